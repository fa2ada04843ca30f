"""The TCP line-stream tracker against the fake adapter on 127.0.0.1.

Oracles: the truth the fake streams (a TCP pose, the target's mounting, the world frame,
the unit); a pose switched at a known time (fresh samples only); one-line
HardwareErrors for a stalled stream, a dropped connection (reconnected at the next
read), a vanished adapter, malformed lines, a stale stream and contradictory units.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stiffbayes.errors import ConfigurationError, HardwareError
from stiffbayes.hardware.stream_tracker import StreamTracker, parse_sample
from stiffbayes.testing.fake_tracker_stream import FakeTrackerStream


def transform(rotvec, xyz):
    t = np.eye(4)
    t[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    t[:3, 3] = xyz
    return t


TCP_A = transform([0.1, 0.2, -1.0], [0.40, -0.15, 0.60])
TCP_B = transform([0.1, 0.2, -1.0], [0.40020, -0.15010, 0.60030])
TARGET = transform([0.0, 0.0, 0.0], [0.5, 0.0, 0.0])  # the reflector at the cantilever's end
WORLD_FROM_BASE = transform([0.0, 0.0, np.pi], [2.0, 0.5, -0.3])  # the tracker stands facing the robot
SD = 10e-6


class Truth:
    def __init__(self, pose):
        self.pose = pose

    def __call__(self):
        return self.pose


def point(tcp):
    return (tcp @ TARGET)[:3, 3]


def table(srv, **kw):
    t = {"host": "127.0.0.1", "port": srv.port, "base_from_world": np.linalg.inv(WORLD_FROM_BASE).tolist(),
         "n_average": 10, "timeout_s": 1.0, "connect_timeout_s": 1.0}
    t.update(kw)
    return t


@pytest.fixture
def truth():
    return Truth(TCP_A)


@pytest.fixture
def server(truth):
    srv = FakeTrackerStream(truth, target_in_tool=TARGET, world_from_base=WORLD_FROM_BASE, noise_m=SD, seed=1,
                            rate_hz=120.0)
    yield srv
    srv.unplug()


def test_line_format_and_config_errors():
    assert parse_sample("12.5 1 2 3", 1e-3)[1].tolist() == [1e-3, 2e-3, 3e-3]
    t, v = parse_sample("12.5 1 2 3 1 0 0 0", 1.0)
    assert t == 12.5 and v.tolist() == [1, 2, 3, 1, 0, 0, 0]
    for bad in ("12.5 1 2", "1 2 3 x", "1 2 3 4 0.5 0 0 0", "nan 1 2 3", ""):
        assert parse_sample(bad, 1.0) is None
    w = "rig.toml [hardware.sensors.tracker]"
    for t, msg in [({"port": 1}, "missing key 'host'"), ({"host": "127.0.0.1"}, "key 'port' must be a port number"),
                   ({"host": "127.0.0.1", "port": 7711, "length_unit": "furlong"}, "key 'length_unit'"),
                   ({"host": "127.0.0.1", "port": 7711, "output": "6d"}, "key 'output'")]:
        with pytest.raises(ConfigurationError, match=msg) as info:
            StreamTracker.from_config(t, where=w, open=False)
        assert "\n" not in str(info.value) and w in str(info.value)


def test_point_reading_in_the_base_frame_fresh_after_each_call(server, truth):
    with StreamTracker.from_config(table(server), where="t") as tr:
        a = tr.read()
        assert a.shape == (3,) and tr.header["length_unit"] == "mm"
        np.testing.assert_allclose(a, point(TCP_A), atol=5 * SD / np.sqrt(10))
        truth.pose = TCP_B
        b = tr.read()
        np.testing.assert_allclose(b - a, point(TCP_B) - point(TCP_A), atol=7 * SD / np.sqrt(10))
        assert tr.last_read_s < 0.5
        # a late buffer: the new pose after waiting, or a refusal
        server.backlog(0.3)
        time.sleep(0.05)
        truth.pose = TCP_A
        np.testing.assert_allclose(tr.read(), point(TCP_A), atol=5 * SD / np.sqrt(10))
        assert tr.last_read_s >= 0.25
        server.backlog(1.5)
        time.sleep(0.05)
        truth.pose = TCP_B
        with pytest.raises(HardwareError, match="taken before the read began"):
            tr.read()


def test_pose_stream_without_header_uses_the_table_unit_and_a_contradiction_is_refused(truth):
    with FakeTrackerStream(truth, fields="pose", length_unit="m", header=False, target_in_tool=TARGET, noise_m=SD,
                           noise_rad=1e-5, clock_offset_s=10.0, clock_rate=1 + 100e-6, seed=2) as srv:
        with StreamTracker.from_config({"host": "127.0.0.1", "port": srv.port, "output": "pose", "length_unit": "m"},
                                       where="t") as tr:
            r = tr.read()
            assert r.shape == (6,)
            want = TCP_A @ TARGET
            np.testing.assert_allclose(r[:3], want[:3, 3], atol=5 * SD / np.sqrt(10))
            np.testing.assert_allclose(r[3:], Rotation.from_matrix(want[:3, :3]).as_rotvec(), atol=5e-5)
    with FakeTrackerStream(truth, length_unit="mm") as srv:
        with StreamTracker.from_config({"host": "127.0.0.1", "port": srv.port, "length_unit": "m"}, where="t") as tr:
            with pytest.raises(HardwareError, match="header says length_unit=mm but the rig table says m"):
                tr.read()


def test_dropped_connection_stalled_stream_garbage_stale_and_a_vanished_adapter(server, truth):
    tol = 5 * SD / np.sqrt(10)
    with StreamTracker.from_config(table(server, timeout_s=0.6), where="t") as tr:
        tr.read()
        server.drop()  # between two reads: the next read reconnects and reads the settled pose
        time.sleep(0.1)
        truth.pose = TCP_B
        np.testing.assert_allclose(tr.read(), point(TCP_B), atol=tol)
        assert tr.n_connects == 2
        # dropped during a read: a clear error, then the next read reconnects
        threading.Timer(0.02, server.drop).start()
        with pytest.raises(HardwareError, match="connection closed by the tracker's adapter") as info:
            tr.read()
        assert "\n" not in str(info.value) and f"127.0.0.1:{server.port}" in str(info.value)
        np.testing.assert_allclose(tr.read(), point(TCP_B), atol=tol)
        for message, inject, undo in [
            ("no sample arrived", lambda: server.stall(True), lambda: server.stall(False)),
            ("malformed packets", lambda: server.set(garbage_rate=1.0), lambda: server.set(garbage_rate=0.0)),
            ("old frame number or timestamp", lambda: server.stale("freeze"), lambda: server.stale(None)),
            ("old frame number or timestamp", lambda: server.clock_jump(-10.0), lambda: server.clock_jump(+10.0)),
        ]:
            inject()
            with pytest.raises(HardwareError, match=message) as info:
                tr.read()
            assert "\n" not in str(info.value)
            undo()
            np.testing.assert_allclose(tr.read(), point(TCP_B), atol=tol)
        server.unplug()
        with pytest.raises(HardwareError, match="no sample arrived|connection closed|cannot connect"):
            tr.read()
        with pytest.raises(HardwareError, match="cannot connect"):
            tr.read()

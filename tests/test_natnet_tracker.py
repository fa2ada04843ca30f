"""The NatNet tracker: the real ``natnet`` client against the fake Motive server on 127.0.0.1.

Oracles: the truth the fake streams (a TCP pose, the body's mounting, the world frame);
the differential reading of two poses against [Δs; log(R₂R₁ᵀ)] of the TCP (the model of
``mechanics.sensors.PoseTracker``); a pose switched at a known time (fresh samples
only: a late buffer, a clock offset, drift and jumps give the new pose or a refusal,
never the old one); one-line HardwareErrors for each fault.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stiffbayes.errors import ConfigurationError, HardwareError
from stiffbayes.hardware.natnet_tracker import NatNetTracker
from stiffbayes.hardware.tracker_samples import InstrumentClock
from stiffbayes.mechanics.sensors import differential
from stiffbayes.testing.fake_natnet import FakeNatNetServer

pytest.importorskip("natnet")


def transform(rotvec, xyz):
    t = np.eye(4)
    t[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    t[:3, 3] = xyz
    return t


TCP_A = transform([0.3, -0.2, 2.0], [0.45, 0.10, 0.52])
TCP_B = transform([0.3004, -0.2001, 2.0003], [0.45012, 0.09995, 0.52021])  # a deflection: 0.25 mm, 0.5 mrad
BODY_IN_TOOL = transform([0.0, 1.2, 0.4], [0.1, 0.0, 0.05])  # the body's axes anywhere on the tool
WORLD_FROM_BASE = transform([-np.pi / 2, 0.0, 0.0], [1.5, -0.2, 0.8])  # Motive's Y-up world
BASE_FROM_WORLD = np.linalg.inv(WORLD_FROM_BASE)


class Truth:
    """The TCP pose the fake streams; switched by the test."""

    def __init__(self, pose):
        self.pose = pose

    def __call__(self):
        return self.pose


def table(srv, **kw):
    t = {"server": "127.0.0.1", "command_port": srv.command_port, "rigid_body": "tool_body",
         "base_from_world": BASE_FROM_WORLD.tolist(), "n_average": 10, "timeout_s": 1.0, "connect_timeout_s": 1.0}
    t.update(kw)
    return t


def expected_pose(tcp):
    t = tcp @ BODY_IN_TOOL
    return np.concatenate([t[:3, 3], Rotation.from_matrix(t[:3, :3]).as_rotvec()])


@pytest.fixture
def truth():
    return Truth(TCP_A)


@pytest.fixture
def server(truth):
    srv = FakeNatNetServer(truth, body_in_tool=BODY_IN_TOOL, world_from_base=WORLD_FROM_BASE, noise_m=20e-6,
                           noise_rad=1e-4, seed=3, clock_offset_s=7321.25)
    yield srv
    srv.unplug()


def test_config_errors_are_one_line_and_name_the_key():
    w = "rig.toml [hardware.sensors.tracker]"
    cases = [({"rigid_body": 1}, "missing key 'server'"),
             ({"server": "127.0.0.1"}, "give key 'rigid_body'"),
             ({"server": "127.0.0.1", "rigid_body": 1, "marker": [1, 1]}, "one of them"),
             ({"server": "127.0.0.1", "rigid_body": 1, "bogus": 2}, "unknown key 'bogus'"),
             ({"server": "motive.local", "rigid_body": 1}, "key 'server' must be an IPv4 address"),
             ({"server": "127.0.0.1", "marker": [1, 1], "output": "pose"}, "a marker gives a point"),
             ({"server": "127.0.0.1", "rigid_body": 1, "base_from_world": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
              "not a rigid transform"),
             ({"server": "127.0.0.1", "rigid_body": 1, "base_from_world": {"quat_wxyz": [1, 1, 0, 0]}}, "unit quaternion"),
             ({"server": "127.0.0.1", "rigid_body": 1, "n_average": 0}, "key 'n_average' must be a positive integer")]
    for t, msg in cases:
        with pytest.raises(ConfigurationError, match=msg) as info:
            NatNetTracker.from_config(t, where=w, open=False)
        assert "\n" not in str(info.value) and w in str(info.value)
    ok = NatNetTracker.from_config({"server": "127.0.0.1", "marker": [1, 1], "sigma": 1e-5, "offset": [0, 0, 0]}, where=w,
                                   open=False)
    assert ok.n_components == 3


def test_pose_reading_is_the_tracked_body_in_the_base_frame_and_differences_as_the_model(server, truth):
    with NatNetTracker.from_config(table(server), where="t") as tr:
        assert tr.server_info.application_name == "Motive" and str(tr.server_info.nat_net_protocol_version) == "4.0.0.0"
        rb = tr.descriptions.rigid_bodies[0]
        assert rb.name == "tool_body" and rb.id_num == 1 and len(rb.markers) == 3 and rb.markers[0].name == "tool_body_1"
        a = tr.read()
        assert a.shape == (6,) and tr.n_components == 6
        sd = 20e-6 / np.sqrt(10)
        np.testing.assert_allclose(a[:3], expected_pose(TCP_A)[:3], atol=5 * sd)
        ra = Rotation.from_rotvec(a[3:]) * Rotation.from_rotvec(expected_pose(TCP_A)[3:]).inv()
        assert ra.magnitude() < 5 * 1e-4 * np.sqrt(3 / 10)
        truth.pose = TCP_B
        b = tr.read()  # the next read sees only frames taken after it was called: the new pose
        d = np.asarray(differential(_pose_sensor(), a, b))
        want_r = Rotation.from_matrix(TCP_B[:3, :3] @ TCP_A[:3, :3].T).as_rotvec()  # log(R_B R_Aᵀ): the mounting cancels
        want_s = (TCP_B @ BODY_IN_TOOL)[:3, 3] - (TCP_A @ BODY_IN_TOOL)[:3, 3]
        np.testing.assert_allclose(d[:3], want_s, atol=7 * sd)
        np.testing.assert_allclose(d[3:], want_r, atol=7 * 1e-4 / np.sqrt(10))
        assert np.linalg.norm(want_s) > 2e-4 and np.linalg.norm(want_r) > 4e-4  # far above the noise
        assert tr.last_read_s < 0.5  # 10 frames at 120 Hz after the call
    # by streaming ID, and a tracked point off the pivot
    r = [0.0, 0.02, 0.0]
    with NatNetTracker.from_config(table(server, rigid_body=1, point_in_body=r, output="point"), where="t") as tr:
        p = tr.read()
        want = (TCP_B @ BODY_IN_TOOL @ transform([0, 0, 0], r))[:3, 3]
        np.testing.assert_allclose(p, want, atol=5 * sd)


def _pose_sensor():
    from stiffbayes.mechanics.sensors import PoseTracker

    return PoseTracker((0.0, 0.0, 0.0), 1e-5)


def test_labeled_marker_as_point_tracker(server, truth):
    t = {k: v for k, v in table(server).items() if k != "rigid_body"} | {"marker": [1, 1]}
    with NatNetTracker.from_config(t, where="t") as tr:
        p = tr.read()
        assert p.shape == (3,)
        np.testing.assert_allclose(p, expected_pose(TCP_A)[:3], atol=5 * 20e-6 / np.sqrt(10))


def test_a_late_buffer_gives_the_new_pose_or_a_refusal_never_the_old(server, truth):
    with NatNetTracker.from_config(table(server, timeout_s=1.0), where="t") as tr:
        a = tr.read()
        server.backlog(0.4)  # from now on every frame arrives 0.4 s after it was taken
        time.sleep(0.05)
        truth.pose = TCP_B
        t0 = time.monotonic()
        b = tr.read()
        took = time.monotonic() - t0
        assert took >= 0.35  # it waited for the frames taken after the call
        np.testing.assert_allclose(b[:3], expected_pose(TCP_B)[:3], atol=5 * 20e-6 / np.sqrt(10))
        assert np.linalg.norm(a[:3] - b[:3]) > 2e-4  # the old pose is far off: a buffered frame would show
        # a backlog longer than the time-out: refused, saying why
        server.backlog(1.6)
        time.sleep(0.05)
        truth.pose = TCP_A
        with pytest.raises(HardwareError, match="taken before the read began") as info:
            tr.read()
        assert "\n" not in str(info.value) and "127.0.0.1" in str(info.value)


def test_clock_offset_drift_and_jumps(truth):
    # the server's clock: 1e5 s ahead and 150 ppm slow; a jump forward is followed, a jump back refused
    srv = FakeNatNetServer(truth, body_in_tool=BODY_IN_TOOL, world_from_base=WORLD_FROM_BASE, noise_m=20e-6,
                           noise_rad=1e-4, seed=4, clock_offset_s=1e5, clock_rate=1 - 150e-6)
    try:
        with NatNetTracker.from_config(table(srv), where="t") as tr:
            for pose in (TCP_A, TCP_B, TCP_A):
                truth.pose = pose
                np.testing.assert_allclose(tr.read()[:3], expected_pose(pose)[:3], atol=5 * 20e-6 / np.sqrt(10))
            srv.clock_jump(+3.0)
            truth.pose = TCP_B
            np.testing.assert_allclose(tr.read()[:3], expected_pose(TCP_B)[:3], atol=5 * 20e-6 / np.sqrt(10))
            srv.clock_jump(-5.0)
            with pytest.raises(HardwareError, match="old frame number or timestamp"):
                tr.read()
    finally:
        srv.unplug()


def test_instrument_clock_estimate_is_never_younger_than_the_truth():
    rng = np.random.default_rng(0)
    c = InstrumentClock(latency_s=0.0, drift_ppm=200.0, warmup_s=0.0)
    o = 42.0
    t_dev = np.arange(0, 20, 1 / 120)
    delay = 0.001 + rng.exponential(0.002, t_dev.size)
    delay[1200:1500] += 0.5  # a backlog of 2.5 s
    for td, dl in zip(t_dev, delay):
        c.add(td + o + dl, td)
        # a sample's mapped time is never later than when it was taken plus the smallest delay
        assert c.host_time(td) <= td + o + 0.0011 + 200e-6 * 20
    assert c.host_time(0.0) >= o  # and never earlier than the truth (the offset is overestimated)


def test_faults_each_end_in_one_line_and_the_next_read_recovers(server, truth):
    sd = 5 * 20e-6 / np.sqrt(10)
    with NatNetTracker.from_config(table(server, timeout_s=0.5), where="t") as tr:
        tr.read()
        for message, inject, undo in [
            ("no sample arrived", lambda: server.silence(True), lambda: server.silence(False)),
            ("malformed packets", lambda: server.set(garbage_rate=1.0), lambda: server.set(garbage_rate=0.0)),
            ("old frame number or timestamp", lambda: server.stale("freeze"), lambda: server.stale(None)),
            ("old frame number or timestamp", lambda: server.stale("replay"), lambda: server.stale(None)),
            ("not tracked", lambda: server.untrack(True), lambda: server.untrack(False)),
        ]:
            inject()
            time.sleep(server.latency_s + 2.0 / server.rate_hz)  # frames already on their way when the fault began are not it
            with pytest.raises(HardwareError, match=message) as info:
                tr.read()
            assert "\n" not in str(info.value) and f"127.0.0.1:{server.command_port}" in str(info.value)
            undo()
            np.testing.assert_allclose(tr.read()[:3], expected_pose(TCP_A)[:3], atol=sd)
        port = server.command_port
        server.unplug()  # Motive quits
        with pytest.raises(HardwareError, match="no sample arrived"):
            tr.read()
        with pytest.raises(HardwareError, match="no answer to the connection request"):
            tr.read()
        again = FakeNatNetServer(truth, command_port=port, body_in_tool=BODY_IN_TOOL, world_from_base=WORLD_FROM_BASE,
                                 noise_m=20e-6, seed=5, clock_offset_s=3.0)  # restarted: a new clock
        try:
            truth.pose = TCP_B
            np.testing.assert_allclose(tr.read()[:3], expected_pose(TCP_B)[:3], atol=sd)
        finally:
            again.unplug()


def test_outlier_frames_are_dropped(server, truth):
    n = {"i": 0}
    spike = TCP_A.copy()
    spike[:3, 3] += [0.004, 0.0, 0.0]

    def pose():
        n["i"] += 1
        return spike if n["i"] % 6 == 0 else TCP_A

    server.set(pose_fn=pose)
    with NatNetTracker.from_config(table(server, n_average=12), where="t") as tr:
        p = tr.read()
        assert tr.last_stats["n_rejected"] >= 1
        np.testing.assert_allclose(p[:3], expected_pose(TCP_A)[:3], atol=5 * 20e-6 / np.sqrt(8))


def test_the_campaign_opens_it_by_entry_point_and_checks_its_components(server):
    from stiffbayes.campaign.backends import open_instrument
    from stiffbayes.mechanics.sensors import PointTracker, PoseTracker

    t = table(server) | {"driver": "natnet"}
    inst = open_instrument("tracker", t, PoseTracker((0.1, 0.0, 0.05), 1e-5), "rig.toml")
    try:
        assert isinstance(inst, NatNetTracker) and inst.read().shape == (6,)
    finally:
        inst.close()
    with pytest.raises(ConfigurationError, match="reads 6 component\\(s\\) but rig sensor 'tracker' \\(point_tracker\\) has 3"):
        open_instrument("tracker", t, PointTracker((0.1, 0.0, 0.05), 1e-5), "rig.toml")

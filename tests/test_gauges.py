"""Several gauges at once, fresh samples only, the gauge box and sensor plug-ins (real pyserial on ptys).

Oracles: the values the fake devices encode (exact to their resolution), the device
counters (lines sent, requests answered: one acquisition per joint reading of a box),
the port's exclusive lock (a box is opened once), wall-clock bounds (concurrent reads),
and for freshness a naive reader of the same stream that does read the old pose: the
stale data is really there, and the reader under test refuses it or reads the new pose.
"""

import importlib
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import serial

from stiffbayes.errors import ConfigurationError, HardwareError
from stiffbayes.hardware.sample_set import DeviceClock, read_together
from stiffbayes.hardware.serial_box import SerialBoxChannel, open_boxes
from stiffbayes.hardware.serial_sensor import SerialSensor
from stiffbayes.testing.fake_serial import FakeSerialBox, FakeSerialDevice

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
TIMED = {"preset": "distance", "timestamp": True}


def late_backlog(dev, value, n, age_s=0.02, after_s=0.1):
    """The device goes quiet, then (``after_s`` later, the read has begun) sends ``n`` old samples of
    ``value`` stamped ``age_s`` and more before now, then streams on."""
    dev.silence()
    dev.backlog(value, n, age_s=age_s)
    threading.Timer(after_s, dev.silence, (False,)).start()


def _box_table(port, channel, **kw):
    return {"driver": "serial-box", "port": port, "channels": 3, "channel": channel, "n_average": 6, "timeout_s": 0.5, **kw}


# ============================================================ several sensors, one timestamp
def test_three_gauges_on_three_ports_are_read_together():
    x = {"a": 0.0123, "b": -0.0045, "c": 0.0301}
    devs = [FakeSerialDevice(lambda k=k: x[k], protocol="distance", rate_hz=50.0, decimals=5) for k in x]
    sensors = {k: SerialSensor(d.port, protocol="distance", n_average=5, timeout=0.5) for k, d in zip(x, devs)}
    try:
        t0 = time.monotonic()
        one = sensors["a"].read()
        single = time.monotonic() - t0  # >= 6 lines at 50 Hz
        t_wall = time.time()
        t0 = time.monotonic()
        values, t = read_together(sensors)
        together = time.monotonic() - t0
        assert list(values) == ["a", "b", "c"] and all(v.shape == (1,) and v.dtype == np.float64 for v in values.values())
        for k in x:
            assert values[k][0] == pytest.approx(x[k], abs=1e-8)
        assert one[0] == pytest.approx(x["a"], abs=1e-8)
        assert t_wall <= t <= t_wall + together  # the common timestamp: when the reads began
        assert single > 0.09 and together < 1.6 * single  # concurrent, not one after the other (3x)
        # one gauge fails: its one-line error, after the others ended
        devs[1].silence()
        with pytest.raises(HardwareError, match=rf"sensor on {devs[1].port}: no complete line") as info:
            read_together(sensors)
        assert "\n" not in str(info.value)
    finally:
        for s in sensors.values():
            s.close()
        for d in devs:
            d.stop()


def test_read_together_keeps_the_order_and_the_error_type():
    class Fixed:
        def __init__(self, v, err=None):
            self.v, self.err, self.n = v, err, 0

        def read(self):
            self.n += 1
            if self.err:
                raise self.err
            return [self.v, 2 * self.v]

    vals, _t = read_together({"z": Fixed(1.0), "a": Fixed(2.0)})
    assert list(vals) == ["z", "a"] and vals["a"].tolist() == [2.0, 4.0]
    vals, _t = read_together({"only": Fixed(3.0)})
    assert vals["only"].tolist() == [3.0, 6.0]
    first, second = HardwareError("first"), ConfigurationError("second")
    sensors = {"ok": Fixed(1.0), "b": Fixed(0, second), "a": Fixed(0, first)}
    with pytest.raises(ConfigurationError, match="second"):  # the first in the sensors' order
        read_together(sensors)
    assert all(s.n == 1 for s in sensors.values())


# ============================================================ the box
@pytest.mark.parametrize("mode", ["stream", "poll"])
def test_box_channels_share_one_port_and_one_acquisition(mode):
    x = [0.0011, -0.0022, 0.0033]
    req = {"request": "R"} if mode == "poll" else {}
    with FakeSerialBox([lambda i=i: x[i] for i in range(3)], mode=mode, request=b"R", rate_hz=400.0, decimals=4) as box:
        chans = {f"g{i}": SerialBoxChannel.from_config(_box_table(box.port, i, **req), where=f"g{i}") for i in (1, 2, 3)}
        try:
            assert open_boxes() == {box.port: 3}
            with pytest.raises(HardwareError, match="could not open the serial port.*lock"):
                SerialSensor(box.port, protocol="distance")  # opened once, exclusively, by the box
            for k in range(2):
                n0 = box.n_requests
                values, _t = read_together(chans)
                for i in (1, 2, 3):
                    assert values[f"g{i}"][0] == pytest.approx(x[i - 1], abs=1e-9)
                if mode == "poll":
                    assert box.n_requests - n0 == 6  # one acquisition for the three channels
            x[1] = -0.0025  # a channel read alone: a fresh acquisition
            assert chans["g2"].read()[0] == pytest.approx(-0.0025, abs=1e-9)
            assert chans["g2"].last_stats["n_samples"] == 6
            # the same box given other keys, the same channel twice: refused, naming the table
            with pytest.raises(ConfigurationError, match=r"g4: key 'n_average' = 7 differs from 6"):
                SerialBoxChannel.from_config(_box_table(box.port, 1, n_average=7, **req), where="g4")
            with pytest.raises(ConfigurationError, match="channel 2 of the box .* already read"):
                SerialBoxChannel.from_config(_box_table(box.port, 2, **req), where="g5")
        finally:
            for c in chans.values():
                c.close()
        assert open_boxes() == {}
        serial.Serial(box.port, exclusive=True).close()  # the last channel closed the port


def test_box_faults_are_one_line_errors_for_every_channel():
    x = [0.001, 0.002, 0.003]
    with FakeSerialBox([lambda i=i: x[i] for i in range(3)], rate_hz=400.0) as box:
        chans = {f"g{i}": SerialBoxChannel.from_config(_box_table(box.port, i), where=f"g{i}") for i in (1, 2, 3)}
        try:
            box.set(garbage_rate=1.0)
            t0 = time.monotonic()
            with pytest.raises(HardwareError, match=r"unparseable lines.*expected lines matching 'ch1 ch2 ch3'") as info:
                read_together(chans)
            assert "\n" not in str(info.value) and time.monotonic() - t0 < 1.0  # one acquisition failed, not three
            box.set(garbage_rate=0.0)
            box.silence()
            with pytest.raises(HardwareError, match="no complete line within the 0.5 s"):
                chans["g3"].read()
            box.silence(False)
            box.inject(b"1.0 2.0\n")  # a line with a channel missing is skipped and counted
            vals, _t = read_together(chans)
            assert vals["g3"][0] == pytest.approx(0.003, abs=1e-9)
            box.unplug()
            with pytest.raises(HardwareError, match="device disconnected or unreadable"):
                read_together(chans)
        finally:
            for c in chans.values():
                c.close()


def test_box_config_errors_name_the_table_and_key():
    base = {"port": "/dev/x", "channels": 3, "channel": 1}
    for extra, msg in [({"channel": 4}, "'channel' 4 is beyond the box's 3 channels"), ({"channels": 0}, "'channels'"),
                       ({"unit": "furlong"}, "'unit' 'furlong'"), ({"colour": 1}, "unknown key 'colour'"),
                       ({"unit": "V"}, "needs keys 'length_m' and 'supply_volts'"), ({"timestamp": "yes"}, "'timestamp'")]:
        with pytest.raises(ConfigurationError, match=msg) as info:
            SerialBoxChannel.from_config({**base, **extra}, where="rig.toml [hardware.sensors.g1]", open=False)
        assert str(info.value).startswith("rig.toml [hardware.sensors.g1]:")
    with pytest.raises(ConfigurationError, match="missing key 'channel'"):
        SerialBoxChannel.from_config({"port": "/dev/x", "channels": 2}, open=False)
    ch = SerialBoxChannel.from_config({**base, "unit": "mV", "length_m": 1.0, "supply_volts": 10.0}, open=False)
    assert ch.box is None and open_boxes() == {}  # validated only


# ============================================================ fresh samples only
def test_a_stale_input_buffer_from_the_old_pose_is_discarded():
    pose = {"x": 0.010}
    with FakeSerialDevice(lambda: pose["x"], protocol="distance", rate_hz=500.0) as dev:
        with SerialSensor(dev.port, protocol="distance", n_average=10, timeout=0.5) as s:
            assert s.read()[0] == pytest.approx(0.010)
            time.sleep(0.1)  # ~50 lines of the old pose wait in the input buffer ...
            pose["x"] = 0.020  # ... the arm moved and settled
            assert s.read()[0] == pytest.approx(0.020)  # only what came after the call
    # poll mode: an old answer left in the buffer is not taken for the new one
    with FakeSerialDevice(lambda: pose["x"], protocol="distance", mode="poll", request=b"R") as dev:
        with SerialSensor(dev.port, protocol="distance", request="R", n_average=3, timeout=0.5) as s:
            assert s.read()[0] == pytest.approx(0.020)
            dev.send_now(b"D=10.000 mm\nD=10.000 mm\n")  # the old pose's answers, late
            time.sleep(0.05)
            assert s.read()[0] == pytest.approx(0.020) and s.last_stats["n_bad_lines"] == 0
    # the naive reader (no flush) of such a buffer reads the old pose: the oracle is real
    with FakeSerialDevice(lambda: pose["x"], protocol="distance", rate_hz=500.0) as dev:
        with serial.Serial(dev.port, 115200, timeout=0.5) as raw:
            raw.reset_input_buffer()
            time.sleep(0.05)
            pose["x"] = 0.030
            raw.readline()
            assert raw.readline().startswith(b"D=20.")


@pytest.mark.parametrize("skew, rate", [(-5000.0, 1.0), (3600.0, 1.0 + 1e-4), (0.0, 1.0)])
def test_a_backlog_of_old_timestamped_samples_is_refused_with_any_clock_skew(skew, rate):
    pose = {"x": 0.010}
    with FakeSerialDevice(lambda: pose["x"], protocol="distance", timestamps=True, clock_skew_s=skew, clock_rate=rate,
                          rate_hz=500.0, noise_m=1e-7, seed=2) as dev:
        with SerialSensor(dev.port, protocol=TIMED, n_average=10, timeout=0.5) as s:
            assert s.protocol.has_time
            assert s.read()[0] == pytest.approx(0.010, abs=1e-6)
            o, span = s.clock.offset()
            assert span >= 0.25 and 0.0 <= (time.monotonic() * rate + skew - time.monotonic()) + o < 0.05 + abs(rate - 1) * 1e4
            pose["x"] = 0.020  # the arm moved; once the read began the device sends its buffer of the old pose:
            late_backlog(dev, 0.010, 300)  # 300 samples, the newest 20 ms before the read
            t0 = time.monotonic()
            r = s.read()[0]
            assert r == pytest.approx(0.020, abs=1e-6), s.last_stats  # correct ...
            assert s.last_stats["n_stale"] >= 299 and time.monotonic() - t0 < 0.4  # ... by refusing the backlog
        # the same backlog through a reader that ignores the timestamps: the old pose
        naive = {"pattern": r"T=\S+\s+D=(?P<value>\S+) mm", "quantity": "distance", "unit": "mm"}
        with SerialSensor(dev.port, protocol=naive, n_average=10, timeout=0.5) as s:
            late_backlog(dev, 0.010, 300)
            assert s.read()[0] == pytest.approx(0.010, abs=1e-6)


def test_a_stuck_stream_is_refused_never_averaged():
    pose = {"x": 0.010}
    with FakeSerialDevice(lambda: pose["x"], protocol="distance", timestamps=True, clock_skew_s=77.0, rate_hz=300.0) as dev:
        with SerialSensor(dev.port, protocol=TIMED, n_average=5, timeout=0.3) as s:
            s.read()
            dev.freeze()  # repeats its last line (value and timestamp) from now on
            pose["x"] = 0.020
            with pytest.raises(HardwareError, match=r"no fresh sample within the 0.3 s time-out: \d+ lines were "
                                                    r"timestamped before the read") as info:
                s.read()
            assert dev.port in str(info.value) and "\n" not in str(info.value)
            dev.freeze(False)
            assert s.read()[0] == pytest.approx(0.020, abs=1e-9)  # live again: correct


def test_timestamped_box_with_a_skewed_clock_and_a_backlog():
    x = [0.001, 0.002, 0.003]
    with FakeSerialBox([lambda i=i: x[i] for i in range(3)], timestamps=True, clock_skew_s=-123.0, rate_hz=400.0) as box:
        chans = {f"g{i}": SerialBoxChannel.from_config(_box_table(box.port, i, timestamp=True), where=f"g{i}")
                 for i in (1, 2, 3)}
        try:
            read_together(chans)
            x[:] = [0.011, 0.012, 0.013]
            late_backlog(box, [0.001, 0.002, 0.003], 200)
            vals, _t = read_together(chans)
            assert [vals[f"g{i}"][0] for i in (1, 2, 3)] == pytest.approx([0.011, 0.012, 0.013], abs=1e-9)
            assert chans["g1"].last_stats["n_stale"] >= 199
        finally:
            for c in chans.values():
                c.close()


def test_device_clock_estimate():
    c = DeviceClock(window_s=1.0, min_span_s=0.1)
    assert c.offset() == (None, 0.0) and not c.trusted and not c.fresh(0.0, 0.0)
    for i, delay in enumerate([0.010, 0.002, 0.030, 0.004]):  # device clock = host - 100 s
        c.add(10.0 + 0.05 * i + delay, 10.0 + 0.05 * i - 100.0)
    o, span = c.offset()
    assert o == pytest.approx(100.002) and span == pytest.approx(0.144) and c.trusted
    assert c.fresh(10.2 - 100.0, 10.2) and not c.fresh(10.19 - 100.0, 10.195)
    c.add(20.0, 19.9 - 100.0)  # the window moved on: only the last line counts
    assert c.offset()[0] == pytest.approx(100.1)


# ============================================================ the example rig, plug-ins
def test_example_rig_with_three_dial_gauges_loads():
    from stiffbayes.campaign.rig import load_rig, rig_from_dict
    from stiffbayes.hardware.config import HardwareConfig
    from stiffbayes.mechanics.sensors import DialGauge

    rig = load_rig(EXAMPLES / "rig_three_gauges.toml")
    assert list(rig.sensors) == ["gauge_x", "gauge_y", "gauge_z"]
    axes = np.stack([np.asarray(s.axis_base) for s in rig.sensors.values()])
    assert all(isinstance(s, DialGauge) for s in rig.sensors.values()) and np.allclose(axes, np.eye(3))
    hw = HardwareConfig.from_rig(rig)
    assert hw.is_real and hw.load_handler == "operator"
    assert [t["port"] for t in hw.sensors.values()] == ["/dev/ttyUSB0", "/dev/ttyUSB1", "/dev/ttyUSB2"]
    # the commented alternative: the three on one box
    import tomllib

    doc = tomllib.loads((EXAMPLES / "rig_three_gauges.toml").read_text())
    doc["hardware"]["sensors"] = {nm: {"driver": "serial-box", "port": "/dev/ttyACM0", "channels": 3, "channel": i + 1,
                                       "unit": "mm", "timestamp": True} for i, nm in enumerate(rig.sensors)}
    hw = HardwareConfig.from_rig(rig_from_dict(doc, where="box rig"))
    for nm, t in hw.sensors.items():
        SerialBoxChannel.from_config({k: v for k, v in t.items() if k != "driver"}, where=nm, open=False)


def test_plugin_sensor_example_is_a_driver_only_when_allowed(monkeypatch):
    from stiffbayes.campaign.backends import open_instrument
    from stiffbayes.mechanics.sensors import DialGauge

    monkeypatch.syspath_prepend(str(EXAMPLES))
    spec = "plugin_sensor:DigimaticGauge"
    model = DialGauge([1.0, 0.0, 0.0], [0.5, 0.0, 0.0], 2e-6)
    pose = {"x": 0.012345}
    sys.modules.pop("plugin_sensor", None)
    with FakeSerialDevice(lambda: pose["x"], mode="poll", request=b"1", terminator=b"\r",
                          encode=lambda x: f"01A{x * 1e3:+010.3f}".encode()) as dev:
        table = {"driver": spec, "port": dev.port, "n_average": 3}
        with pytest.raises(ConfigurationError, match=r"rig.toml \[hardware.sensors.g\]: driver 'plugin_sensor:DigimaticGauge' "
                                                     r"names code to import.*--allow-driver"):
            open_instrument("g", table, model, "rig.toml")
        assert "plugin_sensor" not in sys.modules  # refused before anything was imported
        g = open_instrument("g", table, model, "rig.toml", allow=(spec,))
        try:
            assert g.read()[0] == pytest.approx(0.012345, abs=1e-9) and dev.n_requests == 3
            dev.silence()
            with pytest.raises(HardwareError, match="sensor 'g'.*no valid answer") as info:
                g.read()
            assert "\n" not in str(info.value)
            dev.silence(False)
            dev.set(garbage_rate=1.0)
            with pytest.raises(HardwareError, match="sensor 'g'"):
                g.read()
        finally:
            g.close()
        with pytest.raises(ConfigurationError, match="expected keys port"):
            open_instrument("g", {"driver": spec, "baud": 9600}, model, "rig.toml", allow=(spec,))
    assert importlib.import_module("plugin_sensor").DigimaticGauge.n_components == 1


def test_box_with_addressed_requests():
    x = [0.0011, -0.0022, 0.0033, 0.0044]
    with FakeSerialBox([lambda i=i: x[i] for i in range(4)], mode="poll", request=b"M", addressed=True, timestamps=True,
                       clock_skew_s=9.0, decimals=4) as box:
        table = dict(request="M{channel}", timestamp=True)
        chans = {f"g{i}": SerialBoxChannel.from_config({**_box_table(box.port, i, **table), "channels": 4}, where=f"g{i}")
                 for i in (1, 3, 4)}  # channel 2 not in use: never asked
        try:
            read_together(chans)
            n0 = box.n_requests
            box.inject(b"junk\n")  # a bad answer: the same channel is asked again
            vals, _t = read_together(chans)
            assert [vals[f"g{i}"][0] for i in (1, 3, 4)] == pytest.approx([0.0011, 0.0033, 0.0044], abs=1e-9)
            assert box.n_requests - n0 == 3 * 6 + 1 and chans["g1"].last_stats["n_bad_lines"] == 1
        finally:
            for c in chans.values():
                c.close()

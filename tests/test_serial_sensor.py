"""The serial displacement sensor, read by the real pyserial from a device on a pty pair.

Oracles: seed 000 eq. 112 (x = (L / V_s) V_o) computed by hand, unit factors, the
standard error sigma / sqrt(N) of an average, and exact counts of injected faults.
"""

import os
import time

import numpy as np
import pytest
import serial

from stiffbayes.errors import ConfigurationError, HardwareError, StiffbayesError
from stiffbayes.hardware.serial_sensor import Calibration, LineProtocol, SerialSensor, robust_mean
from stiffbayes.testing.fake_serial import FakeSerialDevice

L, VS = 0.5, 5.0  # wire length [m], supply [V]
CAL = Calibration(length_m=L, supply_volts=VS)


def test_fake_device_is_a_real_tty_for_pyserial():
    with FakeSerialDevice(lambda: 0.2, length_m=L, supply_volts=VS) as dev:
        assert dev.port.startswith("/dev/pts/") and os.path.exists(dev.port)
        with serial.Serial(dev.port, 115200, timeout=1.0) as ser:
            ser.reset_input_buffer()
            ser.readline()  # maybe a fragment
            assert ser.readline() == b"V=2.000000\n"  # (V_s / L) x, eq. 111
    assert not os.path.exists(dev.port)


def test_volts_calibration_eq_112_and_zero():
    x_true = 0.123456  # m
    with FakeSerialDevice(lambda: x_true, length_m=L, supply_volts=VS, decimals=6) as dev:
        volts = x_true * VS / L  # what the device sends: 1.234560 V
        with SerialSensor(dev.port, calibration=CAL, n_average=5, timeout=1.0) as s:
            r = s.read()
            assert r.shape == (1,) and r.dtype == np.float64
            # x = (L / V_s) V_o, to the device's 1e-6 V resolution (1e-7 m)
            assert abs(r[0] - (L / VS) * round(volts, 6)) < 1e-12
            assert s.last_stats["n_samples"] == 5 and s.last_stats["n_bad_lines"] == 0
        zeroed = SerialSensor(dev.port, calibration=Calibration(L, VS, zero_m=0.1), n_average=3)
        assert abs(zeroed.read()[0] - (x_true - 0.1)) < 1e-7
        assert abs(zeroed.tare() - x_true) < 1e-7
        assert abs(zeroed.read()[0]) < 1e-7
        zeroed.close()
        assert not zeroed.is_open


@pytest.mark.parametrize(
    "line, metres",
    [
        (b"D=12.345 mm", 0.012345),
        (b"D=1.2345 cm", 0.012345),
        (b"D=0.012345 m", 0.012345),
        (b"D=12345 um", 0.012345),
        (b"D = -12.345", -0.012345),  # default unit mm
        (b"D=1.2e1 mm", 0.012),
    ],
)
def test_distance_protocol_units(line, metres):
    with FakeSerialDevice(encode=lambda x: line) as dev, SerialSensor(dev.port, protocol="distance", n_average=3) as s:
        assert s.read()[0] == pytest.approx(metres, rel=1e-12)


def test_poll_mode_one_request_per_sample_and_crlf():
    with FakeSerialDevice(lambda: 0.0315, protocol="distance", mode="poll", request=b"MEAS?", terminator=b"\r\n") as dev:
        with SerialSensor(dev.port, protocol="distance", request="MEAS?", n_average=7, timeout=1.0) as s:
            assert s.protocol.mode == "poll" and s.protocol.request == b"MEAS?\n"
            assert s.read()[0] == pytest.approx(0.0315, abs=1e-9)
            assert dev.n_requests == 7 and dev.n_lines == 7
        # the device answers ERR to an unknown request: too many bad lines, clear error
        with SerialSensor(dev.port, protocol="distance", request="X", n_average=3, max_bad_lines=4) as s:
            with pytest.raises(HardwareError, match=r"5 unparseable lines.*ERR unknown command") as info:
                s.read()
            assert dev.port in str(info.value)


def test_averaging_reduces_noise_as_sqrt_n():
    sigma, n = 2e-4, 200
    with FakeSerialDevice(lambda: 0.05, length_m=L, supply_volts=VS, noise_m=sigma, seed=1, rate_hz=2000) as dev:
        with SerialSensor(dev.port, calibration=CAL, n_average=n, timeout=1.0) as s:
            errors = [s.read()[0] - 0.05 for _ in range(3)]
            stats = s.last_stats
    # the standard error is sigma / sqrt(n) = 1.4e-5; 4 standard errors
    assert max(abs(e) for e in errors) < 4 * sigma / np.sqrt(n)
    assert stats["std"] == pytest.approx(sigma, rel=0.2)


def test_robust_mean_rejects_outliers():
    rng = np.random.default_rng(0)
    x = 0.01 + rng.normal(0.0, 1e-5, 100)
    x[:8] += 5e-3  # one-sided spikes: the plain mean is off by 4e-4
    mean, keep = robust_mean(x)
    assert abs(np.mean(x) - 0.01) > 3e-4
    assert abs(mean - 0.01) < 4e-6
    assert not keep[:8].any() and keep[8:].mean() > 0.97
    # quantised readings (MAD = 0) are all kept
    q = np.array([1.0] * 6 + [1.001] * 4)
    m, keep = robust_mean(q)
    assert keep.all() and m == pytest.approx(1.0004)
    m, keep = robust_mean(np.full(5, 2.5))
    assert keep.all() and m == 2.5


def test_outliers_garbage_and_partial_lines_from_the_device():
    x_true = 0.2
    with FakeSerialDevice(
        lambda: x_true,
        length_m=L,
        supply_volts=VS,
        noise_m=1e-6,
        outlier_rate=0.1,
        outlier_m=0.02,
        garbage_rate=0.1,
        partial_rate=0.1,
        seed=7,
    ) as dev:
        with SerialSensor(dev.port, calibration=CAL, n_average=60, timeout=1.0, max_bad_lines=60) as s:
            r = s.read()[0]
            st = s.last_stats
        assert dev.n_garbage > 0 and dev.n_partial > 0 and dev.n_outliers > 0
    assert abs(r - x_true) < 2e-6  # 0.02 m spikes rejected
    assert st["n_rejected"] >= 1 and st["n_used"] + st["n_rejected"] == 60
    # every partial line spoils the line it is glued to: at least one bad line each
    assert st["n_bad_lines"] >= 2


def test_injected_bytes_are_skipped_and_counted():
    with FakeSerialDevice(lambda: 0.1, length_m=L, supply_volts=VS, mode="poll") as dev:
        with SerialSensor(dev.port, calibration=CAL, request="R", n_average=4) as s:
            dev.inject(b"\xff\xfe\x00junk\n")  # a garbage line before the answer
            assert s.read()[0] == pytest.approx(0.1, abs=1e-9)
            assert s.last_stats["n_bad_lines"] == 1
            dev.inject(b"V=1.2")  # a fragment glued to the answer
            assert s.read()[0] == pytest.approx(0.1, abs=1e-9)
            assert s.last_stats["n_bad_lines"] == 1 and s.n_bad_lines_total == 2
            assert dev.n_requests == 10  # a bad answer is asked again
            dev.inject(b"x" * 1000)  # a runaway line without terminator
            assert s.read()[0] == pytest.approx(0.1, abs=1e-9)
            assert s.last_stats["n_bad_lines"] >= 1


def test_garbage_only_raises_a_clear_error():
    with FakeSerialDevice(lambda: 0.1, garbage_rate=1.0) as dev, SerialSensor(dev.port, calibration=CAL, n_average=5) as s:
        with pytest.raises(HardwareError, match=r"unparseable lines while reading 5 samples") as info:
            s.read()
        assert dev.port in str(info.value) and "\n" not in str(info.value)


def test_silence_times_out_naming_port_and_time_out_then_recovers():
    with FakeSerialDevice(lambda: 0.1, length_m=L, supply_volts=VS) as dev:
        with SerialSensor(dev.port, calibration=CAL, n_average=3, timeout=0.3) as s:
            s.read()
            dev.silence()
            t0 = time.monotonic()
            with pytest.raises(HardwareError, match=r"no complete line within the 0.3 s time-out") as info:
                s.read()
            assert 0.25 < time.monotonic() - t0 < 1.5
            assert dev.port in str(info.value)
            dev.silence(False)
            assert s.read()[0] == pytest.approx(0.1, abs=1e-6)


def test_poll_timeout_mentions_the_request():
    with FakeSerialDevice(lambda: 0.1, mode="poll") as dev, SerialSensor(dev.port, calibration=CAL, request="R", timeout=0.2) as s:
        dev.silence()
        with pytest.raises(HardwareError, match=r"time-out after the request b'R\\n'"):
            s.read()


@pytest.mark.parametrize("mode", ["stream", "poll"])
def test_unplugged_device_gives_a_clear_error_and_the_port_vanishes(mode):
    dev = FakeSerialDevice(lambda: 0.1, length_m=L, supply_volts=VS, mode=mode)
    s = SerialSensor(dev.port, calibration=CAL, request="R" if mode == "poll" else None, n_average=3, timeout=0.5)
    assert s.read()[0] == pytest.approx(0.1, abs=1e-6)
    dev.unplug()
    with pytest.raises(HardwareError, match=r"device disconnected or unreadable") as info:
        s.read()
    assert isinstance(info.value, StiffbayesError) and dev.port in str(info.value)
    assert not s.is_open
    with pytest.raises(HardwareError, match=r"could not open the serial port"):
        s.read()  # the next read tries to reopen: the port is gone
    s.close()


def test_open_of_a_missing_port():
    with pytest.raises(HardwareError, match=r"sensor on /dev/does-not-exist: could not open"):
        SerialSensor("/dev/does-not-exist", calibration=CAL)
    s = SerialSensor("/dev/does-not-exist", calibration=CAL, open=False)  # lazy: fails at read
    with pytest.raises(HardwareError, match="could not open"):
        s.read()


def test_port_is_opened_exclusively():
    with FakeSerialDevice(lambda: 0.1) as dev, SerialSensor(dev.port, calibration=CAL) as first:
        with pytest.raises(HardwareError, match=r"could not open the serial port.*lock"):
            SerialSensor(dev.port, calibration=CAL)
        assert first.read()[0] == pytest.approx(0.1, abs=1e-6)


def test_value_fn_feeds_a_simulated_deflection():
    state = {"x": 0.3000}
    with FakeSerialDevice(lambda: state["x"], length_m=L, supply_volts=VS) as dev:
        with SerialSensor(dev.port, calibration=CAL, n_average=5) as s:
            unloaded = s.read()[0]
            state["x"] = 0.3000 - 2.5e-4  # the load pulls the tool 0.25 mm towards the anchor
            loaded = s.read()[0]
    assert loaded - unloaded == pytest.approx(-2.5e-4, abs=2e-7)


def test_from_config_and_its_errors():
    with FakeSerialDevice(lambda: 0.25, length_m=1.0, supply_volts=10.0, mode="poll", request=b"R") as dev:
        cfg = {
            "port": dev.port,
            "baudrate": 9600,
            "protocol": "volts",
            "request": "R\n",
            "length_m": 1.0,
            "supply_volts": 10.0,
            "zero": 0.05,
            "n_average": 4,
            "timeout_s": 0.5,
            "type": "wire_potentiometer",  # the measurement model's keys are ignored
            "anchor": [0.0, 0.0, 0.0],
        }
        with SerialSensor.from_config(cfg) as s:
            assert s.baudrate == 9600 and s.n_average == 4 and s.timeout == 0.5
            assert s.read()[0] == pytest.approx(0.20, abs=1e-6)
        custom = {
            "port": dev.port,
            "protocol": {"pattern": r"V=(?P<value>[-+0-9.]+)", "quantity": "volts", "request": "R"},
            "length_m": 2.0,
            "supply_volts": 10.0,
        }
        with SerialSensor.from_config(custom) as s:
            assert s.read()[0] == pytest.approx(0.50, abs=1e-6)  # same volts, twice the wire
    base = {"port": "/dev/null-sensor", "length_m": 1.0, "supply_volts": 10.0}
    bad = [
        ({"baud": 9600}, "unknown key 'baud'"),
        ({"n_average": 0}, "'n_average' must be a positive integer"),
        ({"n_average": 2.5}, "'n_average'"),
        ({"timeout_s": -1}, "'timeout_s' must be a positive number"),
        ({"zero": "x"}, "'zero'"),
        ({"protocol": "morse"}, "unknown protocol 'morse'"),
        ({"protocol": {"pattern": "V=(\\d+"}}, "not a valid regular expression"),
        ({"protocol": {"pattern": "V=(\\d+)"}}, "named group"),
        ({"protocol": {"preset": "distance", "unit": "furlong"}}, "unknown unit 'furlong'"),
        ({"protocol": {"pattern": "x", "colour": 1}}, "unknown key 'colour'"),
        ({"max_bad_lines": -1}, "'max_bad_lines'"),
    ]
    for extra, msg in bad:
        with pytest.raises(ConfigurationError, match=msg) as info:
            SerialSensor.from_config({**base, **extra}, open=False)
        assert str(info.value).startswith("[sensor]")
    with pytest.raises(ConfigurationError, match="missing key 'port'"):
        SerialSensor.from_config({"length_m": 1.0})
    with pytest.raises(ConfigurationError, match="missing key 'supply_volts'"):
        SerialSensor.from_config({"port": "/dev/x", "length_m": 1.0}, open=False)
    # a distance protocol needs no potentiometer calibration
    s = SerialSensor.from_config({"port": "/dev/x", "protocol": "distance"}, open=False)
    assert s.protocol.quantity == "distance"


def test_line_protocol_parsing():
    p = LineProtocol.from_spec("volts")
    assert p.parse(b"V=1.25") == (1.25, "V")
    assert p.parse(b"  V = -0.5 mV\r") == (-0.5, "mV")
    assert p.to_base(*p.parse(b"V=250 mV")) == pytest.approx(0.25)
    for junk in (b"V=1.2V=1.3", b"V=", b"D=1.0 mm", b"\xff\xfe", b"V=nan", b"V=1e999", b""):
        assert p.parse(junk) is None, junk
    with pytest.raises(ConfigurationError, match="needs calibration length_m"):
        SerialSensor("/dev/x", protocol="volts", open=False)

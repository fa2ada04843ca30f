"""The force meters of [hardware.force_meter], each against a faithful fake on 127.0.0.0/8.

- ur-wrist-ft: the real ur_rtde client (URRobot) against the fake UR controller, whose
  FkPlant streams a known wrench plus seeded Gaussian noise (ft_noise) offset by the
  zeroFtSensor it receives through ur_rtde's control script;
- ati-netft: our RDT client against stiffbayes.testing.fake_netft (the Net F/T's UDP
  packet layout); silence and garbage;
- modbus-loadcell: pymodbus's client against pymodbus's own server (TCP), and over a
  pty pair (RTU framer); server gone.

Oracles: the plant's / server's true wrench (a mean of n noisy samples within 5 σ/√n),
the controller's command log (zeroFtSensor sent), the packet counts, the wrench of a
pull of the measured magnitude along its nominal line (wrench_base), one-line errors.
"""

from __future__ import annotations

import numpy as np
import pytest

from stiffbayes.errors import ConfigurationError, HardwareError
from stiffbayes.testing.fake_ur import FakeURController

TRUE_WRENCH = np.array([3.0, -12.0, -30.0, 1.5, -0.6, 0.25])
SF, SM = 3.5, 0.2


# ============================================================== ur-wrist-ft
@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    log = tmp_path_factory.mktemp("fake_ur_ft") / "commands.jsonl"
    with FakeURController(log_path=log, control_hz=125.0, plant_kwargs={"wrench": [0.0] * 6}, ft_noise=(SF, SM),
                          ft_seed=3) as f:
        yield f


@pytest.fixture(scope="module")
def robot(fake):
    from stiffbayes.hardware.ur import URRobot

    r = URRobot(fake.host, command_timeout=2.0, connect_timeout=2.0, reconnect_attempts=2, backoff=0.1,
                operator=lambda m: None)
    yield r
    r.close()


def test_ur_wrist_ft_zeroes_unloaded_then_averages_fresh_packages(fake, robot):
    from stiffbayes.hardware.ur_ft import URWristFT

    base = np.array([0.5, 0.2, -4.0, 0.1, 0.0, 0.05])  # what the sensor reads unloaded (tool, bias): zeroed away
    fake.plant_call("set_wrench", base.tolist())
    meter = URWristFT.from_config({"n_samples": 50}, where="rig [hardware.force_meter]", robot=robot)
    n_log = len(fake.read_log())
    meter.zero()
    assert [r for r in fake.read_log()[n_log:] if r["kind"] == "command" and r["name"] == "zeroFtSensor"]
    fake.plant_call("set_wrench", (base + TRUE_WRENCH).tolist())  # the load goes on
    w, sd = meter.read()
    se = np.array([SF] * 3 + [SM] * 3) / np.sqrt(50)
    assert np.all(np.abs(w - TRUE_WRENCH) < 5 * se), (w, TRUE_WRENCH)
    assert np.any(np.abs(w - TRUE_WRENCH) > 0.05 * se)  # noisy: a mean of noisy packages, not the truth itself
    np.testing.assert_array_equal(sd, [3.5, 3.5, 3.5, 0.2, 0.2, 0.2])  # the stated precision


def test_ur_wrist_ft_refuses_a_stalled_stream_and_bad_keys(fake, robot):
    from stiffbayes.hardware.ur_ft import URWristFT

    with pytest.raises(ConfigurationError, match=r"unknown key 'samples'"):
        URWristFT.from_config({"samples": 5}, where="rig [hardware.force_meter]", robot=robot)
    with pytest.raises(ConfigurationError, match="robot = 'ur'"):
        URWristFT.from_config({}, where="rig [hardware.force_meter]", robot=None)
    assert URWristFT.from_config({"force_sd": 5.0}, where="w", open=False)["force_sd"] == 5.0
    meter = URWristFT.from_config({"n_samples": 5, "timeout_s": 0.5}, where="rig [hardware.force_meter]", robot=robot)
    with pytest.raises(HardwareError, match="read before zero"):
        meter.read()
    meter.zero()
    fake.stale("freeze")
    try:
        with pytest.raises(HardwareError) as info:
            meter.read()
        assert "\n" not in str(info.value) and any(w in str(info.value) for w in ("stale", "stalled", "not streaming"))
    finally:
        fake.resume_stream()
        fake.reset()

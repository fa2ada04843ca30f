"""stiffbayes.campaign.hardware_session without a controller: the [hardware] table, prompts, arming, dry run.

The campaign runs against the fake UR controller are in test_hardware_campaign.py;
here the parts that need no network: validation of the rig's [hardware] table
(every error one line naming the file and the key), the operator prompts and their
time-outs (a real pipe on stdin), the arming gate in front of a real (simulated)
backend, and the dry run of the shipped examples/rig.toml (UR motion times against
UR's moveJ profile, each leg from where the last ended).
"""

from __future__ import annotations

import math
import os
import re
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import stiffbayes
from stiffbayes.campaign import hardware_session as hardware
from stiffbayes.campaign.loop import CampaignConfig, CampaignSettings
from stiffbayes.campaign.rig import load_rig, rig_from_dict
from stiffbayes.errors import ConfigurationError, HardwareError, SafetyError
from stiffbayes.hardware.guard import GuardedRobot
from stiffbayes.hardware.prompts import PromptLoadHandler
from stiffbayes.hardware.safe_robot import SafeRobot
from stiffbayes.hardware.sim import SimulatedRobot
from stiffbayes.hardware.ur_pose import movej_duration
from stiffbayes.mechanics.loads import ForcePull, HangingMass

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "rig.toml"


@pytest.fixture(scope="module")
def example():
    return load_rig(EXAMPLE)


def rig_with(hw: dict, sensors=None):
    doc = {
        "name": "t", "robot": "ur5",
        "sensors": sensors or {"wire": {"type": "wire_potentiometer", "anchor": [0.9, 0, 0.3], "offset": [0.5, 0, 0], "sigma": 2e-5}},
        "loads": {"mass": {"type": "hanging_mass", "mass": 1.904, "offset": [0.5, 0, 0]}},
        "hardware": hw,
    }
    return rig_from_dict(doc, where="rig.toml")


UR = {"robot": "ur", "host": "127.0.0.9", "sensor": {"port": "/dev/ttyUSB0", "length_m": 1.0, "supply_volts": 10.0}}


def test_the_shipped_rig_is_the_thesis_setup(example):
    hw = hardware.HardwareConfig.from_rig(example)
    assert hw.robot == "ur" and hw.is_real and hw.host == "192.168.1.10" and hw.load_handler == "operator"
    assert (hw.speed_cap, hw.acc_cap) == (example.envelope.speed_cap, example.envelope.acc_cap)  # default: the envelope's
    assert hw.sensors["wire"]["baudrate"] == 115200 and "baud" not in hw.sensors["wire"]
    (load,) = example.loads
    assert isinstance(load, HangingMass) and float(load.mass) == 1.904  # seed 000 §5.3.1
    np.testing.assert_allclose(np.asarray(load.offset_tool), [0.5, 0.0, 0.0])  # the 0.5 m cantilever
    assert example.sensors["wire"].kind == "wire_potentiometer"
    # the optional horizontal pull is there, commented out
    text = EXAMPLE.read_text()
    assert re.search(r"^# \[loads\.pull_x\]", text, re.M) and 'type = "force_pull"' in text
    # the calibration of eq. 112 parses into the serial sensor (nothing is opened)
    from stiffbayes.hardware.serial_sensor import SerialSensor

    s = SerialSensor.from_config(hw.sensors["wire"], open=False)
    assert not s.is_open
    assert s.calibration.to_metres(5.0, "volts") == pytest.approx(1.524 / 10.0 * 5.0)  # x = (L / V_s) V_o


@pytest.mark.parametrize(
    "change, message",
    [
        ({"colour": "red"}, "unknown key 'colour'"),
        ({"host": None}, "needs key 'host'"),
        ({"speed_cap": 0.2}, "below the \\[safety\\] speed_cap"),
        ({"acc_cap": 50.0}, "'acc_cap' must be <= 40"),
        ({"load_handler": "robotic"}, "'load_handler' must be one of operator, automatic"),
        ({"load_handler": "automatic"}, "needs a declared force rig"),
        ({"force_rig": {"driver": "x.y:Z"}}, "load_handler = 'operator'"),
        ({"force_rig": {"driver": "no such/driver"}, "load_handler": "automatic"}, "'driver' must be the name of an installed driver"),
        ({"force_rig": {"host": "x"}, "load_handler": "automatic"}, "missing key 'driver'"),
        ({"tool_mass": 7.0}, "over the robot's rating"),
        ({"tool_cog": [0, 0]}, "'tool_cog' must be a list of 3 numbers"),
        ({"sensor": {"port": "/dev/ttyUSB0"}}, "missing key 'length_m'"),
        ({"sensor": {"port": "/dev/ttyUSB0", "length_m": 1.0, "supply_volts": 10.0, "parity": "E"}}, "unknown key 'parity'"),
        ({"sensor": {"port": "/dev/x", "length_m": 1.0, "supply_volts": 10.0, "baud": 9600, "baudrate": 9600}}, "not both"),
        ({"sensor": "COM3"}, "expected a table"),
        ({"sensor": None, "sensors": {"other": {"port": "/dev/x", "length_m": 1.0, "supply_volts": 10.0}}}, "not a sensor of the rig"),
        ({"max_recoveries": -1}, "'max_recoveries' must be >= 0"),
    ],
)
def test_hardware_table_errors_name_file_and_key(change, message):
    hw = {k: v for k, v in {**UR, **change}.items() if v is not None}
    with pytest.raises(ConfigurationError, match=message) as info:
        hardware.HardwareConfig.from_rig(rig_with(hw))
    assert str(info.value).startswith("rig.toml [hardware]") and "\n" not in str(info.value)


def test_sensor_coverage_and_simulator_rules():
    tracker = {"tracker": {"type": "point_tracker", "offset": [0.1, 0, 0], "sigma": 1e-5}}
    with pytest.raises(ConfigurationError, match="has 3 components"):
        hardware.HardwareConfig.from_rig(rig_with({**UR, "sensor": {**UR["sensor"], "name": "tracker"}}, tracker))
    two = {**tracker, "wire": {"type": "wire_potentiometer", "anchor": [1, 0, 0], "sigma": 1e-5}}
    with pytest.raises(ConfigurationError, match="needs key 'name'"):
        hardware.HardwareConfig.from_rig(rig_with(UR, two))
    with pytest.raises(ConfigurationError, match="rig sensor 'wire' has no serial device"):
        hardware.HardwareConfig.from_rig(rig_with({k: v for k, v in UR.items() if k != "sensor"}))
    with pytest.raises(ConfigurationError, match="robot = 'sim' applies its loads itself"):
        hardware.HardwareConfig.from_rig(rig_with({"robot": "sim", "load_handler": "operator"}))
    with pytest.raises(ConfigurationError, match="key 'host' is for robot = 'ur'"):
        hardware.HardwareConfig.from_rig(rig_with({"robot": "sim", "host": "127.0.0.1"}))
    sim = hardware.HardwareConfig.from_rig(rig_with({"robot": "sim"}))
    assert not sim.is_real and sim.load_handler == "automatic"
    hw = hardware.HardwareConfig.from_rig(rig_with({**UR, "load_handler": "automatic", "force_rig": {"driver": "a.b:C", "host": "x"}}))
    assert hw.force_rig == {"driver": "a.b:C", "host": "x"}


def test_load_prompts_say_what_to_hang_and_where():
    m = HangingMass(1.904, (0.5, 0.0, 0.0), label="cantilever")
    assert hardware.load_prompt(m, "mass", "hang") == (
        "Hang the 1.904 kg mass 0.5 m along tool +x (the cantilever end) (load 'mass', cantilever); "
        "step away, then press Enter (a = abort): ")
    assert hardware.load_prompt(m, "mass", "remove").startswith("Remove the 1.904 kg mass 0.5 m along tool +x")
    p = ForcePull(18.67, (1.0, 0.0, 0.0), (0.0, -0.2, 0.0))
    assert hardware.load_prompt(p, "pull", "hang").startswith("Apply the 18.67 N pull along base [1, 0, 0] at 0.2 m along tool -y")
    assert "at [0.1, 0.2, 0] m in the tool frame" in hardware.load_prompt(HangingMass(1.0, (0.1, 0.2, 0.0)), "m", "hang")


def test_timed_prompt_time_outs_end_of_input_and_stdin(monkeypatch):
    assert hardware.timed_prompt("q? ", 1.0, lambda m: "yes\n") == "yes\n"
    t = time.monotonic()
    with pytest.raises(HardwareError, match=r"no answer within 0.2 s \('Hang the mass'\); campaign stopped"):
        hardware.timed_prompt("Hang the mass", 0.2, lambda m: time.sleep(5))
    assert time.monotonic() - t < 1.0

    def eof(m):
        raise EOFError

    with pytest.raises(HardwareError, match="end of input"):
        hardware.timed_prompt("x", 1.0, eof)
    # the default operator: a line on stdin (a real pipe), bounded by select()
    r, w = os.pipe()
    with os.fdopen(r, "r") as rf, os.fdopen(w, "w") as wf:
        monkeypatch.setattr(sys, "stdin", rf)
        with pytest.raises(HardwareError, match="no answer within 0.1 s"):
            hardware.timed_prompt("press Enter: ", 0.1)
        wf.write("\n")
        wf.flush()
        assert hardware.timed_prompt("press Enter: ", 1.0) == "\n"
        wf.close()
        with pytest.raises(HardwareError, match="end of input"):
            hardware.timed_prompt("press Enter: ", 1.0)


@pytest.fixture(scope="module")
def sim():
    ur5 = stiffbayes.load_robot("ur5")
    return ur5, SimulatedRobot(ur5, np.asarray(ur5.nominal_stiffness), q_start=[0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0])


def test_prompt_load_handler_confirms_then_loads_and_aborts(sim):
    ur5, robot = sim
    env = load_rig(EXAMPLE).envelope
    safe = SafeRobot(robot, ur5, env, armed=True, is_real=False)
    asked = []
    handler = PromptLoadHandler(lambda m: asked.append(m) or "", timeout_s=1.0)
    load = HangingMass(1.904, (0.5, 0.0, 0.0))
    handler.apply(safe, load, "mass")
    assert robot.current_load is load and safe.payload_kg == pytest.approx(1.904) and asked[-1].startswith("Hang")
    handler.remove(safe, load, "mass")
    assert robot.current_load is None and asked[-1].startswith("Remove")
    abort = PromptLoadHandler(lambda m: "a", timeout_s=1.0)
    with pytest.raises(HardwareError, match="operator aborted"):
        abort.apply(safe, load, "mass")
    assert robot.current_load is None  # nothing was applied
    heavy = HangingMass(6.0, (0.5, 0.0, 0.0))
    with pytest.raises(SafetyError, match="payload"):  # the safety layer still checks the rating
        handler.apply(safe, heavy, "heavy")
    assert robot.current_load is None


def test_guarded_robot_moves_only_armed_and_confirmed(sim):
    ur5, robot = sim
    q = np.array([0.1, -1.5, 1.5, -1.5, -1.5, 0.1])
    n0 = robot.n_moves
    with pytest.raises(SafetyError, match="not armed") as info:
        GuardedRobot(robot, armed=False).move_joints(q)
    assert info.value.check == "not_armed"
    asked = []
    declined = GuardedRobot(robot, armed=True, confirm=lambda m: asked.append(m) or False)
    with pytest.raises(SafetyError, match="did not confirm"):
        declined.move_joints(q)
    assert robot.n_moves == n0 and "ARMED" in asked[0]
    ok = GuardedRobot(robot, armed=True, confirm=lambda m: asked.append(m) or True)
    ok.move_joints(q, speed=0.5, acceleration=1.0)
    ok.move_joints(q + 0.01)
    assert robot.n_moves == n0 + 2 and len(asked) == 2  # asked once
    np.testing.assert_allclose(ok.actual_q(), q + 0.01)
    assert ok.epoch() == (0, 0)
    with pytest.raises(SafetyError, match="did not confirm"):
        hardware.confirm_armed(load_rig(EXAMPLE), hardware.HardwareConfig.from_rig(load_rig(EXAMPLE)), lambda m: False)


def test_dry_run_of_the_shipped_rig(tmp_path):
    # the example's host and port, replaced by ones nothing answers on: a dry run touches neither
    text = EXAMPLE.read_text().replace('host = "192.168.1.10"', 'host = "127.77.77.77"').replace("/dev/ttyUSB0", str(tmp_path / "absent"))
    (tmp_path / "rig.toml").write_text(text)
    rig = load_rig(tmp_path / "rig.toml")
    cfg = CampaignConfig(rig=rig, settings=CampaignSettings(strategy="random", n_candidates=256, seed=0))
    lines = []
    motions = hardware.dry_run(cfg, n=4, out=lines.append)
    assert lines[0].startswith("dry run of rig 'thesis-ur5-wire-potentiometer': nothing is connected")
    assert any("UR at 127.77.77.77" in s and "NOT contacted" in s for s in lines)
    assert any("NOT opened" in s and "seed 000 eq. 112" in s for s in lines)
    assert {m.experiment for m in motions} == set(range(4)) and all(m.ok for m in motions)
    for m in motions:
        assert m.duration_s == pytest.approx(movej_duration(m.q_from, m.q_to, 0.5, 1.0))
    np.testing.assert_allclose(motions[0].q_from, [0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0])
    for a, b in zip(motions[:-1], motions[1:]):
        np.testing.assert_allclose(b.q_from, a.q_to)  # each leg starts where the last one ended
    hangs = [s for s in lines if "Hang the 1.904 kg mass 0.5 m along tool +x" in s]
    assert len(hangs) == 4
    assert not (tmp_path / "absent").exists()

"""The rig description: the example rig, its round trip, and one-line errors naming file and key."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from stiffbayes.campaign.rig import Rig, load_rig, rig_from_dict
from stiffbayes.errors import ConfigurationError
from stiffbayes.hardware.envelope import Envelope
from stiffbayes.hardware.safety import pose_ok
from stiffbayes.mechanics.loads import ForcePull, HangingMass, load_to_dict, wrench_base
from stiffbayes.mechanics.sensors import PointTracker, sensor_to_dict

RIG_PATH = Path(__file__).resolve().parents[1] / "examples" / "rig_sim.toml"
TEXT = RIG_PATH.read_text()


@pytest.fixture(scope="module")
def rig():
    return load_rig(RIG_PATH)


def test_example_rig(rig):
    assert isinstance(rig, Rig) and rig.robot.name == "ur5" and rig.robot_ref == "ur5"
    tracker = rig.sensors["tracker"]
    assert isinstance(tracker, PointTracker) and float(tracker.sigma) == 2e-5
    off = np.asarray(tracker.offset_tool)
    assert np.hypot(off[0], off[1]) > 0.05  # off the wrist (tool z) axis: it sees joint 6
    masses = [l for l in rig.loads if isinstance(l, HangingMass)]
    pulls = [l for l in rig.loads if isinstance(l, ForcePull)]
    assert len(masses) >= 3 and len({tuple(np.asarray(m.offset_tool)) for m in masses}) >= 3  # several cantilever offsets
    assert all(float(l.payload_kg) <= rig.robot.payload_max for l in rig.loads)  # within the 5 kg payload
    assert pulls and all(abs(float(p.direction_base[2])) < 1e-12 for p in pulls)  # horizontal pulls
    assert len(rig.loads) == len(rig.load_names) == rig.n_loads
    assert isinstance(rig.envelope, Envelope) and rig.envelope.table_z == 0.0 and rig.envelope.sigma_min == 0.05
    assert rig.task is not None and bool(np.asarray(pose_ok(rig.robot, rig.envelope, rig.task.q)[0]))
    assert rig.hardware == {"robot": "sim"}
    # a horizontal pull gives joint 1 (vertical axis) a torque; a hanging mass never does
    q = rig.task.q
    from stiffbayes.kinematics.chain import jacobian_base

    j = np.asarray(jacobian_base(rig.robot, q))
    assert abs((j.T @ np.asarray(wrench_base(rig.robot, masses[0], q)))[0]) < 1e-12
    assert abs((j.T @ np.asarray(wrench_base(rig.robot, pulls[1], q)))[0]) > 1.0


def test_round_trip_through_dict(rig):
    back = rig_from_dict(rig.to_dict(), where="roundtrip")
    assert back.load_names == rig.load_names
    assert [load_to_dict(l) for l in back.loads] == [load_to_dict(l) for l in rig.loads]
    assert {k: sensor_to_dict(s) for k, s in back.sensors.items()} == {k: sensor_to_dict(s) for k, s in rig.sensors.items()}
    assert back.envelope == rig.envelope
    np.testing.assert_array_equal(back.task.q, rig.task.q)
    np.testing.assert_array_equal(back.task.wrench, rig.task.wrench)
    assert rig.load_index("pull_x_60N") == rig.load_names.index("pull_x_60N")
    with pytest.raises(ConfigurationError, match="no load 'nope'"):
        rig.load_index("nope")


def test_task_from_load_and_degrees(tmp_path):
    text = re.sub(r"\[task\].*?\n\n", "[task]\nq_deg = [0.0, -60.0, 80.0, -110.0, -90.0, 0.0]\nload = \"pull_x_60N\"\n\n", TEXT, flags=re.S)
    p = tmp_path / "rig.toml"
    p.write_text(text)
    r = load_rig(p)
    np.testing.assert_allclose(r.task.q, np.deg2rad([0.0, -60.0, 80.0, -110.0, -90.0, 0.0]))
    np.testing.assert_allclose(r.task.wrench, np.asarray(wrench_base(r.robot, r.loads[r.load_index("pull_x_60N")], r.task.q)))


def _drop_tables(text: str, prefix: str) -> str:
    """The TOML text without the tables whose header starts with ``prefix``."""
    out, skip = [], False
    for line in text.splitlines(keepends=True):
        if line.startswith("["):
            skip = line.startswith(prefix)
        if not skip:
            out.append(line)
    return "".join(out)


BAD = [
    # (what to do to the example text, key/table the message must name)
    (lambda t: "colour = 'red'\n" + t, "unknown key 'colour'"),
    (lambda t: t.replace('robot = "ur5"\n', ""), "missing key 'robot'"),
    (lambda t: t.replace('robot = "ur5"', 'robot = "ur99"'), "key 'robot'"),
    (lambda t: t.replace('type = "point_tracker"', 'type = "laser"'), "[sensors.tracker]: key 'type'"),
    (lambda t: t.replace("sigma = 2e-5", "sigma = 2e-5\ngain = 3"), "[sensors.tracker]: unknown key 'gain'"),
    (lambda t: t.replace("mass = 4.0\noffset = [0.25, 0.0, 0.0]", "mass = 6.0\noffset = [0.25, 0.0, 0.0]", 1), "[loads.mass_4kg_x25]: payload 6 kg is over the rating"),
    (lambda t: t.replace("mass = 1.904\n", ""), "[loads.thesis_1904g_x50]: missing key 'mass'"),
    (lambda t: t.replace("force = 60.0", "force = -60.0", 1), "[loads.pull_x_60N]"),
    (lambda t: t.replace("table_z = 0.0", "tabel_z = 0.0"), "[safety]: unknown key 'tabel_z'"),
    (lambda t: t.replace("q = [0.0, -1.2, 1.5, -1.9, -1.5708, 0.0]", "q = [0.0, -1.2]"), "[task]: key 'q' must be a list of 6 numbers"),
    (lambda t: t.replace("wrench = [0.0, 0.0, -50.0, 0.0, 0.0, 0.0]", 'load = "anvil"'), "[task]: key 'load': no load 'anvil'"),
    (lambda t: t.replace('robot = "sim"', 'robot = "abb"'), "[hardware]: key 'robot' must be one of"),
    (lambda t: _drop_tables(t, "[loads."), "missing table [loads]"),
    (lambda t: t + "\n[sensors\n", "malformed TOML"),
]


@pytest.mark.parametrize("edit,needle", BAD, ids=[b[1][:40] for b in BAD])
def test_bad_rig_is_one_line_naming_file_and_key(tmp_path, edit, needle):
    p = tmp_path / "bad_rig.toml"
    p.write_text(edit(TEXT))
    with pytest.raises(ConfigurationError) as info:
        load_rig(p)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(str(p)), msg
    assert needle in msg, msg


def test_missing_file(tmp_path):
    with pytest.raises(ConfigurationError, match=r"nope\.toml: rig file not found"):
        load_rig(tmp_path / "nope.toml")

"""The rig's cost model (design/cost.py), its [cost] table, and the simulated clock (campaign/sim_clock.py)."""

from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stiffbayes.campaign.config import DEMO_RIG
from stiffbayes.campaign.rig import load_rig, rig_from_dict
from stiffbayes.design.cost import batch_time, experiment_time, marginal_time, move_time
from stiffbayes.errors import ConfigurationError
from stiffbayes.hardware.ur_pose import movej_duration, movej_time
from stiffbayes.testing.fake_ur.plants import MoveJ


def test_movej_time_is_the_fake_controllers_profile():
    rng = np.random.default_rng(3)
    q0 = rng.uniform(-3, 3, (200, 6))
    q1 = q0 + rng.uniform(-1, 1, (200, 6)) * rng.choice([0.01, 0.1, 1.0, 3.0], (200, 1))  # ramp-only and cruising moves
    for v, a in ((0.5, 1.0), (1.05, 1.4), (0.2, 3.0)):
        ref = np.array([MoveJ(x, y, v, a, 0.0).T for x, y in zip(q0, q1)])
        np.testing.assert_allclose(movej_time(q0, q1, v, a), ref, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose([movej_duration(x, y, v, a) for x, y in zip(q0[:5], q1[:5])], ref[:5], rtol=1e-13)
    # traced and vmapped with jax.numpy: the same numbers
    f = jax.jit(jax.vmap(lambda x, y: movej_time(x, y, 0.5, 1.0, xp=jnp)))
    np.testing.assert_allclose(np.asarray(f(q0, q1)), [MoveJ(x, y, 0.5, 1.0, 0.0).T for x, y in zip(q0, q1)], rtol=1e-12)
    assert movej_duration(q0[0], q0[0], 0.5, 1.0) == 0.0
    assert movej_duration(q0[0], q1[0], 0.0, 1.0) == np.inf


def _rig(cost=None, where="rig.toml"):
    doc = copy.deepcopy(DEMO_RIG)
    if cost is not None:
        doc["cost"] = cost
    return rig_from_dict(doc, where=where)


def test_defaults_pairs_and_round_trip():
    rig = _rig()
    c = rig.cost
    assert (c.settle_s, c.dwell_s, c.unloaded_s, c.load_change_s, c.overhead_s) == (2.0, 2.0, 2.0, 60.0, 1.0)
    assert (c.speed, c.acc) == (rig.envelope.speed_cap, rig.envelope.acc_cap)
    assert c.change.shape == (6, 6) and np.all(np.diag(c.change) == 0) and np.all(c.change[~np.eye(6, dtype=bool)] == 60.0)
    rig2 = _rig({"load_change_s": 90, "load_change": {"none -> mass_2500g_x45": 30, "pull_x_80N -> none": 120.5}})
    u = rig2.cost.unloaded_index
    assert rig2.cost.change[u, 0] == 30 and rig2.cost.change[3, u] == 120.5 and rig2.cost.change[0, u] == 90
    again = rig_from_dict(rig2.to_dict(), where="stored rig")  # what a store keeps
    np.testing.assert_array_equal(again.cost.change, rig2.cost.change)


def test_rig_file_cost_table_and_one_line_errors(tmp_path):
    text = (tmp_path / "r.toml")
    base = """robot = "ur5"
[sensors.t]
type = "point_tracker"
offset = [0.2, 0.0, 0.1]
sigma = 2e-5
[loads.m]
type = "hanging_mass"
mass = 2.5
offset = [0.45, 0.0, 0.0]
"""
    text.write_text(base + '[cost]\nsettle_s = 1.5\n[cost.load_change]\n"none -> m" = 20.0\n')
    rig = load_rig(text)
    assert rig.cost.settle_s == 1.5 and rig.cost.change[1, 0] == 20.0 and rig.cost.change[0, 1] == 60.0
    bad = {
        "settle_s = -1": "'settle_s'",
        "dwell = 2": "unknown key 'dwell'",
        'unloaded_s = "2"': "'unloaded_s'",
        '[cost.load_change]\n"m -> x" = 3': "no load 'x'",
        '[cost.load_change]\n"m - none" = 3': "from -> to",
        '[cost.load_change]\n"m -> m" = 3': "into itself",
        '[cost.load_change]\n"m -> none" = -3': "load_change.m -> none",
    }
    for body, needle in bad.items():
        text.write_text(base + "[cost]\n" + body + "\n")
        with pytest.raises(ConfigurationError) as exc:
            load_rig(text)
        msg = str(exc.value)
        assert "\n" not in msg and msg.startswith(str(text)) and "[cost]" in msg and needle in msg, msg


def test_experiment_and_batch_times():
    rig = _rig({"settle_s": 1.0, "dwell_s": 3.0, "unloaded_s": 2.5, "overhead_s": 0.5, "load_change": {"none -> pull_x_80N": 100.0}})
    c = rig.cost
    rng = np.random.default_rng(0)
    q0, route = rng.uniform(-1, 1, 6), rng.uniform(-1, 1, (4, 6))
    t = lambda a, b: float(movej_time(a, b, c.speed, c.acc))  # noqa: E731
    # explicit sum of the steps (module docstring)
    out = t(q0, route[0]) + 1.0 + 2.5
    for i in range(1, 4):
        out += t(route[i - 1], route[i]) + 1.0 + 2.5
    out += 100.0 + 1.0  # hang the pull (pair time), settle
    for i in range(3, -1, -1):
        out += (t(route[i + 1], route[i]) + 1.0 if i < 3 else 0.0) + 3.0 + 0.5
    out += 60.0  # unhook (default)
    assert batch_time(c, q0, route, 3) == pytest.approx(out, rel=1e-13)
    # a batch of one is one experiment; the pool x loads broadcast
    assert batch_time(c, q0, route[:1], 3) == pytest.approx(float(experiment_time(c, q0, route[0], 3)), rel=1e-13)
    grid = experiment_time(c, q0, route[:, None, :], np.arange(5))
    assert grid.shape == (4, 5) and grid[2, 3] == pytest.approx(float(experiment_time(c, q0, route[2], 3)))
    assert float(experiment_time(c, q0, route[1], 3)) - float(experiment_time(c, q0, route[1], 0)) == pytest.approx(40.0)
    np.testing.assert_allclose(marginal_time(c, route[0], route), 2 * (move_time(c, route[0], route) + 1.0) + 2.5 + 3.0 + 0.5)
    # vmap-able
    f = jax.vmap(lambda r: batch_time(c, q0, r, 3, xp=jnp))
    np.testing.assert_allclose(np.asarray(f(jnp.stack([route, route[::-1]]))), [batch_time(c, q0, route, 3), batch_time(c, q0, route[::-1], 3)])


def test_sim_clock_charges_one_cycle_as_experiment_time():
    from stiffbayes.campaign.sim_clock import ClockedRobot, ClockedSensor
    from stiffbayes.hardware.sim import SimulatedRobot

    rig = _rig({"load_change": {"none -> mass_4500g_flange": 25.0}})
    c = rig.cost
    sim = SimulatedRobot(rig.robot, np.asarray(rig.robot.nominal_stiffness), seed=0)
    robot = ClockedRobot(sim, c, rig.loads)
    sensor = ClockedSensor(sim.sensor(rig.sensors["tracker"], name="tracker"), robot)
    q0 = np.asarray(sim.actual_q()).copy()
    q1 = q0 + np.array([0.3, -0.2, 0.1, 0.0, 0.4, 0.0])
    robot.move_joints(q1)
    sensor.read(), sensor.read()  # two sensors / two reads of one state cost one reading
    robot.apply_load(rig.loads[2])
    sensor.read()
    robot.remove_load()
    assert robot.clock_s == pytest.approx(float(experiment_time(c, q0, q1, 2)), rel=1e-13)
    assert robot.loaded_at_s == [pytest.approx(float(experiment_time(c, q0, q1, 2)) - 60.0)]
    robot.move_joints(q1)  # no motion, no time
    assert robot.clock_s == pytest.approx(float(experiment_time(c, q0, q1, 2)))

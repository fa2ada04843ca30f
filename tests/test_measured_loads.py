"""Measured loads (issue 13): the simulated F/T meter, the table's wrench-sd columns,
and the errors-in-variables likelihood against exact oracles."""

from __future__ import annotations

import numpy as np
import pytest

from stiffbayes.errors import ConfigurationError, HardwareError
from stiffbayes.hardware.sim import SimulatedForceMeter, SimulatedRobot
from stiffbayes.kinematics.robots import load_robot
from stiffbayes.mechanics.loads import ForcePull, HangingMass

Q = np.array([0.3, -1.2, 1.3, -1.6, -1.5, 0.2])


@pytest.fixture(scope="module")
def ur5():
    return load_robot("ur5")


def test_force_meter_reads_the_true_wrench_plus_noise(ur5):
    sim = SimulatedRobot(ur5, np.asarray(ur5.nominal_stiffness), seed=1, effects={"pull_loss": 0.05})
    fm = SimulatedForceMeter(sim, sigma_force=3.5, sigma_moment=0.2, seed=3, bias_force=5.0, bias_moment=0.3)
    sim.move_joints(Q)
    fm.zero()
    sim.apply_load(ForcePull(100.0, [0.0, 0.0, -1.0], [0.0, 0.0, 0.1], label="pull"))
    w, sd = fm.read()
    assert sd.tolist() == [3.5, 3.5, 3.5, 0.2, 0.2, 0.2]
    reads = np.array([w] + [fm.read()[0] for _ in range(3999)])
    truth = sim.tcp_wrench()
    (label, factor), = sim.truth["load_factors"]
    assert 0.95 < factor <= 1.0 and abs(truth[2] + 100.0 * factor) < 1e-9
    # the mean is the true (lossy) wrench, not the nominal one; the spread is sd
    se = sd / np.sqrt(len(reads))
    assert np.all(np.abs(reads.mean(0) - truth) < 4.5 * se)
    np.testing.assert_allclose(reads.std(0), sd, rtol=0.05)


def test_force_meter_zero_removes_the_bias_and_close_ends_it(ur5):
    sim = SimulatedRobot(ur5, np.asarray(ur5.nominal_stiffness), seed=2)
    fm = sim.force_meter(0.0, 0.0, seed=4)
    assert np.all(fm.read()[0] == 0.0)  # no bias by default, no noise
    biased = SimulatedForceMeter(sim, 0.0, 0.0, seed=5, bias_force=10.0)
    sim.move_joints(Q)
    raw = biased.read()[0]
    assert np.linalg.norm(raw[:3]) > 1.0  # un-tared: the bias shows
    biased.zero()
    np.testing.assert_allclose(biased.read()[0], 0.0, atol=1e-12)
    sim.apply_load(HangingMass(2.0, [0.0, 0.0, 0.05]))
    np.testing.assert_allclose(biased.read()[0], sim.tcp_wrench(), atol=1e-12)
    biased.close()
    with pytest.raises(HardwareError, match="after close"):
        biased.read()
    with pytest.raises(ConfigurationError, match="sigma_force"):
        SimulatedForceMeter(sim, sigma_force=-1.0)


def test_load_errors_per_application_and_per_case(ur5):
    k = np.asarray(ur5.nominal_stiffness)
    sim = SimulatedRobot(ur5, k, seed=7, effects={"pull_loss": 0.05, "load_case_error_sd": 0.02})
    pull = ForcePull(50.0, [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], label="p")
    mass = HangingMass(1.0, [0.0, 0.0, 0.0], label="m")
    for _ in range(20):
        for load in (pull, mass):
            sim.apply_load(load)
            sim.remove_load()
    f = sim.truth["load_factors"]
    fp = np.array([x for lab, x in f if lab == "p"])
    fmass = np.array([x for lab, x in f if lab == "m"])
    assert np.ptp(fmass) == 0.0 and fmass[0] != 1.0  # one calibration error per case
    case_p = fp.max()  # the pull's losses are spread below its own case factor
    assert 0.0 < np.ptp(fp) < 0.05 and np.all(fp <= case_p)
    ideal = SimulatedRobot(ur5, k, seed=7)
    ideal.apply_load(pull)
    assert ideal.truth["load_factors"] == []
    with pytest.raises(ConfigurationError, match="pull_loss"):
        SimulatedRobot(ur5, k, effects={"pull_loss": 0.9})

"""The simulated rig: hidden truth, exact physics, seeded noise of the stated size."""

import numpy as np
import pytest

import stiffbayes as sb
from stiffbayes.hardware.sim import SimulatedRobot, SimulatedSensor
from stiffbayes.mechanics.elastostatics import deflection_exact, deflection_linear
from stiffbayes.mechanics.loads import THESIS_LOAD, ForcePull, HangingMass, wrench_base
from stiffbayes.mechanics.sensors import (
    JointEncoders,
    PointTracker,
    PoseTracker,
    WirePotentiometer,
    design_matrix,
    differential,
)

K = np.array([1.0e5, 1.0e5, 5.0e4, 1.0e4, 1.0e4, 1.0e4])
Q = np.array([0.3, -1.2, 1.5, -0.5, 1.2, 0.4])


@pytest.fixture(scope="module")
def robot():
    return sb.load_robot("ur5")


def test_truth_is_hidden_but_revealable(robot):
    sim = SimulatedRobot(robot, K, seed=1)
    public = {k: v for k, v in vars(sim).items() if not k.startswith("_")}
    assert not any(isinstance(v, np.ndarray) and np.array_equal(v, K) for v in public.values())
    assert "1e+05" not in repr(sim) and "100000" not in repr(sim)
    np.testing.assert_array_equal(sim.reveal_truth(), K)


def test_physics_is_the_exact_model(robot):
    sim = SimulatedRobot(robot, K, seed=0)
    sim.move_joints(Q)
    np.testing.assert_array_equal(sim.actual_q(), Q)  # motor side: what was commanded
    sag = np.asarray(deflection_exact(robot, Q, None, K))
    np.testing.assert_allclose(sim.tcp_pose(), np.asarray(sb.fk(robot, Q + sag)), atol=1e-14)
    np.testing.assert_allclose(sim.tcp_wrench(), 0.0)
    sim.apply_load(THESIS_LOAD)
    assert sim.current_load is THESIS_LOAD
    loaded = np.asarray(deflection_exact(robot, Q, THESIS_LOAD, K))
    np.testing.assert_allclose(sim.tcp_pose(), np.asarray(sb.fk(robot, Q + loaded)), atol=1e-14)
    np.testing.assert_allclose(sim.tcp_wrench(), np.asarray(wrench_base(robot, THESIS_LOAD, Q + loaded)), atol=1e-12)
    assert sim.is_steady()
    sim.remove_load()
    assert sim.current_load is None
    flat = SimulatedRobot(robot, K, gravity=False)
    flat.move_joints(Q)
    np.testing.assert_allclose(flat.tcp_pose(), np.asarray(sb.fk(robot, Q)), atol=1e-15)


def test_noise_free_measure_matches_the_linear_model(robot):
    sim = SimulatedRobot(robot, K, seed=0)
    tracker = PointTracker([0.0, 0.1, 0.1], sigma=0.0)
    enc = JointEncoders(6, sigma=0.0)
    load = ForcePull(30.0, [1.0, 0.0, -1.0], [0.0, 0.0, 0.05])
    (u_t, u_e), (l_t, l_e) = sim.measure(Q, load, [tracker, enc])
    assert sim.current_load is None
    w = np.asarray(wrench_base(robot, load, Q))
    linear = np.asarray(design_matrix(robot, tracker, Q, w)) @ (1.0 / K)
    np.testing.assert_allclose(l_t - u_t, linear, rtol=3e-2, atol=1e-3 * np.abs(linear).max())
    exact = np.asarray(deflection_exact(robot, Q, load, K)) - np.asarray(deflection_exact(robot, Q, None, K))
    np.testing.assert_allclose(l_e - u_e, exact, atol=1e-15)  # link-side encoders read δq itself
    np.testing.assert_allclose(exact, np.asarray(deflection_linear(robot, Q, w, K)), rtol=3e-2, atol=1e-3 * np.abs(exact).max())


@pytest.mark.parametrize("make", [lambda: PoseTracker([0.05, 0.0, 0.1], 1e-5), lambda: WirePotentiometer([-0.6, -0.4, -0.5], [0, 0, 0.1], 2e-5)])
def test_differential_noise_has_sd_sigma(robot, make):
    """sd of (loaded − unloaded) over N = 2000 pairs is σ within 6 % (≈ 4 standard errors)."""
    sensor = make()
    sim = SimulatedRobot(robot, K, seed=5)
    noisy = SimulatedSensor(sim, sensor, seed=42)
    exact = SimulatedSensor(sim, sensor, seed=0, sigma=0.0)
    sim.move_joints(Q)
    u = np.array([noisy.read() for _ in range(2000)])
    u0 = exact.read()
    sim.apply_load(THESIS_LOAD)
    l_ = np.array([noisy.read() for _ in range(2000)])
    truth = np.asarray(differential(sensor, u0, exact.read()))
    d = np.asarray(differential(sensor, u, l_))
    sigma = float(sensor.sigma)
    np.testing.assert_allclose(d.std(axis=0, ddof=1), sigma, rtol=0.06)
    assert np.all(np.abs(d.mean(axis=0) - truth) < 4 * sigma / np.sqrt(2000))
    assert np.all(np.abs(truth) > 10 * sigma / np.sqrt(2000))  # the signal is really there


def test_deterministic_for_a_seed(robot):
    def run(seed):
        sim = SimulatedRobot(robot, K, seed=seed, q_noise=1e-4)
        u, l_ = sim.measure(Q, THESIS_LOAD, PointTracker([0, 0, 0.1], 1e-5))
        return np.concatenate([sim.actual_q(), u, l_])

    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert 0 < np.abs(a[:6] - Q).max() < 1e-3  # positioning noise: actual_q reports where it went


def test_refusals(robot):
    sim = SimulatedRobot(robot, K)
    with pytest.raises(sb.SafetyError, match="joint 2"):
        sim.move_joints([0.0, 7.0, 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(sb.ConfigurationError, match="'q'"):
        sim.move_joints(np.zeros(5))
    with pytest.raises(sb.SafetyError, match="'speed'"):
        sim.move_joints(Q, speed=50.0)
    with pytest.raises(sb.SafetyError, match="payload"):
        sim.apply_load(HangingMass(6.0, [0, 0, 0.1]))
    with pytest.raises(sb.ConfigurationError, match="'sigma'"):
        SimulatedSensor(sim, PointTracker([0, 0, 0]))  # sigma "infer" has no true value
    with pytest.raises(sb.ConfigurationError, match="'k_true'"):
        SimulatedRobot(robot, -K)
    with pytest.raises(sb.ConfigurationError, match="'k_true'"):
        SimulatedRobot(robot, K[:5])
    sim.apply_load(THESIS_LOAD)
    with pytest.raises(sb.HardwareError, match="already applied"):
        sim.apply_load(THESIS_LOAD)
    sim.close()
    with pytest.raises(sb.HardwareError, match="close"):
        sim.actual_q()

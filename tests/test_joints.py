"""Harmonic-drive joints: the smoothed three-slope curve, its derivative, the play operator."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stiffbayes as sb
from stiffbayes.mechanics.elastostatics import deflection_exact
from stiffbayes.mechanics.joints import (
    HarmonicDrive,
    LostMotion,
    deflection_exact_hd,
    hd_compliance,
    hd_deflection,
    hd_differential,
    play_history,
    play_step,
)
from stiffbayes.mechanics.loads import THESIS_LOAD

# size-32-class catalogue-like values on joint 1, size-20-class on joint 2
HD = HarmonicDrive([5.4e4, 1.3e4], [8.4e4, 1.8e4], [1.1e5, 2.5e4], [29.0, 7.0], [108.0, 25.0])


def _catalogue(tau, k1, k2, k3, t1, t2):
    """The unsmoothed catalogue curve, piece by piece."""
    a = np.abs(tau)
    phi = np.where(a <= t1, a / k1, np.where(a <= t2, t1 / k1 + (a - t1) / k2, t1 / k1 + (t2 - t1) / k2 + (a - t2) / k3))
    return np.sign(tau) * phi


def test_curve_is_odd_continuous_monotone_and_close_to_the_catalogue():
    tau = np.linspace(-300, 300, 60001)[:, None] * np.array([1.0, 0.25])
    phi = np.asarray(hd_deflection(HD, tau))
    np.testing.assert_allclose(np.asarray(hd_deflection(HD, -tau)), -phi, atol=1e-18)
    assert float(hd_deflection(HD, jnp.zeros(2))[0]) == 0.0
    assert np.all(np.diff(phi, axis=0) > 0)  # strictly increasing
    step = np.max(np.abs(np.diff(phi, axis=0)), axis=0)
    assert np.all(step < 1.01 * np.diff(tau, axis=0)[0] / np.array([5.4e4, 1.3e4]))  # no jumps: slope <= 1/K1
    exact = np.stack([_catalogue(tau[:, j], *(np.asarray(getattr(HD, k))[j] for k in ("k1", "k2", "k3", "t1", "t2"))) for j in range(2)], -1)
    # the smoothing (width T1/10) changes the curve by at most ~ w log 2 (1/K1 - 1/K3)
    w = 0.1 * np.array([29.0, 7.0])
    bound = w * np.log(2.0) * (1 / np.array([5.4e4, 1.3e4]) - 1 / np.array([1.1e5, 2.5e4])) * 1.01
    assert np.all(np.max(np.abs(phi - exact), axis=0) <= bound)


@pytest.mark.parametrize("j, tau, k", [(0, 5.0, 5.4e4), (0, 60.0, 8.4e4), (0, 250.0, 1.1e5), (1, 1.0, 1.3e4), (1, 15.0, 1.8e4), (1, 80.0, 2.5e4)])
def test_slopes_are_recovered_far_from_the_breakpoints(j, tau, k):
    t = jnp.zeros(2).at[j].set(tau)
    np.testing.assert_allclose(1.0 / float(hd_compliance(HD, t)[j]), k, rtol=1e-4)
    np.testing.assert_allclose(1.0 / float(hd_compliance(HD, -t)[j]), k, rtol=1e-4)


def test_derivative_is_the_finite_difference_and_the_jax_gradient():
    tau = np.array([-120.0, -29.0, -3.0, 0.0, 2.9, 28.0, 31.0, 107.0, 500.0])
    for j in range(2):
        t = np.zeros((len(tau), 2))
        t[:, j] = tau * (1.0 if j == 0 else 0.25)
        h = 1e-4
        fd = (np.asarray(hd_deflection(HD, t + h)) - np.asarray(hd_deflection(HD, t - h))) / (2 * h)
        np.testing.assert_allclose(np.asarray(hd_compliance(HD, t))[:, j], fd[:, j], rtol=1e-6)
    g = jax.vmap(jax.grad(lambda x: hd_deflection(HD, jnp.stack([x, 0.0]))[0]))(jnp.asarray(tau))
    np.testing.assert_allclose(np.asarray(g), np.asarray(hd_compliance(HD, jnp.stack([tau, 0 * tau], -1)))[:, 0], rtol=1e-12)


def test_usable_under_jit_with_traced_parameters():
    @jax.jit
    def f(k1, tau):
        hd = HarmonicDrive(k1, 2.0 * k1, 3.0 * k1, 10.0, 40.0)
        return hd_differential(hd, 20.0, tau)

    got = float(f(1.0e4, 1e-3))
    np.testing.assert_allclose(got, 1e-3 / 2.0e4, rtol=1e-3)  # the tangent slope at a 20 Nm preload is K2


def test_linear_curve_is_the_ideal_spring_bit_for_bit():
    k = np.array([1e5, 5e4, 1e4])
    tau = np.array([3.0, -70.0, 0.2])
    np.testing.assert_array_equal(np.asarray(hd_deflection(HarmonicDrive.linear(k), tau)), tau / k)


def test_preload_changes_the_slope_a_load_meets():
    small = 1.0
    low = float(hd_differential(HD, jnp.array([0.0, 0.0]), jnp.array([small, 0.0]))[0])
    high = float(hd_differential(HD, jnp.array([200.0, 0.0]), jnp.array([small, 0.0]))[0])
    np.testing.assert_allclose(small / low, 5.4e4, rtol=1e-3)
    np.testing.assert_allclose(small / high, 1.1e5, rtol=1e-3)


@pytest.mark.parametrize("kw, words", [
    (dict(k1=[3e4], k2=[2e4], k3=[4e4], t1=[10], t2=[20]), "'k1' must be <= 'k2'"),
    (dict(k1=[5e4], k2=[5e4], k3=[4e4], t1=[10], t2=[20]), "'k2' must be <= 'k3'"),
    (dict(k1=[-1], k2=[5e4], k3=[6e4], t1=[10], t2=[20]), "'k1' must be > 0"),
    (dict(k1=[1e4], k2=[2e4], k3=[3e4], t1=[20], t2=[10]), "'t2' must be > 't1'"),
    (dict(k1=[1e4], k2=[2e4], k3=[3e4], t1=[0], t2=[10]), "'t1' must be > 0"),
    (dict(k1=[1e4], k2=[2e4], k3=[3e4], t1=[1], t2=[10], width=[0]), "'width' must be > 0"),
])
def test_bad_curves_are_refused(kw, words):
    with pytest.raises(sb.ConfigurationError, match=words):
        HarmonicDrive(**kw)


def test_play_operator_remembers_the_way_in():
    lm = LostMotion([2e-4], [2.0])  # band 2e-4 rad, crossed over 2 Nm
    s0 = lm.initial_state()
    # load to +10 Nm then unload to 0: +b/2 remains; to -10 and back: -b/2
    s, up = play_history(lm, s0, jnp.array([[0.0], [5.0], [10.0], [5.0], [0.0]]))
    np.testing.assert_allclose(np.asarray(up)[:, 0], [0.0, 1e-4, 1e-4, 1e-4, 1e-4], atol=1e-20)
    s2, down = play_history(lm, s, jnp.array([[-10.0], [0.0]]))
    np.testing.assert_allclose(np.asarray(down)[:, 0], [-1e-4, -1e-4], atol=1e-20)
    # a small excursion inside the band moves it only part of the way, and stays bounded
    _, part = play_history(lm, s2, jnp.array([[0.5], [1.0], [0.0]]))
    np.testing.assert_allclose(np.asarray(part)[:, 0], [-0.5e-4, 0.0, 0.0], atol=1e-20)  # crossed over [0, 2r]
    _, part = play_history(lm, s2, jnp.array([[1.5], [3.0], [0.0]]))
    np.testing.assert_allclose(np.asarray(part)[:, 0], [0.5e-4, 1e-4, 1e-4], atol=1e-20)
    taus = 50.0 * np.sin(np.linspace(0, 20, 400))[:, None]
    _, u = play_history(lm, s0, taus)
    assert np.max(np.abs(np.asarray(u))) <= 1e-4 + 1e-20
    # pure: the same state and torque give the same answer
    a = play_step(lm, jnp.array([0.3]), jnp.array([0.7]))
    b = play_step(lm, jnp.array([0.3]), jnp.array([0.7]))
    np.testing.assert_array_equal(np.asarray(a[1]), np.asarray(b[1]))


def test_bad_lost_motion_is_refused():
    with pytest.raises(sb.ConfigurationError, match="'band' must be >= 0"):
        LostMotion([-1e-4], [1.0])
    with pytest.raises(sb.ConfigurationError, match="'torque' must be > 0"):
        LostMotion([1e-4], [0.0])


def test_exact_equilibrium_with_a_linear_curve_is_deflection_exact():
    robot = sb.load_robot("ur5")
    k = np.array([1.0e5, 1.0e5, 5.0e4, 1.0e4, 1.0e4, 1.0e4])
    q = np.array([0.3, -1.2, 1.5, -0.5, 1.2, 0.4])
    a = np.asarray(deflection_exact_hd(robot, q, THESIS_LOAD, HarmonicDrive.linear(k)))
    b = np.asarray(deflection_exact(robot, q, THESIS_LOAD, k))
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)
    # a soft low-torque segment: a joint preloaded below T1 deflects by ~ tau/K1
    hd = HarmonicDrive(0.5 * k, k, k, 1e3 * np.ones(6), 2e3 * np.ones(6))
    dq, tau = deflection_exact_hd(robot, q, THESIS_LOAD, hd, return_torque=True)
    np.testing.assert_allclose(np.asarray(dq), np.asarray(hd_deflection(hd, tau)), atol=1e-15)
    np.testing.assert_allclose(np.asarray(dq)[1:], 2.0 * b[1:], rtol=0.02)

"""The thesis's classical methods (seed 000 eq. 94-105, 121) against exact oracles.

Data are generated with the linear model of :func:`stiffbayes.mechanics.sensors.design_matrix`
(value = H x, x = 1/k), for which both methods are exact without noise.
"""

from __future__ import annotations

import equinox as eqx
import numpy as np
import pytest

import stiffbayes as sb
from stiffbayes.data import table as data
from stiffbayes.design.protocols import inverse_condition_normalised
from stiffbayes.errors import ConfigurationError, DataError
from stiffbayes.inference import classical
from stiffbayes.mechanics import sensors
from stiffbayes.mechanics.loads import THESIS_LOAD, wrench_base

K_TRUE = np.array([1.2e5, 0.9e5, 4.0e4, 1.1e4, 0.8e4, 1.3e4])


@pytest.fixture(scope="module")
def robot():
    return sb.load_robot("ur5")


@pytest.fixture(scope="module")
def pool(robot):
    """512 well-conditioned poses (k_F(J_N)^-1 >= 0.25) and random wrenches loading every joint."""
    rng = np.random.default_rng(0)
    q = rng.uniform(-np.pi, np.pi, (4096, 6))
    q = q[inverse_condition_normalised(robot, q) >= 0.25][:512]
    assert q.shape == (512, 6)
    w = np.concatenate([rng.normal(0, 20.0, (512, 3)), rng.normal(0, 5.0, (512, 3))], axis=1)
    return q, w


@eqx.filter_jit
def _design_matrix(robot, sensor, q, w):
    return sensors.design_matrix(robot, sensor, q, w)


def _linear(robot, sensor, q, w, k=K_TRUE):
    """The oracle data: value = H x (design_matrix, seed 000 eq. 97), jitted on 64-pose chunks."""
    sensor = classical._without_sigma(sensor)  # one compilation per sensor type
    e = q.shape[0]
    pad = (-e) % 64
    qp = np.concatenate([q, np.zeros((pad, 6))])
    wp = np.concatenate([w, np.zeros((pad, 6))])
    h = np.concatenate([np.asarray(_design_matrix(robot, sensor, qp[i : i + 64], wp[i : i + 64])) for i in range(0, e + pad, 64)])[:e]
    return np.einsum("emn,n->em", h, 1.0 / k)


def test_design_rows_are_eq_98(robot, pool):
    """B of the Dumas method for a 6-D pose at the TCP is A_ij = J_ij Σ_l J_lj w_l (eq. 98)."""
    q, w = pool[0][:2], pool[1][:2]
    pose = sensors.PoseTracker([0.0, 0.0, 0.0], None)
    ds = data.make_dataset(robot, {"pose": pose}, q, w, {"pose": np.zeros((2, 6))})
    _, h, _, tau, _ = classical._row_models(ds)
    jac = np.asarray(sb.jacobian_base(robot, q))
    for e in range(2):
        a = np.array([[jac[e, i, j] * sum(jac[e, l, j] * w[e, l] for l in range(6)) for j in range(6)] for i in range(6)])
        np.testing.assert_allclose(h[6 * e : 6 * e + 6], a, rtol=1e-12, atol=1e-12 * np.abs(a).max())
        np.testing.assert_allclose(tau[e], jac[e].T @ w[e], rtol=1e-12)


@pytest.mark.parametrize("n_poses", [2, 5])
def test_dumas_exact_on_noise_free_6d_data(robot, pool, n_poses):
    q, w = pool[0][:n_poses], pool[1][:n_poses]
    pose = sensors.PoseTracker([0.05, 0.02, 0.1], None)
    ds = data.make_dataset(robot, {"pose": pose}, q, w, {"pose": _linear(robot, pose, q, w)})
    res = classical.fit_classical(ds, "dumas")
    assert res.method == "dumas" and res.identified.all()
    np.testing.assert_allclose(res.stiffness, K_TRUE, rtol=1e-9)
    np.testing.assert_allclose(res.compliance, 1.0 / K_TRUE, rtol=1e-9)
    assert np.max(np.abs(res.residuals)) < 1e-12 * np.max(np.abs(ds.frame["value"]))
    assert res.sigma_source == "residuals" and res.dof == 6 * n_poses - 6


def test_developed_exact_on_one_noise_free_6d_test(robot, pool):
    q, w = pool[0][7:8], pool[1][7:8]
    pose = sensors.PoseTracker([0.0, 0.0, 0.0], 1e-6)
    ds = data.make_dataset(robot, {"pose": pose}, q, w, {"pose": _linear(robot, pose, q, w)})
    res = classical.fit_classical(ds, "developed")
    assert res.identified.all() and res.per_test_stiffness.shape == (1, 6)
    np.testing.assert_allclose(res.stiffness, K_TRUE, rtol=1e-9)
    # one test: the covariance is σ² propagated, Cov(δq) = σ² (SᵀS)^-1, x = δq/τ (eq. 104-105)
    s = np.asarray(sensors.sensor_jacobian(robot, pose, q[0]))
    tau = np.asarray(sb.jacobian_base(robot, q[0])).T @ w[0]
    cov = 1e-12 * np.linalg.inv(s.T @ s) / np.outer(tau, tau)
    np.testing.assert_allclose(res.compliance_cov, cov, rtol=1e-6)
    assert res.sigma_source == "data"


def test_developed_eq_121_six_one_component_tests(robot, pool):
    """Six one-component tests at the same pose share δθ exactly: eq. 121 is then exact."""
    rng = np.random.default_rng(3)
    q, w = pool[0][11], pool[1][11]
    dials = {
        f"dial{i}": sensors.DialGauge(rng.normal(size=3), rng.uniform(-0.1, 0.1, 3), None) for i in range(6)
    }
    qs, ws = np.repeat(q[None], 6, axis=0), np.repeat(w[None], 6, axis=0)
    readings = {}
    for i, (name, dial) in enumerate(dials.items()):
        y = np.full((6, 1), np.nan)  # NaN: not read; test i reads dial i only
        y[i] = _linear(robot, dial, q[None], w[None])[0]
        readings[name] = y
    ds = data.make_dataset(robot, dials, qs, ws, readings)
    assert len(ds.frame) == 6
    res = classical.fit_classical(ds, "developed")
    assert res.identified.all()
    np.testing.assert_allclose(res.stiffness, K_TRUE, rtol=1e-9)
    assert any("eq. 121" in note for note in res.notes)


def test_dumas_covariance_is_sigma2_btb_inverse(robot, pool):
    q, w = pool[0][20:24], pool[1][20:24]
    sigma = 3e-6
    tracker = sensors.PointTracker([0.1, 0.0, 0.05], sigma)
    rng = np.random.default_rng(5)
    y = _linear(robot, tracker, q, w) + rng.normal(0, sigma, (4, 3))
    ds = data.make_dataset(robot, {"tracker": tracker}, q, w, {"tracker": y})
    res = classical.fit_classical(ds, "dumas")
    b = np.asarray(_design_matrix(robot, classical._without_sigma(tracker), q, w)).reshape(-1, 6)
    cov = sigma**2 * np.linalg.inv(b.T @ b)
    x0 = np.linalg.solve(b.T @ b, b.T @ y.reshape(-1))  # eq. 103
    np.testing.assert_allclose(res.compliance, x0, rtol=1e-8)
    np.testing.assert_allclose(res.compliance_cov, cov, rtol=1e-8)
    np.testing.assert_allclose(res.stiffness_sd, np.sqrt(np.diag(cov)) / x0**2, rtol=1e-8)
    assert res.sigma_source == "data"


def test_dumas_error_shrinks_like_one_over_sqrt_n(robot, pool):
    """RMS relative error over 24 seeds at N = 8, 32, 128, 512 tests: log-log slope -1/2 ± 0.1.

    Also the reported sd matches the scatter: z = (k̂ - k)/sd has sd 1 ± 0.3.
    """
    sigma = 2e-6
    tracker = sensors.PointTracker([0.1, 0.0, 0.05], sigma)
    ns = np.array([8, 32, 128, 512])
    q_all, w_all = pool
    rms, zs = [], []
    for n in ns:
        errs = []
        for seed in range(24):
            rng = np.random.default_rng(1000 + seed)
            idx = rng.choice(512, size=n, replace=False)
            q, w = q_all[idx], w_all[idx]
            y = _linear(robot, tracker, q, w) + rng.normal(0.0, sigma, (n, 3))
            ds = data.make_dataset(robot, {"tracker": tracker}, q, w, {"tracker": y})
            res = classical.fit_classical(ds, "dumas")
            errs.append(res.stiffness / K_TRUE - 1.0)
            zs.append((res.stiffness - K_TRUE) / res.stiffness_sd)
        rms.append(np.sqrt(np.mean(np.square(errs))))
    slope = np.polyfit(np.log(ns), np.log(rms), 1)[0]
    assert -0.6 < slope < -0.4, (slope, rms)
    z_sd = np.std(np.array(zs))
    assert 0.7 < z_sd < 1.3, z_sd


def test_blind_and_unloaded_joints_are_not_identified(robot, pool):
    """A wire at the flange centre cannot see joint 6; a hanging mass puts no torque on joint 1."""
    q = pool[0][:12]
    w = np.asarray(wrench_base(robot, THESIS_LOAD, q))
    wire = sensors.WirePotentiometer([0.3, -0.4, 0.0], [0.0, 0.0, 0.0], 1e-5)
    ds = data.make_dataset(robot, {"wire": wire}, q, w, {"wire": _linear(robot, wire, q, w)})
    expected = np.array([False, True, True, True, True, False])
    for method in ("dumas", "developed"):
        res = classical.fit_classical(ds, method)
        np.testing.assert_array_equal(res.identified, expected)
        assert np.all(np.isnan(res.stiffness[~expected])) and np.all(np.isnan(res.stiffness_sd[~expected]))
        assert np.all(np.isnan(res.compliance_cov[~expected])) and np.all(np.isnan(res.compliance_cov[:, ~expected]))
        text = " ".join(res.notes)
        assert "joint(s) 1:" in text and "torque" in text
        assert "joint(s) 6:" in text and "cannot see" in text
    res = classical.fit_classical(ds, "dumas")
    np.testing.assert_allclose(res.stiffness[expected], K_TRUE[expected], rtol=1e-9)


def test_rank_deficiency_gives_no_number(robot, pool):
    """One 3-D test and six unknowns: B has rank 3; no joint is estimable on its own."""
    q, w = pool[0][:1], pool[1][:1]
    tracker = sensors.PointTracker([0.1, 0.0, 0.05], None)
    ds = data.make_dataset(robot, {"tracker": tracker}, q, w, {"tracker": _linear(robot, tracker, q, w)})
    res = classical.fit_classical(ds, "dumas")
    assert not res.identified.any()
    assert np.all(np.isnan(res.stiffness)) and any("rank deficient" in n for n in res.notes)
    assert res.sigma_source == "none"


def test_result_is_immutable_and_serialisable(robot, pool):
    q, w = pool[0][:3], pool[1][:3]
    pose = sensors.PoseTracker([0.0, 0.0, 0.0], None)
    ds = data.make_dataset(robot, {"pose": pose}, q, w, {"pose": _linear(robot, pose, q, w)})
    res = classical.fit_classical(ds, "dumas")
    with pytest.raises(ValueError):
        res.stiffness[0] = 1.0
    with pytest.raises(AttributeError):
        res.method = "other"
    d = res.to_dict()
    assert d["method"] == "dumas" and len(d["stiffness"]) == 6 and d["identified"] == [True] * 6


def test_bad_method_and_too_few_readings(robot, pool):
    q, w = pool[0][:1], pool[1][:1]
    tracker = sensors.PointTracker([0.1, 0.0, 0.05], None)
    ds = data.make_dataset(robot, {"tracker": tracker}, q, w, {"tracker": _linear(robot, tracker, q, w)})
    with pytest.raises(ConfigurationError, match="argument 'method'"):
        classical.fit_classical(ds, "bayes")
    with pytest.raises(DataError, match="at least 6 readings"):
        classical.fit_classical(ds, "developed")

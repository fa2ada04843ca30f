"""The numpyro model, its priors and the design arrays (no sampling here).

Oracles: the log density written out by hand (scipy), sensors.design_matrix, the
exact simulator (SimulatedRobot) and elastostatics.deflection_exact.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import stiffbayes as sb
from stiffbayes.data import table as data
from stiffbayes.errors import ConfigurationError, DataError
from stiffbayes.hardware.sim import SimulatedRobot
from stiffbayes.inference.potential import _Config, _model_info
from stiffbayes.inference.model import (
    bucket_size,
    design_from_dataset,
    design_from_rows,
    identified_joints,
    predict_mean,
)
from stiffbayes.inference.priors import Prior, compliance_moments, default_prior, prior_from_meta
from stiffbayes.mechanics import loads, sensors

K_TRUE = np.array([1.2e5, 0.8e5, 4.0e4, 1.5e4, 0.9e4, 1.1e4])


@pytest.fixture(scope="module")
def robot():
    return sb.load_robot("ur5")


@pytest.fixture(scope="module")
def poses():
    rng = np.random.default_rng(4)
    return rng.uniform(-2.0, 2.0, (7, 6))


# ------------------------------------------------------------------ priors
def test_default_prior_centre_and_width(robot):
    p = default_prior(robot)
    np.testing.assert_allclose(np.exp(p.log_k_mean), robot.nominal_stiffness, rtol=1e-12)
    np.testing.assert_allclose(p.log_k_sd, math.log(10.0))
    assert p.space == "log_k" and p.sigma_family == "lognormal"


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"log_k_sd": -1.0}, "log_k_sd"),
        ({"log_k_sd": [1.0, 1.0, 1.0, 1.0, 0.0, 1.0]}, "log_k_sd"),
        ({"sigma_median": -1e-5}, "sigma_median"),
        ({"sigma_log_sd": 0.0}, "sigma_log_sd"),
        ({"space": "x"}, "space"),
        ({"log_k_sd": [1.0, 2.0]}, "log_k_sd"),
    ],
)
def test_prior_validation_names_the_field(kwargs, field):
    with pytest.raises(ConfigurationError, match=field):
        Prior(np.log(np.full(6, 1e4)), **kwargs)


def test_prior_from_meta_keys(robot):
    meta = {"robot": robot, "prior": {"k_guess": 2e4, "rel_sd": 0.5, "sigma_median": 3e-6}}
    p = prior_from_meta(meta)
    np.testing.assert_allclose(p.log_k_mean, np.log(2e4))
    np.testing.assert_allclose(p.log_k_sd, math.sqrt(math.log1p(0.25)))  # log-normal: sd/median relation
    assert float(p.sigma_median) == 3e-6
    with pytest.raises(ConfigurationError, match="log_k_sd"):
        prior_from_meta({"robot": robot, "prior": {"log_k_sd": -2.0}})
    with pytest.raises(ConfigurationError, match="unknown key 'widht'"):
        prior_from_meta({"robot": robot, "prior": {"widht": 1.0}})


def test_compliance_moments_match_monte_carlo():
    p = Prior(np.log([1e4, 5e4]), [0.3, 0.8])
    mean, sd = compliance_moments(p)
    z = np.random.default_rng(0).standard_normal((400_000, 2))
    x = np.exp(-(np.asarray(p.log_k_mean) + np.asarray(p.log_k_sd) * z))
    np.testing.assert_allclose(x.mean(0), mean, rtol=0.01)
    np.testing.assert_allclose(x.std(0), sd, rtol=0.03)


# ------------------------------------------------------------------ design
def _dataset(robot, q, sens, load, values=None, sigma_table=None, loads_meta=None):
    w = np.asarray(loads.wrench_base(robot, load, q))
    if values is None:
        values = {name: np.asarray(sensors.design_matrix(robot, s, q, w)) @ (1 / K_TRUE) for name, s in sens.items()}
    return data.make_dataset(robot, sens, q, w, values, sigma=sigma_table, loads=loads_meta)


def test_design_rows_are_the_sensor_design_matrix(robot, poses):
    tr = sensors.PointTracker((0.1, 0.0, 0.05), sigma=1e-6)
    wire = sensors.WirePotentiometer((0.4, 0.3, -0.2), (0.1, 0.0, 0.0), sigma=None)
    load = loads.HangingMass(3.0, (0.2, 0.0, 0.0))
    ds = _dataset(robot, poses, {"tracker": tr, "wire": wire}, load)
    prior = default_prior(robot)
    d = design_from_dataset(ds, prior)
    m = len(ds.frame)
    assert d.n_rows == m and d.n_padded == bucket_size(m) and d.n_padded >= 64
    arr = ds.arrays()
    w = np.asarray(arr.wrench)
    rows = d.rows()
    for i in range(m):
        name = arr.sensor_names[arr.sensor[i]]
        s = {"tracker": tr, "wire": wire}[name]
        h = np.asarray(sensors.design_matrix(robot, s, arr.q[arr.experiment[i]], w[arr.experiment[i]]))[arr.component[i]]
        np.testing.assert_allclose(np.asarray(d.H)[rows[i]], h, rtol=1e-12, atol=1e-18)
    # padding rows are masked and carry zeros
    assert not np.any(np.asarray(d.mask)[m:]) and np.all(np.asarray(d.H)[m:] == 0)
    # σ: tracker known from the sidecar, wire inferred
    assert d.infer_names == ("wire",)
    known = np.asarray(d.sigma_known)[rows]
    assert np.all(known == (np.asarray(arr.sensor) == arr.sensor_names.index("tracker")))
    # the linear prediction reproduces the noise-free values
    np.testing.assert_allclose(np.asarray(predict_mean(d, jnp.log(K_TRUE)))[rows], arr.value, rtol=1e-12)
    # the linear design carries no geometry: its shapes do not depend on the experiments
    assert d.q.shape == (1, 6) and not d.has_geometry
    de = design_from_dataset(ds, prior, forward="exact")
    assert de.q.shape == (bucket_size(poses.shape[0]), 6) and len(de.sensors) == 2


def test_unidentified_joints(robot, poses):
    prior = default_prior(robot)
    # a point on joint 6's axis: the sensor cannot see joint 6
    tr = sensors.PointTracker((0.0, 0.0, 0.05), sigma=1e-6)
    pull = loads.ForcePull(30.0, (1.0, 0.3, 0.2), (0.2, 0.1, 0.0))
    d = design_from_dataset(_dataset(robot, poses, {"t": tr}, pull), prior)
    assert np.asarray(d.identified).tolist() == [True] * 5 + [False]
    # a hanging mass has no moment about the vertical joint 1 (UR5)
    tr2 = sensors.PointTracker((0.1, 0.0, 0.05), sigma=1e-6)
    d2 = design_from_dataset(_dataset(robot, poses, {"t": tr2}, loads.HangingMass(3.0, (0.2, 0.1, 0.0))), prior)
    assert np.asarray(d2.identified).tolist() == [False] + [True] * 5
    # the flag agrees with sensors.blind_joints where the column is exactly zero
    w = np.asarray(loads.wrench_base(robot, pull, poses))
    np.testing.assert_array_equal(~np.asarray(d.identified), sensors.blind_joints(robot, tr, poses, w))
    # information ratio: a column scaled to 1e-3 of the prior precision is the threshold
    H = np.zeros((4, 2))
    H[:, 0] = 1.0
    H[:, 1] = 1e-9
    p2 = Prior(np.zeros(2), 1.0)
    assert identified_joints(H, np.ones(4), p2).tolist() == [True, False]


def test_unknown_sensor_in_table_is_refused(robot, poses):
    tr = sensors.PointTracker((0.1, 0.0, 0.05), sigma=1e-6)
    ds = _dataset(robot, poses, {"tracker": tr}, loads.HangingMass(3.0))
    from stiffbayes.inference.model import design_from_arrays

    with pytest.raises(DataError, match="sensor 'tracker'"):
        design_from_arrays(robot, {"other": tr}, ds.arrays(), default_prior(robot))
    with pytest.raises(ConfigurationError, match="unknown sensor 'nope'"):
        design_from_dataset(ds, default_prior(robot), sigma={"nope": 1e-5})


# ------------------------------------------------------------ log density
def _hand_log_density(design, prior, u, *, likelihood, load_scale_sd):
    """log p(u | y) in the unconstrained space, written out with scipy."""
    rows = design.rows()
    n = design.n_joints
    log_k = u[:n]
    lp = stats.norm.logpdf(log_k, np.asarray(prior.log_k_mean), np.asarray(prior.log_k_sd)).sum()
    i = n
    c = np.ones(design.n_load_cases)
    if load_scale_sd is not None:
        lc = u[i : i + design.n_load_cases]
        i += design.n_load_cases
        lp += stats.norm.logpdf(lc, 0.0, load_scale_sd).sum()  # LogNormal + log-Jacobian = Normal in log c
        c = np.exp(lc)
    sig_row = np.asarray(design.sigma)[rows].copy()
    if design.infer_names:
        ls = u[i : i + len(design.infer_names)]
        med = float(prior.sigma_median)
        lp += stats.norm.logpdf(ls, math.log(med), float(prior.sigma_log_sd)).sum()
        inferred = ~np.asarray(design.sigma_known)[rows]
        sig_row[inferred] = np.exp(ls)[np.asarray(design.sigma_slot)[rows][inferred]]
    mean = (np.asarray(design.H)[rows] @ np.exp(-log_k)) * c[np.asarray(design.load_case)[rows]]
    y = np.asarray(design.value)[rows]
    if likelihood == "normal":
        lp += stats.norm.logpdf(y, mean, sig_row).sum()
    else:
        lp += stats.t.logpdf(y, 4.0, mean, sig_row).sum()
    return lp


@pytest.mark.parametrize("likelihood, load_scale_sd", [("normal", None), ("student_t", 0.1)])
def test_potential_is_the_hand_written_log_density(robot, poses, likelihood, load_scale_sd):
    tr = sensors.PointTracker((0.1, 0.0, 0.05), sigma=1e-6)
    wire = sensors.WirePotentiometer((0.4, 0.3, -0.2), (0.1, 0.0, 0.0), sigma=None)
    q2 = np.concatenate([poses, poses[:3] + 0.1])
    e = q2.shape[0]
    w = np.concatenate(
        [np.asarray(loads.wrench_base(robot, loads.HangingMass(3.0, (0.2, 0.0, 0.0)), q2[:e - 3])),
         np.asarray(loads.wrench_base(robot, loads.ForcePull(30.0, (1.0, 0.0, 0.0)), q2[e - 3:]))]
    )
    rng = np.random.default_rng(1)
    vals = {
        "tracker": rng.normal(0, 1e-4, (e, 3)),
        "wire": rng.normal(0, 1e-4, (e, 1)),
    }
    ds = data.make_dataset(robot, {"tracker": tr, "wire": wire}, q2, w, vals)
    prior = default_prior(robot)
    d = design_from_dataset(ds, prior)
    assert d.n_load_cases_real == 2 and d.n_load_cases == 4  # padded to a bucket
    cfg = _Config(likelihood, "linear", load_scale_sd, 4.0)
    tools = _model_info(d, prior, cfg)
    pot = jax.jit(tools["potential"])
    for _ in range(3):
        parts = {"log_k": np.log(K_TRUE) + rng.normal(0, 0.3, 6), "sigma": np.log([2e-5])}
        if load_scale_sd is not None:
            parts["load_scale"] = rng.normal(0, 0.05, d.n_load_cases)
        u = tools["ravel"](parts)
        ordered = np.concatenate([parts["log_k"]] + ([parts["load_scale"]] if load_scale_sd else []) + [parts["sigma"]])
        want = -_hand_log_density(d, prior, ordered, likelihood=likelihood, load_scale_sd=load_scale_sd)
        got = float(pot(d, prior, u))
        assert abs(got - want) <= 1e-9 * abs(want), (got, want)


def test_prior_predictive_draws_the_linear_model(robot, poses):
    import numpyro

    tr = sensors.PointTracker((0.1, 0.0, 0.05), sigma=1e-6)
    ds = _dataset(robot, poses, {"tracker": tr}, loads.HangingMass(3.0, (0.2, 0.1, 0.0)))
    prior = default_prior(robot)
    d = design_from_dataset(ds, prior)
    from stiffbayes.inference.model import stiffness_model

    pred = numpyro.infer.Predictive(stiffness_model, num_samples=200)(jax.random.PRNGKey(0), d, prior)
    assert pred["obs"].shape == (200, d.n_padded)
    lk = np.asarray(pred["log_k"])
    resid = np.asarray(pred["obs"])[:, d.rows()] - np.einsum("mn,sn->sm", np.asarray(d.H)[d.rows()], np.exp(-lk))
    assert abs(resid.std() / 1e-6 - 1) < 0.05  # the fixed σ of the tracker
    assert abs(lk.mean(0) - np.asarray(prior.log_k_mean)).max() < 4 * math.log(10) / math.sqrt(200)


def test_compliance_space_prior_density():
    """space='compliance': log p(θ) = log N(e^-θ; m, v) - θ (the Jacobian of x = e^-θ)."""
    from stiffbayes.inference.model import _compliance_prior_logdensity

    p = Prior(np.log([1e4, 3e4]), [0.5, 1.0], space="compliance")
    m, sd = compliance_moments(p)
    th = np.array([9.0, 10.5])
    want = stats.norm.logpdf(np.exp(-th), m, sd).sum() - th.sum()
    assert abs(float(_compliance_prior_logdensity(p, jnp.asarray(th))) - want) < 1e-10


# ------------------------------------------------------------------ exact forward model
def test_exact_forward_reproduces_the_simulator(robot, poses):
    """forward='exact' predicts what SimulatedRobot measures (noise-free), to rounding."""
    k = K_TRUE
    sim = SimulatedRobot(robot, k, seed=1)
    tr0 = sensors.PointTracker((0.1, 0.0, 0.05), sigma=0.0)
    lds = {"mass": loads.HangingMass(5.0, (0.3, 0.1, 0.0)), "pull": loads.ForcePull(40.0, (1.0, 0.5, 0.0), (0.0, 0.0, 0.1))}
    q = poses[:4]
    vals, ws = [], []
    for i in range(q.shape[0]):
        ld = list(lds.values())[i % 2]
        u, l = sim.measure(q[i], ld, tr0)
        vals.append(np.asarray(sensors.differential(tr0, u, l)))
        ws.append(np.asarray(loads.wrench_base(robot, ld, q[i])))
    tr = sensors.PointTracker((0.1, 0.0, 0.05), sigma=1e-6)
    ds = data.make_dataset(robot, {"t": tr}, q, np.array(ws), {"t": np.array(vals)}, loads=lds)
    d = design_from_dataset(ds, default_prior(robot), forward="exact")
    rows = d.rows()
    y = np.asarray(d.value)[rows]
    exact = np.asarray(jax.jit(lambda dd, lk: predict_mean(dd, lk, forward="exact"))(d, jnp.log(k)))[rows]
    linear = np.asarray(predict_mean(d, jnp.log(k)))[rows]
    scale = np.abs(y).max()
    assert np.abs(exact - y).max() <= 1e-10 * scale
    # the linear model is off by the second-order effects (gravity, K_C, the rotated arm)
    assert 1e-6 * scale < np.abs(linear - y).max() < 0.05 * scale


def test_design_from_rows_checks():
    p = Prior(np.zeros(2), 1.0)
    with pytest.raises(ConfigurationError, match="'H'"):
        design_from_rows(np.zeros(3), np.zeros(3), prior=p)
    with pytest.raises(DataError, match="sigma must be > 0"):
        design_from_rows(np.ones((3, 2)), np.zeros(3), prior=p, sigma=[1.0, 0.0, 1.0])
    with pytest.raises(ConfigurationError, match="2 joints"):
        design_from_rows(np.ones((3, 3)), np.zeros(3), prior=p)
    d = design_from_rows(np.ones((40, 2)), np.zeros(40), prior=p, sigma=np.ones(40))
    assert d.n_padded == 64 and d.n_rows == 40

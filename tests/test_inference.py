"""The fits against oracles: NUTS and emcee against the exact conjugate posterior.

Linear-Gaussian case (linear model, known σ, the Gaussian compliance prior of
``space="compliance"``): the posterior of x = 1/k is exactly the conjugate Gaussian
(truncated to x > 0, which is immaterial here: every mean is > 30 sd from 0).
Tolerance from the Monte-Carlo error: |Δmean| ≤ 4 sd / √ESS and
|sd_hat / sd − 1| ≤ 4 / √(2 ESS) (the Gaussian standard error of an sd), ESS the
bulk effective sample size of the sampler's draws of that joint.
"""

import math

import arviz as az
import numpy as np
import pytest

import stiffbayes as sb
from stiffbayes.data import table as data
from stiffbayes.errors import ConfigurationError
from stiffbayes.inference.exact_linear import exact_linear_posterior
from stiffbayes.inference.fits import fit, fit_design
from stiffbayes.inference.laplace import laplace_fit, laplace_start, laplace_update
from stiffbayes.inference.model import design_from_dataset
from stiffbayes.inference.priors import default_prior
from stiffbayes.mechanics import loads, sensors

K_TRUE = np.array([1.2e5, 0.8e5, 4.0e4, 1.5e4, 0.9e4, 1.1e4])
SIGMA = 2e-6
#: NUTS sizes shared by every NUTS test of the suite (one compilation)
NUTS = dict(num_chains=4, num_samples=500, num_warmup=500)


def make_dataset(robot, n_exp, *, seed, offset=(0.1, 0.0, 0.05), sigma=SIGMA, outliers=0, sidecar_sigma=True, pulls=None):
    """Linear-model data: point tracker, ``pulls`` pulls (default half) then hanging masses."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-2.2, 2.2, (n_exp, 6))
    pull = loads.ForcePull(40.0, (1.0, 0.4, 0.2), (0.2, 0.1, 0.0))
    mass = loads.HangingMass(4.0, (0.3, 0.0, 0.1))
    half = n_exp // 2 if pulls is None else pulls
    w = np.concatenate([np.asarray(loads.wrench_base(robot, pull, q[:half])), np.asarray(loads.wrench_base(robot, mass, q[half:]))])
    tr = sensors.PointTracker(offset, sigma=sigma if sidecar_sigma else None)
    y = np.asarray(sensors.design_matrix(robot, tr, q, w)) @ (1 / K_TRUE) + sigma * rng.standard_normal((n_exp, 3))
    if outliers:
        y.reshape(-1)[rng.choice(y.size, outliers, replace=False)] += 40 * sigma
    return data.make_dataset(robot, {"tracker": tr}, q, w, {"tracker": y})


@pytest.fixture(scope="module")
def robot():
    return sb.load_robot("ur5")


@pytest.fixture(scope="module")
def oracle_case(robot):
    ds = make_dataset(robot, 20, seed=3)  # 60 readings -> bucket of 64
    prior = default_prior(robot, space="compliance")
    design = design_from_dataset(ds, prior)
    idx, mean, cov = exact_linear_posterior(design, prior)
    assert idx.tolist() == list(range(6))
    sd = np.sqrt(np.diag(cov))
    assert np.all(mean / sd > 30)  # truncation at x = 0 immaterial
    return ds, prior, design, mean, sd


def _check_against_oracle(post, mean, sd, label):
    x = 1.0 / post.k_draws()
    nc, nd = post.num_chains, post.num_draws
    ds = az.convert_to_dataset({"x": x.reshape(nc, nd, -1)})
    ess = np.asarray(az.ess(ds)["x"].values)
    assert np.all(ess > 300), (label, ess)
    d_mean = np.abs(x.mean(0) - mean)
    assert np.all(d_mean <= 4 * sd / np.sqrt(ess)), (label, d_mean / (sd / np.sqrt(ess)))
    rel_sd = np.abs(x.std(0, ddof=1) / sd - 1)
    assert np.all(rel_sd <= 4 / np.sqrt(2 * ess)), (label, rel_sd, 4 / np.sqrt(2 * ess))


def test_exact_linear_draws_match_the_analytic_posterior(oracle_case):
    ds, prior, design, mean, sd = oracle_case
    post = fit(ds, method="exact-linear", prior=prior, num_chains=1, num_samples=20000, seed=1)
    x = 1.0 / post.k_draws()
    n = x.shape[0]
    np.testing.assert_array_less(np.abs(x.mean(0) - mean), 4 * sd / math.sqrt(n))
    assert post.info["truncated_fraction"] == 0.0
    assert post.iid and np.all(np.isnan(post.summary(warn=False)["r_hat"]))


def test_nuts_agrees_with_exact_linear(oracle_case):
    ds, prior, design, mean, sd = oracle_case
    post = fit(ds, method="nuts", prior=prior, seed=2, progress=False, **NUTS)
    assert post.diagnostics()["divergences"] == 0
    _check_against_oracle(post, mean, sd, "nuts")
    # the same compiled sampler serves a second data set of the same padded shape
    from stiffbayes.inference.mcmc import _nuts_runner
    from stiffbayes.inference.potential import _Config, _tools_key

    before = _nuts_runner.cache_info().currsize
    ds2 = make_dataset(ds.meta.robot, 19, seed=8)  # 57 readings, same bucket of 64
    fit(ds2, method="nuts", prior=prior, seed=3, progress=False, **NUTS)
    assert _nuts_runner.cache_info().currsize == before
    runner = _nuts_runner(_tools_key(design, prior, _Config()), NUTS["num_samples"], NUTS["num_warmup"], True, 0.8, 10)
    assert runner._cache_size() == 1  # one compiled signature for both data sets


def test_emcee_agrees_with_exact_linear(oracle_case):
    ds, prior, design, mean, sd = oracle_case
    post = fit(ds, method="emcee", prior=prior, seed=4, progress=False, num_samples=2500, num_warmup=500)
    assert post.num_chains == 32 and post.num_draws == 2500  # chains are the walkers
    assert 0.2 < post.info["acceptance_fraction"] < 0.8
    _check_against_oracle(post, mean, sd, "emcee")


def test_laplace_is_close_in_the_data_dominated_case(oracle_case):
    ds, prior, design, mean, sd = oracle_case
    post = fit(ds, method="laplace", prior=prior, num_chains=1, num_samples=8000, seed=5)
    assert post.info["laplace_converged"]
    x = 1.0 / post.k_draws()
    # Gaussian in log k vs Gaussian in x: they differ at the order of the relative sd (< 1 %)
    assert np.all(np.abs(x.mean(0) - mean) < 0.1 * sd)
    assert np.all(np.abs(x.std(0) / sd - 1) < 0.05)


def test_laplace_update_equals_a_full_fit_and_reuses_the_compilation(robot):
    full = make_dataset(robot, 14, seed=11)
    arrays = full.arrays()
    frame = full.frame
    first = data.Dataset(frame=frame[frame.experiment < 10].reset_index(drop=True), meta=full.meta)
    rest = data.Dataset(frame=frame[frame.experiment >= 10].reset_index(drop=True), meta=full.meta)
    st = laplace_start(first, num_draws=500)
    from stiffbayes.inference.laplace import _laplace_core

    n_before = _laplace_core.cache_info().currsize
    st2 = laplace_update(st, rest)
    assert _laplace_core.cache_info().currsize == n_before  # 30 -> 42 readings: same bucket
    ref = laplace_fit(design_from_dataset(full, default_prior(robot)), default_prior(robot), num_draws=500)
    np.testing.assert_allclose(np.asarray(st2.u_map), np.asarray(ref.u_map), rtol=0, atol=1e-6)
    assert st2.design.n_rows == len(frame) == arrays.value.shape[0]
    post = st2.posterior()
    assert post.method == "laplace" and post.log_k_draws().shape == (500, 6)
    with pytest.raises(ConfigurationError, match="laplace_start"):
        laplace_update(laplace_fit(ref.design, ref.prior), rest)


def test_posterior_concentrates_as_data_grow(robot):
    widths = []
    for n_exp in (24, 96, 384):  # 72, 288, 1152 readings
        ds = make_dataset(robot, n_exp, seed=20 + n_exp)
        post = fit(ds, method="exact-linear", num_chains=1, num_samples=4000, seed=0, log_likelihood=False)
        widths.append(post.summary(warn=False)["rel_halfwidth"].to_numpy())
        med = post.summary(warn=False)["median"].to_numpy()
        lo, hi = post.summary(warn=False)["ci_low"].to_numpy(), post.summary(warn=False)["ci_high"].to_numpy()
        assert np.mean((lo <= K_TRUE) & (K_TRUE <= hi)) >= 4 / 6, (n_exp, med)
    w = np.array(widths)
    ratio = w[:-1] / w[1:]  # 4x the data: ~2x narrower (1/sqrt(N)), per joint up to the design's luck
    assert np.all(ratio > 1.4), ratio
    gmean = np.exp(np.log(ratio).mean(axis=1))
    assert np.all((gmean > 1.7) & (gmean < 2.4)), gmean


def test_uninformed_joint_keeps_its_prior_and_is_flagged(robot):
    ds = make_dataset(robot, 20, seed=5, offset=(0.0, 0.0, 0.05))  # the point is on joint 6's axis
    prior = default_prior(robot)
    post = fit(ds, method="nuts", seed=6, progress=False, **NUTS)
    assert post.identified.tolist() == [True] * 5 + [False]
    lk = post.log_k_draws()
    ess = float(post.summary(warn=False)["ess_bulk"].iloc[5])
    s6 = lk[:, 5].std(ddof=1)
    assert abs(s6 / math.log(10) - 1) < 4 / math.sqrt(2 * ess)
    assert abs(lk[:, 5].mean() - float(prior.log_k_mean[5])) < 4 * math.log(10) / math.sqrt(ess)
    df = post.summary(warn=False)
    assert not bool(df["identified"].iloc[5])
    assert any("joint 6 not identified" in w for w in df.attrs["warnings"])
    assert post.to_dict()["joints"][5]["identified"] is False
    # exact-linear draws an unidentified joint from its log-normal prior
    ex = fit(ds, method="exact-linear", num_chains=1, num_samples=4000)
    assert abs(ex.log_k_draws()[:, 5].std() / math.log(10) - 1) < 0.05


def test_student_t_resists_outliers(robot):
    ds = make_dataset(robot, 20, seed=9, outliers=3)
    normal = fit(ds, method="laplace", num_chains=1, num_samples=2000)
    robust = fit(ds, method="laplace", likelihood="student_t", num_chains=1, num_samples=2000)
    err_n = np.abs(np.log(normal.summary(warn=False)["median"].to_numpy() / K_TRUE))
    err_t = np.abs(np.log(robust.summary(warn=False)["median"].to_numpy() / K_TRUE))
    assert err_t.max() < 0.5 * err_n.max()
    sd_t = robust.log_k_draws().std(0)
    assert np.all(err_t < 4 * sd_t)


def test_load_scale_uncertainty_widens_the_posterior(robot):
    ds = make_dataset(robot, 20, seed=12, pulls=20)  # one load case
    base = fit(ds, method="laplace", num_chains=1, num_samples=4000)
    unc = fit(ds, method="laplace", load_scale_sd=0.05, num_chains=1, num_samples=4000)
    assert "load_scale" in unc.idata.posterior and unc.idata.posterior["load_scale"].shape[-1] == 1
    # y = c H x: the data see θ − log c only, so a 5 % load uncertainty adds in quadrature
    s0, s1 = base.log_k_draws().std(0), unc.log_k_draws().std(0)
    np.testing.assert_allclose(s1, np.sqrt(s0**2 + 0.05**2), rtol=0.1)


def test_inferred_sigma(robot):
    ds = make_dataset(robot, 20, seed=13, sidecar_sigma=False)
    post = fit(ds, method="laplace", num_chains=1, num_samples=4000)
    s = post.sigma_summary()["tracker"]
    assert s["inferred"] and s["ci_low"] < SIGMA < s["ci_high"]
    with pytest.raises(ConfigurationError, match="exact-linear.*infer"):
        fit(ds, method="exact-linear")
    ok = fit(ds, method="exact-linear", sigma={"tracker": SIGMA}, num_chains=1, num_samples=100)
    assert ok.sigma_summary()["tracker"] == {"inferred": False, "value": SIGMA}
    # the Laplace draws with an inferred σ are importance-corrected, and say how well
    assert post.info["laplace_importance"] and 0 < post.info["laplace_psis_ess"] <= 4000
    assert post.info["laplace_psis_khat"] < 0.7
    known = fit(ds, method="laplace", sigma={"tracker": SIGMA}, num_chains=1, num_samples=1000)
    assert not known.info["laplace_importance"] and "laplace_psis_khat" not in known.info
    assert not any("Pareto" in m for m in post.diagnostics()["warnings"])
    post.info["laplace_psis_khat"] = 0.93  # what a fit far from Gaussian reports
    assert any("Pareto k = 0.93 > 0.7" in m and "nuts" in m for m in post.diagnostics()["warnings"])


def test_psis_resampling_reproduces_the_target():
    """Draws from N(0, 1) reweighted to the target N(0.5, 0.8²): log w = log p - log q."""
    from stiffbayes.inference.laplace import _psis_resample

    rng = np.random.default_rng(0)
    x = rng.standard_normal(20000)
    log_w = -0.5 * ((x - 0.5) / 0.8) ** 2 + 0.5 * x**2
    out, khat, ess = _psis_resample({"x": x}, log_w, seed=1)
    w = np.exp(log_w - log_w.max())
    w /= w.sum()
    assert ess == pytest.approx(1 / np.sum(w**2), rel=0.05) and khat < 0.5
    y = np.asarray(out["x"])
    assert y.shape == x.shape
    assert abs(y.mean() - 0.5) < 4 * 0.8 / math.sqrt(ess)
    assert abs(y.std() / 0.8 - 1) < 4 / math.sqrt(2 * ess)


def test_bad_arguments(robot):
    ds = make_dataset(robot, 6, seed=1)
    with pytest.raises(ConfigurationError, match="method"):
        fit(ds, method="mcmc")
    with pytest.raises(ConfigurationError, match="likelihood"):
        fit(ds, method="laplace", likelihood="cauchy")
    with pytest.raises(ConfigurationError, match="load_scale_sd"):
        fit(ds, method="laplace", load_scale_sd=-0.1)
    with pytest.raises(ConfigurationError, match="num_samples"):
        fit(ds, method="laplace", num_samples=0)
    with pytest.raises(ConfigurationError, match="3 joints"):
        fit(ds, method="laplace", prior=sb.Prior(np.zeros(3)))
    with pytest.raises(ConfigurationError, match="exact-linear"):
        fit(ds, method="exact-linear", likelihood="student_t")
    with pytest.raises(sb.DataError):
        fit("/nonexistent/table.csv")
    d = design_from_dataset(ds, default_prior(robot))
    with pytest.raises(ConfigurationError, match="nwalkers"):
        fit_design(d, default_prior(robot), method="emcee", nwalkers=5, num_samples=10, num_warmup=0)

"""The population model of a fleet (stiffbayes.fleet.population): recovery, prior division, the prior TOML."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

import stiffbayes  # noqa: F401  (float64)
from stiffbayes.errors import DataError
from stiffbayes.fleet.population import (
    PopulationPosterior,
    _numpyro_model,
    fit_population,
    record_from_draws,
    select_records,
)

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
UR5_NOMINAL = np.array([1e5, 1e5, 5e4, 1e4, 1e4, 1e4])


def _synthetic_fleet(seed, R=12, mu=None, tau=0.149, draws=1500):
    """R robots from N(mu, tau^2) per joint; each robot's campaign: a Gaussian likelihood of sd 2-5 %
    combined with the default prior N(log k0, log^2 10) -> exact posterior -> draws."""
    rng = np.random.default_rng(seed)
    mu = np.log(UR5_NOMINAL) + 0.3 * rng.standard_normal(6) if mu is None else mu
    theta = mu + tau * rng.standard_normal((R, 6))
    m0, s0 = np.log(UR5_NOMINAL), math.log(10.0)
    recs = []
    for r in range(R):
        s = rng.uniform(0.02, 0.05, 6)
        y = theta[r] + s * rng.standard_normal(6)
        v = 1.0 / (1.0 / s**2 + 1.0 / s0**2)
        m = v * (y / s**2 + m0 / s0**2)
        d = m + np.sqrt(v) * rng.standard_normal((draws, 6))
        recs.append(record_from_draws(f"ur5-{r:02d}", "ur5", 2020.0 + r / 10, d))
    return recs, mu, np.full(6, tau), theta


def test_population_recovered_from_synthetic_posteriors():
    recs, mu, tau, theta = _synthetic_fleet(3)
    pop = fit_population(recs, num_warmup=400, num_samples=400, num_chains=2, seed=1)
    lo, hi = pop.interval("mu")
    assert np.all((lo <= mu) & (mu <= hi)), (lo, mu, hi)
    # the interval is as narrow as 12 robots allow: ~ 2 * 1.96 * tau / sqrt(12)
    assert np.all(hi - lo < 2.5 * 1.96 * 2 * tau / math.sqrt(12))
    tlo, thi = pop.interval("tau")
    assert np.sum((tlo <= tau) & (tau <= thi)) >= 5  # six 95 % intervals (this seed: joint 4's lower end is 0.152)
    # each robot's log k under the population: close to its truth (shrunk a little)
    th = pop.flat("theta").mean(axis=0)
    assert np.sqrt(np.mean((th - theta) ** 2)) < 0.05
    assert pop.info["divergences"] <= 5 and pop.info["r_hat_max"] < 1.1  # 2 short chains (this seed: 1.052)
    pm, ps = pop.predictive()
    assert np.allclose(pm, pop.flat("mu").mean(0))
    assert np.all(ps > pop.flat("tau").mean(0)) and np.all(ps < 2.5 * tau)


def _correlated_fleet(seed, R=12, tau=0.149, draws=4000, population="normal"):
    """R robots whose campaigns measured log k with correlated Gaussian errors (sd 2-5 %, the
    cross-joint correlations a rig's poses leave), each combined with the default prior.
    ``population="t3"``: the robots' scores are Student-t with 3 degrees of freedom scaled to
    unit variance (heavy tails: a robot or two unlike the fleet), which the model does not have."""
    rng = np.random.default_rng(seed)
    mu = np.log(UR5_NOMINAL) + 0.3 * rng.standard_normal(6)
    z = rng.standard_normal((R, 6)) if population == "normal" else rng.standard_t(3, (R, 6)) / math.sqrt(3.0)
    theta = mu + tau * z
    m0, s0 = np.log(UR5_NOMINAL), math.log(10.0)
    recs = []
    for r in range(R):
        a = rng.standard_normal((6, 6))
        c = a @ a.T + 6 * np.eye(6)
        d = rng.uniform(0.02, 0.05, 6) / np.sqrt(np.diag(c))
        cov = c * np.outer(d, d)  # correlations up to ~0.6, sd 2-5 %
        y = theta[r] + np.linalg.cholesky(cov) @ rng.standard_normal(6)
        prec = np.linalg.inv(cov) + np.eye(6) / s0**2
        v = np.linalg.inv(prec)
        m = v @ (np.linalg.solve(cov, y) + m0 / s0**2)
        recs.append(record_from_draws(f"ur5-{r:02d}", "ur5", 2020.0, m + rng.standard_normal((draws, 6)) @ np.linalg.cholesky(v).T))
    return recs, mu


@pytest.mark.parametrize("population", ["normal", "t3"])
def test_default_sampler_converges_on_a_12_robot_fleet_and_covers_mu(population):
    # the defaults (4 chains x (1000 + 2000) draws, every chain started near the robots' mean):
    # r_hat < 1.01 and no divergence where 4 x 500 draws gave 1.005-1.015 (module docstring)
    recs, mu = _correlated_fleet(11, population=population)
    pop = fit_population(recs, seed=3)
    assert pop.info["r_hat_max"] < 1.01 and pop.info["divergences"] == 0, pop.info
    assert pop.info["ess_min"] > 1000 and pop.mu.shape == (4, 2000, 6)
    lo, hi = pop.interval("mu")
    covered = (lo <= mu) & (mu <= hi)
    tlo, thi = pop.interval("tau")
    if population == "normal":
        assert covered.all(), (lo, mu, hi)
        assert np.all((tlo <= 0.149) & (0.149 <= thi)), (tlo, thi)
    else:
        # heavy-tailed robots (not in the model): the sampler is as good, but the normal
        # population's mean is pulled by the outlying robots: this seed misses joint 3's
        # mu by 0.015 in log k (1.5 %, a tenth of its interval's width); the other five hold
        assert covered.sum() == 5 and not covered[2], (lo, mu, hi)
        assert mu[2] - lo[2] > -0.15 * (hi[2] - lo[2])
        print("t3 population: tau intervals", np.round(tlo, 3), np.round(thi, 3))


def test_the_model_is_non_centred():
    import jax
    from numpyro import handlers

    recs, *_ = _synthetic_fleet(0, R=4, draws=200)
    h, L = map(np.stack, zip(*(r.information() for r in recs)))
    tr = handlers.trace(handlers.seed(_numpyro_model, jax.random.PRNGKey(0))).get_trace(h, L, np.log(UR5_NOMINAL), 2.3, 0.5)
    z = tr["z"]
    assert z["type"] == "sample" and z["value"].shape == (4, 6)
    assert np.all(np.asarray(z["fn"].base_dist.scale) == 1.0) and np.all(np.asarray(z["fn"].base_dist.loc) == 0.0)  # z ~ N(0, 1)
    assert tr["theta"]["type"] == "deterministic"
    np.testing.assert_allclose(tr["theta"]["value"], tr["mu"]["value"] + tr["tau"]["value"] * z["value"], rtol=1e-12)


def test_the_campaign_prior_is_divided_out():
    # a campaign run with a strong prior: the record's information is the likelihood alone
    rng = np.random.default_rng(5)
    y, s = np.array([11.5, 11.6, 10.8, 9.2, 9.3, 9.1]), np.array([0.03, 0.04, 0.05, 0.03, 0.04, 0.6])
    m0, s0 = y + 0.2, np.full(6, 0.1)
    v = 1 / (1 / s**2 + 1 / s0**2)
    m = v * (y / s**2 + m0 / s0**2)
    d = m + np.sqrt(v) * rng.standard_normal((200_000, 6))
    rec = record_from_draws("r", "ur5", 0.0, d, prior=(m0, s0))
    h, L = rec.information()
    np.testing.assert_allclose(np.diag(L), 1 / s**2, rtol=0.02, atol=0.05)
    np.testing.assert_allclose(np.linalg.solve(L, h), y, atol=0.01)
    # an unexcited joint (posterior = prior) carries no information, never negative
    d2 = d.copy()
    d2[:, 5] = m0[5] + s0[5] * rng.standard_normal(d.shape[0])
    rec2 = record_from_draws("r", "ur5", 0.0, d2, prior=(m0, s0))
    h2, L2 = rec2.information()
    assert np.all(np.linalg.eigvalsh(L2) >= -1e-9)
    assert L2[5, 5] < 5.0 and abs(h2 @ np.eye(6)[5]) < 5.0 * 12  # ~ nothing left of the prior's 100
    assert not rec2.identified()[5] and rec2.identified()[:5].all()


def test_records_selection_and_errors():
    recs, *_ = _synthetic_fleet(1, R=3, draws=100)
    later = [record_from_draws(r.robot_id, "ur5", r.time + 3, np.random.default_rng(0).normal(r.log_k_mean, 0.05, (100, 6))) for r in recs]
    assert [r.time for r in select_records(later + recs, "first")] == [r.time for r in recs]
    assert [r.time for r in select_records(recs + later, "latest")] == [r.time for r in later]
    with pytest.raises(DataError, match="at least 2"):
        fit_population(recs[:1])
    other = record_from_draws("x", "ur10", 0.0, np.random.default_rng(0).normal(10, 0.05, (100, 6)))
    with pytest.raises(DataError, match="several models"):
        fit_population(recs + [other])
    with pytest.raises(DataError, match="draws"):
        record_from_draws("x", "ur5", 0.0, np.full((3, 6), np.nan))


@pytest.fixture(scope="module")
def small_population():
    recs, *_ = _synthetic_fleet(2, R=6, draws=400)
    return fit_population(recs, num_warmup=200, num_samples=200, num_chains=2, seed=0)


def test_prior_toml_accepted_by_a_campaign_toml_and_a_sidecar(small_population, tmp_path):
    from stiffbayes.campaign.config import load_campaign_config
    from stiffbayes.inference.priors import prior_from_meta

    pop = small_population
    text = pop.prior_toml(inflate=1.5)
    pm, ps = pop.predictive()
    camp = tmp_path / "campaign.toml"
    camp.write_text(f'rig = "{(EXAMPLES / "rig_sim.toml").as_posix()}"\nstore = "c.db"\n[campaign]\nmax_experiments = 5\n\n' + text)
    cfg = load_campaign_config(camp)
    np.testing.assert_allclose(np.asarray(cfg.prior.log_k_mean), pm, rtol=1e-15)
    np.testing.assert_allclose(np.asarray(cfg.prior.log_k_sd), 1.5 * ps, rtol=1e-15)
    assert cfg.prior.space == "log_k"
    meta = {"robot": cfg.rig.robot, "prior": tomllib.loads(text)["prior"]}
    p2 = prior_from_meta(meta, where="data.toml")
    np.testing.assert_allclose(np.asarray(p2.log_k_mean), pm, rtol=1e-15)


def test_population_netcdf_round_trip(small_population, tmp_path):
    pop = small_population
    p = pop.to_netcdf(tmp_path / "pop.nc")
    back = PopulationPosterior.from_netcdf(p)
    assert back.model == pop.model and back.robot_ids == pop.robot_ids
    np.testing.assert_array_equal(back.mu, pop.mu)
    np.testing.assert_array_equal(back.theta, pop.theta)
    np.testing.assert_allclose(back.predictive()[1], pop.predictive()[1])
    assert len(back.records) == len(pop.records) and back.records[0].robot_id == pop.records[0].robot_id
    with pytest.raises(DataError, match="not found"):
        PopulationPosterior.from_netcdf(tmp_path / "missing.nc")
    (tmp_path / "junk.nc").write_bytes(b"not a netcdf")
    with pytest.raises(DataError, match="population posterior"):
        PopulationPosterior.from_netcdf(tmp_path / "junk.nc")

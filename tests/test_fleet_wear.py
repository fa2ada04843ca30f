"""Wear flags (stiffbayes.fleet.wear): a joint's latest stiffness against its own history and the fleet."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

import stiffbayes  # noqa: F401
from stiffbayes.errors import ConfigurationError
from stiffbayes.fleet.population import PopulationPosterior, record_from_draws
from stiffbayes.fleet.wear import wear_table

K0 = np.log([1e5, 1e5, 5e4, 1e4, 1e4, 1e4])


def _rec(rid, t, mean, sd, seed, prior=None):
    rng = np.random.default_rng(seed)
    return record_from_draws(rid, "ur5", t, mean + sd * rng.standard_normal((20_000, mean.size)), prior=prior)


def _fleet():
    sd = np.full(6, 0.015)
    base = K0 + 0.1
    worn = base.copy()
    worn[2] += math.log(0.85)  # joint 3 lost 15 %
    return [
        _rec("worn", 2.0, worn, sd, 1), _rec("worn", 0.0, base, sd, 2),        # given out of time order
        _rec("fine", 0.0, base, sd, 3), _rec("fine", 2.0, base + 0.005, sd, 4),
        _rec("once", 0.0, base, sd, 5),
    ]


def test_a_15_percent_loss_is_flagged_and_nothing_else():
    wt = wear_table(_fleet(), drop=0.05, prob=0.95)
    assert len(wt) == 18 and list(wt.robot_id.unique()) == ["fine", "once", "worn"]
    flagged = wt[wt.flagged]
    assert list(zip(flagged.robot_id, flagged.joint)) == [("worn", 3)]
    r = flagged.iloc[0]
    assert r.drop_median == pytest.approx(0.15, abs=0.01) and r.p_drop > 0.999
    assert r.first_time == 0.0 and r.latest_time == 2.0 and r.n_campaigns == 2
    assert (wt[wt.robot_id == "once"].p_drop == 0).all()


def test_p_drop_matches_the_draws():
    # the Gaussian formula against Monte Carlo from the two campaigns' draws
    rng = np.random.default_rng(7)
    m0, m1, s = K0.copy(), K0 + np.array([0, -0.05, -0.08, 0.02, -0.1, 0.0]), np.full(6, 0.04)
    d0, d1 = m0 + s * rng.standard_normal((200_000, 6)), m1 + s * rng.standard_normal((200_000, 6))
    recs = [record_from_draws("a", "ur5", 0.0, d0), record_from_draws("a", "ur5", 1.0, d1)]
    wt = wear_table(recs, drop=0.05)
    mc = np.mean(np.exp(d1 - d0) < 0.95, axis=0)
    np.testing.assert_allclose(wt.p_drop.to_numpy(), mc, atol=0.006)
    expected = norm.cdf((m0 - m1 + math.log(0.95)) / (s * math.sqrt(2)))
    np.testing.assert_allclose(wt.p_drop.to_numpy(), expected, atol=0.006)


def test_a_joint_the_rig_never_excited_is_never_flagged():
    prior = (K0, np.full(6, math.log(10.0)))
    sd = np.array([0.015] * 5 + [math.log(10.0)])  # joint 6: the posterior is the prior
    a = _rec("r", 0.0, K0, sd, 1, prior)
    b = _rec("r", 1.0, K0 - np.array([0, 0, 0, 0, 0, 2.0]), sd, 2, prior)
    wt = wear_table([a, b])
    assert not wt.flagged.any() and not wt.informed.iloc[5]


def test_against_the_population():
    rng = np.random.default_rng(0)
    mu = K0 + 0.01 * rng.standard_normal((2, 500, 6))
    tau = np.abs(0.15 + 0.01 * rng.standard_normal((2, 500, 6)))
    pop = PopulationPosterior("ur5", ("a",), mu, tau, mu[:, :, None, :])
    pm, ps = pop.predictive()
    rec = _rec("x", 0.0, K0 + 0.3, np.full(6, 0.02), 3)
    wt = wear_table([rec], pop)
    z = (rec.log_k_mean - pm) / np.sqrt(ps**2 + np.diag(rec.log_k_cov))
    np.testing.assert_allclose(wt.pop_z.to_numpy(), z)
    assert np.all(wt.pop_z > 1.8) and not wt.flagged.any()


@pytest.mark.parametrize("kw", [{"drop": 0.0}, {"drop": 1.2}, {"prob": 0.4}, {"prob": 1.0}])
def test_bad_arguments(kw):
    with pytest.raises(ConfigurationError, match=list(kw)[0]):
        wear_table(_fleet(), **kw)

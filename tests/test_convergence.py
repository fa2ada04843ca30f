"""Rank-normalised R̂ and bulk/tail ESS (inference/convergence.py) against ArviZ's, the oracle."""

import arviz as az
import numpy as np
import pytest

from stiffbayes.inference.convergence import ess_bulk, ess_tail, rhat


def _chains(seed, c=4, d=500, k=3, ties=False):
    rng = np.random.default_rng(seed)
    x = np.empty((c, d, k))
    for i in range(k):  # AR(1) chains of different autocorrelation and offsets
        phi = [0.0, 0.7, 0.95][i]
        e = rng.normal(size=(c, d))
        x[:, 0, i] = e[:, 0]
        for t in range(1, d):
            x[:, t, i] = phi * x[:, t - 1, i] + e[:, t]
        x[:, :, i] += 0.3 * i * np.arange(c)[:, None]  # chains that disagree for the later components
    if ties:
        x = np.round(x, 1)  # repeated values, as a sampler's rejected steps repeat the state
    return x


@pytest.mark.parametrize("seed,ties", [(0, False), (1, True), (2, False)])
def test_equal_to_arviz(seed, ties):
    x = _chains(seed, ties=ties)
    ds = az.convert_to_dataset({"v": x})
    np.testing.assert_allclose(rhat(x), az.rhat(ds)["v"].values, rtol=1e-10)
    np.testing.assert_allclose(ess_bulk(x), az.ess(ds, method="bulk")["v"].values, rtol=1e-10)
    np.testing.assert_allclose(ess_tail(x), az.ess(ds, method="tail")["v"].values, rtol=1e-10)


def test_degenerate_cases():
    one_chain = _chains(3, c=1)
    assert np.all(np.isnan(rhat(one_chain)))
    assert np.all(np.isfinite(ess_bulk(one_chain)))
    const = np.ones((4, 100, 2))
    assert np.all(ess_bulk(const) == 400)
    short = _chains(4, d=3)
    assert np.all(np.isnan(ess_bulk(short))) and np.all(np.isnan(rhat(short)))
    rng = np.random.default_rng(5)
    apart = rng.normal(size=(4, 400, 1)) + np.arange(4)[:, None, None]  # chains 1 sd apart
    assert rhat(apart)[0] > 1.3 and rhat(rng.normal(size=(4, 400, 1)))[0] < 1.01

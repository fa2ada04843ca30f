"""compare.loo: PSIS-LOO of importance-resampled draws (repeats collapsed into weights).

Oracles: draws without repeats give ArviZ's own loo; draws that repeat each distinct one
the same number of times are the same discrete posterior, so they give the loo of the
distinct draws; unequal repeats equal the exact weighted LOO where no smoothing binds.
"""

import warnings

import arviz as az
import numpy as np
import pytest

from stiffbayes.inference.compare import loo


def _idata(ll):
    return az.from_dict(posterior={"theta": ll[..., 0]}, log_likelihood={"obs": ll})


@pytest.fixture(scope="module")
def ll():
    rng = np.random.default_rng(7)
    theta = rng.normal(0.3, 0.2, 400)
    y = rng.normal(0.3, 1.0, 25)
    return -0.5 * (y[None, :] - theta[:, None]) ** 2 - 0.5 * np.log(2 * np.pi)  # (S, n)


def test_distinct_draws_are_arviz_loo(ll):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = az.loo(_idata(ll[None]), pointwise=True)
    got = loo(_idata(ll[None]))
    assert got["elpd_loo"] == pytest.approx(ref["elpd_loo"], abs=1e-12)
    assert got["p_loo"] == pytest.approx(ref["p_loo"], abs=1e-12)


def test_repeated_draws_are_the_loo_of_the_distinct_ones(ll):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = az.loo(_idata(ll[None]), pointwise=True)
    rep = np.repeat(ll, 3, axis=0)[np.random.default_rng(1).permutation(3 * ll.shape[0])]
    got = loo(_idata(rep[None]))
    assert got["n_samples"] == ll.shape[0]
    assert got["elpd_loo"] == pytest.approx(ref["elpd_loo"], rel=1e-9)
    assert got["p_loo"] == pytest.approx(ref["p_loo"], rel=1e-9)
    np.testing.assert_allclose(np.asarray(got["loo_i"]), np.asarray(ref["loo_i"]), rtol=1e-9)
    assert np.all(np.isfinite(np.asarray(got["pareto_k"])))


def test_unequal_repeats_are_the_weighted_loo(ll):
    counts = np.random.default_rng(2).integers(1, 6, ll.shape[0])
    got = loo(_idata(np.repeat(ll, counts, axis=0)[None]))
    # exact self-normalised weighted LOO (the smoothing only trims the largest ratios: close)
    w = counts / counts.sum()
    exact = np.log(1.0 / np.sum(w[:, None] * np.exp(-ll), axis=0) * 1.0)
    assert float(got["elpd_loo"]) == pytest.approx(float(exact.sum()), abs=0.05)
    assert np.isfinite(got["se"]) and got["se"] > 0

"""Exact LOO refits where PSIS is unreliable (inference.fits.exact_loo_points, compare.refined_loo).

Oracle for the refit: the same model fitted to the table with the reading deleted (a
different path: a shorter table, not a masked row), its draws' density of the deleted
reading computed from the closed-form vjm mean H x and the sensor's σ. Tolerance: Laplace
draws (4000, iid) of two fits with different seeds and designs, 0.02 nats (2 % for a 60 σ
outlier, whose density is a far tail of the draws).
"""

from __future__ import annotations

import numpy as np
import pytest

import stiffbayes  # noqa: F401  (float64)
from stiffbayes.data.table import Dataset
from stiffbayes.inference.compare import compare_models, loo, refined_loo
from stiffbayes.inference.fits import exact_loo_points, fit

from test_models import _simulate


@pytest.fixture(scope="module")
def data():
    ds, _ = _simulate([], n=4, seed=3)
    frame = ds.frame.copy()
    frame.loc[7, "value"] += 60 * 1e-5  # a gross outlier (60 σ) on one reading: PSIS cannot leave it out
    return Dataset(frame=frame, meta=ds.meta)


def _held_out_density(ds, i, draws):
    """log (1/S) Σ_s N(y_i; (H x_s)_i, σ²) over log-k draws (S, n), H of the vjm model."""
    from scipy.special import logsumexp

    from stiffbayes.inference.model import design_from_dataset
    from stiffbayes.inference.priors import prior_from_meta

    d = design_from_dataset(ds, prior_from_meta(ds.meta))
    h, y, s = np.asarray(d.H)[i], float(np.asarray(d.value)[i]), float(np.asarray(d.sigma)[i])
    mu = np.exp(-draws) @ h
    ll = -0.5 * ((y - mu) / s) ** 2 - np.log(s * np.sqrt(2 * np.pi))
    return float(logsumexp(ll) - np.log(ll.size))


def test_exact_loo_is_the_fit_without_the_reading(data):
    got = exact_loo_points(data, [7, 20], method="laplace", num_chains=1, num_samples=4000, seed=0)
    for j, i in enumerate((7, 20)):
        rest = Dataset(frame=data.frame.drop(index=i).reset_index(drop=True), meta=data.meta)
        post = fit(rest, method="laplace", num_chains=1, num_samples=4000, seed=1, progress=False)
        want = _held_out_density(data, i, post.log_k_draws())
        # the outlier's density is a far tail (~ -1660 nats): its Monte-Carlo spread between seeds is ~10 nats
        assert abs(got[j] - want) < (0.02 * abs(want) if i == 7 else 0.02), (i, got[j], want)
    assert got[0] < got[1] - 100  # the outlier is improbable given the others


def test_refined_loo_refits_the_unreliable_readings(data):
    opts = {"method": "laplace", "num_chains": 1, "num_samples": 2000, "seed": 0, "importance": True}
    post = fit(data, progress=False, **opts)
    raw = loo(post.idata)
    bad = np.flatnonzero(~(np.asarray(raw.pareto_k) <= raw.good_k))
    assert 7 in bad  # the outlier's PSIS is unreliable
    out, refitted = refined_loo(data, post, opts)
    np.testing.assert_array_equal(refitted, bad)
    exact = exact_loo_points(data, bad, **opts)
    np.testing.assert_allclose(np.asarray(out["loo_i"])[bad], exact)
    keep = np.setdiff1d(np.arange(np.asarray(raw.loo_i).size), bad)
    np.testing.assert_allclose(np.asarray(out["loo_i"])[keep], np.asarray(raw.loo_i)[keep])
    assert out["elpd_loo"] == pytest.approx(float(np.sum(out["loo_i"])))
    assert out["p_loo"] == pytest.approx(float(raw["elpd_loo"] + raw["p_loo"]) - out["elpd_loo"])
    assert not out["warning"] and np.all(np.asarray(out["pareto_k"])[bad] == 0.0)
    assert refined_loo(data, post, opts, max_refits=0)[1].size == 0  # too many: PSIS as it is
    res = compare_models(data, ("vjm", "links"), num_chains=1, num_samples=1000, seed=0)
    assert all(r["refits"] >= 1 for r in res["compare"]), res["compare"]
    assert not any(r["warning"] for r in res["compare"])

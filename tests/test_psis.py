"""PSIS (inference/psis.py) against arviz.psislw, the oracle."""

import arviz as az
import numpy as np

from stiffbayes.inference.psis import psislw


def test_equal_to_arviz():
    rng = np.random.default_rng(0)
    s = 4000
    lw = np.stack([rng.normal(size=s), 3 * rng.standard_t(2, size=s), rng.normal(size=s) * 0.01,
                   np.log(rng.pareto(0.8, size=s) + 1e-3)])  # light, heavy, tiny and very heavy tails
    ours, k = psislw(lw)
    ref, kref = az.psislw(lw.copy())
    np.testing.assert_allclose(k, kref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=1e-12)
    assert k[3] > 0.7 > k[0]  # the very heavy tail is flagged, the normal one not
    np.testing.assert_allclose(np.exp(ours).sum(axis=1), 1.0, rtol=1e-12)
    raw, _ = psislw(lw[:1], normalize=False)
    np.testing.assert_allclose(raw, az.psislw(lw[:1].copy(), normalize=False)[0], rtol=1e-12)


def test_short_tail_gives_inf():
    lw, k = psislw(np.zeros((1, 10)) + np.arange(10))
    assert np.isinf(k[0])

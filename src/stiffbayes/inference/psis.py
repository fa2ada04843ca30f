r"""Pareto-smoothed importance sampling (PSIS, Vehtari et al. 2024), on numpy arrays.

:func:`psislw` smooths the largest importance ratios of each row by the generalized
Pareto distribution fitted to them (Zhang & Stephens' empirical-Bayes estimate with a
weak prior pulling k̂ towards 0.5) and returns the smoothed log weights and k̂: with
M = ⌈min(S/5, 3 √(S/r_eff))⌉ tail draws above the cutoff u,

.. math:: \tilde w_{(S-M+i)} = u + F^{-1}_{\hat k, \hat\sigma}\!\left(\frac{i - 1/2}{M}\right),
          \quad i = 1..M,

truncated at the largest raw weight. It is the same algorithm, step for step, as
``arviz.psislw`` (tests/test_psis.py holds the two equal to 1e-12). Why not import
ArviZ's: ``import arviz`` costs ~0.6 s (it loads xarray's plotting, matplotlib and
scipy.stats), more than the whole sampling of a 60-reading NUTS fit, and every fit
computes PSIS for its checks (issue 11); ArviZ stays the library of ``--compare`` and of
the notebooks.
"""

from __future__ import annotations

import numpy as np
from scipy.special import logsumexp

__all__ = ["psislw"]


def psislw(log_weights, reff: float = 1.0, normalize: bool = True):
    """PSIS of each row of ``log_weights`` (..., S).

    Returns (smoothed log weights (..., S), normalised to log-sum-exp 0 when
    ``normalize``; k̂ (...), ``inf`` where the tail has ≤ 4 draws).
    """
    lw = np.array(log_weights, dtype=np.float64, copy=True)
    n = lw.shape[-1]
    cutoff_ind = -int(np.ceil(min(n / 5.0, 3 * (n / reff) ** 0.5))) - 1
    cutoffmin = np.log(np.finfo(float).tiny)
    flat = lw.reshape(-1, n)
    k = np.empty(flat.shape[0])
    for i in range(flat.shape[0]):
        flat[i], k[i] = _psis_row(flat[i], cutoff_ind, cutoffmin, normalize)
    return flat.reshape(lw.shape), k.reshape(lw.shape[:-1])


def _psis_row(x, cutoff_ind, cutoffmin, normalize):
    x = np.array(x, dtype=np.float64)
    max_x = np.max(x)
    x -= max_x
    order = np.argsort(x)
    xcutoff = max(x[order[cutoff_ind]], cutoffmin)
    expxcutoff = np.exp(xcutoff)
    (tail,) = np.where(x > xcutoff)
    x_tail = x[tail]
    m = len(x_tail)
    if m <= 4:
        k = np.inf
    else:
        tail_order = np.argsort(x_tail)
        x_tail = np.exp(x_tail) - expxcutoff
        k, sigma = _gpdfit(x_tail[tail_order])
        if np.isfinite(k):
            sti = np.arange(0.5, m) / m
            x[tail[tail_order]] = np.log(_gpinv(sti, k, sigma) + expxcutoff)
            x[x > 0] = 0
    if normalize:
        x -= logsumexp(x)
    else:
        x += max_x
    return x, k


def _gpdfit(ary):
    r"""(k̂, σ̂) of the generalized Pareto distribution of the sorted exceedances ``ary``
    (Zhang & Stephens 2009, the posterior mean of b over a grid, prior on k of weight 10 at 0.5)."""
    prior_bs, prior_k = 3, 10
    n = len(ary)
    m_est = 30 + int(n**0.5)
    b_ary = 1 - np.sqrt(m_est / (np.arange(1, m_est + 1, dtype=float) - 0.5))
    b_ary /= prior_bs * ary[int(n / 4 + 0.5) - 1]
    b_ary += 1 / ary[-1]
    k_ary = np.log1p(-b_ary[:, None] * ary).mean(axis=1)
    len_scale = n * (np.log(-(b_ary / k_ary)) - k_ary - 1)
    weights = 1 / np.exp(len_scale - len_scale[:, None]).sum(axis=1)
    real = weights >= 10 * np.finfo(float).eps
    if not np.all(real):
        weights, b_ary = weights[real], b_ary[real]
    weights /= weights.sum()
    b_post = np.sum(b_ary * weights)
    k_post = np.log1p(-b_post * ary).mean()
    sigma = -k_post / b_post
    k_post = (n * k_post + prior_k * 0.5) / (n + prior_k)
    return k_post, sigma


def _gpinv(probs, kappa, sigma):
    """Inverse CDF of the generalized Pareto distribution (shape κ, scale σ, location 0)."""
    x = np.full_like(probs, np.nan)
    if sigma <= 0:
        return x
    ok = (probs > 0) & (probs < 1)
    if np.all(ok):
        x = -np.log1p(-probs) if np.abs(kappa) < np.finfo(float).eps else np.expm1(-kappa * np.log1p(-probs)) / kappa
        return x * sigma
    if np.abs(kappa) < np.finfo(float).eps:
        x[ok] = -np.log1p(-probs[ok])
    else:
        x[ok] = np.expm1(-kappa * np.log1p(-probs[ok])) / kappa
    x *= sigma
    x[probs == 0] = 0
    x[probs == 1] = np.inf if kappa >= 0 else -sigma / kappa
    return x

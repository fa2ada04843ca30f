r"""Rank-normalised split R̂ and bulk / tail effective sample sizes (Vehtari et al. 2021).

For draws θ of one scalar in C chains of D draws, split each chain in half (2C chains
of N = ⌊D/2⌋), replace every draw by the normal score of its rank,
z = Φ⁻¹((r − 3/8) / (2CN + 1/4)) (average ranks for ties, Blom's offset), and

.. math:: \hat R = \max\big(\hat R(z), \hat R(z_{|\theta - \mathrm{med}|})\big), \qquad
          \hat R(z) = \sqrt{\frac{\frac{N-1}{N} W + B/N}{W}},

W the mean within-chain variance, B/N the variance of the chain means.
ESS = 2CN / τ̂, τ̂ = −1 + 2 Σ ρ̂_t over Geyer's initial monotone sequence of the
autocorrelations pooled over chains (FFT); bulk ESS on z, tail ESS the smaller of the
ESS of the indicators θ ≤ q₀.₀₅ and θ ≤ q₀.₉₅.

The same algorithm, step for step, as ArviZ's ``rhat`` (method "rank") and ``ess``
("bulk", "tail"); tests/test_convergence.py holds them equal to 1e-10. Why not call
ArviZ's: ``import arviz`` costs ~0.6 s of start-up (xarray plotting, matplotlib,
scipy.stats) in every ``stiffbayes fit`` (issue 11), and its functions take xarray
datasets; these take the (C, D) arrays the samplers return.
"""

from __future__ import annotations

import numpy as np
from scipy.fft import next_fast_len
from scipy.special import ndtri

__all__ = ["rhat", "ess_bulk", "ess_tail"]


def _valid(ary, min_chains):
    return not np.any(np.isnan(ary)) and ary.shape[0] >= min_chains and ary.shape[1] >= 4


def _average_ranks(a):
    """1-based ranks of a flat array, ties given their average rank (scipy.stats.rankdata "average")."""
    order = np.argsort(a, kind="mergesort")
    s = a[order]
    start = np.flatnonzero(np.r_[True, s[1:] != s[:-1]])
    end = np.r_[start[1:], s.size]
    avg = 0.5 * (start + end + 1)  # ranks start+1 .. end, averaged
    ranks = np.empty(a.size)
    ranks[order] = np.repeat(avg, end - start)
    return ranks


def _z_scale(ary):
    r = _average_ranks(np.asarray(ary, np.float64).ravel())
    return ndtri((r - 3 / 8) / (r.size - 2 * 3 / 8 + 1)).reshape(np.shape(ary))


def _split(ary):
    half = ary.shape[1] // 2
    return np.concatenate([ary[:, :half], ary[:, -half:]], axis=0)


def _rhat_plain(ary):
    n = ary.shape[1]
    w = np.mean(np.var(ary, axis=1, ddof=1))
    b = n * np.var(np.mean(ary, axis=1), ddof=1)
    return np.sqrt((b / w + n - 1) / n)


def _autocov(ary):
    n = ary.shape[1]
    m = next_fast_len(2 * n)
    x = ary - ary.mean(axis=1, keepdims=True)
    f = np.fft.rfft(x, n=m, axis=1)
    f *= np.conjugate(f)
    return np.fft.irfft(f, n=m, axis=1)[:, :n] / n


def _ess(ary):
    ary = np.asarray(ary, np.float64)
    if np.any(np.isnan(ary)):
        return np.nan
    if (np.max(ary) - np.min(ary)) < np.finfo(float).resolution:
        return float(ary.size)
    n_chain, n_draw = ary.shape
    acov = _autocov(ary)
    mean_var = np.mean(acov[:, 0]) * n_draw / (n_draw - 1.0)
    var_plus = mean_var * (n_draw - 1.0) / n_draw
    if n_chain > 1:
        var_plus += np.var(ary.mean(axis=1), ddof=1)
    rho = np.zeros(n_draw)
    even, odd = 1.0, 1.0 - (mean_var - np.mean(acov[:, 1])) / var_plus
    rho[0], rho[1] = even, odd
    t = 1
    while t < n_draw - 3 and even + odd > 0.0:  # Geyer's initial positive sequence
        even = 1.0 - (mean_var - np.mean(acov[:, t + 1])) / var_plus
        odd = 1.0 - (mean_var - np.mean(acov[:, t + 2])) / var_plus
        if even + odd >= 0:
            rho[t + 1], rho[t + 2] = even, odd
        t += 2
    max_t = t - 2
    if even > 0:
        rho[max_t + 1] = even
    t = 1
    while t <= max_t - 2:  # Geyer's initial monotone sequence
        if rho[t + 1] + rho[t + 2] > rho[t - 1] + rho[t]:
            rho[t + 1] = rho[t + 2] = (rho[t - 1] + rho[t]) / 2.0
        t += 2
    total = n_chain * n_draw
    tau = -1.0 + 2.0 * np.sum(rho[: max_t + 1]) + np.sum(rho[max_t + 1: max_t + 2])
    tau = max(tau, 1 / np.log10(total))
    return np.nan if np.isnan(rho).any() else total / tau


def _per_component(fn, draws):
    """Apply ``fn`` to each scalar component of draws (C, D, ...): returns (...)."""
    a = np.asarray(draws, np.float64)
    flat = a.reshape(a.shape[0], a.shape[1], -1)
    return np.array([fn(flat[:, :, i]) for i in range(flat.shape[2])]).reshape(a.shape[2:])


def rhat(draws) -> np.ndarray:
    """Rank-normalised split R̂ of each component of draws (C, D, ...); NaN with < 2 chains or < 4 draws."""
    def one(x):
        if not _valid(x, 2):
            return np.nan
        s = _split(x)
        return max(_rhat_plain(_z_scale(s)), _rhat_plain(_z_scale(np.abs(s - np.median(s)))))

    return _per_component(one, draws)


def ess_bulk(draws) -> np.ndarray:
    """Bulk ESS (rank-normalised split chains) of each component of draws (C, D, ...)."""
    return _per_component(lambda x: _ess(_z_scale(_split(x))) if _valid(x, 1) else np.nan, draws)


def ess_tail(draws) -> np.ndarray:
    """Tail ESS: the smaller ESS of the 5 % and 95 % quantile indicators, per component of (C, D, ...)."""
    def one(x):
        if not _valid(x, 1):
            return np.nan
        lo, hi = np.quantile(x, [0.05, 0.95])  # type-7 quantiles, as ArviZ's mquantiles(alphap=betap=1)
        return min(_ess(_split((x <= lo).astype(float))), _ess(_split((x <= hi).astype(float))))

    return _per_component(one, draws)

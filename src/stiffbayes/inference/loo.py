r"""Leave-one-out residuals of a fit's readings: PSIS, the linear-Gaussian closed form, the moment form.

The model checks (:mod:`stiffbayes.inference.checks`) flag a reading as an outlier on its
LOO-standardized residual, r_i = (y_i − E_{−i} μ_i) / √(E_{−i} σ_i² + Var_{−i} μ_i), the
reading judged by the posterior of all the others. Three ways to get it:
:func:`loo_checks` (Pareto-smoothed importance sampling of the draws, any model),
:func:`gaussian_loo_residuals` (exact for the linear-Gaussian model),
:func:`moment_loo_residuals` (from the draws' moments of μ_i, where PSIS's k̂ says it
fails). :func:`find_outliers` flags them one at a time, re-judging the rest without them.
"""

from __future__ import annotations

import warnings

import numpy as np

from stiffbayes.inference.psis import psislw

__all__ = ["find_outliers", "gaussian_loo_residuals", "loo_checks", "moment_loo_residuals"]


def loo_checks(y, mu, sigma, loglik):
    r"""PSIS-LOO on the pointwise log-likelihood and the LOO-standardized residuals.

    One :func:`~stiffbayes.inference.psis.psislw` call (ArviZ's PSIS) on −log p(y_i | θ_s) gives the smoothed log weights
    lw_{s,i} and the Pareto k̂_i; then, as :func:`arviz.loo` (pointwise) computes them,
    elpd_loo = Σ_i log Σ_s exp(lw_{s,i} + ll_{s,i}) and p_loo = lppd − elpd_loo with
    lppd = Σ_i log mean_s exp(ll_{s,i}). (The same numbers as ``arviz.loo`` with
    r_eff = 1, at half its cost: its weights are not returned, and the residuals need them.)

    Returns a dict: ``elpd_loo``, ``p_loo``, ``pareto_k`` (m,), ``residual_loo`` (m,)
    (module docstring).
    """
    from scipy.special import logsumexp

    s = loglik.shape[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lw, k = psislw(-loglik.T)  # (m, S), normalised
    elpd_i = logsumexp(lw + loglik.T, axis=1)
    lppd_i = logsumexp(loglik, axis=0) - np.log(s)
    r_loo = _weighted_residuals(y, mu, sigma, np.exp(lw).T)
    return {
        "elpd_loo": float(np.sum(elpd_i)),
        "p_loo": float(np.sum(lppd_i - elpd_i)),
        "pareto_k": np.asarray(k, np.float64).reshape(-1),
        "residual_loo": r_loo,
    }


def _weighted_residuals(y, mu, sigma, w):
    """(y − E_w μ) / √(E_w σ² + Var_w μ) per reading, w (S, m) normalised weights."""
    e_mu = np.sum(w * mu, axis=0)
    v_mu = np.maximum(np.sum(w * mu**2, axis=0) - e_mu**2, 0.0)
    e_s2 = np.sum(w * np.broadcast_to(np.asarray(sigma) ** 2, mu.shape), axis=0)
    return (np.asarray(y) - e_mu) / np.sqrt(e_s2 + v_mu)


def gaussian_loo_residuals(y, H, sigma, prior_mean, prior_var, left_out=()):
    r"""Closed-form LOO-standardized residuals of the linear-Gaussian model.

    The compliances have the Gaussian prior x ~ N(m, diag v) (the moments of the fit's
    prior, :func:`~stiffbayes.inference.priors.compliance_moments`) and the readings
    y_i = h_iᵀ x + ε_i, ε_i ~ N(0, σ_i²) (σ the fit's, posterior mean where inferred): the
    posterior of ``exact-linear``. Leaving out the readings F,

    .. math:: P_F = \mathrm{diag}(1/v) + \sum_{j \notin F} h_j h_j^T / \sigma_j^2, \qquad
              \bar x_F = P_F^{-1} \big(m / v + \sum_{j \notin F} h_j y_j / \sigma_j^2\big);

    leaving out reading i ∉ F as well, its predictive is N(h_iᵀ x̄_{F,-i}, σ_i² / (1 − ℓ_i))
    with leverage ℓ_i = h_iᵀ P_F⁻¹ h_i / σ_i², so

    .. math:: r_i = \frac{y_i - h_i^T \bar x_F}{\sigma_i \sqrt{1 - \ell_i}}

    and a reading of F gets (y_i − h_iᵀ x̄_F) / √(σ_i² + h_iᵀ P_F⁻¹ h_i). Parameters: y (m,),
    H (m, p), sigma (m,), prior_mean, prior_var (p,), left_out: indices F. Returns r (m,).
    """
    y, H, sigma = np.asarray(y, np.float64), np.asarray(H, np.float64), np.asarray(sigma, np.float64)
    m, p = H.shape
    if p == 0:
        return y / sigma
    f = np.asarray(list(left_out), dtype=int)
    w = np.ones(m)
    w[f] = 0.0
    a = H * (w / sigma**2)[:, None]
    # scale the unknowns to unit prior sd: P_F is then well conditioned to solve
    sd = np.sqrt(np.asarray(prior_var, np.float64))
    hs = H * sd[None, :]
    p_f = np.eye(p) + (hs * (w / sigma**2)[:, None]).T @ hs
    b = np.asarray(prior_mean, np.float64) / sd + (a * sd[None, :]).T @ y
    c = np.linalg.cholesky(p_f)
    z_f = np.linalg.solve(c.T, np.linalg.solve(c, b))
    e = y - hs @ z_f
    lev = np.sum(np.linalg.solve(c, hs.T) ** 2, axis=0) / sigma**2
    out = np.empty(m)
    keep = w > 0
    out[keep] = e[keep] / (sigma[keep] * np.sqrt(np.clip(1.0 - lev[keep], 1e-12, None)))
    out[~keep] = e[~keep] / np.sqrt(sigma[~keep] ** 2 + lev[~keep] * sigma[~keep] ** 2)
    return out


def find_outliers(residuals, r_loo, threshold, *, max_outliers=None):
    r"""Readings beyond ``threshold`` by a forward search that keeps one outlier from
    masking or smearing onto others.

    The reading with the largest |r^loo| beyond the threshold is flagged; the residuals
    of the others are then recomputed leaving out the flagged readings as well
    (``residuals(flagged)`` -> (m,): :func:`gaussian_loo_residuals`, or PSIS weights
    ∝ 1 / Π_{o ∈ flagged ∪ {i}} p(y_o | θ_s)); repeated until no reading is beyond the
    threshold (at most ``max_outliers``, default m / 4).

    Returns
    -------
    flagged : list of reading indices, in the order found; r : (m,) the residuals of the
    last pass (the flagged readings keep theirs at the time they were flagged)
    """
    r = np.asarray(r_loo, np.float64).copy()
    m = r.size
    max_outliers = max(1, m // 4) if max_outliers is None else int(max_outliers)
    flagged: list[int] = []
    while len(flagged) < max_outliers:
        free = np.setdiff1d(np.arange(m), flagged)
        i = free[np.argmax(np.abs(r[free]))]
        if abs(r[i]) <= threshold:
            break
        flagged.append(int(i))
        free = free[free != i]
        if free.size == 0:
            break
        r[free] = residuals(flagged)[free]
    return flagged, r


def _psis_residuals(y, mu, sigma, loglik):
    """``residuals(flagged)`` of :func:`find_outliers` by PSIS (any likelihood and forward model)."""
    sigma = np.broadcast_to(sigma, mu.shape)

    def fn(flagged):
        base = loglik[:, flagged].sum(axis=1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            lw, _ = psislw(-(base[None, :] + loglik.T))
        return _weighted_residuals(y, mu, sigma, np.exp(lw).T)

    return fn


def moment_loo_residuals(y, mu, sigma):
    r"""LOO-standardized residuals from the posterior moments of the means, any model.

    In the linear-Gaussian model the leave-one-out residual is e_i / (1 − h_i) with
    variance σ_i² / (1 − h_i), h_i = Var(μ_i) / σ_i² the reading's leverage, so

    .. math:: r_i = \frac{y_i - \mathbb E\,\mu_i}{\sqrt{\mathbb E\,\sigma_i^2 - \operatorname{Var}\mu_i}}

    from the draws' mean and variance of μ_i alone: no importance weights, so it holds
    where PSIS does not (Pareto k̂ > 0.7, e.g. the repeated draws of an importance-resampled
    Laplace fit). The leverage is capped at ½ (the denominator floored at ½ E σ²): beyond
    it the draws' variance of μ_i says more about a loosely sampled posterior (a few
    hundred resampled Laplace draws of the hd curve) than about the reading.
    """
    mu = np.asarray(mu, np.float64)
    e_s2 = np.mean(np.broadcast_to(np.asarray(sigma, np.float64) ** 2, mu.shape), axis=0)
    den = np.maximum(e_s2 - np.var(mu, axis=0), 0.5 * e_s2)
    return (np.asarray(y, np.float64) - mu.mean(axis=0)) / np.sqrt(den)


def _with_moments(residuals, r_mom, bad):
    """``residuals(flagged)`` with the readings of unreliable PSIS (``bad``) taken from ``r_mom``."""
    if not np.any(bad):
        return residuals

    def fn(flagged):
        r = np.asarray(residuals(flagged), np.float64).copy()
        r[bad] = r_mom[bad]
        return r

    return fn

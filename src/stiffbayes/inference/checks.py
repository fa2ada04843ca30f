r"""Checks that say when the stiffness model does not fit the data (issue 12).

Every Bayesian fit gets a ``checks`` dict (:func:`model_checks`), JSON-ready:

Posterior predictive χ² check
    For each posterior draw θ_s (at most :data:`LOO_DRAWS`, evenly thinned) (compliances, σ, load factors) the mean μ_s = μ(θ_s)
    and noise scale σ_s of every reading give the discrepancy

    .. math:: T(y, \theta_s) = \sum_i \Big(\frac{y_i - \mu_{s,i}}{\sigma_{s,i}}\Big)^2

    (over all readings and per sensor), and the predictive p-value
    p = P(T(y^{rep}, θ) ≥ T(y, θ) | y) with y^rep ~ p(y | θ_s) (Gelman, Meng & Stern
    1996). For the normal likelihood T(y^rep, θ_s) ~ χ²_m exactly, so the indicator is
    replaced by its conditional expectation p = mean_s Q_{χ²_m}(T(y, θ_s))
    (Rao-Blackwellised: same expectation, no replicate noise); for the Student-t
    likelihood y^rep is drawn. With σ inferred each draw uses its own σ_s.
Standardized residuals
    r_i = (y_i − μ̄_i) / σ̄_i with μ̄ the posterior mean prediction and σ̄_i² the posterior
    mean of σ_i², and the leave-one-out version

    .. math:: r^{loo}_i = \frac{y_i - E_{loo}[\mu_i]}{\sqrt{E_{loo}[\sigma_i^2] + Var_{loo}[\mu_i]}}

    with E_loo the PSIS-weighted average over the draws (weights ∝ 1/p(y_i | θ_s),
    Pareto-smoothed, :func:`arviz.psislw`): y_i is judged by a fit that did not see it,
    so one large outlier does not hide itself. For the linear model with the normal
    likelihood (and no load factor) they are computed in closed form from the posterior
    linear-Gaussian model with the fit's σ and the moments of its prior
    (:func:`gaussian_loo_residuals`; exact for ``exact-linear``), else from the PSIS
    weights.
PSIS-LOO
    Pareto-smoothed importance sampling (:func:`arviz.psislw`, what :func:`arviz.loo`
    runs) on the pointwise log-likelihood of at most :data:`LOO_DRAWS` evenly thinned
    draws: elpd_loo, p_loo, the Pareto k̂ of every reading; k̂ > 0.7 marks readings the
    fit leans on too hard.
Outliers
    readings with |r^loo_i| > z_α, z_α = Φ⁻¹(1 − α / (2 m)) (Bonferroni over the m
    readings at family-wise α = :data:`ALPHA_OUTLIER`), named by their experiment id.
Diagnosis
    For a misfit localised in joint j whose compliance varies with a covariate z of the
    experiment (gravity torque, load torque), the residual is r_i ≈ β g_ij (z_e(i) − z̄)
    with g_ij = H_ij x̄_j / σ̄_i (the reading's sensitivity to a relative change of
    x_j). For global covariates (load magnitude, experiment index = drift) the
    regressors are (z − z̄) (an offset) and (μ̄_i / σ̄_i)(z − z̄) (a gain). Each
    regressor u is projected off the span of the columns g_·j and a constant (what the
    fit itself absorbs), u⊥, and its correlation (without the flagged outliers when they
    are at most max(2, m/20): isolated gross errors) c = r·u⊥ / (|r| |u⊥|) is tested by
    t = c √(ν / (1 − c²)), ν = m − rank − 1; significant when its two-sided p-value is
    below α / K over the K regressors (α = :data:`ALPHA_DIAGNOSIS`). The strongest
    significant one is named ("residuals grow with the gravity torque of joint 2
    (r = 0.71)").
Verdict
    ``misfit`` = overall p < :data:`ALPHA_PPC`, or a sensor's p < :data:`ALPHA_SENSOR`
    / S (Bonferroni over S sensors), or an outlier, or a significant diagnosis (the
    readings with k̂ > :data:`KHAT_BAD` are reported, and named in the message, but do
    not decide: :data:`KHAT_IN_VERDICT`);
    no verdict (``checkable`` False, ``misfit`` False, a ``note``) when the m readings
    exceed the p parameters by fewer than :data:`MIN_DOF`. Each part is a
    test at about 1 % or less; the posterior predictive p-value is conservative (θ is
    fitted to y), so together they stay under the 5 % false-alarm budget. Calibrated by
    simulation (``experiments/model_checks_calibration.py``, numbers in its JSON).
"""

from __future__ import annotations

import functools

import numpy as np
# scipy.special, not scipy.stats: the same functions (stats calls these), without ~0.5 s of import in every fit
from scipy import special

from stiffbayes._validate import device_array
from stiffbayes.errors import ConfigurationError
from stiffbayes.inference.loo import (
    _psis_residuals,
    _with_moments,
    find_outliers,
    gaussian_loo_residuals,
    loo_checks,
    moment_loo_residuals,
)

__all__ = [
    "ALPHA_DIAGNOSIS",
    "ALPHA_OUTLIER",
    "ALPHA_PPC",
    "ALPHA_SENSOR",
    "KHAT_BAD",
    "KHAT_COUNT",
    "MIN_DOF",
    "diagnose",
    "experiment_covariates",
    "find_outliers",
    "gaussian_loo_residuals",
    "loo_checks",
    "misfit_message",
    "model_checks",
    "outlier_threshold",
    "ppc_chi2",
    "standardized_residuals",
]

#: overall posterior predictive p-value below this is a misfit
ALPHA_PPC = 0.01
#: family-wise level of the per-sensor p-values (Bonferroni over the sensors)
ALPHA_SENSOR = 0.01
#: family-wise false-alarm rate of the outlier flag per data set (Bonferroni over readings)
ALPHA_OUTLIER = 0.01
#: family-wise level of the residual diagnosis (Bonferroni over the regressors)
ALPHA_DIAGNOSIS = 0.01
#: Pareto k̂ above this marks a reading the fit leans on too hard
KHAT_BAD = 0.7
#: whether readings with k̂ > KHAT_BAD enter the verdict (at least KHAT_COUNT of them and
#: KHAT_FRACTION of the readings). Off: k̂ measures a reading's influence, which is high
#: for well-specified data too when the readings are few or some are much more precise
#: than the rest (a dial gauge beside a tracker), and in the calibration it never
#: decided a verdict that the other parts had not (module docstring). Reported always.
KHAT_IN_VERDICT = False
KHAT_COUNT = 3
KHAT_FRACTION = 0.05
#: no verdict unless the readings exceed the parameters by this many (a fit through
#: nearly every reading has influential readings and wild LOO residuals by construction)
MIN_DOF = 10
#: at most this many draws enter the checks of an exact-forward fit (each costs a solve)
EXACT_DRAWS = 256
#: at most this many draws (evenly thinned) enter the checks
LOO_DRAWS = 1000


# ------------------------------------------------------------------ the pieces
def ppc_chi2(y, mu, sigma, groups=None, *, likelihood="normal", nu=4.0, seed=0):
    r"""Posterior predictive p-value of the χ² discrepancy (module docstring).

    Parameters
    ----------
    y : (m,) readings; mu : (S, m) predicted means per draw; sigma : (S, m) or (m,) noise sd
    groups : (m,) int, optional: a p-value per group (sensor) as well
    likelihood : "normal" (exact χ²_m tail, Rao-Blackwellised) or "student_t" (replicates)

    Returns
    -------
    p : float, overall; p_groups : dict group -> float; t_obs : (S,) T(y, θ_s)
    """
    y = np.asarray(y, np.float64)
    mu = np.atleast_2d(np.asarray(mu, np.float64))
    sigma = np.broadcast_to(np.asarray(sigma, np.float64), mu.shape)
    z2 = ((y[None, :] - mu) / sigma) ** 2
    rng = np.random.default_rng(seed)
    zrep2 = None if likelihood == "normal" else rng.standard_t(nu, size=mu.shape) ** 2  # = stats.t.rvs(nu, random_state=rng)

    def p_of(sel):
        t_obs = z2[:, sel].sum(axis=1)
        if zrep2 is None:
            return float(np.mean(special.gammaincc(0.5 * np.sum(sel), 0.5 * t_obs))), t_obs  # = Q_{χ²_k}(T)
        return float(np.mean(zrep2[:, sel].sum(axis=1) >= t_obs)), t_obs

    allsel = np.ones(y.shape[0], bool)
    p, t_obs = p_of(allsel)
    pg = {}
    if groups is not None:
        groups = np.asarray(groups)
        for g in np.unique(groups):
            pg[g.item()] = p_of(groups == g)[0]
    return p, pg, t_obs


def standardized_residuals(y, mu, sigma):
    r"""r_i = (y_i − μ̄_i) / σ̄_i, μ̄ the mean of ``mu`` (S, m) over draws, σ̄² the mean σ²."""
    mu = np.atleast_2d(np.asarray(mu, np.float64))
    s2 = np.broadcast_to(np.asarray(sigma, np.float64) ** 2, mu.shape).mean(axis=0)
    return (np.asarray(y, np.float64) - mu.mean(axis=0)) / np.sqrt(s2)


def pointwise_loglik(y, mu, sigma, *, likelihood="normal", nu=4.0):
    """log p(y_i | θ_s), (S, m), of the normal or Student-t likelihood."""
    sigma = np.broadcast_to(np.asarray(sigma, np.float64), np.shape(mu))
    z = (np.asarray(y)[None, :] - mu) / sigma
    if likelihood == "normal":
        return -0.5 * z**2 - np.log(sigma) - 0.5 * np.log(2 * np.pi)
    logpdf = (special.gammaln(0.5 * (nu + 1)) - special.gammaln(0.5 * nu) - 0.5 * np.log(nu * np.pi)
              - 0.5 * (nu + 1) * np.log1p(z * z / nu))  # Student-t log density (stats.t.logpdf)
    return logpdf - np.log(sigma)


def outlier_threshold(m: int, alpha: float = ALPHA_OUTLIER) -> float:
    r"""z_α = Φ⁻¹(1 − α / (2 m)): the |residual| one of m N(0, 1) readings exceeds with probability ≤ α."""
    return float(-special.ndtri(alpha / (2 * max(int(m), 1))))  # = stats.norm.isf


def diagnose(r, g, mu_over_sigma, experiment, covariates, *, alpha: float = ALPHA_DIAGNOSIS):
    r"""Which covariate the residuals follow (module docstring, "Diagnosis").

    Parameters
    ----------
    r : (m,) standardized residuals; g : (m, n) sensitivities H_ij x̄_j / σ̄_i
    mu_over_sigma : (m,) μ̄_i / σ̄_i; experiment : (m,) experiment index of each reading
    covariates : list of (label, z (E,), joint or None) — per-experiment values

    Returns
    -------
    list of dicts (label, joint, r, p, significant), strongest first.
    """
    r = np.asarray(r, np.float64)
    m = r.size
    if m == 0:  # no reading kept (e.g. one experiment): nothing to diagnose
        return []
    g = np.asarray(g, np.float64)
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(g)) and np.all(np.isfinite(mu_over_sigma))):
        return []  # draws that overflowed (a diverged fit): no regression to run; the PPC says the rest
    basis = np.column_stack([g[:, np.any(g != 0, axis=0)], np.ones(m)])
    q, sv, _ = np.linalg.svd(basis, full_matrices=False)
    q = q[:, sv > 1e-10 * sv.max()]
    dof = m - q.shape[1] - 1
    if dof < 3:
        return []
    out = []
    cands = []
    for label, z, joint in covariates:
        zi = np.asarray(z, np.float64)[experiment]
        dz = zi - zi.mean()
        if joint is not None:
            cands.append((label, joint, g[:, joint] * dz))
        else:
            cands.append((label, None, dz))
            cands.append((label, None, mu_over_sigma * dz))
    k = len(cands)
    nr = np.linalg.norm(r)
    if k == 0 or nr == 0:
        return []
    u = np.column_stack([c[2] for c in cands])
    u_perp = u - q @ (q.T @ u)
    nu = np.linalg.norm(u_perp, axis=0)
    ok = nu > 1e-12 * np.maximum(np.linalg.norm(u, axis=0), 1e-300)
    c = np.clip((r @ u_perp) / (np.where(ok, nu, 1.0) * nr), -0.999999, 0.999999)
    p = 2 * special.stdtr(dof, -np.abs(c) * np.sqrt(dof / (1 - c * c)))  # = 2 stats.t.sf(|t|, dof)
    for (label, joint, _), ci, pi, oki in zip(cands, c, p, ok):
        if oki:
            out.append({"label": label, "joint": None if joint is None else int(joint) + 1, "r": float(ci), "p": float(pi),
                        "significant": bool(pi < alpha / k)})
    # one entry per label (the stronger of a global covariate's two regressors)
    best = {}
    for d in sorted(out, key=lambda d: d["p"]):
        best.setdefault(d["label"], d)
    return sorted(best.values(), key=lambda d: d["p"])


_COV_JIT = None


def experiment_covariates(robot, q, wrench):
    r"""Per-experiment covariates of the diagnosis: gravity torques τ_g(q) (E, n), load
    torques Jᵀ w (E, n) and the load magnitude |f| (E,) (jitted, batch padded to a bucket)."""
    global _COV_JIT
    import jax.numpy as jnp

    from stiffbayes._buckets import bucket
    from stiffbayes.kinematics.chain import jacobian_base
    from stiffbayes.mechanics.elastostatics import gravity_torques

    if _COV_JIT is None:  # a traced program: a warm process loads it from disk (stiffbayes._traces)
        from stiffbayes._traces import traced
        from stiffbayes.kinematics import _native

        _COV_JIT = traced("experiment_covariates",
                          lambda rb, qq, ww: (gravity_torques(rb, qq), jnp.einsum("eki,ek->ei", jacobian_base(rb, qq), ww)),
                          custom_calls=(_native.TARGET,), prepare=_native.available)
    q = np.asarray(q, np.float64)
    w = np.asarray(wrench, np.float64)
    e = q.shape[0]
    size = max(int(bucket(e)), e)
    qp = np.concatenate([q, np.repeat(q[:1], size - e, axis=0)]) if size > e else q
    wp = np.concatenate([w, np.zeros((size - e, 6))]) if size > e else w
    tg, tl = _COV_JIT(robot, device_array(qp), device_array(wp))
    return np.asarray(tg)[:e], np.asarray(tl)[:e], np.linalg.norm(w[:, :3], axis=1)


def _covariate_list(n, tau_g, tau_l, load, n_exp):
    covs = []
    for j in range(n):
        if tau_g is not None:
            covs.append((f"gravity torque of joint {j + 1}", tau_g[:, j], j))
            covs.append((f"|gravity torque| of joint {j + 1}", np.abs(tau_g[:, j]), j))
        if tau_l is not None:
            covs.append((f"load torque of joint {j + 1}", tau_l[:, j], j))
            covs.append((f"|load torque| of joint {j + 1}", np.abs(tau_l[:, j]), j))
    if load is not None:
        covs.append(("load magnitude", load, None))
    covs.append(("experiment index (drift)", np.arange(n_exp, dtype=np.float64), None))
    return covs


# -------------------------------------------------------------- draws -> arrays
@functools.cache
def _exact_mean_fn():
    import jax

    from stiffbayes.inference.model import predict_mean

    return jax.jit(jax.vmap(lambda d, lk, ls: predict_mean(d, lk, ls, forward="exact"), in_axes=(None, 0, 0)))


def _own_model(cfg) -> bool:
    """True for a model other than vjm without nuisance (its means come from tracing the model)."""
    return getattr(cfg, "model_name", "vjm") != "vjm" or bool(getattr(cfg, "nuisance", ()))


def _draw_arrays(design, samples, cfg, seed=0, prior=None):
    """(mu (S, m), sigma (S, m), chains) of the real rows for the draws of ``samples``.

    vjm: mu = H x (or the exact forward model); the other models of
    :mod:`stiffbayes.inference.models` and any nuisance terms: their own means, by
    tracing the fit's model at each draw (:func:`stiffbayes.inference.idata.predictive_moments`).
    """
    from stiffbayes.inference.models import EXTRA_SITES

    rows = design.rows()
    lk = np.asarray(samples["log_k"], np.float64)
    c = lk.shape[0] if lk.ndim == 3 else 1
    flat = {k: np.asarray(v, np.float64).reshape((-1,) + np.asarray(v).shape[(2 if lk.ndim == 3 else 1):])
            for k, v in samples.items() if k in ("log_k", "sigma", "load_scale") + EXTRA_SITES}
    s = flat["log_k"].shape[0]
    if s > LOO_DRAWS:  # evenly thinned (keeps every chain's share)
        step = -(-s // LOO_DRAWS)
        flat = {k: v[::step] for k, v in flat.items()}
        s, c = flat["log_k"].shape[0], 1
    if cfg.forward == "exact" and s > EXACT_DRAWS:
        keep = np.sort(np.random.default_rng(seed).choice(s, EXACT_DRAWS, replace=False))
        flat = {k: v[keep] for k, v in flat.items()}
        s, c = EXACT_DRAWS, 1
    if _own_model(cfg):
        from stiffbayes.inference.idata import predictive_moments

        mu, sig = predictive_moments(design, prior, cfg, flat)
        return mu, np.array(sig), c, flat
    if cfg.forward == "exact":
        import jax.numpy as jnp

        ls = flat.get("load_scale", np.ones((s, design.n_load_cases)))
        mu = np.asarray(_exact_mean_fn()(design, jnp.asarray(flat["log_k"]), jnp.asarray(ls)))[:, rows]
    else:
        mu = np.exp(-flat["log_k"]) @ np.asarray(design.H)[rows].T
        if "load_scale" in flat:
            mu = mu * flat["load_scale"][:, np.asarray(design.load_case)[rows]]
    sig = np.broadcast_to(np.asarray(design.sigma, np.float64)[rows], mu.shape).copy()
    known = np.asarray(design.sigma_known)[rows]
    if "sigma" in flat and not np.all(known):
        slot = np.asarray(design.sigma_slot)[rows]
        sig[:, ~known] = flat["sigma"][:, slot[~known]]
    if getattr(design, "load_noise", None) is not None:  # a measured load's error, integrated out
        from stiffbayes.inference.measured_loads import marginal_sd_draws

        sig = marginal_sd_draws(design, flat, sig)
    return mu, sig, c, flat


# ----------------------------------------------------------------- the verdict
def model_checks(design, samples, cfg, *, prior=None, covariates=None, experiment_ids=None, seed=0) -> dict:
    r"""All checks of one fit (module docstring), a JSON-ready dict.

    Parameters
    ----------
    design : the fit's :class:`~stiffbayes.inference.model.Design`
    samples : the fit's constrained draws (``log_k``, ``sigma``, ``load_scale``), (C, D, ...)
    cfg : the fit's model options (``likelihood``, ``forward``, ``nu``)
    prior : the fit's :class:`~stiffbayes.inference.priors.Prior` (the closed-form LOO
        residuals use its compliance moments)
    covariates : dict with ``tau_g`` (E, n), ``tau_load`` (E, n), ``load`` (E,) per
        experiment (:func:`experiment_covariates`), optional
    experiment_ids : (E,) the experiment ids of the design's experiment indices

    Returns
    -------
    dict with ``ppc_p``, ``ppc_p_per_sensor``, ``pareto_k_max``, ``n_pareto_k_bad``,
    ``khat_experiments``, ``outliers`` (experiment ids), ``outlier_threshold``,
    ``max_abs_residual``, ``elpd_loo``, ``p_loo``, ``diagnosis`` (str or None),
    ``correlations`` (the strongest few), ``misfit``, ``reasons``, ``message``,
    ``thresholds`` and ``readings`` (per reading: experiment id, sensor, component,
    residual, residual_loo, pareto_k, load, gravity torques).
    """
    rows = design.rows()
    m = rows.size
    y = np.asarray(design.value, np.float64)[rows]
    exp = np.asarray(design.experiment)[rows]
    sens = np.asarray(design.sensor)[rows]
    names = list(design.sensor_names)
    n_exp = int(exp.max()) + 1 if m else 0
    ids = np.arange(n_exp) if experiment_ids is None else np.asarray(experiment_ids)
    if _own_model(cfg) and prior is None:
        raise ConfigurationError(f"model_checks: model {cfg.model_name!r} (or its nuisance terms) needs the fit's prior")
    mu, sig, _, flat = _draw_arrays(design, samples, cfg, seed, prior)
    p, pg, _ = ppc_chi2(y, mu, sig, sens, likelihood=cfg.likelihood, nu=cfg.nu, seed=seed)
    p_sensor = {names[int(k)]: v for k, v in pg.items()}
    r = standardized_residuals(y, mu, sig)
    thin = slice(None, None, max(1, -(-mu.shape[0] // LOO_DRAWS)))
    mu_t, sig_t = mu[thin], sig[thin]
    ll = pointwise_loglik(y, mu_t, sig_t, likelihood=cfg.likelihood, nu=cfg.nu)
    loo = loo_checks(y, mu_t, sig_t, ll)
    k = loo["pareto_k"]
    thr = outlier_threshold(m)
    idx = np.flatnonzero(np.asarray(design.identified))
    if cfg.forward == "linear" and cfg.likelihood == "normal" and "load_scale" not in flat and not _own_model(cfg) and idx.size:
        # the linear-Gaussian model: LOO in closed form (PSIS misjudges the others once a
        # gross outlier has pulled the posterior, its k̂ > 1; the draws' own moments of x
        # are useless for a weakly identified joint, whose x is far from Gaussian)
        from stiffbayes.inference.priors import compliance_moments

        pm, psd = compliance_moments(prior) if prior is not None else (np.exp(-flat["log_k"]).mean(0), 1e3 * np.exp(-flat["log_k"]).mean(0))
        h_id, s_bar0 = np.asarray(design.H, np.float64)[rows][:, idx], np.sqrt((sig**2).mean(axis=0))

        def residuals(flagged):
            return gaussian_loo_residuals(y, h_id, s_bar0, np.asarray(pm)[idx], np.asarray(psd)[idx] ** 2, flagged)

        loo["residual_loo"] = residuals(())
        loo_kind = "gaussian"
    else:
        # PSIS where its k̂ says it is reliable, the moment form (moment_loo_residuals) where not
        bad = np.asarray(k) > KHAT_BAD
        residuals = _with_moments(_psis_residuals(y, mu_t, sig_t, ll), moment_loo_residuals(y, mu, sig), bad)
        loo["residual_loo"] = residuals(())
        loo_kind = "psis" if not np.any(bad) else "psis+moments"
    out_rows, r_loo = find_outliers(residuals, loo["residual_loo"], thr)
    outliers = sorted({int(ids[exp[i]]) for i in out_rows})
    bad_k = np.flatnonzero(k > KHAT_BAD)

    cov = covariates or {}
    tau_g, tau_l, load = cov.get("tau_g"), cov.get("tau_load"), cov.get("load")
    xbar = np.exp(-flat["log_k"]).mean(axis=0)
    s_bar = np.sqrt((sig**2).mean(axis=0))
    g = np.asarray(design.H, np.float64)[rows] * xbar[None, :] / s_bar[:, None]
    g[:, ~np.asarray(design.identified)] = 0.0
    covs = _covariate_list(design.n_joints, tau_g, tau_l, load, n_exp)
    # a few isolated outliers would drive any correlation: leave them out; many are a
    # systematic misfit, which is what the diagnosis is for
    keep = np.setdiff1d(np.arange(m), out_rows) if len(out_rows) <= max(2, m // 20) else np.arange(m)
    corr = diagnose(r[keep], g[keep], (mu.mean(axis=0) / s_bar)[keep], exp[keep], covs)
    sig_corr = [d for d in corr if d["significant"]]
    diagnosis = None
    if sig_corr:
        d = sig_corr[0]
        diagnosis = f"residuals {'grow' if d['r'] > 0 else 'fall'} with the {d['label']} (r = {d['r']:.2f})"

    reasons = []
    if p < ALPHA_PPC:
        reasons.append(f"posterior predictive chi2 p = {p:.2g} < {ALPHA_PPC:g}")
    n_s = max(len(p_sensor), 1)
    for nm, ps in p_sensor.items():
        if ps < ALPHA_SENSOR / n_s and len(p_sensor) > 1:
            reasons.append(f"sensor {nm} p = {ps:.2g} < {ALPHA_SENSOR / n_s:.2g}")
    if outliers:
        reasons.append(f"outlier readings (|r_loo| > {thr:.2f}) in experiment(s) {', '.join(map(str, outliers))}")
    if KHAT_IN_VERDICT and bad_k.size >= max(KHAT_COUNT, int(np.ceil(KHAT_FRACTION * m))):
        reasons.append(f"{bad_k.size} readings with Pareto k > {KHAT_BAD}")
    if diagnosis is not None:
        reasons.append(diagnosis)
    n_par = int(np.sum(np.asarray(design.identified))) + len(design.infer_names) + (design.n_load_cases_real if "load_scale" in flat else 0)
    n_par += sum(int(np.prod(v.shape[1:])) for k, v in flat.items() if k not in ("log_k", "sigma", "load_scale"))  # the models' own
    checkable = m - n_par >= MIN_DOF
    note = None
    if not checkable:
        note = (f"{m} readings for {n_par} parameters: too few beyond the parameters (< {MIN_DOF}) to check the model; "
                "no verdict")
        reasons = []
    checks = {
        "ppc_p": float(p),
        "ppc_p_per_sensor": p_sensor,
        "pareto_k_max": float(np.nanmax(k)) if m and np.any(np.isfinite(k)) else float("nan"),
        "n_pareto_k_bad": int(bad_k.size),
        "khat_experiments": sorted({int(ids[exp[i]]) for i in bad_k}),
        "outliers": outliers,
        "outlier_threshold": thr,
        "max_abs_residual": float(np.max(np.abs(r_loo))) if m else 0.0,
        "elpd_loo": loo["elpd_loo"],
        "loo_residuals": loo_kind,
        "p_loo": loo["p_loo"],
        "diagnosis": diagnosis,
        "correlations": [dict(d) for d in corr[:5]],
        "misfit": bool(reasons),
        "reasons": reasons,
        "checkable": bool(checkable),
        "note": note,
        "n_readings": int(m),
        "n_parameters": n_par,
        "thresholds": {"alpha_ppc": ALPHA_PPC, "alpha_sensor": ALPHA_SENSOR, "alpha_outlier": ALPHA_OUTLIER,
                       "alpha_diagnosis": ALPHA_DIAGNOSIS, "khat_bad": KHAT_BAD, "khat_in_verdict": KHAT_IN_VERDICT,
                       "min_dof": MIN_DOF},
        "n_draws": int(mu.shape[0]),
        "readings": {
            "experiment": [int(ids[e]) for e in exp],
            "experiment_index": [int(e) for e in exp],
            "sensor": [names[int(s)] for s in sens],
            "component": [int(c) for c in np.asarray(design.component)[rows]],
            "residual": [float(v) for v in r],
            "residual_loo": [float(v) for v in r_loo],
            "pareto_k": [float(v) for v in k],
            "load": None if load is None else [float(load[e]) for e in exp],
            "gravity_torque": None if tau_g is None else [[float(v) for v in tau_g[e]] for e in exp],
        },
    }
    checks["message"] = misfit_message(checks)
    return checks


def misfit_message(checks: dict) -> str | None:
    """The one line the CLI prints when the model does not fit (None when it fits)."""
    if not checks or not checks.get("misfit"):
        return None
    parts = [r for r in checks.get("reasons", []) if r != checks.get("diagnosis")]
    where = checks.get("diagnosis")
    msg = "the model does not fit the data: " + "; ".join(parts) if parts else "the model does not fit the data"
    if where:
        msg += ("; " if parts else ": ") + where
    kx = checks.get("khat_experiments") or []
    if kx and not KHAT_IN_VERDICT:
        more = f", +{len(kx) - 5} more" if len(kx) > 5 else ""
        msg += f"; Pareto k > {KHAT_BAD} (the fit leans on) experiment(s) {', '.join(map(str, kx[:5]))}{more}"
    return msg

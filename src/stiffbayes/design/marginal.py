r"""The nuisance side of the design criteria (issue 12 part 4): joint covariances and the dense kernel.

:mod:`stiffbayes.design.criteria` scores an experiment by the update of the covariance of
θ = log k. With nuisance parameters ν that the posterior correlates with θ (the hd
curve's shape, the fixture geometry δg), the reading is linearised in φ = (θ, ν) and the
criterion is taken on a block of the updated joint covariance: :func:`joint_covariance`
builds Σ_φ from a fit's draws, :func:`_joint_columns` the readings' Jacobian G in φ per
(candidate, draw), :func:`_eval_joint` the criteria of G. The contexts (``ctx``) are
:class:`stiffbayes.design.criteria._Context`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from stiffbayes.design._algebra import spd_inverse_logdet as _spd_inverse_logdet
from stiffbayes.errors import ConfigurationError
from stiffbayes.inference.models import HD_SITES
from stiffbayes.mechanics.sensor_geometry import geometry_size, with_geometry

__all__ = ["posterior_covariance", "joint_covariance", "HD_SLOPES", "WORST_REL_BETA"]

#: parameter kinds of the hd model's slopes block (log K2, log K1/K2, log K3/K2): what A and D are taken on
HD_SLOPES = 3
#: sharpness β of the smooth maximum of criterion "worst_rel"
WORST_REL_BETA = 8.0

def posterior_covariance(draws, cov=None, n_extra: int = 0, required: int = 0) -> np.ndarray:
    """Σ of θ = log k: ``cov`` if given, else the sample covariance of the draws.

    ``cov`` may be (n, n), or (n + e, n + e) with e = ``n_extra`` > 0 nuisance
    parameters ν: the joint Σ of (θ, ν) (:func:`joint_covariance`: the hd curve's
    parameters, then the fixture geometry δg), which the criteria then marginalise. Only
    the first ``required`` of them are needed: (n + required, …) is also taken (no fixture).
    """
    d = np.asarray(draws, dtype=np.float64)
    n = d.shape[1]
    if cov is None:
        if d.shape[0] < 2:
            raise ConfigurationError("argument 'cov': one draw has no covariance; pass cov=(n, n)")
        c = np.cov(d, rowvar=False).reshape(n, n)
    else:
        c = np.asarray(cov, dtype=np.float64)
        sizes = {n + required, n + n_extra}
        if c.ndim != 2 or c.shape[0] != c.shape[1] or c.shape[0] not in sizes or not np.all(np.isfinite(c)):
            want = " or ".join(f"({z}, {z})" for z in sorted(sizes))
            raise ConfigurationError(f"argument 'cov': expected a finite {want} covariance, got shape {c.shape}")
    c = 0.5 * (c + c.T)
    if np.min(np.linalg.eigvalsh(c)) < -1e-12 * max(1.0, float(np.max(np.abs(np.diag(c))))):
        raise ConfigurationError("argument 'cov': not positive semi-definite")
    return c


def joint_covariance(draws, fixture=None, hd=None) -> np.ndarray:
    r"""Joint covariance of θ = log k (S, n), the hd parameters (S, 4, n) and the fixture geometry δg (S, p).

    The order is θ, then ``hd`` by site (:data:`stiffbayes.inference.models.HD_SITES`,
    each n joints), then δg. The rows are the same posterior draws (a fit of the
    ``hd`` model, or with the ``fixture`` nuisance term:
    :meth:`stiffbayes.inference.posterior.Posterior.fixture_draws`, ``hd_draws``).
    Passed as ``cov`` to a criterion (with ``hd`` for the hd model), the nuisance is
    marginalised: the criterion is taken on the stiffness block of the updated joint covariance.
    """
    d = np.asarray(draws, dtype=np.float64)
    parts = [d]
    for name, a in (("hd", hd), ("fixture", fixture)):
        if a is None:
            continue
        try:
            f = np.asarray(a, dtype=np.float64)
        except (TypeError, ValueError):
            raise ConfigurationError(f"argument {name!r}: not a numeric array of draws") from None
        f = f.reshape(f.shape[0], -1) if f.ndim >= 2 else f
        if f.ndim != 2 or d.ndim != 2 or f.shape[0] != d.shape[0] or d.shape[0] < 2 or not np.all(np.isfinite(f)):
            raise ConfigurationError(f"argument {name!r}: expected finite draws aligned with the {d.shape[0]} log-k draws, got {np.shape(a)}")
        parts.append(f)
    x = np.hstack(parts)
    return np.cov(x, rowvar=False).reshape(x.shape[1], x.shape[1])


def _is_hd(ctx) -> bool:
    """Whether the criterion is of the hd model (static: a shape)."""
    return ctx.hd.ndim == 3


def _from_reduction(kind: str, d, ctx):
    """Criteria "reduction", "worst" and "worst_rel" from d (S, n, X), the draws' variance reductions."""
    if kind == "reduction":
        return jnp.mean(d, axis=0)
    var = jnp.diagonal(ctx.cov)
    if kind == "worst_rel":  # φ(v) = (1/β) log(1 + Σ_j (v_j / s_j²)^{β/2})
        def phi(v, axis):
            z = 0.5 * WORST_REL_BETA * jnp.log(jnp.maximum(v, 1e-300) / ctx.t2.reshape((-1,) + (1,) * (v.ndim - axis - 1)))
            return jax.nn.softplus(jax.scipy.special.logsumexp(z, axis=axis)) / WORST_REL_BETA

        return phi(var, 0) - jnp.mean(phi(var[None, :, None] - d, 1), axis=0)
    per = jnp.max(var) - jnp.max(var[None, :, None] - d, axis=1)
    return jnp.mean(per, axis=0)


def _eval_joint(kind: str, g, mu, ctx):
    r"""Criterion of the readings' Jacobian G (X, S, M, P) in φ = (θ, ν): (X,), or (n, X) for "reduction".

    ``mu`` (X, S, M) is ∂y/∂ε of the load factor. With Σ_φ the joint posterior
    covariance, S_s = I + G_s Σ_φ G_sᵀ (+ s_L² μ̃ μ̃ᵀ), and the updated covariance of θ
    is the θθ block of Σ_φ − Σ_φ G_sᵀ S_s⁻¹ G_s Σ_φ, so with B_s = G_s Σ_φ[:, θ] (M × n):

    - A: tr(S_s⁻¹ B_s B_sᵀ); task: tr(S_s⁻¹ B_s D_s H_tᵀ H_t D_s B_sᵀ);
    - reduction / worst / worst_rel: d_sj = (B_sᵀ S_s⁻¹ B_s)_jj;
    - D: I(y; θ) = ½ log det S_s − ½ log det(I + F_s Σ_{ν|θ} F_sᵀ + s_L² μ̃ μ̃ᵀ), F_s the
      ν columns of G_s (the readings' entropy given θ keeps the nuisance's).

    Dense per (candidate, draw): the packed form of :func:`_eval_h` would need
    n(1 + p) packed columns; these matrices are small (M ≤ ~9, P ≤ ~40).
    """
    n = ctx.cov.shape[0]
    nb = ctx.cov_aug.shape[0] - ctx.cond.shape[0]  # the criterion's block: θ, or the hd slopes for A and D
    eye = jnp.eye(g.shape[-2])
    lm = ctx.load_var * mu[..., :, None] * mu[..., None, :]
    inv, logdet = _spd_inverse_logdet(eye + jnp.einsum("xsai,ij,xsbj->xsab", g, ctx.cov_aug, g) + lm)
    if kind == "D":
        f = g[..., nb:]
        _, logdet_g = _spd_inverse_logdet(eye + jnp.einsum("xsai,ij,xsbj->xsab", f, ctx.cond, f) + lm)
        return 0.5 * jnp.mean(logdet - logdet_g, axis=1)
    bm = jnp.einsum("xsai,ij->xsaj", g, ctx.cov_aug[:, :nb if kind == "A" else n])  # (X, S, M, b or n)
    if kind in ("A", "task"):
        if kind == "task":
            bm = jnp.einsum("xsaj,sj,tj->xsat", bm, ctx.x, ctx.task_h)
        return jnp.mean(jnp.einsum("xsab,xsat,xsbt->xs", inv, bm, bm), axis=1)
    return _from_reduction(kind, jnp.einsum("xsab,xsaj,xsbj->sjx", inv, bm, bm), ctx)


def _joint_columns(s, ds, tau_w, tau_g, ctx):
    r"""G (X, S, M, P) and μ (X, S, M) of the readings y = S̃ Δφ, per (candidate × load) and draw.

    ``s`` (X, M, n) = S̃, ``ds`` (X, M, n, p) = ∂S̃/∂g or None, ``tau_w`` (X, n) the
    load's torques, ``tau_g`` (X, n) the gravity preload (hd). The joint deflection Δφ is

    - vjm: Δφ = τ_w ⊙ x_s, ∂Δφ/∂θ_j = −τ_wj x_sj;
    - hd: Δφ = φ(τ_g + τ_w) − φ(τ_g), φ the smooth three-slope curve of the draw's
      (θ, log K1/K2, log K3/K2, log T1, log T2) (:func:`stiffbayes.inference.models.hd_curve`),
      each joint's derivatives by forward mode (one tangent per parameter kind: a
      joint's Δφ depends on its own parameters only);

    G = [S̃ ∂Δφ/∂θ, S̃ ∂Δφ/∂ν_hd, (∂S̃/∂g) Δφ] and μ = S̃ ∂Δφ/∂ε, the load factor
    scaling τ_w (vjm: μ = S̃ Δφ = H̃ x_s).
    """
    if _is_hd(ctx):
        from stiffbayes.inference.models import hd_curve
        from stiffbayes.mechanics.joints import hd_compliance, hd_deflection

        th = jnp.log(1.0 / ctx.x)  # (S, n)
        pars = (th,) + tuple(ctx.hd[:, i] for i in range(len(HD_SITES)))
        tg, tw = tau_g[:, None, :], tau_w[:, None, :]  # (X, 1, n)

        def dphi(*p):
            curve = hd_curve(*p)
            return hd_deflection(curve, tg + tw) - hd_deflection(curve, tg)

        delta, lin = jax.linearize(dphi, *pars)  # the curve evaluated once, then one tangent per kind
        ones, zero = jnp.ones_like(th), jnp.zeros_like(th)
        cols = [lin(*(ones if j == i else zero for j in range(len(pars)))) for i in range(len(pars))]  # each (X, S, n)
        dl = hd_compliance(hd_curve(*pars), tg + tw) * tw  # ∂Δφ/∂ε
    else:
        delta = tau_w[:, None, :] * ctx.x[None]  # (X, S, n)
        cols, dl = [-delta], delta
    g = [s[:, None] * c[:, :, None, :] for c in cols]  # each (X, S, M, n)
    if ds is not None:
        g.append(jnp.einsum("xmnp,xsn->xsmp", ds, delta))
    return jnp.concatenate(g, axis=-1), jnp.einsum("xmn,xsn->xsm", s, dl)


def _moved(sensors: tuple, g) -> tuple:
    """The sensors with their geometry moved by g (concatenated per sensor, :func:`geometry_size`)."""
    out, i = [], 0
    for s in sensors:
        k = geometry_size(s)
        out.append(with_geometry(s, g[i:i + k]))
        i += k
    return tuple(out)


def _hd_draws(hd, d: np.ndarray) -> np.ndarray | None:
    """The draws' hd parameters as (S, 4, n) (sites :data:`stiffbayes.inference.models.HD_SITES`), or None."""
    if hd is None:
        return None
    try:
        a = np.asarray(hd, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigurationError("argument 'hd': not a numeric (S, 4, n) array of hd-parameter draws") from None
    if a.shape != (d.shape[0], len(HD_SITES), d.shape[1]) or not np.all(np.isfinite(a)):
        raise ConfigurationError(f"argument 'hd': expected finite ({d.shape[0]}, {len(HD_SITES)}, {d.shape[1]}) draws "
                                 f"({', '.join(HD_SITES)}) aligned with the log-k draws, got {a.shape}")
    return a

r"""Measured loads: the true load is latent, the table's wrench its noisy observation (issue 13).

When the measurement table has the ``sd_fx_N .. sd_mz_Nm`` columns
(:attr:`stiffbayes.data.table.Dataset.wrench_sd`), experiment e's wrench is a
measurement, w_meas,e = w_e + η_e with η_e ~ N(0, D_e), D_e = diag(sd_e²), and the
true wrench w_e is unknown. With a flat prior on w_e, w_e | w_meas ~ N(w_meas, D_e).

Marginalised, not sampled. The linear reading is linear in the wrench for given
compliances x = 1/k (seed 000 eq. 64, 69a, 97):

.. math:: y_i = c\,\big(S(q_e)\,K^{-1} J(q_e)^T w_e\big)_i + \varepsilon_i
              = c\, a_i(x)^T w_e + \varepsilon_i, \qquad
          a_i(x) = J(q_e)\,\mathrm{diag}(S_i(q_e))\, x = T_i\, x

(S_i the sensor Jacobian's row, c the load-case scale when inferred; H_i = w_eᵀ T_i
is the row of the design matrix), so w_e integrates out exactly: the readings of one
experiment are jointly Gaussian,

.. math:: y_e \sim N\big(c\,A_e(x)\, w_{\mathrm{meas},e},\; R_e + c^2 A_e(x) D_e A_e(x)^T\big),

a dense block per experiment (every sensor and component of the experiment shares the
same load error). With v_i = c D_e^{1/2} a_i (``Design.load_noise`` holds
L_i = D_e^{1/2} T_i, (M, 6, n), so that v_i = c L_i x), Woodbury's identity gives the
log density from one 6×6 matrix per experiment, C_e = I + Σ_{i∈e} v_i v_iᵀ / σ_i²,
b_e = Σ_{i∈e} v_i r_i / σ_i² (r = y − mean), η_e = C_e⁻¹ b_e:

.. math:: r^T \Sigma^{-1} r = \sum_i \big(r_i - v_i^T \eta_{e(i)}\big)^2/\sigma_i^2 + \sum_e |\eta_e|^2, \qquad
          \log|\Sigma| = \sum_i \log \sigma_i^2 + \sum_e \log|C_e|

(the least-squares form of Woodbury's r̃ᵀr̃ − bᵀC⁻¹b: a sum of squares, accurate also
where the load term dominates and the textbook difference cancels)

(exact also where some sd are 0: D^{1/2} enters, never D⁻¹).

Why marginalised rather than latent w in NUTS: the parameter vector stays (log k, σ,
load scales): the Laplace Hessian, NUTS's dense mass matrix and the compiled samplers
keep their size whatever the number of experiments (latent w adds 6 per experiment:
360 dimensions for 60 experiments), the result is exact for the linear model at given
k, and there is no funnel between w and k for the sampler to struggle with.

How it enters :func:`stiffbayes.inference.model.stiffness_model`: the ``obs`` site of
each reading uses its *marginal* sd √(σ_i² + |v_i|²) (so the pointwise log-likelihood
of LOO and the model checks see each reading's full variance) and a factor
``load_noise`` adds the within-experiment correlation, log N(y; μ, Σ) −
Σ_i log N(y_i; μ_i, Σ_ii): the potential is the exact joint density. With no
wrench-sd columns ``Design.load_noise`` is None and the model is today's, unchanged.

First order elsewhere: ``forward="exact"`` keeps its exact mean at w_meas and the
linear a_i for the covariance; the ``hd`` and ``links`` models and the ``loads``
nuisance use vjm's a_i (the load noise term is itself a few-percent correction of the
signal, so the model difference in it is second order). ``student_t`` gets the
marginal scale per reading and no correlation factor (an approximation).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from stiffbayes._buckets import MIN_BUCKET, bucket
from stiffbayes.errors import DataError

__all__ = ["load_noise_rows", "row_vectors", "marginal_variance", "correlation_logdensity", "joint_logdensity",
           "marginal_sd_draws", "dense_covariance"]


@functools.lru_cache(maxsize=None)
def _t_fn():
    from stiffbayes.kinematics.chain import jacobian_base
    from stiffbayes.mechanics.sensors import sensor_jacobian

    def t_of(robot, sensor, q):
        j = jacobian_base(robot, q)  # (E, 6, n)
        s = sensor_jacobian(robot, sensor, q)  # (E, m, n)
        return j[:, None, :, :] * s[:, :, None, :]  # (E, m, 6, n): T[e, c, k, j] = J_kj S_cj

    return jax.jit(t_of)


def load_noise_rows(robot, sensors: dict, names, q, wrench_sd, experiment, sensor, component, *, where="data") -> np.ndarray | None:
    r"""``L`` (m, 6, n): L_i = D_e^{1/2} T_i of every reading (module docstring), or None.

    Parameters
    ----------
    robot : Robot; sensors : name -> sensor model; names : the design's sensor names
    q : (E, n) poses [rad]; wrench_sd : (E, 6) [N, N m] or None
    experiment, sensor, component : (m,) the rows' experiment, sensor index, component

    None when ``wrench_sd`` is None or all zero (every load exactly known: today's model).
    The poses are padded to a bucketed batch (one compilation per sensor kind and bucket).
    """
    if wrench_sd is None:
        return None
    sd = np.asarray(wrench_sd, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if sd.shape != (q.shape[0], 6):
        raise DataError(f"{where}: wrench_sd has shape {sd.shape}, expected ({q.shape[0]}, 6)")
    if not np.all(np.isfinite(sd)) or np.any(sd < 0):
        raise DataError(f"{where}: a wrench sd is negative or not finite")
    if not np.any(sd > 0):
        return None
    exp, sens, comp = (np.asarray(a, dtype=np.int64) for a in (experiment, sensor, component))
    n = robot.n_joints
    out = np.zeros((exp.shape[0], 6, n))
    fn = _t_fn()
    for si, nm in enumerate(names):
        rows = np.flatnonzero(sens == si)
        if rows.size == 0:
            continue
        used = np.unique(exp[rows])
        size = bucket(used.size, MIN_BUCKET, maximum=None)
        qp = np.concatenate([q[used], np.repeat(q[used[:1]], size - used.size, axis=0)])
        t = np.asarray(fn(robot, sensors[nm], jnp.asarray(qp)))[: used.size]  # (E_s, m_s, 6, n)
        pos = np.searchsorted(used, exp[rows])
        out[rows] = t[pos, comp[rows]] * sd[exp[rows]][:, :, None]
    return out


def row_vectors(design, log_k, load_scale=None):
    """v_i = c L_i x (M, 6): each reading's sensitivity to the load error, in units of its sd."""
    v = jnp.einsum("mkn,n->mk", design.load_noise, jnp.exp(-log_k))
    if load_scale is not None:
        v = v * load_scale[design.load_case][:, None]
    return jnp.where(design.mask[:, None], v, 0.0)


def marginal_variance(design, log_k, sigma, load_scale=None):
    """Σ_ii = σ_i² + |v_i|² (M,): a reading's variance with its load's error integrated out."""
    v = row_vectors(design, log_k, load_scale)
    return sigma**2 + jnp.sum(v * v, axis=1)


def _woodbury(v, r, sigma, experiment, mask):
    """(quadratic form, log det) of Σ = diag(σ²) + (block-diagonal V Vᵀ) at residual r.

    Whitened (u_i = v_i / σ_i, r̃_i = r_i / σ_i) and in the least-squares form

        r̃ᵀ (I + U Uᵀ)⁻¹ r̃ = min_η |r̃ − U η|² + |η|²,  η* = C⁻¹ Uᵀ r̃ per experiment,

    a sum of squares: no cancellation where the load term dominates (large compliances),
    which the textbook |r̃|² − bᵀ C⁻¹ b loses to rounding (and an optimiser then exploits).
    """
    m = r.shape[0]
    inv = jnp.where(mask, 1.0 / sigma, 0.0)
    u = v * inv[:, None]
    rt = jnp.where(mask, r, 0.0) * inv
    c = jnp.eye(6)[None] + jax.ops.segment_sum(u[:, :, None] * u[:, None, :], experiment, num_segments=m)  # experiments <= rows
    b = jax.ops.segment_sum(rt[:, None] * u, experiment, num_segments=m)  # (m, 6)
    chol = jnp.linalg.cholesky(c)
    eta = jax.scipy.linalg.cho_solve((chol, True), b[..., None])[..., 0]
    res = rt - jnp.sum(u * eta[experiment], axis=1)
    quad = jnp.sum(jnp.where(mask, res * res, 0.0)) + jnp.sum(eta * eta)
    logdet = jnp.sum(jnp.where(mask, 2.0 * jnp.log(sigma), 0.0)) + 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=1, axis2=2)))
    return quad, logdet


def joint_logdensity(design, y, mean, sigma, log_k, load_scale=None):
    """log N(y; mean, Σ) of the real rows, Σ = diag(σ²) + the load-error blocks (module docstring)."""
    v = row_vectors(design, log_k, load_scale)
    quad, logdet = _woodbury(v, y - mean, sigma, design.experiment, design.mask)
    m = jnp.sum(design.mask)
    return -0.5 * (quad + logdet + m * jnp.log(2.0 * jnp.pi))


def correlation_logdensity(design, y, mean, sigma, log_k, load_scale=None):
    r"""log N(y; μ, Σ) − Σ_i log N(y_i; μ_i, Σ_ii): what the per-row marginal ``obs`` sites miss."""
    full = joint_logdensity(design, y, mean, sigma, log_k, load_scale)
    var = marginal_variance(design, log_k, sigma, load_scale)
    r = jnp.where(design.mask, y - mean, 0.0)
    rows = -0.5 * jnp.where(design.mask, r * r / var + jnp.log(2.0 * jnp.pi * var), 0.0)
    return full - jnp.sum(rows)


def marginal_sd_draws(design, flat, sigma) -> np.ndarray:
    """√(σ² + |v|²) of the real rows for draws (numpy; the model checks): ``flat`` holds
    ``log_k`` (S, n) and optionally ``load_scale`` (S, L), ``sigma`` is (S, m)."""
    rows = design.rows()
    v = np.einsum("mkn,sn->smk", np.asarray(design.load_noise, np.float64)[rows], np.exp(-np.asarray(flat["log_k"])))
    if "load_scale" in flat:
        v = v * np.asarray(flat["load_scale"])[:, np.asarray(design.load_case)[rows]][:, :, None]
    return np.sqrt(np.asarray(sigma) ** 2 + np.sum(v * v, axis=2))


def dense_covariance(design, log_k, sigma, load_scale=None) -> np.ndarray:
    """Σ of the real rows as a dense matrix (numpy; tests and small studies only)."""
    rows = design.rows()
    v = np.asarray(row_vectors(design, jnp.asarray(log_k), load_scale))[rows]
    e = np.asarray(design.experiment)[rows]
    same = e[:, None] == e[None, :]
    return np.diag(np.asarray(sigma, dtype=np.float64)[rows] ** 2) + same * (v @ v.T)

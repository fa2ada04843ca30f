r"""Experiment design: which pose and which load to measure next (DESIGN §9).

Candidates are joint configurations drawn uniformly inside the joint limits and kept
only if they pass the safety envelope (:func:`stiffbayes.safety.pose_ok`), crossed
with the rig's load cases. Each (pose, load) pair is scored by a *criterion*; every
criterion has the same positional signature

.. code-block:: python

    criterion(draws, robot, sensors, q, loads, **context) -> scores   # (C, L), higher = better

with ``draws`` (S, n) posterior draws of θ = log k, ``q`` (C, n) candidate poses and
``loads`` a list of L load cases; keyword ``context`` (``cov``, ``task``, ...) has
defaults (bind it with :func:`functools.partial` or :func:`get_criterion`).

The linear model
----------------
For one experiment the differential readings of all sensors, stacked (M rows), are
y = H x + ε with x = 1/k = exp(−θ), H = S(q) diag(J(q)ᵀ w(q)) (seed 000 eq. 96-98,
:func:`stiffbayes.sensors.design_matrix`) and ε ~ N(0, R), R = diag(σ²). Linearised
in θ at a draw θ_s:

.. math:: G_s = \frac{\partial y}{\partial \theta} = -H\,\mathrm{diag}(x_s), \qquad
          \tilde G_s = R^{-1/2} G_s

and the Gaussian update of the current covariance Σ of θ is
Σ' = (Σ⁻¹ + Gᵀ R⁻¹ G)⁻¹ = Σ − Σ G̃ᵀ (I + G̃ Σ G̃ᵀ)⁻¹ G̃ Σ (Woodbury).

Criteria (pseudo-Bayesian: each linearised criterion is averaged over the draws,
each draw with its own G_s; Σ is the covariance of all draws)

- ``A``: expected reduction of Σ_j Var(θ_j): tr Σ − tr Σ' = tr(S_s⁻¹ G̃ Σ Σ G̃ᵀ) with
  S_s = I + G̃ Σ G̃ᵀ.
- ``D`` (linearised EIG): ½ log det(I + R^{-1/2} G Σ Gᵀ R^{-1/2}) = ½ log det S_s, the
  mutual information of the linear-Gaussian model.
- ``worst``: reduction of the largest variance, max_j Σ_jj − max_j Σ'_jj.
- ``eig``: nested Monte-Carlo expected information gain of the *nonlinear* model
  y = H exp(−θ) + ε (the reference the others are checked against; Ryan 2003):
  EIG ≈ (1/N) Σ_n [log p(y_n|θ_n) − log (1/M) Σ_m p(y_n|θ_m)] with N outer and M
  inner draws (defaults 256 and 512) and y_n simulated from θ_n.
- ``task`` (after Klimchik & Pashkevich): reduction of the predicted variance of the
  TCP deflection δp = J_v K⁻¹ Jᵀ w_t at the user's task pose q_t and wrench w_t;
  with H_t = J_v(q_t) diag(J(q_t)ᵀ w_t), G_t = −H_t diag(x_s):
  tr(G_t Σ G_tᵀ) − tr(G_t Σ' G_tᵀ) = tr(S_s⁻¹ G̃ Σ G_tᵀ G_t Σ G̃ᵀ)  [m²].

All linearised criteria reduce to traces and log-determinants of M×M matrices
G̃ Q_s G̃ᵀ = H̃ (D_s Q D_s) H̃ᵀ, so H̃ = R^{-1/2} H is computed once per candidate
(the Jacobians do not depend on the draws; draws only scale its columns) and the
work is batched over candidates (``lax.map`` over blocks, vmapped inside) × draws,
with a closed-form (unrolled) Cholesky of the small M×M systems.

:func:`refine` polishes the best few candidates by gradient ascent through the
differentiable kinematics (optimistix BFGS; q = lo + (hi − lo)·sigmoid(u) keeps every
iterate inside the joint limits), re-checks them with ``pose_ok`` and discards any
refined pose that leaves the envelope. :func:`next_experiment` returns a
:class:`Proposal`; :func:`offline_design` is the classical batch D-optimal design
(greedy + exchange, at the prior mean); :func:`unexcitable_joints` names the joints
the rig cannot excite at all (reported, never silently ignored).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .errors import ConfigurationError, SafetyError
from .kinematics import fk, jacobian_base
from .loads import force_and_offset
from .safety import describe_reasons, pose_ok
from .sensors import Sensor, sensor_jacobian

__all__ = [
    "CRITERIA",
    "Proposal",
    "OfflineDesign",
    "candidate_poses",
    "design_matrices",
    "posterior_covariance",
    "criterion_a",
    "criterion_d",
    "criterion_worst",
    "criterion_eig",
    "criterion_task",
    "get_criterion",
    "variance_reduction",
    "nested_mc_eig",
    "linear_gaussian_eig",
    "refine",
    "refine_candidates",
    "next_experiment",
    "offline_design",
    "unexcitable_joints",
]

_LINEAR_KINDS = ("A", "D", "worst", "task")
#: default nested Monte-Carlo sizes of the ``eig`` criterion (outer N, inner M)
EIG_OUTER, EIG_INNER = 256, 512


# =================================================================== inputs
def _sensor_tuple(sensors) -> tuple[tuple, tuple]:
    if isinstance(sensors, Sensor):
        items = [("sensor", sensors)]
    elif isinstance(sensors, dict):
        items = list(sensors.items())
    else:
        try:
            items = [(f"sensor{i}", s) for i, s in enumerate(sensors)]
        except TypeError:
            raise ConfigurationError(f"argument 'sensors': expected a sensor, a list or a dict of sensors, got {type(sensors).__name__}") from None
    if not items:
        raise ConfigurationError("argument 'sensors': no sensor given")
    for name, s in items:
        if not isinstance(s, Sensor):
            raise ConfigurationError(f"argument 'sensors': {name!r} is not a sensor model ({type(s).__name__})")
        if s.sigma is None or not float(s.sigma) > 0:
            raise ConfigurationError(
                f"argument 'sensors': sensor {name!r} has no noise scale (sigma = infer or 0); experiment design needs sigma > 0"
            )
    return tuple(s for _, s in items), tuple(str(n) for n, _ in items)


def _load_arrays(robot, loads) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(L, 3) world-fixed forces [N] and (L, 3) tool-frame points [m] of the loads."""
    if loads is None or (not isinstance(loads, (list, tuple)) and hasattr(loads, "offset_tool")):
        loads = [loads]
    loads = list(loads)
    if not loads:
        raise ConfigurationError("argument 'loads': no load case given")
    fs, rs = zip(*(force_and_offset(robot, l) for l in loads))
    return jnp.stack([jnp.asarray(f, dtype=jnp.float64) for f in fs]), jnp.stack([jnp.asarray(r, dtype=jnp.float64) for r in rs])


def _draws(draws, n: int, name: str = "draws") -> np.ndarray:
    if hasattr(draws, "log_k_draws"):
        draws = draws.log_k_draws()
    try:
        d = np.asarray(draws, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigurationError(f"argument {name!r}: not a numeric (S, n) array of log-k draws") from None
    if d.ndim == 1:
        d = d[None, :]
    if d.ndim != 2 or d.shape[1] != n:
        raise ConfigurationError(f"argument {name!r}: expected shape (S, {n}) log-k draws, got {d.shape}")
    if d.shape[0] < 1 or not np.all(np.isfinite(d)):
        raise ConfigurationError(f"argument {name!r}: needs at least one finite draw")
    return d


def _candidates(q, n: int) -> np.ndarray:
    try:
        a = np.asarray(q, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigurationError("argument 'q': not a numeric (C, n) array of candidate poses") from None
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != n or a.shape[0] < 1:
        raise ConfigurationError(f"argument 'q': expected shape (C, {n}) candidate poses, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigurationError("argument 'q': non-finite joint value")
    return a


def posterior_covariance(draws, cov=None) -> np.ndarray:
    """Σ of θ = log k: ``cov`` if given (n, n), else the sample covariance of the draws."""
    d = np.asarray(draws, dtype=np.float64)
    n = d.shape[1]
    if cov is None:
        if d.shape[0] < 2:
            raise ConfigurationError("argument 'cov': one draw has no covariance; pass cov=(n, n)")
        c = np.cov(d, rowvar=False).reshape(n, n)
    else:
        c = np.asarray(cov, dtype=np.float64)
        if c.shape != (n, n) or not np.all(np.isfinite(c)):
            raise ConfigurationError(f"argument 'cov': expected a finite ({n}, {n}) covariance, got shape {c.shape}")
    c = 0.5 * (c + c.T)
    if np.min(np.linalg.eigvalsh(c)) < -1e-12 * max(1.0, float(np.max(np.abs(np.diag(c))))):
        raise ConfigurationError("argument 'cov': not positive semi-definite")
    return c


# ============================================================== linear model
def _whitened_design(robot, sensors: tuple, force, offset, q):
    """H̃ = R^{-1/2} H for every load, shape (..., L, M, n); q (..., n)."""
    t = fk(robot, q)
    jac = jacobian_base(robot, q)
    r_base = jnp.einsum("...ij,lj->...li", t[..., :3, :3], offset)  # (..., L, 3)
    f = jnp.broadcast_to(force, r_base.shape)
    w = jnp.concatenate([f, jnp.cross(r_base, f)], axis=-1)  # (..., L, 6), loads.wrench_base
    tau = jnp.einsum("...kn,...lk->...ln", jac, w)  # J^T w (seed 000 eq. 64)
    s = jnp.concatenate([sensor_jacobian(robot, sen, q) / sen.sigma for sen in sensors], axis=-2)  # (..., M, n)
    return s[..., None, :, :] * tau[..., :, None, :]


def design_matrices(robot, sensors, q, loads, *, whiten: bool = True):
    r"""Stacked design matrices of every (candidate, load), shape (C, L, M, n).

    .. math:: H_{cl} = \begin{bmatrix} S_1(q_c) \\ \vdots \end{bmatrix}
              \mathrm{diag}\big(J(q_c)^T w_l(q_c)\big)

    (seed 000 eq. 96-98 for each sensor, :func:`stiffbayes.sensors.design_matrix`),
    rows of sensor k divided by σ_k when ``whiten`` (R^{-1/2} H).
    """
    sens, _ = _sensor_tuple(sensors)
    qa = jnp.asarray(_candidates(q, robot.n_joints))
    force, offset = _load_arrays(robot, loads)
    h = _whitened_design_jit(robot, sens, force, offset, qa)
    if not whiten:
        sig = jnp.concatenate([jnp.full((s.n_components,), s.sigma) for s in sens])
        h = h * sig[:, None]
    return np.asarray(h)


_whitened_design_jit = eqx.filter_jit(_whitened_design)


# ======================================================= small dense algebra
def _pairs(m: int) -> list[tuple[int, int]]:
    """Index pairs (a, b), a <= b, of the packed upper triangle of an m×m matrix."""
    return [(a, b) for a in range(m) for b in range(a, m)]


def _pack(mats) -> np.ndarray:
    """Symmetric (..., n, n) -> packed upper triangles (K, ...), K = n(n+1)/2."""
    n = mats.shape[-1]
    iu, ju = np.triu_indices(n)
    return np.moveaxis(np.asarray(mats)[..., iu, ju], -1, 0)


def _packed_quadratic(h, v):
    r"""Quadratic forms h_a Q_s h_bᵀ for every row pair (a ≤ b), shape (P, S, X).

    ``h`` (X, M, n); ``v`` (K, S) the packed upper triangles of S symmetric n×n
    matrices Q_s. With f_{ab,ij} = h_ai h_bj + h_aj h_bi (i < j), h_ai h_bi (i = j),
    h_a Q h_bᵀ = Σ_{i≤j} f_{ab,ij} Q_ij: one matrix product (P·X, K) @ (K, S)
    for all candidates and draws at once.
    """
    m, n = h.shape[-2], h.shape[-1]
    iu, ju = np.triu_indices(n)
    off = jnp.asarray((iu != ju).astype(np.float64))
    hi, hj = h[..., iu], h[..., ju]  # (X, M, K)
    feats = jnp.stack([hi[:, a] * hj[:, b] + off * hi[:, b] * hj[:, a] for a, b in _pairs(m)], 0)  # (P, X, K)
    return jnp.einsum("pxk,ks->psx", feats, v)


def _packed_inverse_logdet(entries: dict, m: int):
    """Inverse (packed dict) and log-determinant of SPD matrices given by their entries.

    ``entries[(a, b)]`` (a <= b) are arrays of one batch shape. A trace-time unrolled
    Cholesky S = L Lᵀ, then S⁻¹ = L⁻ᵀ L⁻¹: elementwise over the batch, far faster
    than per-matrix LAPACK calls for millions of small (M×M) systems.
    """
    el = {}
    for j in range(m):
        acc = entries[(j, j)]
        for k in range(j):
            acc = acc - el[(j, k)] ** 2
        d = jnp.sqrt(acc)
        el[(j, j)] = d
        for i in range(j + 1, m):
            acc = entries[(j, i)]
            for k in range(j):
                acc = acc - el[(i, k)] * el[(j, k)]
            el[(i, j)] = acc / d
    logdet = 2.0 * sum(jnp.log(el[(i, i)]) for i in range(m))
    li = {}
    for i in range(m):
        li[(i, i)] = 1.0 / el[(i, i)]
        for j in range(i):
            acc = el[(i, j)] * li[(j, j)]
            for k in range(j + 1, i):
                acc = acc + el[(i, k)] * li[(k, j)]
            li[(i, j)] = -acc / el[(i, i)]
    inv = {}
    for a, b in _pairs(m):
        acc = li[(b, a)] * li[(b, b)]
        for k in range(b + 1, m):
            acc = acc + li[(k, a)] * li[(k, b)]
        inv[(a, b)] = acc
    return inv, logdet


def _spd_inverse_logdet(s):
    """Inverse and log-determinant of SPD matrices (..., M, M) (dense in, dense out)."""
    m = s.shape[-1]
    inv, logdet = _packed_inverse_logdet({(a, b): s[..., a, b] for a, b in _pairs(m)}, m)
    rows = [jnp.stack([inv[(min(a, b), max(a, b))] for b in range(m)], -1) for a in range(m)]
    return jnp.stack(rows, -2), logdet


# ========================================================== scoring kernels
class _Context(eqx.Module):
    """What a linearised criterion needs besides H̃, packed for :func:`_packed_quadratic`.

    x (S, n) compliances of the draws; cov (n, n) Σ; v_sig (K, S) packed
    D_s Σ D_s; v_q (K, S) packed Q_s of the criterion (A: D_s Σ Σ D_s; task:
    (D_s Σ D_s) H_tᵀ H_t (D_s Σ D_s)); w (n, S, n) with w[i, s, j] = x_si Σ_ij.
    """

    x: jnp.ndarray
    cov: jnp.ndarray
    v_sig: jnp.ndarray
    v_q: jnp.ndarray
    w: jnp.ndarray


def _context(kind: str, draws: np.ndarray, cov: np.ndarray, task_h=None) -> _Context:
    x = np.exp(-draws)
    sig_s = x[:, :, None] * cov[None] * x[:, None, :]
    if kind == "task":
        ht = np.asarray(task_h)
        q_s = sig_s @ (ht.T @ ht)[None] @ sig_s
    else:
        q_s = x[:, :, None] * (cov @ cov)[None] * x[:, None, :]
    w = np.transpose(x[:, :, None] * cov[None], (1, 0, 2))
    return _Context(x=jnp.asarray(x), cov=jnp.asarray(cov), v_sig=jnp.asarray(_pack(sig_s)), v_q=jnp.asarray(_pack(q_s)), w=jnp.asarray(w))


def _eval_h(kind: str, h, ctx: _Context):
    """Criterion of H̃ (X, M, n), averaged over the draws: (X,), or (n, X) for "reduction"."""
    m = h.shape[-2]
    n_s = ctx.v_sig.shape[1]
    if kind in ("A", "task"):  # one product for both quadratic forms
        k12 = _packed_quadratic(h, jnp.concatenate([ctx.v_sig, ctx.v_q], axis=1))
        k1, k2 = k12[:, :n_s], k12[:, n_s:]
    else:
        k1 = _packed_quadratic(h, ctx.v_sig)  # (P, S, X)
    pairs = _pairs(m)
    entries = {pq: k1[i] + (1.0 if pq[0] == pq[1] else 0.0) for i, pq in enumerate(pairs)}
    inv, logdet = _packed_inverse_logdet(entries, m)
    if kind == "D":
        return 0.5 * jnp.mean(logdet, axis=0)
    if kind in ("A", "task"):
        tr = sum((1.0 if a == b else 2.0) * inv[(a, b)] * k2[i] for i, (a, b) in enumerate(pairs))
        return jnp.mean(tr, axis=0)
    # worst / reduction: d_sj = diag(Σ G̃ᵀ S⁻¹ G̃ Σ)_j with B = G̃ Σ (up to sign)
    bm = jnp.einsum("xai,isj->asjx", h, ctx.w)  # (M, S, n, X)
    d = sum((1.0 if a == b else 2.0) * inv[(a, b)][:, None, :] * bm[a] * bm[b] for a, b in pairs)  # (S, n, X)
    if kind == "reduction":
        return jnp.mean(d, axis=0)
    var = jnp.diagonal(ctx.cov)
    per = jnp.max(var) - jnp.max(var[None, :, None] - d, axis=1)
    return jnp.mean(per, axis=0)


def _blocked(fn, q, batch_size: int):
    """Apply ``fn`` to blocks of ``batch_size`` candidates (``lax.map``), concatenated."""
    c = q.shape[0]
    b = max(1, min(int(batch_size), c))
    nb = -(-c // b)
    pad = nb * b - c
    qp = jnp.concatenate([q, jnp.broadcast_to(q[:1], (pad, q.shape[1]))]) if pad else q
    out = jax.lax.map(fn, qp.reshape(nb, b, q.shape[1]))
    return jax.tree_util.tree_map(lambda o: o.reshape((nb * b,) + o.shape[2:])[:c], out)


def _candidate_block(kind: str, robot, sensors, force, offset, ctx, qb):
    h = _whitened_design(robot, sensors, force, offset, qb)  # (B, L, M, n)
    b, l, m, n = h.shape
    out = _eval_h(kind, h.reshape(b * l, m, n), ctx)
    if kind == "reduction":
        return jnp.transpose(out.reshape(n, b, l), (1, 2, 0))  # (B, L, n)
    return out.reshape(b, l)


@eqx.filter_jit
def _linear_scores(kind: str, robot, sensors: tuple, force, offset, q, ctx: _Context, batch_size: int):
    return _blocked(lambda qb: _candidate_block(kind, robot, sensors, force, offset, ctx, qb), q, batch_size)


def _nmc_terms(h, x_outer, x_inner, noise):
    """Per-outer-sample terms of the nested MC EIG for H̃ (L, M, n): shape (L, N)."""
    mu_o = jnp.einsum("lai,ni->lna", h, x_outer)
    y = mu_o + noise[None]
    mu_i = jnp.einsum("lai,mi->lma", h, x_inner)
    d2 = jnp.sum(y**2, -1)[..., :, None] - 2.0 * jnp.einsum("lna,lma->lnm", y, mu_i) + jnp.sum(mu_i**2, -1)[..., None, :]
    log_marg = jax.scipy.special.logsumexp(-0.5 * d2, axis=-1) - jnp.log(x_inner.shape[0])
    return -0.5 * jnp.sum(noise**2, -1)[None] - log_marg


@eqx.filter_jit
def _eig_scores(robot, sensors: tuple, force, offset, q, x_outer, x_inner, noise, batch_size: int):
    def one(qc):
        t = _nmc_terms(_whitened_design(robot, sensors, force, offset, qc), x_outer, x_inner, noise)
        return jnp.mean(t, -1), jnp.std(t, -1) / jnp.sqrt(t.shape[-1])

    return _blocked(jax.vmap(one), q, batch_size)


# =========================================================== public criteria
def _prepare(draws, robot, sensors, q, loads, cov):
    n = robot.n_joints
    d = _draws(draws, n)
    sens, names = _sensor_tuple(sensors)
    qa = _candidates(q, n)
    force, offset = _load_arrays(robot, loads)
    c = posterior_covariance(d, cov)
    return d, sens, names, jnp.asarray(qa), force, offset, c


def _linear(kind, draws, robot, sensors, q, loads, cov, batch_size, task_h=None):
    d, sens, _, qa, force, offset, c = _prepare(draws, robot, sensors, q, loads, cov)
    ctx = _context(kind, d, c, task_h)
    return np.asarray(_linear_scores(kind, robot, sens, force, offset, qa, ctx, int(batch_size)))


def criterion_a(draws, robot, sensors, q, loads, *, cov=None, batch_size: int = 128):
    r"""A-optimality: expected reduction of Σ_j Var(log k_j), shape (C, L).

    .. math:: \overline{\operatorname{tr}\Sigma - \operatorname{tr}\Sigma'_s}
              = \frac1S \sum_s \operatorname{tr}\big(\Sigma \tilde G_s^T
              (I + \tilde G_s \Sigma \tilde G_s^T)^{-1} \tilde G_s \Sigma\big)

    (Woodbury form of Σ' = (Σ⁻¹ + Gᵀ R⁻¹ G)⁻¹; G_s = −H diag(exp(−θ_s)), H of
    seed 000 eq. 97). ``cov``: Σ (default: covariance of ``draws``).
    """
    return _linear("A", draws, robot, sensors, q, loads, cov, batch_size)


def criterion_d(draws, robot, sensors, q, loads, *, cov=None, batch_size: int = 128):
    r"""D-optimality / linearised EIG, shape (C, L) [nats].

    .. math:: \frac1S \sum_s \tfrac12 \log\det\big(I + R^{-1/2} G_s \Sigma G_s^T R^{-1/2}\big)

    the mutual information between θ and y of the linear-Gaussian model at draw s.
    """
    return _linear("D", draws, robot, sensors, q, loads, cov, batch_size)


def criterion_worst(draws, robot, sensors, q, loads, *, cov=None, batch_size: int = 128):
    r"""Worst-joint criterion: reduction of max_j Var(log k_j), shape (C, L).

    .. math:: \frac1S \sum_s \big(\max_j \Sigma_{jj} - \max_j \Sigma'_{s,jj}\big)
    """
    return _linear("worst", draws, robot, sensors, q, loads, cov, batch_size)


def _task_matrix(robot, task) -> np.ndarray:
    """H_t = J_v(q_t) diag(J(q_t)ᵀ w_t), (3, n): δp_task = H_t x (seed 000 eq. 64-69)."""
    if task is None:
        raise ConfigurationError("criterion 'task' needs a task (a [task] table in the rig: q and wrench)")
    qt = np.asarray(getattr(task, "q", None) if not isinstance(task, tuple) else task[0], dtype=np.float64)
    wt = np.asarray(getattr(task, "wrench", None) if not isinstance(task, tuple) else task[1], dtype=np.float64)
    if qt.shape != (robot.n_joints,) or wt.shape != (6,) or not (np.all(np.isfinite(qt)) and np.all(np.isfinite(wt))):
        raise ConfigurationError(f"argument 'task': needs q ({robot.n_joints},) and wrench (6,), finite")
    jac = np.asarray(jacobian_base(robot, qt))
    return jac[:3] * (jac.T @ wt)[None, :]


def criterion_task(draws, robot, sensors, q, loads, *, task=None, cov=None, batch_size: int = 128):
    r"""Task criterion (after Klimchik & Pashkevich), shape (C, L) [m²].

    Expected reduction of the predicted variance of the TCP deflection at the task
    pose q_t under the task wrench w_t, δp = H_t x with H_t = J_v diag(Jᵀ w_t)
    (seed 000 eq. 64-69), G_t = −H_t diag(x_s):

    .. math:: \frac1S \sum_s \operatorname{tr}\big(G_{t} \Sigma \tilde G_s^T
              (I + \tilde G_s \Sigma \tilde G_s^T)^{-1} \tilde G_s \Sigma G_{t}^T\big)

    ``task``: a :class:`stiffbayes.rig.Task` (or a (q, wrench) tuple).
    """
    return _linear("task", draws, robot, sensors, q, loads, cov, batch_size, task_h=_task_matrix(robot, task))


def criterion_eig(draws, robot, sensors, q, loads, *, n_outer: int = EIG_OUTER, n_inner: int = EIG_INNER, seed: int = 0, return_se: bool = False, batch_size: int = 16, cov=None):
    r"""Nested Monte-Carlo EIG of the nonlinear model, shape (C, L) [nats].

    .. math:: \widehat{\mathrm{EIG}} = \frac1N \sum_{n=1}^N \Big[\log p(y_n|\theta_n)
              - \log \frac1M \sum_{m=1}^M p(y_n|\theta_m)\Big], \quad
              y_n = H e^{-\theta_n} + \varepsilon_n

    θ_n (N = ``n_outer``) and θ_m (M = ``n_inner``) resampled from two disjoint
    parts of ``draws`` (split in proportion N : M; give many draws, e.g. all of a
    posterior's, not a subset of 64),
    ε ~ N(0, R); the same random numbers for every candidate (common random numbers,
    so differences between candidates are less noisy). Biased upwards by O(1/M). With
    ``return_se`` also returns the Monte-Carlo standard error (C, L). ``cov`` is
    accepted for the common signature and ignored.
    """
    n = robot.n_joints
    d = _draws(draws, n)
    sens, _ = _sensor_tuple(sensors)
    qa = jnp.asarray(_candidates(q, n))
    force, offset = _load_arrays(robot, loads)
    rng = np.random.default_rng(seed)
    m_rows = sum(s.n_components for s in sens)
    if d.shape[0] < 4:
        raise ConfigurationError(f"argument 'draws': the nested MC EIG needs at least 4 draws, got {d.shape[0]}")
    # disjoint outer and inner pools: an outer θ_n among its own inner samples would
    # inflate p(y_n) and bias the estimate down
    perm = rng.permutation(d.shape[0])
    n_o = max(2, min(d.shape[0] // 2, round(d.shape[0] * n_outer / (n_outer + n_inner))))
    pool_o, pool_i = d[perm[:n_o]], d[perm[n_o:]]
    x_outer = np.exp(-pool_o[rng.integers(0, pool_o.shape[0], size=int(n_outer))])
    x_inner = np.exp(-pool_i[rng.integers(0, pool_i.shape[0], size=int(n_inner))])
    noise = rng.standard_normal((int(n_outer), m_rows))
    mean, se = _eig_scores(robot, sens, force, offset, qa, jnp.asarray(x_outer), jnp.asarray(x_inner), jnp.asarray(noise), int(batch_size))
    return (np.asarray(mean), np.asarray(se)) if return_se else np.asarray(mean)


#: the criteria by name (same positional signature)
CRITERIA: dict[str, Callable] = {
    "A": criterion_a,
    "D": criterion_d,
    "eig": criterion_eig,
    "worst": criterion_worst,
    "task": criterion_task,
}


def get_criterion(name: str, *, rig=None, **context) -> Callable:
    """The criterion ``name`` with its context bound (``task`` from ``rig`` for "task")."""
    if name not in CRITERIA:
        raise ConfigurationError(f"argument 'criterion': must be one of {', '.join(CRITERIA)}, got {name!r}")
    if name == "task" and "task" not in context:
        context["task"] = None if rig is None else rig.task
    return functools.partial(CRITERIA[name], **context) if context else CRITERIA[name]


def variance_reduction(draws, robot, sensors, q, loads, *, cov=None, batch_size: int = 128) -> np.ndarray:
    r"""Expected reduction of each Var(log k_j), shape (C, L, n) (linearised, draw-averaged).

    .. math:: \frac1S \sum_s \operatorname{diag}\big(\Sigma \tilde G_s^T
              (I + \tilde G_s \Sigma \tilde G_s^T)^{-1} \tilde G_s \Sigma\big)

    Summed over j it is criterion A.
    """
    d, sens, _, qa, force, offset, c = _prepare(draws, robot, sensors, q, loads, cov)
    ctx = _context("A", d, c)
    return np.asarray(_linear_scores("reduction", robot, sens, force, offset, qa, ctx, int(batch_size)))


def linear_gaussian_eig(g, cov, r) -> np.ndarray:
    r"""Exact EIG of y = G θ + ε, θ ~ N(μ, Σ), ε ~ N(0, R): ½ log det(I + R^{-1/2} G Σ Gᵀ R^{-1/2}).

    ``g`` (..., M, n), ``cov`` (n, n), ``r`` (M, M) or (M,) variances. A test oracle.
    """
    g = np.asarray(g, dtype=np.float64)
    r = np.asarray(r, dtype=np.float64)
    r = np.diag(r) if r.ndim == 1 else r
    w = np.linalg.cholesky(np.linalg.inv(r)).T  # w^T w = R^-1
    gw = w @ g
    m = g.shape[-2]
    return 0.5 * np.linalg.slogdet(np.eye(m) + gw @ np.asarray(cov) @ np.swapaxes(gw, -1, -2))[1]


def nested_mc_eig(forward: Callable, theta_outer, theta_inner, noise) -> tuple[float, float]:
    r"""Nested Monte-Carlo EIG of y = forward(θ) + ε, ε ~ N(0, I) (whitened), and its MC error.

    .. math:: \widehat{\mathrm{EIG}} = \frac1N\sum_n \Big[-\tfrac12|\varepsilon_n|^2
              - \log\frac1M\sum_m e^{-\frac12|y_n - f(\theta_m)|^2}\Big]

    (the Gaussian constants cancel). ``forward`` maps θ (n,) to (M,);
    ``theta_outer`` (N, n), ``theta_inner`` (M, n) prior/posterior draws, ``noise``
    (N, M) standard normal. Returns (estimate, standard error over the outer samples).
    """
    theta_outer = jnp.asarray(theta_outer, dtype=jnp.float64)
    theta_inner = jnp.asarray(theta_inner, dtype=jnp.float64)
    noise = jnp.asarray(noise, dtype=jnp.float64)
    mu_o = jax.vmap(forward)(theta_outer)
    mu_i = jax.vmap(forward)(theta_inner)
    y = mu_o + noise
    d2 = jnp.sum((y[:, None, :] - mu_i[None, :, :]) ** 2, -1)
    log_marg = jax.scipy.special.logsumexp(-0.5 * d2, axis=1) - jnp.log(theta_inner.shape[0])
    t = -0.5 * jnp.sum(noise**2, -1) - log_marg
    return float(jnp.mean(t)), float(jnp.std(t) / jnp.sqrt(t.shape[0]))


# ================================================================ candidates
def _bucket(n: int) -> int:
    return max(1024, 1 << (int(n) - 1).bit_length())


def candidate_poses(robot, envelope, n: int, *, seed: int = 0, max_tries: int | None = None) -> np.ndarray:
    """``n`` joint configurations drawn uniformly inside the limits that pass the envelope.

    Draws fixed-size batches (so that :func:`stiffbayes.safety.pose_ok` compiles
    once), keeps the poses ``pose_ok`` accepts, and tops up until ``n`` have passed.

    Parameters
    ----------
    robot : Robot
    envelope : stiffbayes.safety.Envelope
    n : number of candidates wanted (>= 1)
    seed : seed of the NumPy generator
    max_tries : give up after this many drawn poses (default max(100 n, 10^5))

    Returns
    -------
    (n, n_joints) array [rad], every row accepted by ``pose_ok``.

    Raises
    ------
    SafetyError
        Fewer than ``n`` poses passed within ``max_tries``; the message gives the
        acceptance rate and the checks that refused most.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ConfigurationError(f"argument 'n': number of candidates must be a positive integer, got {n!r}")
    n = int(n)
    max_tries = max(100 * n, 100_000) if max_tries is None else int(max_tries)
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(robot.lower), np.asarray(robot.upper)
    batch = _bucket(n)
    kept, total, tried = [], 0, 0
    reasons = np.zeros(32, dtype=np.int64)
    while total < n and tried < max_tries:
        q = rng.uniform(lo, hi, size=(batch, robot.n_joints))
        mask, codes = pose_ok(robot, envelope, q)
        mask, codes = np.asarray(mask), np.asarray(codes)
        kept.append(q[mask])
        total += int(mask.sum())
        tried += batch
        for bit in range(5):
            reasons[bit] += int(np.sum((codes >> bit) & 1))
    if total < n:
        worst = [describe_reasons(1 << b)[0] for b in np.argsort(-reasons)[:2] if reasons[b] > 0]
        raise SafetyError(
            f"candidate_poses: only {total} of {tried} random poses pass the safety envelope, {n} needed "
            f"(refused mostly by: {', '.join(worst) or 'none'}); widen the envelope or ask for fewer candidates"
        )
    return np.concatenate(kept)[:n]


# ==================================================================== results
@dataclasses.dataclass(frozen=True, eq=False)
class Proposal:
    """The next experiment (what :func:`next_experiment` returns).

    Attributes
    ----------
    q : (n,) joint configuration [rad] (passes the safety envelope)
    load : the load case to apply
    load_index : its index in the rig's loads
    load_name : its name in the rig
    score : criterion value (higher = better; units of the criterion)
    criterion : "A" | "D" | "eig" | "worst" | "task"
    why : a short text: which joints it informs most, and what the rig cannot excite
    variance_before : (n,) current Var(log k_j) (from the draws)
    variance_reduction : (n,) expected reduction of each Var(log k_j) (linearised)
    refined : whether gradient refinement improved on the best random candidate
    n_candidates : number of (pose) candidates scored
    unexcitable : joint indices (0-based) this rig cannot excite at all
    """

    q: np.ndarray
    load: object
    load_index: int
    load_name: str
    score: float
    criterion: str
    why: str
    variance_before: np.ndarray
    variance_reduction: np.ndarray
    refined: bool
    n_candidates: int
    unexcitable: tuple

    def to_dict(self) -> dict:
        """A JSON-ready dict (q in rad and deg)."""
        from .loads import load_to_dict

        return {
            "q_rad": [float(v) for v in self.q],
            "q_deg": [float(v) for v in np.rad2deg(self.q)],
            "load_index": int(self.load_index),
            "load_name": self.load_name,
            "load": load_to_dict(self.load),
            "score": float(self.score),
            "criterion": self.criterion,
            "why": self.why,
            "variance_before": [float(v) for v in self.variance_before],
            "variance_reduction": [float(v) for v in self.variance_reduction],
            "refined": bool(self.refined),
            "n_candidates": int(self.n_candidates),
            "unexcitable_joints": [int(j) + 1 for j in self.unexcitable],  # 1-based joint numbers
        }


@dataclasses.dataclass(frozen=True, eq=False)
class OfflineDesign:
    """A batch design fixed in advance (what :func:`offline_design` returns).

    Attributes
    ----------
    q : (N, n) joint configurations [rad]
    load_indices : (N,) indices into the rig's loads
    loads : tuple of the N loads
    log_det : log det of the final information matrix (prior precision included)
    log_det_greedy : the same after the greedy phase, before exchanges
    n_exchanges : number of exchange moves that improved the design
    """

    q: np.ndarray
    load_indices: np.ndarray
    loads: tuple
    log_det: float
    log_det_greedy: float
    n_exchanges: int


# ================================================================= refinement
def _refine_solver():
    """The optimistix minimiser of :func:`refine` (BFGS with a backtracking line search)."""
    return optx.BFGS(rtol=1e-8, atol=1e-8)


@eqx.filter_jit
def _refine_kernel(kind: str, robot, sensors: tuple, force, offset, ctx: _Context, q0, load_idx, lo, hi, max_steps: int):
    def score(qc, l):
        h = _whitened_design(robot, sensors, force[l][None], offset[l][None], qc)  # (1, M, n)
        return _eval_h(kind, h, ctx)[0]

    def one(q_start, l, lo_c, hi_c):
        width = hi_c - lo_c
        p0 = jnp.clip((q_start - lo_c) / width, 1e-6, 1 - 1e-6)
        u0 = jnp.log(p0) - jnp.log1p(-p0)
        scale = jnp.abs(score(q_start, l)) + 1e-300

        def objective(u, _):
            return -score(lo_c + width * jax.nn.sigmoid(u), l) / scale

        sol = optx.minimise(objective, _refine_solver(), u0, max_steps=max_steps, throw=False)
        return lo_c + width * jax.nn.sigmoid(sol.value)

    return jax.vmap(one)(q0, load_idx, lo, hi)


def refine_candidates(kind: str, draws, robot, sensors, q0, loads, load_index, envelope, *, cov=None, task=None, radius: float = 0.3, max_steps: int = 40):
    r"""Gradient refinement of candidates (C, n) each with its load (C,), through the kinematics.

    Maximises the linearised criterion ``kind`` (``"eig"`` is refined through its
    linearisation ``"D"``) over q in the box [max(lower + margin, q0 − radius),
    min(upper − margin, q0 + radius)], reparametrised q = lo + (hi − lo) sigmoid(u)
    so that every iterate stays inside the joint limits; optimistix BFGS on
    −score / |score(q0)|. Every refined pose is re-checked with ``pose_ok``; one that
    fails the envelope is replaced by its starting pose.

    Returns
    -------
    q : (C, n) refined poses (or the starting ones), ok : (C,) bool — True where the
    refined pose passed the envelope.
    """
    lin_kind = "D" if kind == "eig" else kind
    if lin_kind not in _LINEAR_KINDS:
        raise ConfigurationError(f"argument 'criterion': must be one of {', '.join(CRITERIA)}, got {kind!r}")
    n = robot.n_joints
    d = _draws(draws, n)
    sens, _ = _sensor_tuple(sensors)
    q0 = _candidates(q0, n)
    force, offset = _load_arrays(robot, loads)
    c = posterior_covariance(d, cov)
    ctx = _context(lin_kind, d, c, _task_matrix(robot, task) if lin_kind == "task" else None)
    margin = float(envelope.joint_margin) + 1e-9
    lo = np.maximum(np.asarray(robot.lower) + margin, q0 - radius)
    hi = np.minimum(np.asarray(robot.upper) - margin, q0 + radius)
    lo, hi = np.minimum(lo, q0), np.maximum(hi, q0)
    hi = np.maximum(hi, lo + 1e-9)
    li = jnp.asarray(np.asarray(load_index, dtype=np.int32).reshape(-1))
    q_ref = np.asarray(_refine_kernel(lin_kind, robot, sens, force, offset, ctx, jnp.asarray(q0), li, jnp.asarray(lo), jnp.asarray(hi), int(max_steps)))
    ok = np.all(np.isfinite(q_ref), axis=1)
    q_ref = np.where(ok[:, None], q_ref, q0)
    mask, _ = pose_ok(robot, envelope, q_ref)
    ok &= np.asarray(mask)
    return np.where(ok[:, None], q_ref, q0), ok


#: the public name of :func:`refine_candidates`
refine = refine_candidates


# ============================================================ next experiment
def _why(kind, score, var_before, red, unexcitable, load_name) -> str:
    """One line: the score, the (up to 3) joints whose Var(log k) shrinks most, the blind ones."""
    frac = np.where(var_before > 0, red / np.where(var_before > 0, var_before, 1.0), 0.0)
    order = [int(j) for j in np.argsort(-red) if red[j] > 0.01 * max(float(red.max()), 1e-300)][:3]
    units = {"A": "", "D": " nats", "eig": " nats", "worst": "", "task": " m^2"}[kind]
    parts = [f"criterion {kind} = {score:.4g}{units} with load {load_name!r}"]
    if order:
        parts.append("informs most " + ", ".join(f"joint {j + 1} (Var(log k) {var_before[j]:.3g} -> {var_before[j] - red[j]:.3g}, -{100 * frac[j]:.0f}%)" for j in order))
    else:
        parts.append("informs no joint noticeably")
    if unexcitable:
        parts.append("the rig cannot excite joint(s) " + ", ".join(str(j + 1) for j in unexcitable) + " at all (their variance stays the prior's)")
    return "; ".join(parts)


@functools.lru_cache(maxsize=16)
def _unexcitable_cached(rig, n_samples: int, seed: int, rtol: float) -> tuple:
    q = candidate_poses(rig.robot, rig.envelope, n_samples, seed=seed)
    h = design_matrices(rig.robot, rig.sensors, q, list(rig.loads), whiten=False)  # (C, L, M, n)
    n = rig.robot.n_joints
    total = np.zeros(n)
    row = 0
    for sensor in _sensor_tuple(rig.sensors)[0]:  # the rule of sensors.blind_joints
        block = h[:, :, row : row + sensor.n_components, :].reshape(-1, n)
        row += sensor.n_components
        col = np.linalg.norm(block, axis=0)
        if col.max() > 0:
            total += (col / col.max()) ** 2
    return tuple(int(j) for j in np.flatnonzero(np.sqrt(total) <= rtol))


def unexcitable_joints(rig, *, n_samples: int = 256, seed: int = 0, rtol: float = 1e-9) -> tuple:
    """Joints (0-based) that no load and no sensor of the rig can excite, at any safe pose.

    Stacks the design matrices H of every load at ``n_samples`` safe poses
    (:func:`candidate_poses`) and applies the rule of
    :func:`stiffbayes.sensors.blind_joints` (each sensor's block scaled by its largest
    column norm; joint j is blind when its scaled column norm is <= ``rtol``), e.g.
    UR5 joint 1 (index 0) when the rig only hangs masses (a vertical force has no
    moment about the vertical axis of joint 1). Their stiffness cannot be identified
    with this rig; the design reports them (:attr:`Proposal.unexcitable`, ``why``).
    Cached per rig.
    """
    return _unexcitable_cached(rig, int(n_samples), int(seed), float(rtol))


def next_experiment(
    posterior_or_draws,
    rig,
    *,
    criterion: str = "A",
    n_candidates: int = 2000,
    n_draws: int = 64,
    seed: int = 0,
    refine: bool = True,
    n_refine: int = 4,
    candidates=None,
    batch_size: int = 128,
    eig_samples: tuple = (EIG_OUTER, EIG_INNER),
) -> Proposal:
    """Propose the next (pose, load) for a rig given the current posterior.

    Parameters
    ----------
    posterior_or_draws : a Posterior (``log_k_draws()``) or an (S, n) array of log-k draws
    rig : stiffbayes.rig.Rig
    criterion : "A" | "D" | "eig" | "worst" | "task" (module docstring)
    n_candidates : number of random safe poses (each crossed with every load)
    n_draws : draws the linearised criteria average over (a random subset; Σ uses all)
    seed : seed of the candidates and of the draw subset
    refine : polish the best ``n_refine`` (pose, load) pairs by gradient (:func:`refine`)
    candidates : (C, n) poses to use instead of random ones (those failing the
        envelope are dropped)
    eig_samples : (outer, inner) sizes of the nested MC of criterion "eig"

    Returns
    -------
    Proposal — every proposed pose passes :func:`stiffbayes.safety.pose_ok`.
    """
    robot = rig.robot
    n = robot.n_joints
    if criterion not in CRITERIA:
        raise ConfigurationError(f"argument 'criterion': must be one of {', '.join(CRITERIA)}, got {criterion!r}")
    draws = _draws(posterior_or_draws, n, "posterior_or_draws")
    cov = posterior_covariance(draws) if draws.shape[0] > 1 else None
    if cov is None:
        raise ConfigurationError("argument 'posterior_or_draws': needs at least two draws (a covariance)")
    rng = np.random.default_rng(seed)
    sub = draws if draws.shape[0] <= n_draws else draws[rng.choice(draws.shape[0], int(n_draws), replace=False)]
    if candidates is None:
        q = candidate_poses(robot, rig.envelope, int(n_candidates), seed=seed)
    else:
        q = _candidates(candidates, n)
        mask, _ = pose_ok(robot, rig.envelope, q)
        q = q[np.asarray(mask)]
        if q.shape[0] == 0:
            raise SafetyError("argument 'candidates': no candidate pose passes the safety envelope")
    loads = list(rig.loads)
    task = rig.task
    if criterion == "task":
        _task_matrix(robot, task)  # refuse early without a task
    if criterion == "eig":
        scores = criterion_eig(draws, robot, rig.sensors, q, loads, n_outer=eig_samples[0], n_inner=eig_samples[1], seed=seed)
    else:
        scores = _linear(criterion, sub, robot, rig.sensors, q, loads, cov, batch_size, _task_matrix(robot, task) if criterion == "task" else None)
    flat = np.argsort(-scores, axis=None)
    best_c, best_l = np.unravel_index(flat[0], scores.shape)
    q_best, l_best, s_best, refined = q[best_c], int(best_l), float(scores[best_c, best_l]), False
    if refine and n_refine > 0:
        top = flat[: int(n_refine)]
        tc, tl = np.unravel_index(top, scores.shape)
        q_ref, ok = refine_candidates(criterion, sub, robot, rig.sensors, q[tc], loads, tl, rig.envelope, cov=cov, task=task)
        if np.any(ok):
            idx = np.flatnonzero(ok)
            for i in idx:  # a few (≤ n_refine) re-scorings with the true criterion
                qi, li = q_ref[i][None], [loads[int(tl[i])]]
                if criterion == "eig":
                    s = float(criterion_eig(draws, robot, rig.sensors, qi, li, n_outer=eig_samples[0], n_inner=eig_samples[1], seed=seed)[0, 0])
                else:
                    s = float(_linear(criterion, sub, robot, rig.sensors, qi, li, cov, 1, _task_matrix(robot, task) if criterion == "task" else None)[0, 0])
                if s > s_best:
                    q_best, l_best, s_best, refined = q_ref[i], int(tl[i]), s, True
    mask, codes = pose_ok(robot, rig.envelope, q_best[None])
    if not bool(np.asarray(mask)[0]):  # pragma: no cover - candidates and refined poses are checked
        raise SafetyError(f"next_experiment: the proposed pose fails the envelope ({describe_reasons(int(np.asarray(codes)[0]))})")
    red = variance_reduction(sub, robot, rig.sensors, q_best[None], [loads[l_best]], cov=cov)[0, 0]
    unexc = unexcitable_joints(rig)
    var_before = np.diag(cov).copy()
    name = rig.load_names[l_best]
    return Proposal(
        q=np.asarray(q_best, dtype=np.float64),
        load=loads[l_best],
        load_index=l_best,
        load_name=name,
        score=s_best,
        criterion=criterion,
        why=_why(criterion, s_best, var_before, red, unexc, name),
        variance_before=var_before,
        variance_reduction=red,
        refined=refined,
        n_candidates=int(q.shape[0]),
        unexcitable=unexc,
    )


# ============================================================ offline design
def _prior_moments(robot, prior) -> tuple[np.ndarray, np.ndarray]:
    n = robot.n_joints
    if prior is None:
        from .priors import default_prior

        prior = default_prior(robot)
    if hasattr(prior, "log_k_mean") and hasattr(prior, "log_k_sd"):
        mean, sd = np.asarray(prior.log_k_mean, dtype=np.float64), np.asarray(prior.log_k_sd, dtype=np.float64)
        cov = np.diag(np.broadcast_to(sd, (n,)) ** 2)
    elif isinstance(prior, tuple) and len(prior) == 2:
        mean = np.asarray(prior[0], dtype=np.float64)
        sd = np.asarray(prior[1], dtype=np.float64)
        cov = sd if sd.ndim == 2 else np.diag(np.broadcast_to(sd, (n,)) ** 2)
    else:
        d = _draws(prior, n, "prior")
        mean, cov = d.mean(axis=0), posterior_covariance(d)
    if mean.shape != (n,) or cov.shape != (n, n) or not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise ConfigurationError(f"argument 'prior': expected {n} log-k means and sds (or a Prior, or (S, {n}) draws)")
    return mean, cov


def offline_design(robot, rig, n: int, prior=None, *, n_candidates: int = 2000, seed: int = 0, exchange: bool = True, max_passes: int = 10) -> OfflineDesign:
    r"""The classical batch D-optimal design at the prior mean (greedy, then exchange).

    With G_c = −R^{-1/2} H_c diag(exp(−θ₀)) linearised at the prior mean θ₀ (seed 000
    eq. 97) and the information matrix of a design ξ

    .. math:: M(\xi) = \Sigma_0^{-1} + \sum_{c \in \xi} G_c^T G_c

    (the prior precision Σ₀⁻¹ keeps it regular when a joint is not excited: Bayesian
    D-optimality), the greedy phase adds the (pose, load) pair that most increases
    log det M, N times (repeats allowed); the exchange phase (Fedorov) then replaces
    any point by a better candidate while log det M increases.

    Parameters
    ----------
    robot : Robot (the rig's robot unless you want another model of it)
    rig : stiffbayes.rig.Rig — sensors, loads and envelope
    n : number of experiments N
    prior : a stiffbayes.priors.Prior, (mean, sd) of log k, (S, n) draws, or None
        (the robot's default prior)
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ConfigurationError(f"argument 'n': number of experiments must be a positive integer, got {n!r}")
    mean, cov0 = _prior_moments(robot, prior)
    q = candidate_poses(robot, rig.envelope, int(n_candidates), seed=seed)
    h = design_matrices(robot, rig.sensors, q, list(rig.loads))  # (C, L, M, nj) whitened
    g = h * np.exp(-mean)[None, None, None, :]
    c_count, l_count = g.shape[:2]
    g = g.reshape(c_count * l_count, g.shape[2], g.shape[3])
    info = np.einsum("kai,kaj->kij", g, g)  # G^T G per candidate
    m0 = np.linalg.inv(cov0)
    chosen: list[int] = []
    m = m0.copy()
    for _ in range(int(n)):
        ld = np.linalg.slogdet(m[None] + info)[1]
        k = int(np.argmax(ld))
        chosen.append(k)
        m = m + info[k]
    ld_greedy = float(np.linalg.slogdet(m)[1])
    swaps = 0
    if exchange:
        for _ in range(int(max_passes)):
            improved = False
            for i in range(len(chosen)):
                m_minus = m - info[chosen[i]]
                ld = np.linalg.slogdet(m_minus[None] + info)[1]
                k = int(np.argmax(ld))
                if ld[k] > np.linalg.slogdet(m)[1] + 1e-10:
                    chosen[i] = k
                    m = m_minus + info[k]
                    swaps += 1
                    improved = True
            if not improved:
                break
    chosen_arr = np.asarray(chosen)
    ci, li = np.divmod(chosen_arr, l_count)
    return OfflineDesign(
        q=q[ci],
        load_indices=li.astype(np.int64),
        loads=tuple(rig.loads[int(l)] for l in li),
        log_det=float(np.linalg.slogdet(m)[1]),
        log_det_greedy=ld_greedy,
        n_exchanges=swaps,
    )

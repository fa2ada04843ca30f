r"""Design criteria: how much a (pose, load) experiment would teach (DESIGN §9).

Every criterion has the positional signature of :mod:`stiffbayes.design.proposals`::

    criterion(draws, robot, sensors, q, loads, **context) -> scores   # (C, L), higher = better

The linear model
----------------
For one experiment the differential readings of all sensors, stacked (M rows), are
y = H x + ε with x = 1/k = exp(−θ), H = S(q) diag(J(q)ᵀ w(q)) (seed 000 eq. 96-98,
:func:`stiffbayes.mechanics.sensors.design_matrix`) and ε ~ N(0, R), R = diag(σ²). Linearised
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
- ``worst_rel``: the stopping rule's own quantity, smoothed: the reduction of
  φ(Σ) = (1/β) log(1 + Σ_j (σ_j / s)^β), σ_j = sqrt(Σ_jj), s the sd of log k at which
  the rule's relative half-width is met (asinh(target)/z, 0.0509 for ±10 % at 95 %;
  :func:`target_log_sd`), β = 8: a log-sum-exp of the joints'
  widths against the target, ≈ max_j log(σ_j/s) while a joint is wide, → 0 once all
  meet it, so it spends experiments on the joint that blocks the stop.
- ``eig``: nested Monte-Carlo expected information gain of the *nonlinear* model
  y = H exp(−θ) + ε (the reference the others are checked against; Ryan 2003):
  EIG ≈ (1/N) Σ_n [log p(y_n|θ_n) − log (1/M) Σ_m p(y_n|θ_m)] with N outer and M
  inner draws (defaults 256 and 512) and y_n simulated from θ_n.
- ``task`` (after Klimchik & Pashkevich): reduction of the predicted variance of the
  TCP deflection δp = J_v K⁻¹ Jᵀ w_t at the user's task pose q_t and wrench w_t;
  with H_t = J_v(q_t) diag(J(q_t)ᵀ w_t), G_t = −H_t diag(x_s):
  tr(G_t Σ G_tᵀ) − tr(G_t Σ' G_tᵀ) = tr(S_s⁻¹ G̃ Σ G_tᵀ G_t Σ G̃ᵀ)  [m²].

Nuisance marginalised (issue 12): a load whose true size differs from its nominal
one by a per-application factor (1 + ε), ε ~ N(0, s_L²) (the ``loads`` nuisance of
:mod:`stiffbayes.inference.models`, or a measured load's relative uncertainty), makes
the reading y = (1 + ε) H x + noise. The new experiment's ε is a nuisance parameter of
its own; augmenting θ with it, G_aug = [G_s, μ_s] (μ_s = H x_s, the predicted
reading), Σ_aug = diag(Σ, s_L²), and taking the criterion on the stiffness block of
the updated covariance gives the same formulas with

.. math:: S_s = I + \tilde G_s \Sigma \tilde G_s^T + s_L^2\, \tilde\mu_s \tilde\mu_s^T,
          \qquad \tilde\mu_s = R^{-1/2} H x_s

(the stiffness block of the Woodbury update), and for ``D`` the mutual information
of y and θ with ε integrated out: ½ log det S_s − ½ log(1 + s_L² |μ̃_s|²).
``load_sd`` = s_L (default 0: the nominal loads are exact, today's criteria).

Fixture geometry marginalised (issue 12): the hand-measured sensor geometry δg (tool
offsets, wire anchors, dial axes; p parameters, :func:`stiffbayes.mechanics.sensor_geometry.geometry_size`)
is shared by every experiment, so the posterior correlates it with θ. Given the joint
covariance Σ_φ of φ = (θ, δg) as ``cov`` ((n + p)², :func:`joint_covariance` of a fit
with the ``fixture`` term), the new reading is linearised in φ,
G_s = [−H̃ D_s, ∂(H̃ x_s)/∂g], and every criterion is taken on the θ block of the
updated joint covariance (D: the mutual information of y and θ with δg integrated
out); :func:`_eval_h`'s packed algebra becomes a dense M × (n + p) one
(:func:`_eval_joint`), ∂S̃/∂g by forward-mode differentiation of the kinematics.

The hd model (issue 12): with ``hd`` (S, 4, n), each draw's curve parameters (log K1/K2,
log K3/K2, log T1, log T2 per joint, aligned with ``draws``) and ``cov`` the joint Σ of
(θ, hd parameters[, δg]), the readings are the hd model's,
y = S̃(q) [φ(τ_g(q) + Jᵀw) − φ(τ_g(q))] (the gravity preload of each pose included;
:mod:`stiffbayes.inference.models`), linearised in all parameters at each draw. A and D
are taken on the slopes block (log K2, log K1/K2, log K3/K2), the breakpoints
marginalised: a load then counts by where its torque window lies on the curve, so that
the rig's loads and poses are chosen to separate the slopes; worst and worst_rel stay on
log K2 (the reported stiffness, the stopping rule's). ``task`` is of the vjm model only.

All linearised criteria reduce to traces and log-determinants of M×M matrices
G̃ Q_s G̃ᵀ = H̃ (D_s Q D_s) H̃ᵀ, so H̃ = R^{-1/2} H is computed once per candidate
(the Jacobians do not depend on the draws; draws only scale its columns) and the
work is batched over candidates (``lax.map`` over blocks, vmapped inside) × draws,
with a closed-form (unrolled) Cholesky of the small M×M systems.
"""

from __future__ import annotations

import functools
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from stiffbayes._buckets import bucket, pad_rows
from stiffbayes._traces import traced
from stiffbayes._validate import device_array, is_traced
from stiffbayes.design import _algebra
from stiffbayes.design.marginal import (
    HD_SLOPES,
    WORST_REL_BETA,  # noqa: F401  (the criteria's constant, here as before)
    _eval_joint,
    _from_reduction,
    _hd_draws,
    _is_hd,
    _joint_columns,
    _moved,
    joint_covariance,
    posterior_covariance,
)
from stiffbayes.kinematics._native import TARGET as _NATIVE_TARGET
from stiffbayes.kinematics._native import available as _native_available
from stiffbayes.errors import ConfigurationError
from stiffbayes.kinematics.chain import fk, jacobian_base
from stiffbayes.inference.models import HD_SITES
from stiffbayes.mechanics.elastostatics import gravity_torques
from stiffbayes.mechanics.loads import force_and_offset
from stiffbayes.mechanics.sensor_geometry import geometry_size
from stiffbayes.mechanics.sensors import Sensor, sensor_jacobian

__all__ = [
    "CRITERIA",
    "EIG_OUTER",
    "EIG_INNER",
    "design_matrices",
    "posterior_covariance",
    "joint_covariance",
    "criterion_a",
    "criterion_d",
    "criterion_worst",
    "criterion_worst_rel",
    "target_log_sd",
    "criterion_eig",
    "criterion_task",
    "get_criterion",
    "variance_reduction",
    "nested_mc_eig",
    "linear_gaussian_eig",
]

_LINEAR_KINDS = ("A", "D", "worst", "worst_rel", "task")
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
    if is_traced(fs, rs):
        return jnp.stack([jnp.asarray(f, dtype=jnp.float64) for f in fs]), jnp.stack([jnp.asarray(r, dtype=jnp.float64) for r in rs])
    # concrete loads: stacked by NumPy (eager jnp.stack compiles a program per count)
    return (device_array(np.stack([np.asarray(f, dtype=np.float64) for f in fs])),
            device_array(np.stack([np.asarray(r, dtype=np.float64) for r in rs])))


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


# ============================================================== linear model
def _design_parts(robot, sensors: tuple, force, offset, q):
    """S̃ = R^{-1/2} S(q) (..., M, n), the sensors' whitened Jacobians, and τ = Jᵀw (..., L, n) of every load."""
    t = fk(robot, q)
    jac = jacobian_base(robot, q)
    r_base = jnp.einsum("...ij,lj->...li", t[..., :3, :3], offset)  # (..., L, 3)
    f = jnp.broadcast_to(force, r_base.shape)
    w = jnp.concatenate([f, jnp.cross(r_base, f)], axis=-1)  # (..., L, 6), loads.wrench_base
    tau = jnp.einsum("...kn,...lk->...ln", jac, w)  # J^T w (seed 000 eq. 64)
    s = jnp.concatenate([sensor_jacobian(robot, sen, q) / sen.sigma for sen in sensors], axis=-2)  # (..., M, n)
    return s, tau


def _whitened_design(robot, sensors: tuple, force, offset, q):
    """H̃ = R^{-1/2} H = S̃ diag(τ) for every load, shape (..., L, M, n); q (..., n)."""
    s, tau = _design_parts(robot, sensors, force, offset, q)
    return s[..., None, :, :] * tau[..., :, None, :]


def design_matrices(robot, sensors, q, loads, *, whiten: bool = True):
    r"""Stacked design matrices of every (candidate, load), shape (C, L, M, n).

    .. math:: H_{cl} = \begin{bmatrix} S_1(q_c) \\ \vdots \end{bmatrix}
              \mathrm{diag}\big(J(q_c)^T w_l(q_c)\big)

    (seed 000 eq. 96-98 for each sensor, :func:`stiffbayes.mechanics.sensors.design_matrix`),
    rows of sensor k divided by σ_k when ``whiten`` (R^{-1/2} H).
    """
    sens, _ = _sensor_tuple(sensors)
    qa = _candidates(q, robot.n_joints)
    force, offset = _load_arrays(robot, loads)
    h = _whitened_design_jit(robot, sens, force, offset, _padded(qa))[: qa.shape[0]]
    if not whiten:
        sig = jnp.concatenate([jnp.full((s.n_components,), s.sigma) for s in sens])
        h = h * sig[:, None]
    return np.asarray(h)


# a traced program: a warm process loads it from disk instead of tracing the kinematics (stiffbayes._traces)
_whitened_design_jit = traced("whitened-design", _whitened_design, custom_calls=(_NATIVE_TARGET,), prepare=_native_available)


# small dense algebra (stiffbayes.design._algebra)
_pairs, _pack, _packed_quadratic = _algebra.pairs, _algebra.pack, _algebra.packed_quadratic
_packed_inverse_logdet, _spd_inverse_logdet = _algebra.packed_inverse_logdet, _algebra.spd_inverse_logdet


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
    t2: jnp.ndarray  # (n,) target variances s_j² of criterion "worst_rel"
    load_var: jnp.ndarray  # () s_L², variance of the new experiment's load factor (0: nominal loads exact)
    cov_aug: jnp.ndarray  # (P, P) joint Σ of (θ, ν): ν the hd curve's parameters then δg (P = n: neither)
    cond: jnp.ndarray  # (P − b, P − b) Σ_{ν|β} = Σ_νν − Σ_νβ Σ_ββ⁻¹ Σ_βν, β the criterion's block of b (module docstring)
    task_h: jnp.ndarray  # (3, n) H_t of criterion "task" (zeros otherwise)
    hd: jnp.ndarray  # (S, 4, n) the draws' hd parameters (log K1/K2, log K3/K2, log T1, log T2), or (0,): the vjm model


def _context(kind: str, draws: np.ndarray, cov: np.ndarray, task_h=None, target_sd=None, load_sd: float = 0.0, hd=None) -> _Context:
    """The criterion's context; ``cov`` is Σ of θ (n, n) or the joint Σ of (θ, ν) (module docstring); ``hd`` (S, 4, n)."""
    n = draws.shape[1]
    cov_aug = np.asarray(cov, dtype=np.float64)
    cov = cov_aug[:n, :n]
    x = np.exp(-draws)
    sig_s = x[:, :, None] * cov[None] * x[:, None, :]
    ht = np.zeros((3, n)) if task_h is None else np.asarray(task_h, dtype=np.float64)
    if kind == "task":
        q_s = sig_s @ (ht.T @ ht)[None] @ sig_s
    else:
        q_s = x[:, :, None] * (cov @ cov)[None] * x[:, None, :]
    w = np.transpose(x[:, :, None] * cov[None], (1, 0, 2))
    if target_sd is None:
        target_sd = target_log_sd(0.10)
    t2 = np.broadcast_to(np.asarray(target_sd, dtype=np.float64), (cov.shape[0],)) ** 2
    ls = float(load_sd)
    if not (np.isfinite(ls) and ls >= 0.0):
        raise ConfigurationError(f"argument 'load_sd': must be a number >= 0 (sd of the load factor), got {load_sd!r}")
    nb = n * (HD_SLOPES if hd is not None and kind in ("A", "D") else 1)  # the block the criterion is taken on
    cgt = cov_aug[nb:, :nb]
    cond = cov_aug[nb:, nb:] - cgt @ np.linalg.pinv(cov_aug[:nb, :nb]) @ cgt.T
    cond = 0.5 * (cond + cond.T)
    w_, v_ = np.linalg.eigh(cond) if cond.size else (np.zeros(0), np.zeros((0, 0)))
    cond = (v_ * np.maximum(w_, 0.0)) @ v_.T  # PSD (round-off of a nearly degenerate Σ)
    return _Context(x=device_array(x), cov=device_array(cov), v_sig=device_array(_pack(sig_s)), v_q=device_array(_pack(q_s)),
                    w=device_array(w), t2=device_array(t2), load_var=device_array(ls * ls), cov_aug=device_array(cov_aug),
                    cond=device_array(cond), task_h=device_array(ht), hd=device_array(np.zeros(0) if hd is None else hd))


def _n_fixture(ctx: _Context) -> int:
    """p, the fixture parameters marginalised (static: a shape)."""
    n = ctx.cov.shape[0]
    return ctx.cov_aug.shape[0] - n * (1 + len(HD_SITES) * _is_hd(ctx))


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
    mu = jnp.einsum("xai,si->asx", h, ctx.x)  # (M, S, X) whitened predicted readings μ̃_s = R^{-1/2} H x_s
    entries = {pq: k1[i] + (1.0 if pq[0] == pq[1] else 0.0) + ctx.load_var * mu[pq[0]] * mu[pq[1]] for i, pq in enumerate(pairs)}
    inv, logdet = _packed_inverse_logdet(entries, m)
    if kind == "D":  # I(y; θ) with the load factor integrated out
        return 0.5 * jnp.mean(logdet - jnp.log1p(ctx.load_var * jnp.sum(mu * mu, axis=0)), axis=0)
    if kind in ("A", "task"):
        tr = sum((1.0 if a == b else 2.0) * inv[(a, b)] * k2[i] for i, (a, b) in enumerate(pairs))
        return jnp.mean(tr, axis=0)
    # worst / reduction: d_sj = diag(Σ G̃ᵀ S⁻¹ G̃ Σ)_j with B = G̃ Σ (up to sign)
    bm = jnp.einsum("xai,isj->asjx", h, ctx.w)  # (M, S, n, X)
    d = sum((1.0 if a == b else 2.0) * inv[(a, b)][:, None, :] * bm[a] * bm[b] for a, b in pairs)  # (S, n, X)
    return _from_reduction(kind, d, ctx)


def _scores_at(kind: str, robot, sensors: tuple, force, offset, q, ctx: _Context):
    """Criterion of every (pose, load): q (B, n) -> (B, L), or (B, L, n) for "reduction"."""
    p = _n_fixture(ctx)
    n = q.shape[-1]
    if not p and not _is_hd(ctx):
        h = _whitened_design(robot, sensors, force, offset, q)  # (B, L, M, n)
        b, l, m, _ = h.shape
        out = _eval_h(kind, h.reshape(b * l, m, n), ctx)
    else:
        s, tau = _design_parts(robot, sensors, force, offset, q)  # (B, M, n), (B, L, n)
        b, l, m = q.shape[0], tau.shape[1], s.shape[-2]
        sx = jnp.broadcast_to(s[:, None], (b, l, m, n)).reshape(b * l, m, n)
        ds = None
        if p:
            ds = jax.jacfwd(lambda g: _design_parts(robot, _moved(sensors, g), force, offset, q)[0])(jnp.zeros(p))  # (B, M, n, p)
            ds = jnp.broadcast_to(ds[:, None], (b, l, m, n, p)).reshape(b * l, m, n, p)
        tau_g = jnp.broadcast_to(gravity_torques(robot, q)[:, None], (b, l, n)).reshape(b * l, n) if _is_hd(ctx) else None
        g, mu = _joint_columns(sx, ds, tau.reshape(b * l, n), tau_g, ctx)
        out = _eval_joint(kind, g, mu, ctx)
    if kind == "reduction":
        return jnp.transpose(out.reshape(n, b, l), (1, 2, 0))  # (B, L, n)
    return out.reshape(b, l)


def _blocked(fn, q, batch_size: int):
    """Apply ``fn`` to blocks of ``batch_size`` candidates (``lax.map``), concatenated."""
    c = q.shape[0]
    b = max(1, min(int(batch_size), c))
    nb = -(-c // b)
    pad = nb * b - c
    qp = jnp.concatenate([q, jnp.broadcast_to(q[:1], (pad, q.shape[1]))]) if pad else q
    out = jax.lax.map(fn, qp.reshape(nb, b, q.shape[1]))
    return jax.tree_util.tree_map(lambda o: o.reshape((nb * b,) + o.shape[2:])[:c], out)


@functools.lru_cache(maxsize=None)
def _linear_program(kind: str, batch_size: int):
    """The linearised scores of one criterion, traced once per machine and version (stiffbayes._traces)."""
    def run(robot, sensors, force, offset, q, ctx):
        return _blocked(lambda qb: _scores_at(kind, robot, sensors, force, offset, qb, ctx), q, batch_size)

    return traced(f"scores-{kind}", run, static=(kind, batch_size), custom_calls=(_NATIVE_TARGET,), prepare=_native_available)


def _linear_scores(kind: str, robot, sensors: tuple, force, offset, q, ctx: _Context, batch_size: int):
    return _linear_program(kind, int(batch_size))(robot, sensors, force, offset, q, ctx)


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
def _prepare(draws, robot, sensors, q, loads, cov, hd=None):
    n = robot.n_joints
    d = _draws(draws, n)
    sens, names = _sensor_tuple(sensors)
    qa = _candidates(q, n)
    force, offset = _load_arrays(robot, loads)
    h = _hd_draws(hd, d)
    n_hd = 0 if h is None else len(HD_SITES) * n
    if h is not None and cov is None:
        raise ConfigurationError("argument 'cov': the hd model needs the joint covariance of (log k, hd parameters) (joint_covariance)")
    c = posterior_covariance(d, cov, n_hd + sum(geometry_size(s) for s in sens), required=n_hd)
    return d, sens, names, qa, force, offset, c, h


def _padded(qa: np.ndarray) -> jnp.ndarray:
    """Candidates padded to a bucket size (few compiled shapes; the caller slices ``[:C]``)."""
    return device_array(pad_rows(qa, bucket(qa.shape[0])))


def _linear(kind, draws, robot, sensors, q, loads, cov, batch_size, task_h=None, target_sd=None, load_sd: float = 0.0, hd=None):
    d, sens, _, qa, force, offset, c, h = _prepare(draws, robot, sensors, q, loads, cov, hd)
    if h is not None and kind == "task":
        raise ConfigurationError("argument 'hd': criterion 'task' predicts the task deflection with the vjm model; use A, D, worst or worst_rel")
    ctx = _context(kind, d, c, task_h, target_sd, load_sd, h)
    return np.asarray(_linear_scores(kind, robot, sens, force, offset, _padded(qa), ctx, int(batch_size)))[: qa.shape[0]]


def criterion_a(draws, robot, sensors, q, loads, *, cov=None, batch_size: int = 128, load_sd: float = 0.0, hd=None):
    r"""A-optimality: expected reduction of Σ_j Var(log k_j), shape (C, L).

    .. math:: \overline{\operatorname{tr}\Sigma - \operatorname{tr}\Sigma'_s}
              = \frac1S \sum_s \operatorname{tr}\big(\Sigma \tilde G_s^T
              (I + \tilde G_s \Sigma \tilde G_s^T)^{-1} \tilde G_s \Sigma\big)

    (Woodbury form of Σ' = (Σ⁻¹ + Gᵀ R⁻¹ G)⁻¹; G_s = −H diag(exp(−θ_s)), H of
    seed 000 eq. 97). ``cov``: Σ (default: covariance of ``draws``), or the joint Σ of (θ, δg)
    to marginalise the fixture geometry (module docstring). ``load_sd``: sd of the
    new experiment's load factor, marginalised (module docstring; 0 = nominal loads exact).
    """
    return _linear("A", draws, robot, sensors, q, loads, cov, batch_size, load_sd=load_sd, hd=hd)


def criterion_d(draws, robot, sensors, q, loads, *, cov=None, batch_size: int = 128, load_sd: float = 0.0, hd=None):
    r"""D-optimality / linearised EIG, shape (C, L) [nats].

    .. math:: \frac1S \sum_s \tfrac12 \log\det\big(I + R^{-1/2} G_s \Sigma G_s^T R^{-1/2}\big)

    the mutual information between θ and y of the linear-Gaussian model at draw s (with
    ``load_sd`` > 0, of the model whose load factor is integrated out: module docstring).
    """
    return _linear("D", draws, robot, sensors, q, loads, cov, batch_size, load_sd=load_sd, hd=hd)


def criterion_worst(draws, robot, sensors, q, loads, *, cov=None, batch_size: int = 128, load_sd: float = 0.0, hd=None):
    r"""Worst-joint criterion: reduction of max_j Var(log k_j), shape (C, L).

    .. math:: \frac1S \sum_s \big(\max_j \Sigma_{jj} - \max_j \Sigma'_{s,jj}\big)
    """
    return _linear("worst", draws, robot, sensors, q, loads, cov, batch_size, load_sd=load_sd, hd=hd)


def target_log_sd(target: float, prob: float = 0.95) -> float:
    r"""sd of log k at which the equal-tailed interval's relative half-width is ``target``.

    For log k ~ N(μ, σ²): (k_hi − k_lo) / (2 k_med) = sinh(z σ), z = Φ⁻¹((1 + p)/2), so
    σ = asinh(target) / z (0.0509 for ±10 % at 95 %).
    """
    from statistics import NormalDist  # the stdlib's: scipy.stats costs ~0.5 s of import

    if not (0 < float(target) and 0 < float(prob) < 1):
        raise ConfigurationError(f"argument 'target'/'prob': need target > 0 and 0 < prob < 1, got {target!r}, {prob!r}")
    return float(np.arcsinh(float(target)) / NormalDist().inv_cdf(0.5 * (1.0 + float(prob))))


def criterion_worst_rel(draws, robot, sensors, q, loads, *, cov=None, target: float = 0.10, prob: float = 0.95, batch_size: int = 128,
                        load_sd: float = 0.0, hd=None):
    r"""The stopping rule's criterion: reduction of the smooth worst relative width, shape (C, L).

    .. math:: \varphi(\Sigma) = \frac1\beta \log\Big(1 + \sum_j \big(\Sigma_{jj} / s^2\big)^{\beta/2}\Big),
              \qquad \text{score} = \varphi(\Sigma) - \frac1S \sum_s \varphi(\Sigma'_s)

    with s = asinh(target) / z the sd of log k at which the equal-tailed ``prob``
    interval is ±``target`` (:func:`target_log_sd`), β = 8
    (:data:`WORST_REL_BETA`), Σ'_s the linearised posterior covariance after the
    experiment at draw s. Every joint counts in φ as (σ_j/s)^β: the joint furthest
    from the target dominates (the rule stops on the worst joint), joints already
    inside it add almost nothing.
    """
    return _linear("worst_rel", draws, robot, sensors, q, loads, cov, batch_size, target_sd=target_log_sd(target, prob), load_sd=load_sd,
                   hd=hd)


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


def criterion_task(draws, robot, sensors, q, loads, *, task=None, cov=None, batch_size: int = 128, load_sd: float = 0.0, hd=None):
    r"""Task criterion (after Klimchik & Pashkevich), shape (C, L) [m²].

    Expected reduction of the predicted variance of the TCP deflection at the task
    pose q_t under the task wrench w_t, δp = H_t x with H_t = J_v diag(Jᵀ w_t)
    (seed 000 eq. 64-69), G_t = −H_t diag(x_s):

    .. math:: \frac1S \sum_s \operatorname{tr}\big(G_{t} \Sigma \tilde G_s^T
              (I + \tilde G_s \Sigma \tilde G_s^T)^{-1} \tilde G_s \Sigma G_{t}^T\big)

    ``task``: a :class:`stiffbayes.campaign.rig.Task` (or a (q, wrench) tuple).
    """
    return _linear("task", draws, robot, sensors, q, loads, cov, batch_size, task_h=_task_matrix(robot, task), load_sd=load_sd, hd=hd)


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
    accepted for the common signature and ignored (a joint (θ, δg) one is refused).
    """
    n = robot.n_joints
    d = _draws(draws, n)
    sens, _ = _sensor_tuple(sensors)
    if cov is not None and np.shape(cov) != (n, n):
        raise ConfigurationError("argument 'cov': criterion 'eig' (nested Monte Carlo) does not marginalise the fixture geometry; "
                                 "use A, D, worst, worst_rel or task")
    qa = _candidates(q, n)
    n_cand = qa.shape[0]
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
    mean, se = _eig_scores(robot, sens, force, offset, _padded(qa), jnp.asarray(x_outer), jnp.asarray(x_inner), jnp.asarray(noise), int(batch_size))
    mean, se = np.asarray(mean)[:n_cand], np.asarray(se)[:n_cand]
    return (mean, se) if return_se else mean


#: the criteria by name (same positional signature)
CRITERIA: dict[str, Callable] = {
    "A": criterion_a,
    "D": criterion_d,
    "eig": criterion_eig,
    "worst": criterion_worst,
    "worst_rel": criterion_worst_rel,
    "task": criterion_task,
}


def get_criterion(name: str, *, rig=None, **context) -> Callable:
    """The criterion ``name`` with its context bound (``task`` from ``rig`` for "task")."""
    if name not in CRITERIA:
        raise ConfigurationError(f"argument 'criterion': must be one of {', '.join(CRITERIA)}, got {name!r}")
    if name == "task" and "task" not in context:
        context["task"] = None if rig is None else rig.task
    return functools.partial(CRITERIA[name], **context) if context else CRITERIA[name]


def variance_reduction(draws, robot, sensors, q, loads, *, cov=None, batch_size: int = 128, load_sd: float = 0.0, hd=None) -> np.ndarray:
    r"""Expected reduction of each Var(log k_j), shape (C, L, n) (linearised, draw-averaged).

    .. math:: \frac1S \sum_s \operatorname{diag}\big(\Sigma \tilde G_s^T
              (I + \tilde G_s \Sigma \tilde G_s^T)^{-1} \tilde G_s \Sigma\big)

    Summed over j it is criterion A (``load_sd``: as there).
    """
    d, sens, _, qa, force, offset, c, h = _prepare(draws, robot, sensors, q, loads, cov, hd)
    ctx = _context("A", d, c, load_sd=load_sd, hd=h)
    return np.asarray(_linear_scores("reduction", robot, sens, force, offset, _padded(qa), ctx, int(batch_size)))[: qa.shape[0]]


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

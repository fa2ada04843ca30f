r"""Gradient refinement of the best candidates through the kinematics (:func:`refine_candidates`).

The best (pose, load) pairs of the random candidates are polished by maximising the
linearised criterion over q in a box around each, reparametrised
q = lo + (hi − lo) sigmoid(u) so every iterate stays inside the joint limits
(Adam on central differences: :func:`_refine_kernel`), one traced program per
criterion. :func:`_load_refinement` starts loading that program in a thread while a
design draws and scores its candidates.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from stiffbayes._traces import traced
from stiffbayes.design import criteria as _criteria
from stiffbayes.design.criteria import (
    _LINEAR_KINDS,
    CRITERIA,
    _Context,
    _context,
    _load_arrays,
    _prepare,
    _sensor_tuple,
    _task_matrix,
    _scores_at,
)
from stiffbayes.errors import ConfigurationError
from stiffbayes.hardware.safety import pose_ok
from stiffbayes.kinematics._native import TARGET as _NATIVE_TARGET
from stiffbayes.kinematics._native import available as _native_available

__all__ = ["refine", "refine_candidates"]


# ================================================================= refinement
#: Adam's step in the logit space of the box, its moment rates, and the central-difference step
_LR, _B1, _B2, _EPS, _FD_STEP = 0.2, 0.9, 0.999, 1e-8, 1e-4


def _refine_kernel(kind: str, robot, sensors: tuple, force, offset, ctx: _Context, q0, load_idx, lo, hi, max_steps: int):
    r"""Each candidate's pose polished by ``max_steps`` Adam steps on −score/|score(q₀)|.

    In u with q = lo + (hi − lo) σ(u); the gradient by central differences,
    ∂f/∂u_j ≈ (f(u + h e_j) − f(u − h e_j)) / 2h (h = 1e-4: q moves ≤ 1.5e-5 rad, the
    error ~h² relative), all 2n + 1 evaluations of one step in one vmap; the best
    iterate is kept. Why not reverse-mode gradients with a quasi-Newton solver
    (optimistix BFGS, until this version): differentiating the whitened design through
    the kinematics made a program of ~6 700 operations whose executable took 0.5 s to
    load from the cache in every ``design``, a quarter of the command; this one is
    forward evaluations only, loads in ~0.2 s, and reached the same refined scores
    (A and D on three candidate pools: equal to 4 digits).
    """
    def score(qc, l):
        return _scores_at(kind, robot, sensors, force[l][None], offset[l][None], qc[None], ctx)[0, 0]

    def one(q_start, l, lo_c, hi_c):
        width = hi_c - lo_c
        p0 = jnp.clip((q_start - lo_c) / width, 1e-6, 1 - 1e-6)
        u0 = jnp.log(p0) - jnp.log1p(-p0)
        scale = jnp.abs(score(q_start, l)) + 1e-300
        n = u0.shape[0]
        steps = _FD_STEP * jnp.eye(n)

        def objective(u):
            return -score(lo_c + width * jax.nn.sigmoid(u), l) / scale

        def body(i, c):
            u, m, v, best_u, best_f = c
            vals = jax.vmap(objective)(jnp.concatenate([u[None], u[None] + steps, u[None] - steps]))
            f, g = vals[0], (vals[1:n + 1] - vals[n + 1:]) / (2 * _FD_STEP)
            better = jnp.isfinite(f) & (f < best_f)
            best_u, best_f = jnp.where(better, u, best_u), jnp.where(better, f, best_f)
            g = jnp.where(jnp.isfinite(f) & jnp.all(jnp.isfinite(g)), g, 0.0)
            m = _B1 * m + (1 - _B1) * g
            v = _B2 * v + (1 - _B2) * g * g
            t = (i + 1).astype(u.dtype)
            u = u - _LR * (m / (1 - _B1 ** t)) / (jnp.sqrt(v / (1 - _B2 ** t)) + _EPS)
            return u, m, v, best_u, best_f

        z = jnp.zeros_like(u0)
        u, _, _, best_u, best_f = jax.lax.fori_loop(0, max_steps, body, (u0, z, z, u0, jnp.inf))
        f = objective(u)
        best_u = jnp.where(jnp.isfinite(f) & (f < best_f), u, best_u)
        return lo_c + width * jax.nn.sigmoid(best_u)

    return jax.vmap(one)(q0, load_idx, lo, hi)


@functools.lru_cache(maxsize=None)
def _refine_program(kind: str, max_steps: int):
    """:func:`_refine_kernel` for one criterion, traced once per machine and version (stiffbayes._traces)."""
    def run(robot, sensors, force, offset, ctx, q0, load_idx, lo, hi):
        return _refine_kernel(kind, robot, sensors, force, offset, ctx, q0, load_idx, lo, hi, max_steps)

    return traced(f"refine-{kind}", run, static=(kind, max_steps), custom_calls=(_NATIVE_TARGET,), prepare=_native_available)


def refine_candidates(kind: str, draws, robot, sensors, q0, loads, load_index, envelope, *, cov=None, task=None, radius: float = 0.3, max_steps: int = 40,
                      target_sd=None, load_sd: float = 0.0, hd=None):
    r"""Gradient refinement of candidates (C, n) each with its load (C,), through the kinematics.

    Maximises the linearised criterion ``kind`` (``"eig"`` is refined through its
    linearisation ``"D"``) over q in the box [max(lower + margin, q0 − radius),
    min(upper − margin, q0 + radius)], reparametrised q = lo + (hi − lo) sigmoid(u)
    so that every iterate stays inside the joint limits (:func:`_refine_box`);
    ``max_steps`` Adam steps on −score / |score(q0)| with central-difference gradients
    (:func:`_refine_kernel`). Every refined pose is re-checked with ``pose_ok``; one
    that fails the envelope is replaced by its starting pose.

    Returns
    -------
    q : (C, n) refined poses (or the starting ones), ok : (C,) bool — True where the
    refined pose passed the envelope.
    """
    lin_kind = "D" if kind == "eig" else kind
    if lin_kind not in _LINEAR_KINDS:
        raise ConfigurationError(f"argument 'criterion': must be one of {', '.join(CRITERIA)}, got {kind!r}")
    d, sens, _, q0, force, offset, c, h = _prepare(draws, robot, sensors, q0, loads, cov, hd)
    ctx = _context(lin_kind, d, c, _task_matrix(robot, task) if lin_kind == "task" else None, target_sd, load_sd, h)
    lo, hi = _refine_box(robot, envelope, q0, radius)
    li = np.asarray(load_index, dtype=np.int32).reshape(-1)
    q_ref = np.asarray(_refine_program(lin_kind, int(max_steps))(robot, sens, force, offset, ctx, q0, li, lo, hi))
    ok = np.all(np.isfinite(q_ref), axis=1)
    q_ref = np.where(ok[:, None], q_ref, q0)
    mask, _ = pose_ok(robot, envelope, q_ref)
    ok &= np.asarray(mask)
    return np.where(ok[:, None], q_ref, q0), ok


#: the public name of :func:`refine_candidates`
refine = refine_candidates


def _refine_box(robot, envelope, q0, radius: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """The box (lo, hi), each (C, n), that the refinement of poses ``q0`` (C, n) searches:
    [max(lower + margin, q0 − radius), min(upper − margin, q0 + radius)], always holding q0."""
    margin = float(envelope.joint_margin) + 1e-9
    lo = np.maximum(np.asarray(robot.lower) + margin, q0 - radius)
    hi = np.minimum(np.asarray(robot.upper) - margin, q0 + radius)
    lo, hi = np.minimum(lo, q0), np.maximum(hi, q0)
    return lo, np.maximum(hi, lo + 1e-9)



_REFINABLE = ("A", "D", "eig", "worst", "worst_rel", "task")
_LOADED: set = set()


def _load_refinement(criterion, sub, robot, rig, cov, n_refine, target, prob, load_sd, hd=None):
    """Start loading the refinement's program in a thread, while the candidates are drawn and scored.

    The refinement is the largest program of a design (its executable takes ~0.2 s to
    load from the compilation cache); run once on placeholder poses of the real
    shapes (its result is discarded), it is ready when the real refinement starts. Once
    per process and shape; the thread's failure only means the real call loads it.
    """
    import threading

    lin_kind = "D" if criterion == "eig" else criterion
    sens, _ = _sensor_tuple(rig.sensors)
    key = (lin_kind, n_refine, sub.shape, np.shape(cov), None if hd is None else np.shape(hd), len(sens), len(rig.loads))
    if key in _LOADED or (lin_kind == "task" and rig.task is None):
        return None
    _LOADED.add(key)
    force, offset = _load_arrays(robot, list(rig.loads))
    tsd = _criteria.target_log_sd(target, prob) if lin_kind == "worst_rel" else None
    ctx = _context(lin_kind, sub, cov, _task_matrix(robot, rig.task) if lin_kind == "task" else None, tsd, load_sd, hd)
    mid = 0.5 * (np.maximum(np.asarray(robot.lower), -np.pi) + np.minimum(np.asarray(robot.upper), np.pi))
    q0 = np.tile(mid, (n_refine, 1))
    args = (robot, sens, force, offset, ctx, q0, np.zeros(n_refine, np.int32), q0 - 0.3, q0 + 0.3)

    def run():
        try:
            jax.block_until_ready(_refine_program(lin_kind, 40)(*args))
        except Exception:  # noqa: BLE001 - a placeholder run; the real refinement reports its own errors
            return

    t = threading.Thread(target=run, name="stiffbayes-load-refinement", daemon=True)
    t.start()
    return t

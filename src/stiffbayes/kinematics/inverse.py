r"""Inverting the kinematics: inverse kinematics of a pose and damped inverses of a Jacobian.

:func:`ik` solves for joint angles inside the limits that reach a TCP pose (Levenberg–
Marquardt from several starts, the limits kept by a smooth reparametrisation). The SVD
tools give the singular values and the manipulability of a Jacobian and its damped
least-squares inverse, with a fixed or a variable damping (seed 001 eq. 2.75-2.89).
Forward kinematics and the Jacobians themselves are :mod:`stiffbayes.kinematics.chain`.

Every function is batched over the leading dimensions of its array arguments and its
array work is jitted; :func:`ik` checks its arguments as the public entries of the
chain do and raises :class:`~stiffbayes.errors.ConfigurationError`.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from stiffbayes.errors import ConfigurationError, UnreachableError
from stiffbayes.kinematics.chain import _check_q, _fk_single, _shared
from stiffbayes.kinematics.robot import Robot
from stiffbayes.kinematics.transforms import pose_error

__all__ = [
    "ik",
    "IKResult",
    "dls_inverse",
    "variable_damping",
    "dls_inverse_variable",
    "singular_values",
    "manipulability",
]


# --------------------------------------------------------------------------- SVD tools
@jax.jit
def singular_values(j):
    """Singular values of J, shape (..., min(m, n)), in decreasing order (seed 001 eq. 2.79)."""
    return jnp.linalg.svd(jnp.asarray(j, dtype=jnp.float64), compute_uv=False)


@jax.jit
def manipulability(j):
    r"""Yoshikawa's manipulability :math:`w = \sqrt{\det(J J^T)} = \prod_i \sigma_i`, shape (...,).

    For a redundant or square J (m <= n) this is :math:`\sqrt{\det(J J^T)}`; for n < m
    (fewer joints than task coordinates, where :math:`J J^T` is always singular) the
    product of the n singular values is :math:`\sqrt{\det(J^T J)}`. Zero at a
    singularity. Units are those of J (mixed m / rad for a [v; ω] Jacobian).
    """
    return jnp.prod(singular_values(j), axis=-1)


@jax.jit
def dls_inverse(j, damping):
    r"""Damped least-squares inverse of J, shape (..., n, m) (seed 001 eq. 2.75-2.80).

    .. math:: J^{-1}_{dls} = J^T (J J^T + \xi^2 I)^{-1} = (J^T J + \xi^2 I)^{-1} J^T
              = \sum_i \frac{\sigma_i}{\sigma_i^2 + \xi^2} v_i u_i^T

    (eq. 2.76 prints the factors of the first form in the other order, which only
    type-checks for square J; eq. 2.75 and the SVD form 2.80 fix the meaning.) Computed
    through the SVD, so it is exact at ξ = 0 away from singularities (the
    pseudo-inverse) and bounded by :math:`\|J^{-1}_{dls}\|_2 \le 1 / (2 \xi)` for
    ξ > 0 even at a singularity. A singular direction with σ = ξ = 0 maps to zero,
    as in the pseudo-inverse.

    Parameters
    ----------
    j : (..., m, n) array
    damping : float or (...,) array
        The damping factor ξ (not squared), in the units of J.
    """
    j = jnp.asarray(j, dtype=jnp.float64)
    xi = jnp.asarray(damping, dtype=jnp.float64)
    u, s, vt = jnp.linalg.svd(j, full_matrices=False)
    den = s**2 + xi[..., None] ** 2
    g = jnp.where(den > 0.0, s / jnp.where(den > 0.0, den, 1.0), 0.0)
    return jnp.einsum("...ki,...k,...jk->...ij", vt, g, u)


@jax.jit
def variable_damping(sigma_min, *, epsilon, damping_max, eta=1.0):
    r"""Damping factor ξ that grows inside the singular region (seed 001 eq. 2.83).

    .. math:: \xi^2 = \begin{cases} 0 & \hat\sigma_6 \ge \varepsilon \\
              \left(1 - (\hat\sigma_6 / \varepsilon)^{2\eta}\right) \xi_{max}^2 &
              \hat\sigma_6 < \varepsilon \end{cases}

    Returns ξ (the square root), shape of ``sigma_min``; η = 1 is the law of
    Chiaverini that the seed modifies.
    """
    sigma_min = jnp.asarray(sigma_min, dtype=jnp.float64)
    ratio = jnp.clip(sigma_min / epsilon, 0.0, 1.0)
    xi2 = (1.0 - ratio ** (2.0 * eta)) * damping_max**2
    return jnp.sqrt(jnp.where(sigma_min < epsilon, jnp.maximum(xi2, 0.0), 0.0))


@jax.jit
def dls_inverse_variable(j, *, epsilon, damping_max, eta=1.0):
    r"""DLS inverse with the variable damping of eq. 2.83, shape (..., n, m).

    :math:`\hat\sigma_6` is the exact smallest singular value of J (the seed estimates
    it recursively, eqs. 2.84-2.89; with a batched SVD at hand the exact value is
    cheaper and never wrong). Equals the pseudo-inverse outside the singular region
    :math:`\sigma_{min} \ge \varepsilon`.
    """
    s = singular_values(j)
    return dls_inverse(j, variable_damping(s[..., -1], epsilon=epsilon, damping_max=damping_max, eta=eta))


# --------------------------------------------------------------------------- IK
class IKResult(NamedTuple):
    """Result of :func:`ik` (arrays; leading dims are those of the targets).

    Attributes
    ----------
    q : (..., n) joint solution [rad], always inside the joint limits
    residual : (...,) max(|position error| [m], |rotation error| [rad]) at ``q``
    converged : (...,) bool, ``residual <= tol``
    """

    q: jnp.ndarray
    residual: jnp.ndarray
    converged: jnp.ndarray


def _to_u(robot: Robot, q):
    c = 0.5 * (robot.upper + robot.lower)
    h = 0.5 * (robot.upper - robot.lower)
    return jnp.arcsin(jnp.clip((q - c) / h, -1.0 + 1e-9, 1.0 - 1e-9))


def _from_u(robot: Robot, u):
    c = 0.5 * (robot.upper + robot.lower)
    h = 0.5 * (robot.upper - robot.lower)
    return c + h * jnp.sin(u)


def _residual_norm(e):
    return jnp.maximum(jnp.linalg.norm(e[..., :3], axis=-1), jnp.linalg.norm(e[..., 3:], axis=-1))


@eqx.filter_jit
def _ik_core(robot: Robot, targets, starts, q_ref, tol: float, max_steps: int):
    """targets (B,4,4), starts (B,S,n), q_ref (B,n) -> (q (B,n), residual (B,), converged (B,))."""
    solver = optx.LevenbergMarquardt(rtol=1e-14, atol=1e-14)

    def residual_fn(u, target):
        return pose_error(_fk_single(robot, _from_u(robot, u)), target)

    def solve_one(target, q_start):
        sol = optx.least_squares(residual_fn, solver, _to_u(robot, q_start), args=target,
                                 max_steps=max_steps, throw=False)
        q = _from_u(robot, sol.value)
        res = _residual_norm(pose_error(_fk_single(robot, q), target))
        res = jnp.where(jnp.isfinite(res), res, jnp.inf)
        return q, res

    b, n_s, n = starts.shape
    # one flat vmap over targets x starts (cheaper to trace than a nested vmap)
    q_all, res_all = jax.vmap(solve_one)(jnp.repeat(targets, n_s, axis=0), starts.reshape(b * n_s, n))
    q_all, res_all = q_all.reshape(b, n_s, n), res_all.reshape(b, n_s)
    ok = res_all <= tol
    dist = jnp.linalg.norm(q_all - q_ref[:, None, :], axis=-1)
    # converged starts: the one closest to q0; otherwise the smallest residual
    score = jnp.where(ok, dist, jnp.inf)
    best = jnp.where(jnp.any(ok, axis=1), jnp.argmin(score, axis=1), jnp.argmin(res_all, axis=1))
    q = jnp.take_along_axis(q_all, best[:, None, None], axis=1)[:, 0]
    res = jnp.take_along_axis(res_all, best[:, None], axis=1)[:, 0]
    return q, res, res <= tol


def ik(robot: Robot, target_pose, q0, *, n_starts: int = 8, seed: int = 0, tol: float = 1e-10,
       max_steps: int = 200, raise_on_failure: bool = False) -> IKResult:
    r"""Inverse kinematics of the TCP: joint angles inside the limits that reach a pose.

    Minimises the 6-D pose error :math:`e(q) = [p^* - p(q);\ \log(R^* R(q)^T)]`
    (:func:`~stiffbayes.kinematics.transforms.pose_error`; the classical closed-form route of
    seed 001 §2.2.2 only exists for Pieper arms) with optimistix' Levenberg–Marquardt
    least-squares solver. The limits are kept by the smooth reparametrisation

    .. math:: q = c + h \sin u, \quad c = (q_{hi} + q_{lo})/2,\ h = (q_{hi} - q_{lo})/2,

    so every iterate, and the answer, lies inside [lower, upper]. Starts: ``q0``
    (clipped into the limits) plus ``n_starts - 1`` uniform random configurations
    inside the limits (NumPy generator ``seed``), solved together under ``vmap``.
    Among the starts that converge, the one closest to ``q0`` is returned; if none
    converges, the one with the smallest residual, with ``converged=False`` -- an
    unreachable target is reported, never answered with a wrong pose.

    Parameters
    ----------
    robot : Robot
    target_pose : (..., 4, 4) TCP pose in the base frame [m]
    q0 : (n,) or (..., n) initial guess [rad], broadcast against the targets
    n_starts : number of starts per target (>= 1)
    seed : seed of the random starts
    tol : convergence threshold on max(|Δp| [m], |Δθ| [rad])
    max_steps : Levenberg–Marquardt iterations per start
    raise_on_failure : raise :class:`~stiffbayes.errors.UnreachableError` when a
        target does not converge (concrete input only)

    Returns
    -------
    IKResult(q (..., n), residual (...,), converged (...,))
    """
    n = robot.n_joints
    if not isinstance(n_starts, (int, np.integer)) or n_starts < 1:
        raise ConfigurationError(f"argument 'n_starts': must be a positive integer, got {n_starts!r}")
    if not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ConfigurationError(f"argument 'max_steps': must be a positive integer, got {max_steps!r}")
    if not (np.isfinite(tol) and tol > 0):
        raise ConfigurationError(f"argument 'tol': must be a positive number, got {tol!r}")
    try:
        target = np.asarray(target_pose, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigurationError("argument 'target_pose': not a numeric array") from None
    if target.ndim < 2 or target.shape[-2:] != (4, 4):
        raise ConfigurationError(f"argument 'target_pose': expected shape (..., 4, 4), got {target.shape}")
    if not np.all(np.isfinite(target)):
        raise ConfigurationError(f"argument 'target_pose': non-finite value at index {np.argwhere(~np.isfinite(target))[0].tolist()}")
    rot = target[..., :3, :3]
    orth = np.abs(np.swapaxes(rot, -1, -2) @ rot - np.eye(3)).max(axis=(-1, -2)) if rot.size else np.zeros(0)
    if np.any(orth > 1e-6) or np.any(np.linalg.det(rot) < 0):
        raise ConfigurationError("argument 'target_pose': rotation part is not a proper rotation matrix")
    q0 = np.asarray(_check_q(robot, q0, "q0"))
    batch = np.broadcast_shapes(target.shape[:-2], q0.shape[:-1])
    tb = np.broadcast_to(target, batch + (4, 4)).reshape(-1, 4, 4)
    qb = np.broadcast_to(q0, batch + (n,)).reshape(-1, n)
    lo, hi = np.asarray(robot.lower), np.asarray(robot.upper)
    qb = np.clip(qb, lo, hi)
    rng = np.random.default_rng(seed)
    rand = rng.uniform(lo, hi, size=(qb.shape[0], n_starts - 1, n))
    starts = np.concatenate([qb[:, None, :], rand], axis=1)
    q, res, conv = _ik_core(_shared(robot), jnp.asarray(tb), jnp.asarray(starts), jnp.asarray(qb), float(tol), int(max_steps))
    out = IKResult(q.reshape(batch + (n,)), res.reshape(batch), conv.reshape(batch))
    if raise_on_failure and not bool(np.all(np.asarray(out.converged))):
        idx = np.argwhere(~np.asarray(out.converged).reshape(batch))
        where = f" (target index {idx[0].tolist()})" if batch else ""
        worst = float(np.max(np.asarray(out.residual)))
        raise UnreachableError(f"ik: target pose not reached{where}: residual {worst:.3g} > tol {tol:g}")
    return out

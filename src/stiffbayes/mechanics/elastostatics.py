r"""Elastostatics of a serial arm with rigid links and torsional-spring joints (VJM).

Seed 000 §3 (eq. 64-92), DESIGN §5. Joint j is a linear spring of stiffness k_j
[Nm/rad] between the motor side (the commanded/encoder position q_j) and the link
side q_j + δq_j: τ_j = k_j δq_j (65-67), K = diag(k).

Linear model (constant Jacobian)
    τ = Jᵀ w (64),  δq = K⁻¹ Jᵀ w,  δd = J δq = C w,  C = J K⁻¹ Jᵀ (69, 69a).

Geometric stiffening
    K_C = ∂(J(q)ᵀ w)/∂q with w held constant (87), so (K − K_C) δq = Jᵀ w and the
    Cartesian stiffness is K_X = J⁻ᵀ (K − K_C) J⁻¹ (88), ≈ J⁻ᵀ K J⁻¹ (90) when K_C is
    negligible; the indices v_p, v_r (91-92) measure how much K_C matters.

Exact equilibrium (the simulator's model, :func:`deflection_exact`)
    For a motor-side configuration q, the link side sits at q + δq with

    .. math:: K\,\delta q = J(q+\delta q)^T\, w(q+\delta q) + \tau_g(q+\delta q)

    where w is the load's wrench re-evaluated at the deflected pose (a hanging mass
    stays vertical, a pull keeps its world direction; the tool offset rotates with
    the tool, :mod:`stiffbayes.mechanics.loads`) and τ_g the gravity torques of the links
    (omitted with ``gravity=False``). ``load=None`` gives the unloaded (gravity-only)
    sag. A measurement is loaded − unloaded, so the gravity sag cancels to first
    order; the exact model keeps the rest. Solved by Newton's method (optimistix) on
    the residual δq − K⁻¹(Jᵀw + τ_g), in radians.

Gravity sign convention
    :func:`gravity_torques` returns the generalised force that gravity *exerts* on
    the joints, τ_g = Σ_i m_i J_{c_i}ᵀ g (the same sign as Jᵀ w for an external
    wrench, so both add on the right-hand side above). Pinocchio's
    ``computeGeneralizedGravity`` returns the torque that *holds* the arm, g(q) = −τ_g.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from stiffbayes.errors import ConfigurationError
from stiffbayes.kinematics.chain import fk, jacobian_base, joint_frames
from stiffbayes.mechanics.loads import force_and_offset, wrench_from_pose

__all__ = [
    "joint_torques",
    "deflection_linear",
    "tcp_deflection_linear",
    "compliance_cartesian",
    "stiffness_cartesian",
    "complementary_stiffness",
    "kc_influence",
    "gravity_torques",
    "load_torques",
    "deflection_exact",
    "deflection_differential_linear",
    "PrincipalCompliance",
    "principal_compliance",
]


# ----------------------------------------------------------------------- arg checks
def _traced(x) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x))


def _arr(x, name, last, *, positive=False):
    if _traced(x):
        return jnp.asarray(x)
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigurationError(f"argument {name!r}: not a numeric array") from None
    if a.ndim == 0 or a.shape[-1] != last:
        got = "a scalar" if a.ndim == 0 else f"shape {a.shape}"
        raise ConfigurationError(f"argument {name!r}: last dimension must be {last}, got {got}")
    if not np.all(np.isfinite(a)):
        raise ConfigurationError(f"argument {name!r}: non-finite value at index {np.argwhere(~np.isfinite(a))[0].tolist()}")
    if positive and np.any(a <= 0):
        raise ConfigurationError(f"argument {name!r}: stiffness must be > 0 (got {a.reshape(-1)[np.argmax(a.reshape(-1) <= 0)]})")
    return jnp.asarray(a)


def _q(robot, q):
    return _arr(q, "q", robot.n_joints)


def _k(robot, k):
    return _arr(k, "k", robot.n_joints, positive=True)


def _w(w):
    return _arr(w, "wrench", 6)


# ------------------------------------------------------------------- linear model
def joint_torques(robot, q, wrench):
    r"""Joint torques balancing a TCP wrench: τ = J(q)ᵀ w, shape (..., n) (seed 000 eq. 64).

    ``wrench`` (..., 6) is [f; m] at the TCP in the base frame (broadcast against q).
    """
    q, wrench = _q(robot, q), _w(wrench)
    return jnp.einsum("...ij,...i->...j", jacobian_base(robot, q), wrench)


def deflection_linear(robot, q, wrench, k):
    r"""Linear joint deflection δq = K⁻¹ J(q)ᵀ w, shape (..., n) (seed 000 eq. 64-67)."""
    return joint_torques(robot, q, wrench) / _k(robot, k)


def tcp_deflection_linear(robot, q, wrench, k):
    r"""Linear TCP deflection screw δd = J δq = J K⁻¹ Jᵀ w = C w, shape (..., 6) (eq. 68-69).

    Rows [δp; δθ] in the base frame (translation of the TCP, small rotation vector).
    """
    q = _q(robot, q)
    return jnp.einsum("...ij,...j->...i", jacobian_base(robot, q), deflection_linear(robot, q, wrench, k))


def compliance_cartesian(robot, q, k):
    r"""Cartesian compliance of the TCP, C = J K⁻¹ Jᵀ, shape (..., 6, 6) (seed 000 eq. 69a)."""
    q, k = _q(robot, q), _k(robot, k)
    jac = jacobian_base(robot, q)
    return jnp.einsum("...ij,...j,...kj->...ik", jac, 1.0 / k, jac)


def _kc_single(robot, q, wrench):
    return jax.jacfwd(lambda qq: jacobian_base(robot, qq).T @ wrench)(q)


@jax.jit
def _kc_batched(robot, q, wrench):
    batch = jnp.broadcast_shapes(q.shape[:-1], wrench.shape[:-1])
    qf = jnp.broadcast_to(q, batch + q.shape[-1:]).reshape(-1, q.shape[-1])
    wf = jnp.broadcast_to(wrench, batch + (6,)).reshape(-1, 6)
    out = jax.vmap(lambda a, b: _kc_single(robot, a, b))(qf, wf)
    return out.reshape(batch + out.shape[1:])


def complementary_stiffness(robot, q, wrench):
    r"""Complementary stiffness K_C = ∂(J(q)ᵀ w)/∂q at constant w, shape (..., n, n) (eq. 87).

    .. math:: K_C = \left[\frac{\partial J^T}{\partial q_1} w \;\cdots\;
              \frac{\partial J^T}{\partial q_n} w\right]

    computed with ``jax.jacfwd`` of the geometric Jacobian; column j is the change
    of the joint torques when joint j rotates (the geometric stiffening of the load).
    """
    return _kc_batched(robot, _q(robot, q), _w(wrench))


def stiffness_cartesian(robot, q, k, wrench=None):
    r"""Cartesian stiffness K_X of the TCP, shape (..., 6, 6) (seed 000 eq. 88, 90).

    .. math:: K_X = J^{-T} (K - K_C) J^{-1} \;(88), \qquad
              K_X \approx J^{-T} K J^{-1} \;(90,\ \texttt{wrench=None})

    Computed as [J (K − K_C)⁻¹ Jᵀ]⁻¹, which equals (88) for a square J and extends
    it to redundant arms (n > 6). Needs n >= 6 and a non-singular J (a singular
    pose gives inf/NaN entries: use :func:`compliance_cartesian` there).
    """
    n = robot.n_joints
    if n < 6:
        raise ConfigurationError(f"argument 'robot': stiffness_cartesian needs at least 6 joints ({robot.name!r} has {n}); use compliance_cartesian")
    q, k = _q(robot, q), _k(robot, k)
    jac = jacobian_base(robot, q)
    kk = jnp.broadcast_to(jnp.eye(n) * k[..., None, :], jnp.broadcast_shapes(q.shape[:-1], k.shape[:-1]) + (n, n))
    if wrench is not None:
        kk = kk - complementary_stiffness(robot, q, wrench)
    c_eff = jac @ jnp.linalg.solve(kk, jnp.swapaxes(jac, -1, -2))
    return jnp.linalg.inv(c_eff)


def kc_influence(robot, q, wrench, k):
    r"""The thesis's influence indices of K_C on the TCP deflection (seed 000 eq. 91-92).

    With δd_{K_C} = J (K − K_C)⁻¹ Jᵀ w (K_C kept, eq. 85 with 88) and
    δd_0 = J K⁻¹ Jᵀ w (K_C neglected, eq. 90):

    .. math:: v_p = \frac{|\delta p_{K_C} - \delta p_0|}{\max(|\delta p_{K_C}|, |\delta p_0|)}, \qquad
              v_r = \max_{x,y,z} |\delta r_{K_C} - \delta r_0|

    Returns ``(v_p, v_r)``, each of shape (...,): v_p is relative (dimensionless),
    v_r an absolute rotation [rad].
    """
    q, k, wrench = _q(robot, q), _k(robot, k), _w(wrench)
    n = robot.n_joints
    jac = jacobian_base(robot, q)
    tau = jnp.einsum("...ij,...i->...j", jac, wrench)
    kk = jnp.eye(n) * k[..., None, :] - complementary_stiffness(robot, q, wrench)
    d_kc = jnp.einsum("...ij,...j->...i", jac, jnp.linalg.solve(kk, tau[..., None])[..., 0])
    d_0 = jnp.einsum("...ij,...j->...i", jac, tau / k)
    num = jnp.linalg.norm(d_kc[..., :3] - d_0[..., :3], axis=-1)
    den = jnp.maximum(jnp.linalg.norm(d_kc[..., :3], axis=-1), jnp.linalg.norm(d_0[..., :3], axis=-1))
    v_p = num / jnp.where(den > 0, den, 1.0)
    v_r = jnp.max(jnp.abs(d_kc[..., 3:] - d_0[..., 3:]), axis=-1)
    return v_p, v_r


# ------------------------------------------------------------------------- gravity
def _gravity(robot, q):
    frames = joint_frames(robot, q)  # (..., n, 4, 4)
    rot, p = frames[..., :3, :3], frames[..., :3, 3]
    com = p + jnp.einsum("...nij,nj->...ni", rot, robot.coms)
    z = jnp.einsum("...nij,nj->...ni", rot, robot.axes)
    force = robot.masses[:, None] * robot.gravity[None, :]  # (n, 3), base frame
    n = robot.n_joints
    upper = jnp.triu(jnp.ones((n, n)))  # [j, i] = 1 for i >= j (links moved by joint j)
    sum_moment = jnp.einsum("ji,...ik->...jk", upper, jnp.cross(com, force))
    sum_force = upper @ force
    moment_about_p = sum_moment - jnp.cross(p, sum_force)
    return jnp.sum(z * moment_about_p, axis=-1)


def gravity_torques(robot, q):
    r"""Generalised force of gravity on the joints τ_g(q), shape (..., n).

    .. math:: \tau_{g,j} = z_j \cdot \sum_{i \ge j} (c_i - p_j) \times m_i g
              = \sum_i m_i\, J_{c_i}^T g

    with c_i the centre of mass of link i (``robot.coms`` in joint frame i), z_j, p_j
    joint j's axis and origin, g = ``robot.gravity`` (base frame). Sign: the torque
    gravity exerts (like Jᵀ w), i.e. minus pinocchio's ``computeGeneralizedGravity``.
    The payload is not included: it is a load (:mod:`stiffbayes.mechanics.loads`).
    """
    return _gravity(robot, _q(robot, q))


def _load_torque_single(robot, q, force, offset, gravity: bool):
    w = wrench_from_pose(fk(robot, q), force, offset)
    tau = jacobian_base(robot, q).T @ w
    if gravity:
        tau = tau + _gravity(robot, q)
    return tau


def load_torques(robot, q, load, *, gravity=True):
    r"""Joint torques of the load (re-evaluated at q) plus, optionally, gravity, shape (..., n).

    .. math:: \tau(q) = J(q)^T w(q) + \tau_g(q)

    The right-hand side of the exact equilibrium (module docstring).
    """
    q = _q(robot, q)
    force, offset = force_and_offset(robot, load)
    w = wrench_from_pose(fk(robot, q), force, offset)
    tau = jnp.einsum("...ij,...i->...j", jacobian_base(robot, q), w)
    return tau + _gravity(robot, q) if gravity else tau


# ---------------------------------------------------------------- exact equilibrium
def _exact_single(robot, q, force, offset, k, dq0, gravity, rtol, atol, max_steps):
    import optimistix as optx  # here, not at the top: the gravity torques of every fit need this module, not the solver

    def residual(dq, _):
        return dq - _load_torque_single(robot, q + dq, force, offset, gravity) / k

    sol = optx.root_find(residual, optx.Newton(rtol=rtol, atol=atol), dq0, max_steps=max_steps, throw=False)
    res = residual(sol.value, None)
    ok = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
    return sol.value, ok, jnp.max(jnp.abs(res)), sol.stats["num_steps"]


@functools.partial(jax.jit, static_argnames=("gravity", "rtol", "atol", "max_steps"))
def _exact_batched(robot, q, force, offset, k, dq0, gravity, rtol, atol, max_steps):
    n = q.shape[-1]
    batch = jnp.broadcast_shapes(q.shape[:-1], k.shape[:-1], dq0.shape[:-1])
    flat = lambda x: jnp.broadcast_to(x, batch + (n,)).reshape(-1, n)
    out = jax.vmap(lambda a, b, c: _exact_single(robot, a, force, offset, b, c, gravity, rtol, atol, max_steps))(
        flat(q), flat(k), flat(dq0)
    )
    return jax.tree_util.tree_map(lambda o: o.reshape(batch + o.shape[1:]), out)


def deflection_exact(robot, q, load, k, *, gravity=True, dq0=None, rtol=1e-12, atol=1e-15, max_steps=64, return_info=False):
    r"""Exact static joint deflection δq under a load and (optionally) gravity, shape (..., n).

    Solves (module docstring)

    .. math:: K\,\delta q = J(q+\delta q)^T\, w(q+\delta q) + \tau_g(q+\delta q)

    for δq by Newton's method (``optimistix.Newton``; residual in rad), batched over
    the leading dimensions of ``q`` (and of ``k``, ``dq0``). ``q`` is the motor-side
    configuration; the link side is q + δq. ``load=None`` gives the gravity-only sag;
    ``gravity=False`` drops τ_g. ``dq0`` is the initial guess (default K⁻¹ τ(q), the
    linear deflection). To first order δq(load) − δq(None) = K⁻¹ Jᵀ w
    (:func:`deflection_linear`).

    Raises
    ------
    ConfigurationError
        (concrete input only) when Newton fails to converge at some pose — the load
        exceeds what the joint springs can hold (K − ∂τ/∂q not positive definite).
    """
    q, k = _q(robot, q), _k(robot, k)
    force, offset = force_and_offset(robot, load)
    if dq0 is None:
        dq0 = load_torques(robot, q, load, gravity=gravity) / k
    else:
        dq0 = _arr(dq0, "dq0", robot.n_joints)
    dq, ok, res, steps = _exact_batched(robot, q, force, offset, k, dq0, bool(gravity), float(rtol), float(atol), int(max_steps))
    if not _traced((q, k, dq0, force, offset)):
        okn = np.asarray(ok)
        if not np.all(okn):
            idx = np.argwhere(~okn.reshape(-1))[0][0] if okn.ndim else 0
            raise ConfigurationError(
                f"deflection_exact: no static equilibrium found at pose index {int(idx)} "
                "(stiffness too low for the load and gravity?)"
            )
    if return_info:
        return dq, {"converged": ok, "max_residual": res, "num_steps": steps}
    return dq


@jax.jit
def _tangent_batched(robot, q_u, force, offset, k):
    n = q_u.shape[-1]
    batch = jnp.broadcast_shapes(q_u.shape[:-1], k.shape[:-1])
    qf = jnp.broadcast_to(q_u, batch + (n,)).reshape(-1, n)
    kf = jnp.broadcast_to(k, batch + (n,)).reshape(-1, n)

    def single(qq, kk):
        kg = jax.jacfwd(lambda x: _gravity(robot, x))(qq)
        tau = _load_torque_single(robot, qq, force, offset, False)
        return jnp.linalg.solve(jnp.diag(kk) - kg, tau)

    return jax.vmap(single)(qf, kf).reshape(batch + (n,))


def deflection_differential_linear(robot, q, load, k, *, gravity=True):
    r"""First-order (in the load) differential deflection δq(load) − δq(no load), shape (..., n).

    Linearises the exact equilibrium in the load about the unloaded equilibrium
    q_u = q + δq_g (the gravity sag, :func:`deflection_exact` with ``load=None``):

    .. math:: \big(K - \partial\tau_g/\partial q\,|_{q_u}\big)\,\Delta q
              = J(q_u)^T\, w(q_u)

    This is what the exact differential of the simulator tends to for small loads
    (the difference is second order in the load). The plain linear model
    K⁻¹ J(q)ᵀ w(q) (:func:`deflection_linear`, the thesis's and the inference's)
    differs from it to *first* order, by the gravity sag and gravity's own tangent
    stiffness: relative size ~ |∂τ_g/∂q| / k (about 1e-3 for a UR5 at its nominal
    stiffness). With ``gravity=False`` it is K⁻¹ J(q)ᵀ w(q).
    """
    q, k = _q(robot, q), _k(robot, k)
    force, offset = force_and_offset(robot, load)
    if not gravity:
        return _load_torques_plain(robot, q, force, offset) / k
    q_u = q + deflection_exact(robot, q, None, k, gravity=True)
    return _tangent_batched(robot, q_u, force, offset, k)


def _load_torques_plain(robot, q, force, offset):
    w = wrench_from_pose(fk(robot, q), force, offset)
    return jnp.einsum("...ij,...i->...j", jacobian_base(robot, q), w)


# ---------------------------------------------------------- principal compliance
class PrincipalCompliance(NamedTuple):
    """Principal compliances and directions of a 3x3 block of C (seed 000 §3.1.2).

    values : (..., 3) deflection per unit load along each principal direction,
        largest first (m/N for the translational block, rad/(Nm) for the rotational)
    directions : (..., 3, 3) unit principal directions as columns (base frame)
    """

    values: jnp.ndarray
    directions: jnp.ndarray

    @property
    def semi_axes(self):
        """(..., 3, 3) ellipsoid semi-axes as columns: the deflection under a unit load
        along each principal direction (direction times compliance)."""
        return self.directions * self.values[..., None, :]


def principal_compliance(robot, q, k, *, block: str = "translation") -> PrincipalCompliance:
    r"""Principal directions and magnitudes of the TCP compliance (seed 000 eq. 72-81).

    Under a unit force |F| = 1 the squared deflection |Δp|² = Fᵀ C² F is extreme
    along the eigenvectors of C (eq. 76); the extremes are the eigenvalues of C,
    √λ(C²) (eq. 79, 81), and the principal axes are orthonormal (eq. 80). ``block``
    selects the translational (force → displacement, C[:3, :3]) or rotational
    (moment → rotation, C[3:, 3:]) 3x3 block of C = J K⁻¹ Jᵀ. The compliance
    ellipsoid's semi-axes are ``result.semi_axes``.
    """
    if block not in ("translation", "rotation"):
        raise ConfigurationError(f"argument 'block' must be 'translation' or 'rotation', got {block!r}")
    c = compliance_cartesian(robot, q, k)
    sub = c[..., :3, :3] if block == "translation" else c[..., 3:, 3:]
    vals, vecs = jnp.linalg.eigh(0.5 * (sub + jnp.swapaxes(sub, -1, -2)))
    return PrincipalCompliance(values=vals[..., ::-1], directions=vecs[..., :, ::-1])

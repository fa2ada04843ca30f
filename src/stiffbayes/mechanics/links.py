r"""Link compliance: flexible links in the virtual-joint model (Klimchik–Pashkevich VJM).

Pure JAX, float64, SI. A compliant link is a 6-dof virtual spring at its distal end:
under the wrench W_e = [f; m] the link transmits (everything beyond it pulls on its
end), the end frame moves by the small twist δt_e = [δp; δθ] = C_e W_e, with C_e the
6×6 compliance of the link end (base-frame components, rows/columns [translation;
rotation]). The rest of the chain is rigid.

Euler–Bernoulli tube (:func:`tube_compliance`)
    A straight cantilever of length L along the local x axis, clamped at its root,
    loaded at its tip; a circular tube of outer / inner diameter D, d, Young's modulus
    E, shear modulus G = E / (2(1 + ν)):

    .. math:: A = \tfrac{\pi}{4}(D^2 - d^2), \quad I = \tfrac{\pi}{64}(D^4 - d^4), \quad J_t = 2I

    .. math:: \delta x = \frac{L}{EA} F_x, \quad
              \delta y = \frac{L^3}{3EI} F_y + \frac{L^2}{2EI} M_z, \quad
              \theta_z = \frac{L^2}{2EI} F_y + \frac{L}{EI} M_z,

    .. math:: \delta z = \frac{L^3}{3EI} F_z - \frac{L^2}{2EI} M_y, \quad
              \theta_y = -\frac{L^2}{2EI} F_z + \frac{L}{EI} M_y, \quad
              \theta_x = \frac{L}{G J_t} M_x

    (shear deformation neglected: slender links, L/D ≈ 5). The matrix is symmetric
    positive definite; a tube is symmetric about its axis, so only the axis direction
    matters when it is turned into the base frame: C = diag(R, R) C_local diag(R, R)ᵀ
    with R's first column the axis (:func:`rotate_compliance`).

Transport to the TCP (:func:`tcp_compliance`)
    With r_e = p_tcp − p_e (base frame) the TCP wrench w = [f; m] acts on the link end
    as W_e = Γ_e w, Γ_e = [[I, 0], [[r_e]×, I]] (f, m + r_e × f), and the end's twist
    moves the TCP by δp_tcp = δp_e + δθ_e × r_e, δθ_tcp = δθ_e, i.e. by Γ_eᵀ δt_e. The
    links add in series:

    .. math:: \delta t_{tcp} = \Big(\sum_e \Gamma_e^T C_e \Gamma_e\Big) w = C_{links}\, w

    to be added to the joints' J K⁻¹ Jᵀ w (first order; the links' own weight is a
    constant sag at a pose and cancels in a loaded-minus-unloaded reading).

Robot links (:func:`link_points`, :func:`link_tcp_displacement`)
    The link carried by joint j (1-based) runs from joint j's origin to joint j+1's
    origin (:func:`stiffbayes.kinematics.chain.joint_frames`); its axis is the unit
    vector between them, its end point joint j+1's origin.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from stiffbayes._validate import is_traced
from stiffbayes.errors import ConfigurationError
from stiffbayes.kinematics.chain import fk, joint_frames

__all__ = [
    "Tube",
    "UR5_TUBES",
    "tube_compliance",
    "rotate_compliance",
    "transport_matrix",
    "tcp_compliance",
    "link_points",
    "link_compliances",
    "link_tcp_compliance",
    "link_tcp_displacement",
]

#: aluminium (6061-T6-like) [Pa], ν
ALUMINIUM_E, ALUMINIUM_NU = 70.0e9, 0.33


def _positive(x, name, where):
    if isinstance(x, bool) or not isinstance(x, (int, float, np.floating, np.integer)) or not math.isfinite(x) or x <= 0:
        raise ConfigurationError(f"{where}: argument {name!r} must be a positive number, got {x!r}")
    return float(x)


class Tube(eqx.Module):
    r"""A thin-walled circular tube link, an Euler–Bernoulli cantilever (module docstring).

    Parameters
    ----------
    outer_d, inner_d : outer and inner diameter [m], 0 <= inner_d < outer_d
    length : L [m], > 0
    e : Young's modulus E [Pa] (default aluminium, 70 GPa)
    nu : Poisson's ratio ν (default 0.33), G = E / (2(1 + ν))
    """

    outer_d: jnp.ndarray
    inner_d: jnp.ndarray
    length: jnp.ndarray
    e: jnp.ndarray
    nu: jnp.ndarray

    def __init__(self, outer_d, inner_d, length, e=ALUMINIUM_E, nu=ALUMINIUM_NU):
        if is_traced((outer_d, inner_d, length, e, nu)):
            self.outer_d, self.inner_d, self.length, self.e, self.nu = (jnp.asarray(v, dtype=jnp.float64) for v in (outer_d, inner_d, length, e, nu))
            return
        where = "Tube"
        D, L, E = _positive(outer_d, "outer_d", where), _positive(length, "length", where), _positive(e, "e", where)
        if isinstance(inner_d, bool) or not isinstance(inner_d, (int, float, np.floating, np.integer)) or not 0 <= inner_d < D:
            raise ConfigurationError(f"{where}: argument 'inner_d' must be in [0, outer_d) m, got {inner_d!r}")
        if isinstance(nu, bool) or not isinstance(nu, (int, float, np.floating)) or not -1.0 < nu < 0.5:
            raise ConfigurationError(f"{where}: argument 'nu' must be in (-1, 0.5), got {nu!r}")
        self.outer_d, self.inner_d, self.length, self.e, self.nu = (jnp.asarray(float(v)) for v in (D, inner_d, L, E, nu))

    @property
    def area(self):
        """Cross-section A = π/4 (D² − d²) [m²]."""
        return jnp.pi / 4.0 * (self.outer_d**2 - self.inner_d**2)

    @property
    def second_moment(self):
        """Second moment of area I = π/64 (D⁴ − d⁴) [m⁴] (polar: J_t = 2I)."""
        return jnp.pi / 64.0 * (self.outer_d**4 - self.inner_d**4)

    @property
    def shear_modulus(self):
        """G = E / (2(1 + ν)) [Pa]."""
        return self.e / (2.0 * (1.0 + self.nu))


#: ASSUMED geometry of the UR5's two long links (Universal Robots publishes none):
#: aluminium tubes of 0.090 m outer diameter and 4 mm wall (inner 0.082 m), the upper
#: arm 0.425 m and the forearm 0.392 m long (the UR5's a2, a3). EI ≈ 7.1e4 Nm²: a
#: 100 N tip force bends the upper arm by ≈ 36 µm. Joint (1-based) -> Tube.
UR5_TUBES = {2: Tube(0.090, 0.082, 0.425), 3: Tube(0.090, 0.082, 0.392)}


def tube_compliance(tube: Tube):
    r"""6×6 compliance of a tube's free end in its local frame (axis x), rows [δp; δθ].

    Module docstring: axial L/(EA), bending L³/(3EI), L²/(2EI), L/(EI), torsion L/(G J_t).
    """
    L, E, I = tube.length, tube.e, tube.second_moment
    a, b, c = L**3 / (3.0 * E * I), L**2 / (2.0 * E * I), L / (E * I)
    z = jnp.zeros_like(L)
    axial, tors = L / (E * tube.area), L / (tube.shear_modulus * 2.0 * I)
    rows = [
        [axial, z, z, z, z, z],
        [z, a, z, z, z, b],
        [z, z, a, z, -b, z],
        [z, z, z, tors, z, z],
        [z, z, -b, z, c, z],
        [z, b, z, z, z, c],
    ]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def _frame_from_axis(axis):
    """A rotation whose first column is the unit ``axis`` (..., 3) (the other two: any)."""
    x = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
    helper = jnp.where(jnp.abs(x[..., 2:3]) < 0.9, jnp.array([0.0, 0.0, 1.0]), jnp.array([1.0, 0.0, 0.0]))
    y = jnp.cross(helper, x)
    y = y / jnp.linalg.norm(y, axis=-1, keepdims=True)
    return jnp.stack([x, y, jnp.cross(x, y)], -1)


def rotate_compliance(c_local, rot):
    r"""A 6×6 compliance given in a frame of orientation ``rot`` (..., 3, 3), in base components.

    .. math:: C = \begin{bmatrix} R & 0 \\ 0 & R \end{bmatrix} C_{local}
              \begin{bmatrix} R & 0 \\ 0 & R \end{bmatrix}^T
    """
    z = jnp.zeros_like(rot)
    big = jnp.concatenate([jnp.concatenate([rot, z], -1), jnp.concatenate([z, rot], -1)], -2)
    return big @ c_local @ jnp.swapaxes(big, -1, -2)


def _skew(r):
    z = jnp.zeros_like(r[..., 0])
    return jnp.stack([jnp.stack([z, -r[..., 2], r[..., 1]], -1),
                      jnp.stack([r[..., 2], z, -r[..., 0]], -1),
                      jnp.stack([-r[..., 1], r[..., 0], z], -1)], -2)


def transport_matrix(r):
    r"""Γ = [[I, 0], [[r]×, I]] (..., 6, 6): a wrench [f; m] at a point moved by −r, i.e.
    the wrench at a link end of a TCP wrench, r = p_tcp − p_e. Γᵀ carries the end's
    twist [δp; δθ] to the TCP (δp + δθ × r, δθ)."""
    r = jnp.asarray(r, dtype=jnp.float64)
    eye = jnp.broadcast_to(jnp.eye(3), r.shape[:-1] + (3, 3))
    z = jnp.zeros_like(eye)
    return jnp.concatenate([jnp.concatenate([eye, z], -1), jnp.concatenate([_skew(r), eye], -1)], -2)


def tcp_compliance(c_ends, p_ends, p_tcp):
    r"""TCP compliance of compliant links in series: Σ_e Γ_eᵀ C_e Γ_e, (..., 6, 6).

    ``c_ends`` (..., L, 6, 6) the links' end compliances (base components), ``p_ends``
    (..., L, 3) their end points, ``p_tcp`` (..., 3) [m] (module docstring).
    """
    g = transport_matrix(jnp.asarray(p_tcp)[..., None, :] - jnp.asarray(p_ends))
    return jnp.sum(jnp.swapaxes(g, -1, -2) @ jnp.asarray(c_ends) @ g, axis=-3)


def link_points(robot, q, joint: int):
    """(root, end) points [m] of the link carried by ``joint`` (1-based): joint j's and
    joint j+1's origins (the TCP's for the last joint), each (..., 3)."""
    n = robot.n_joints
    if isinstance(joint, bool) or not isinstance(joint, (int, np.integer)) or not 1 <= joint <= n:
        raise ConfigurationError(f"argument 'joint': must be an integer in 1..{n}, got {joint!r}")
    frames = joint_frames(robot, q)
    root = frames[..., joint - 1, :3, 3]
    end = frames[..., joint, :3, 3] if joint < n else fk(robot, q)[..., :3, 3]
    return root, end


def link_compliances(robot, q, links: dict):
    r"""Base-frame end compliances (..., L, 6, 6) and end points (..., L, 3) of ``links``.

    ``links`` maps a joint (1-based; the link it carries) to a :class:`Tube` (axis from
    the link's root to its end) or to a (6, 6) compliance already in the frame of joint
    j (``joint_frames(q)[j-1]``'s orientation) at the link's end.
    """
    cs, ends = [], []
    for joint, spec in links.items():
        root, end = link_points(robot, q, joint)
        if isinstance(spec, Tube):
            c = rotate_compliance(tube_compliance(spec), _frame_from_axis(end - root))
        else:
            c6 = jnp.asarray(spec, dtype=jnp.float64)
            if c6.shape != (6, 6):
                raise ConfigurationError(f"argument 'links': joint {joint}: expected a Tube or a 6x6 compliance, got shape {c6.shape}")
            c = rotate_compliance(c6, joint_frames(robot, q)[..., joint - 1, :3, :3])
        cs.append(c)
        ends.append(end)
    return jnp.stack(cs, -3), jnp.stack(ends, -2)


def link_tcp_compliance(robot, q, links: dict):
    """The links' TCP compliance C_links(q) (..., 6, 6), base frame (module docstring)."""
    if not links:
        return jnp.zeros(jnp.shape(q)[:-1] + (6, 6))
    c, ends = link_compliances(robot, q, links)
    return tcp_compliance(c, ends, fk(robot, q)[..., :3, 3])


def link_tcp_displacement(robot, q, wrench, links: dict):
    r"""Small TCP twist [δp; δθ] (..., 6) the compliant links add under a TCP wrench
    ``wrench`` [f; m] (base frame): C_links(q) w."""
    return jnp.einsum("...ij,...j->...i", link_tcp_compliance(robot, q, links), jnp.asarray(wrench, dtype=jnp.float64))

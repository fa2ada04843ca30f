"""Rigid transforms as plain arrays (4x4 homogeneous matrices, 3x3 rotations).

All functions are pure, jit/vmap/grad-able and work on float64 arrays. Angles in rad,
lengths in m.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "skew",
    "rot_axis",
    "rot_x",
    "rot_y",
    "rot_z",
    "homogeneous",
    "translation",
    "inverse",
    "rpy_to_matrix",
    "log_so3",
    "pose_error",
]


def skew(v):
    """Skew-symmetric matrix [v]x with [v]x u = v x u."""
    v = jnp.asarray(v)
    z = jnp.zeros_like(v[..., 0])
    return jnp.stack(
        [
            jnp.stack([z, -v[..., 2], v[..., 1]], -1),
            jnp.stack([v[..., 2], z, -v[..., 0]], -1),
            jnp.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def rot_axis(axis, angle):
    """Rodrigues' formula R = I + sin(t) [a]x + (1 - cos(t)) [a]x^2 for a unit axis a."""
    k = skew(axis)
    s = jnp.sin(angle)[..., None, None]
    c = jnp.cos(angle)[..., None, None]
    return jnp.eye(3) + s * k + (1.0 - c) * (k @ k)


def _xp(*xs):
    """numpy for concrete numpy/Python inputs, jax.numpy for JAX arrays and tracers.

    Building a robot from its file makes a few fixed transforms; in NumPy they cost
    microseconds, where each eager JAX operation of a new shape compiles (issue 11).
    """
    return jnp if any(isinstance(x, jax.Array) for x in xs) else np


def _rot_elem(angle, i, j):
    xp = _xp(angle)
    angle = xp.asarray(angle, dtype=xp.float64)
    c, s = xp.cos(angle), xp.sin(angle)
    if xp is np:
        r = np.broadcast_to(np.eye(3), np.shape(angle) + (3, 3)).copy()
        r[..., i, i] = c
        r[..., j, j] = c
        r[..., i, j] = -s
        r[..., j, i] = s
        return r
    r = jnp.broadcast_to(jnp.eye(3), jnp.shape(angle) + (3, 3))
    r = r.at[..., i, i].set(c).at[..., j, j].set(c)
    return r.at[..., i, j].set(-s).at[..., j, i].set(s)


def rot_x(angle):
    """Rotation about x by ``angle`` (a NumPy array for NumPy input, else a JAX array)."""
    return _rot_elem(angle, 1, 2)


def rot_y(angle):
    """Rotation about y by ``angle`` (a NumPy array for NumPy input, else a JAX array)."""
    return _rot_elem(angle, 2, 0)


def rot_z(angle):
    """Rotation about z by ``angle`` (a NumPy array for NumPy input, else a JAX array)."""
    return _rot_elem(angle, 0, 1)


def homogeneous(rotation, position):
    """4x4 transform [[R, p], [0, 1]] from a 3x3 rotation and a 3-vector (NumPy in, NumPy out)."""
    xp = _xp(rotation, position)
    rotation = xp.asarray(rotation)
    position = xp.asarray(position)
    batch = np.broadcast_shapes(rotation.shape[:-2], position.shape[:-1])
    top = xp.concatenate(
        [xp.broadcast_to(rotation, batch + (3, 3)), xp.broadcast_to(position, batch + (3,))[..., None]], -1
    )
    bottom = xp.broadcast_to(xp.array([0.0, 0.0, 0.0, 1.0]), batch + (1, 4))
    return xp.concatenate([top, bottom], -2)


def translation(x=0.0, y=0.0, z=0.0):
    """Pure translation as a 4x4 transform (NumPy; used to build fixed placements)."""
    t = np.eye(4)
    t[:3, 3] = [x, y, z]
    return t


def inverse(t):
    """Inverse of a rigid transform: [[R^T, -R^T p], [0, 1]]."""
    r = t[..., :3, :3]
    p = t[..., :3, 3]
    rt = jnp.swapaxes(r, -1, -2)
    return homogeneous(rt, -jnp.einsum("...ij,...j->...i", rt, p))


def rpy_to_matrix(rpy):
    """Roll-pitch-yaw (fixed axes x, y, z): R = Rz(yaw) Ry(pitch) Rx(roll) (URDF convention)."""
    xp = _xp(rpy)
    rpy = xp.asarray(rpy, dtype=xp.float64)
    return rot_z(rpy[..., 2]) @ rot_y(rpy[..., 1]) @ rot_x(rpy[..., 0])


def log_so3(r):
    r"""Rotation vector w (axis * angle, |w| <= pi) with exp([w]x) = R.

    With :math:`v = (R_{32}-R_{23}, R_{13}-R_{31}, R_{21}-R_{12}) = 2 \sin t \, a` and
    :math:`c = (\mathrm{tr} R - 1)/2 = \cos t`, the angle is
    :math:`t = \mathrm{atan2}(|v|/2, c)` and :math:`w = t / (2 \sin t) \, v`. Three
    branches keep values *and* derivatives finite and accurate to ~1e-15:

    * t < 1e-3: :math:`w = (1/2 + \sin^2 t / 12) v` (series, exact to O(t^4); the
      derivative at the identity is the identity, not NaN);
    * c < -1/2 (t > 2π/3): the axis from the symmetric part,
      :math:`a a^T = ((R + R^T)/2 - c I) / (1 - c)`, column of the largest diagonal,
      sign chosen so that :math:`a \cdot v \ge 0` (the sign is arbitrary at t = π);
    * otherwise the plain formula.
    """
    r = jnp.asarray(r)
    vee = jnp.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    c = (r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2] - 1.0) / 2.0
    s2 = jnp.sum(vee**2, -1) / 4.0  # sin^2 t (smooth everywhere)
    small = (c > 0.0) & (s2 < 1e-6)
    near_pi = c < -0.5
    s2_safe = jnp.where(small | (s2 <= 0.0), 1.0, s2)
    s = jnp.where(s2 > 0.0, jnp.sqrt(s2_safe), 0.0)
    s = jnp.where(small, 1.0, s)
    t = jnp.arctan2(s, jnp.where(small, 1.0, c))
    # generic branch (s > 0 there)
    factor = jnp.where(small | near_pi, 0.5, t / (2.0 * jnp.where(small | near_pi, 1.0, s)))
    factor = jnp.where(small, 0.5 + s2 / 12.0, factor)
    w_generic = factor[..., None] * vee
    # near pi: axis from the symmetric part
    sym = 0.5 * (r + jnp.swapaxes(r, -1, -2))
    denom = jnp.where(near_pi, 1.0 - c, 1.0)
    b = (sym - c[..., None, None] * jnp.eye(3)) / denom[..., None, None]
    diag = jnp.stack([b[..., 0, 0], b[..., 1, 1], b[..., 2, 2]], -1)
    k = jnp.argmax(diag, -1)
    col = jnp.take_along_axis(b, k[..., None, None], axis=-1)[..., 0]
    bkk = jnp.take_along_axis(diag, k[..., None], axis=-1)[..., 0]
    bkk = jnp.where(near_pi & (bkk > 0.0), bkk, 1.0)
    axis = col / jnp.sqrt(bkk)[..., None]
    sign = jnp.where(jnp.sum(axis * vee, -1) < 0.0, -1.0, 1.0)
    w_pi = (sign * t)[..., None] * axis
    return jnp.where(near_pi[..., None], w_pi, w_generic)


def pose_error(t_current, t_target):
    """6-vector [p_target - p; log(R_target R^T)] in the base frame (zero iff equal)."""
    dp = t_target[..., :3, 3] - t_current[..., :3, 3]
    dr = t_target[..., :3, :3] @ jnp.swapaxes(t_current[..., :3, :3], -1, -2)
    return jnp.concatenate([dp, log_so3(dr)], -1)

"""Rigid transforms as plain arrays (4x4 homogeneous matrices, 3x3 rotations).

All functions are pure, jit/vmap/grad-able and work on float64 arrays. Angles in rad,
lengths in m.
"""

from __future__ import annotations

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


def _rot_elem(angle, i, j):
    c, s = jnp.cos(angle), jnp.sin(angle)
    r = jnp.broadcast_to(jnp.eye(3), jnp.shape(angle) + (3, 3))
    r = r.at[..., i, i].set(c).at[..., j, j].set(c)
    return r.at[..., i, j].set(-s).at[..., j, i].set(s)


def rot_x(angle):
    """Rotation about x by ``angle``."""
    return _rot_elem(jnp.asarray(angle, dtype=jnp.float64), 1, 2)


def rot_y(angle):
    """Rotation about y by ``angle``."""
    return _rot_elem(jnp.asarray(angle, dtype=jnp.float64), 2, 0)


def rot_z(angle):
    """Rotation about z by ``angle``."""
    return _rot_elem(jnp.asarray(angle, dtype=jnp.float64), 0, 1)


def homogeneous(rotation, position):
    """4x4 transform [[R, p], [0, 1]] from a 3x3 rotation and a 3-vector."""
    rotation = jnp.asarray(rotation)
    position = jnp.asarray(position)
    batch = jnp.broadcast_shapes(rotation.shape[:-2], position.shape[:-1])
    top = jnp.concatenate(
        [jnp.broadcast_to(rotation, batch + (3, 3)), jnp.broadcast_to(position, batch + (3,))[..., None]], -1
    )
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0]), batch + (1, 4))
    return jnp.concatenate([top, bottom], -2)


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
    rpy = jnp.asarray(rpy, dtype=jnp.float64)
    return rot_z(rpy[..., 2]) @ rot_y(rpy[..., 1]) @ rot_x(rpy[..., 0])


def log_so3(r):
    """Rotation vector w (axis * angle, |w| <= pi) with exp([w]x) = R.

    Smooth near the identity (uses the series of t / (2 sin t)); near pi it falls back
    to the symmetric part, which is adequate for pose errors in IK.
    """
    tr = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
    cos_t = jnp.clip((tr - 1.0) / 2.0, -1.0, 1.0)
    t = jnp.arccos(cos_t)
    vee = jnp.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    small = t < 1e-6
    t_safe = jnp.where(small, 1.0, t)
    factor = jnp.where(small, 0.5 + t**2 / 12.0, t_safe / (2.0 * jnp.sin(jnp.where(small, 1.0, t_safe))))
    near_pi = t > jnp.pi - 1e-6
    # near pi: axis from the diagonal of (R + I) / 2
    diag = jnp.sqrt(jnp.clip((jnp.stack([r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]], -1) + 1.0) / 2.0, 0.0, 1.0))
    sign = jnp.where(vee >= 0, 1.0, -1.0)
    w_pi = t[..., None] * diag * sign
    return jnp.where(near_pi[..., None], w_pi, factor[..., None] * vee)


def pose_error(t_current, t_target):
    """6-vector [p_target - p; log(R_target R^T)] in the base frame (zero iff equal)."""
    dp = t_target[..., :3, 3] - t_current[..., :3, 3]
    dr = t_target[..., :3, :3] @ jnp.swapaxes(t_current[..., :3, :3], -1, -2)
    return jnp.concatenate([dp, log_so3(dr)], -1)

"""Forward kinematics and geometric Jacobians of a :class:`~stiffbayes.robot.Robot`.

Every function is pure and batched over the leading dimensions of ``q``: ``q`` of
shape (..., n) gives results of shape (..., 4, 4), (..., 6, n) and so on. They can be
jitted, vmapped and differentiated. Frames are in the names (DESIGN §3).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .robot import Robot
from .transforms import rot_axis

__all__ = [
    "fk",
    "joint_frames",
    "jacobian_base",
    "jacobian_tool",
]


def _joint_frames_single(robot: Robot, q):
    """(n, 4, 4) base-frame poses of the joint frames (after each rotation) and the TCP."""
    theta = q + robot.offsets
    t = robot.base
    frames = []
    for i in range(robot.n_joints):
        rot = rot_axis(robot.axes[i], theta[i])
        t = t @ robot.placements[i]
        t = jnp.concatenate(
            [jnp.concatenate([t[:3, :3] @ rot, t[:3, 3:]], axis=1), t[3:]], axis=0
        )
        frames.append(t)
    return jnp.stack(frames), t @ robot.tool


def _batched(fn, robot: Robot, q, core_out: int):
    q = jnp.asarray(q, dtype=jnp.float64)
    batch = q.shape[:-1]
    flat = q.reshape((-1, q.shape[-1]))
    out = jax.vmap(lambda qq: fn(robot, qq))(flat)
    return jax.tree_util.tree_map(lambda o: o.reshape(batch + o.shape[1:]), out)


def joint_frames(robot: Robot, q):
    r"""Base-frame poses of every joint frame, shape (..., n, 4, 4).

    Frame i is ``B P_1 R_1 ··· P_i R_i``: its origin lies on joint i's axis and the
    axis is ``R a_i`` in the base frame (seed 000 eq. 7 for the DH case).
    """
    return _batched(lambda r, qq: _joint_frames_single(r, qq)[0], robot, q, 3)


def fk(robot: Robot, q):
    r"""TCP pose in the base frame, shape (..., 4, 4).

    .. math:: T(q) = B \prod_i P_i R(a_i, q_i + o_i) \; T_{tool}

    (seed 000 eq. 7; seed 001 Figure 2.6 for the IRB1400).
    """
    return _batched(lambda r, qq: _joint_frames_single(r, qq)[1], robot, q, 2)


def _jacobian_single(robot: Robot, q):
    frames, tcp = _joint_frames_single(robot, q)
    z = jnp.einsum("nij,nj->ni", frames[:, :3, :3], robot.axes)  # joint axes, base frame
    p = frames[:, :3, 3]
    jv = jnp.cross(z, tcp[:3, 3][None, :] - p)
    return jnp.concatenate([jv.T, z.T], axis=0)


def jacobian_base(robot: Robot, q):
    r"""Geometric Jacobian of the TCP in the base frame, shape (..., 6, n), rows [v; ω].

    Column i of a revolute joint (seed 000 eq. 49-50):

    .. math:: J_i = \begin{bmatrix} z_i \times (p_{tcp} - p_i) \\ z_i \end{bmatrix}

    with z_i the joint axis and p_i a point on it, both in the base frame.
    """
    return _batched(_jacobian_single, robot, q, 2)


def jacobian_tool(robot: Robot, q):
    r"""Geometric Jacobian of the TCP expressed in the tool (TCP) frame, shape (..., 6, n).

    .. math:: J^{tool} = \mathrm{diag}(R^T, R^T) \, J^{base}

    where R is the TCP orientation; the reference point stays the TCP.
    """

    def single(r, qq):
        j = _jacobian_single(r, qq)
        rt = _joint_frames_single(r, qq)[1][:3, :3].T
        return jnp.concatenate([rt @ j[:3], rt @ j[3:]], axis=0)

    return _batched(single, robot, q, 2)

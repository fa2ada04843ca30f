r"""The UR's conventions for poses and moveJ timing (pure numpy, no I/O).

UR poses are [x, y, z, rx, ry, rz] in the base frame (metres, rotation vector
r = θ·axis, θ in [0, π]); :func:`ur_pose_to_matrix` / :func:`matrix_to_ur_pose`
convert to and from 4x4 homogeneous transforms (Rodrigues' formula,
R = I + sin θ [k]× + (1 - cos θ) [k]×²). :func:`movej_duration` is the time of the
controller's trapezoidal moveJ profile, which bounds how long
:class:`stiffbayes.hardware.ur.URRobot` waits for a motion.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["ur_pose_to_matrix", "matrix_to_ur_pose", "movej_duration", "movej_time"]


def ur_pose_to_matrix(pose) -> np.ndarray:
    """4x4 transform of a UR pose [x, y, z, rx, ry, rz] (rotation vector, Rodrigues)."""
    p = np.asarray(pose, dtype=np.float64).reshape(6)
    w = p[3:]
    th = float(np.linalg.norm(w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-9:
        r = np.eye(3) + k + 0.5 * k @ k
    else:
        r = np.eye(3) + (math.sin(th) / th) * k + ((1.0 - math.cos(th)) / th**2) * (k @ k)
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = r, p[:3]
    return t


def matrix_to_ur_pose(t) -> np.ndarray:
    """UR pose [x, y, z, rx, ry, rz] of a 4x4 transform; the rotation angle is in [0, π].

    Through the unit quaternion (largest-diagonal branch), accurate near 0 and π.
    """
    t = np.asarray(t, dtype=np.float64).reshape(4, 4)
    r = t[:3, :3]
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    cand = [tr, r[0, 0], r[1, 1], r[2, 2]]
    i = int(np.argmax(cand))
    if i == 0:
        s = 2.0 * math.sqrt(max(1.0 + tr, 1e-300))
        qw, qx, qy, qz = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif i == 1:
        s = 2.0 * math.sqrt(max(1.0 + r[0, 0] - r[1, 1] - r[2, 2], 1e-300))
        qw, qx, qy, qz = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif i == 2:
        s = 2.0 * math.sqrt(max(1.0 - r[0, 0] + r[1, 1] - r[2, 2], 1e-300))
        qw, qx, qy, qz = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 - r[0, 0] - r[1, 1] + r[2, 2], 1e-300))
        qw, qx, qy, qz = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
    if qw < 0:
        qw, qx, qy, qz = -qw, -qx, -qy, -qz
    v = np.array([qx, qy, qz])
    vn = float(np.linalg.norm(v))
    rv = (2.0 / qw) * v if vn < 1e-12 else (2.0 * math.atan2(vn, qw) / vn) * v
    return np.concatenate([t[:3, 3], rv])


def movej_time(q_from, q_to, speed, acceleration, xp=np):
    """Time of UR's moveJ profile [s], batched: T = D/v + v/a if D >= v²/a, else 2·sqrt(D/a).

    D = max_i |q_to,i - q_from,i| over the last axis (the leading joint; the others are
    scaled to arrive at the same time), v the joint speed [rad/s] > 0, a the joint
    acceleration [rad/s²] > 0; q_from and q_to broadcast, shape (...). The one formula
    of the profile (the fake controller's ``MoveJ`` is its reference); ``xp`` is the
    array module (``jax.numpy`` to trace / vmap it).
    """
    d = xp.max(xp.abs(xp.asarray(q_to) - xp.asarray(q_from)), axis=-1)
    d_ramp = speed * speed / acceleration
    cruise = d / speed + speed / acceleration
    ramp = 2.0 * xp.sqrt(xp.maximum(d, 0.0) / acceleration)
    return xp.where(d >= d_ramp, cruise, ramp)


def movej_duration(q_from, q_to, speed: float, acceleration: float) -> float:
    """Time of UR's moveJ profile [s] of one motion (:func:`movej_time`); inf if a cap is not positive."""
    if speed <= 0 or acceleration <= 0:
        d = float(np.max(np.abs(np.asarray(q_to, dtype=np.float64) - np.asarray(q_from, dtype=np.float64))))
        return 0.0 if d <= 0.0 else math.inf
    return float(movej_time(np.asarray(q_from, dtype=np.float64), np.asarray(q_to, dtype=np.float64), float(speed), float(acceleration)))

r"""The safety layer: limits every commanded motion must pass before it is sent.

Nothing moves before :func:`check_motion` has accepted it (DESIGN §10). A motion is a
``moveJ`` from ``q_from`` to ``q_to``: the controller interpolates *linearly in joint
space*, so the path is

.. math:: q(s) = q_{from} + s\,(q_{to} - q_{from}), \qquad s \in [0, 1].

Checks, each with a one-line :class:`~stiffbayes.errors.SafetyError` naming the check
and the joint/value (``err.check`` holds the check's name):

``joint_limits``   ``lower + joint_margin <= q_to <= upper - joint_margin``. The set is
                   a box, hence convex: if ``q_from`` is inside the hard limits the whole
                   straight path is, so only the target is tested with the margin.
``table``          every moving joint-frame origin (frames 2..n: shoulder, elbow,
                   wrists, flange — points on the joint axes; frame 1's origin is on
                   joint 1's axis, fixed to the base, and skipped) and the TCP stay at
                   ``z >= table_z + clearance`` (base frame) *anywhere along the path*.
                   Consecutive points are joined by straight links, so the links are
                   above the table when the points are (convexity of a half-space).
``workspace_box``  the TCP stays inside ``[box_lo, box_hi]`` anywhere along the path.
``wire_range``     every wire potentiometer of the rig with a measuring range
                   (``range_m`` = [lo, hi] of the anchor-to-attachment distance
                   |s − a|) stays inside it anywhere along the path (``wires``).
``singularity``    :math:`\sigma_{min}(J_N(q_{to})) \ge` ``sigma_min`` with the
                   normalised Jacobian :math:`J_N = [J_v / L;\ J_\omega]` (seed 000,
                   normalising length L, eq. 118-119 and the text after eq. 119; the
                   condition number of J itself is meaningless because its rows have
                   different units). Passing *near* a singularity in joint space is
                   harmless for moveJ, so only the target is tested.
``speed``, ``acceleration``  joint speed <= ``speed_cap`` and <= min(robot.velocity_max),
                   joint acceleration <= ``acc_cap`` (rad/s, rad/s^2, as ur_rtde moveJ).
``payload``        the mass carried <= ``robot.payload_max`` (an unknown rating, 0 kg,
                   refuses any payload).
``not_armed``      a real robot moves only when the campaign was armed (``--armed``;
                   raised by :class:`~stiffbayes.hardware.safe_robot.SafeRobot`).

Path sampling (the stated step)
-------------------------------
The path is sampled at ``N = ceil(max_j |Δq_j| / path_step) + 1`` equally spaced values
of s (default ``path_step = 0.005`` rad, 0.29°, of the most-moving joint per step).
Between samples a point can move at most

.. math:: D = \sum_j |\delta_j| \, R_j, \qquad \delta = \Delta q / (N - 1),

where :math:`R_j` bounds the distance of any checked point from joint axis j (the sum
of the norms of the downstream placement translations and the tool offset; the point
moves on an arc of radius <= R_j when joint j turns). Every point of the path is within
D/2 of a sample, so the samples are tested against the limits *tightened by D/2*: the
check is conservative and sound, not a heuristic. For a bare UR5 (sum_j R_j = 2.86 m)
the tightening is at most path_step/2 * 2.86 m = 7.2 mm.

The envelope
------------
The limits are an :class:`~stiffbayes.hardware.envelope.Envelope` (its defaults, a UR5 on
a table, and :func:`~stiffbayes.hardware.envelope.default_envelope` for any robot, are
documented there); :class:`~stiffbayes.hardware.safe_robot.SafeRobot` runs
:func:`check_motion` before every motion it forwards to a robot backend.

Batched pose filter for experiment design
-----------------------------------------
:func:`pose_ok` checks candidate poses (static checks: limits, table, box, singularity)
in one jitted, vmapped call and returns a mask and bit-coded reasons (``REASON_*``);
10^4 UR5 poses take ~50 ms on one CPU core after compilation (the batched 6x6 SVD is
most of it).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from stiffbayes._buckets import bucket, pad_rows
from stiffbayes._traces import traced
from stiffbayes.kinematics._native import TARGET as _NATIVE_TARGET
from stiffbayes.kinematics._native import available as _native_available
from stiffbayes.errors import SafetyError
from stiffbayes.hardware.envelope import Envelope
from stiffbayes.kinematics.chain import jacobian_base, joint_frames
from stiffbayes.kinematics.robot import Robot

__all__ = [
    "pose_ok",
    "describe_reasons",
    "sigma_min_normalised",
    "path_samples",
    "path_excursion_bound",
    "check_motion",
    "REASON_JOINT_LIMITS",
    "REASON_TABLE",
    "REASON_BOX",
    "REASON_SINGULAR",
    "REASON_NONFINITE",
    "REASON_WIRE",
]

#: reason bits of :func:`pose_ok` (0 = pose accepted)
REASON_JOINT_LIMITS = 1
REASON_TABLE = 2
REASON_BOX = 4
REASON_SINGULAR = 8
REASON_NONFINITE = 16
REASON_WIRE = 32
_REASON_NAMES = {
    REASON_JOINT_LIMITS: "joint_limits",
    REASON_TABLE: "table",
    REASON_BOX: "workspace_box",
    REASON_SINGULAR: "singularity",
    REASON_NONFINITE: "nonfinite",
    REASON_WIRE: "wire_range",
}


def _refuse(check: str, message: str) -> SafetyError:
    err = SafetyError(f"safety ({check}): {message}")
    err.check = check
    return err


def sigma_min_normalised(robot: Robot, q, L):
    r"""Smallest singular value of the normalised Jacobian, shape (...,).

    .. math:: J_N = \begin{bmatrix} J_v / L \\ J_\omega \end{bmatrix}, \qquad
              \sigma_{min}(J_N)

    with J the base-frame geometric Jacobian (seed 000 eq. 117) and L the normalising
    length (seed 000 eq. 119). σ_min → 0 at a singularity; 1/κ(J_N) (eq. 118 uses the
    Frobenius condition number) carries the same information up to scale.
    """
    j = jacobian_base(robot, q)
    jn = jnp.concatenate([j[..., :3, :] / L, j[..., 3:, :]], axis=-2)
    return jnp.linalg.svd(jn, compute_uv=False)[..., -1]


def _points_and_tcp(robot: Robot, q):
    """Checked points (..., n+1, 3) (joint-frame origins then the TCP) and the TCP pose (..., 4, 4)."""
    frames = joint_frames(robot, q)
    tcp = frames[..., -1, :, :] @ robot.tool
    return jnp.concatenate([frames[..., :, :3, 3], tcp[..., None, :3, 3]], axis=-2), tcp


def _wire_rows(wires):
    """(W, 8) array of an envelope's wire rows (W may be 0)."""
    return jnp.reshape(jnp.asarray(wires, dtype=jnp.float64), (-1, 8)) if len(wires) else jnp.zeros((0, 8))


def _wire_distances(rows, tcp):
    """(..., W) anchor-to-attachment distances |R o + p − a| for wire rows (W, 8) and TCP poses (..., 4, 4)."""
    s = jnp.einsum("...ij,wj->...wi", tcp[..., :3, :3], rows[:, 3:6]) + tcp[..., None, :3, 3]
    return jnp.linalg.norm(s - rows[:, :3], axis=-1)


def _pose_codes(robot: Robot, env: Envelope, q):
    q = jnp.asarray(q, dtype=jnp.float64)
    finite = jnp.all(jnp.isfinite(q), axis=-1)
    qs = jnp.where(finite[..., None], q, 0.0)
    lo = robot.lower + env.joint_margin
    hi = robot.upper - env.joint_margin
    limits = jnp.any((qs < lo) | (qs > hi), axis=-1)
    pts, tcp_pose = _points_and_tcp(robot, qs)
    rows = _wire_rows(env.wires)
    dist = _wire_distances(rows, tcp_pose)
    wire = jnp.any((dist < rows[:, 6]) | (dist > rows[:, 7]), axis=-1)
    table = jnp.any(pts[..., 1:, 2] < env.table_z + env.clearance, axis=-1)  # frame 1 is fixed
    tcp = pts[..., -1, :]
    box = jnp.any((tcp < jnp.asarray(env.box_lo)) | (tcp > jnp.asarray(env.box_hi)), axis=-1)
    sing = ~(sigma_min_normalised(robot, qs, env.L) >= env.sigma_min)
    codes = (
        REASON_JOINT_LIMITS * limits
        + REASON_TABLE * table
        + REASON_BOX * box
        + REASON_SINGULAR * sing
        + REASON_WIRE * wire
    ).astype(jnp.int32)
    codes = jnp.where(finite, codes, REASON_NONFINITE)
    return codes == 0, codes


_pose_codes_jit = jax.jit(_pose_codes)


def pose_ok(robot: Robot, envelope: Envelope, q):
    """Static safety checks of candidate poses, batched: ``(mask, reason_codes)``.

    Parameters
    ----------
    robot : Robot
    envelope : Envelope
    q : (..., n) joint configurations [rad]

    Returns
    -------
    mask : (...,) bool, True where the pose passes every static check
    reason_codes : (...,) int32, bitwise OR of ``REASON_JOINT_LIMITS`` (outside limits
        minus ``joint_margin``), ``REASON_TABLE`` (a joint-frame origin or the TCP below
        ``table_z + clearance``), ``REASON_BOX`` (TCP outside the box),
        ``REASON_SINGULAR`` (σ_min(J_N) < ``sigma_min``), ``REASON_WIRE`` (a wire
        potentiometer outside its measuring range); ``REASON_NONFINITE`` alone for
        NaN/inf input. :func:`describe_reasons` names them.

    Jitted (``jax.jit``) and vectorised: compiled once per batch shape, so
    keep the candidate batch shape fixed. Usable inside a traced function as well.
    Path checks (moveJ from the current pose) are :func:`check_motion`'s job.
    """
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((robot, envelope, q))):
        return _pose_codes_jit(robot, envelope, q)
    qa = np.asarray(q, dtype=np.float64)
    if qa.ndim == 0 or qa.size == 0:
        return _pose_codes_jit(robot, envelope, qa)
    # a concrete batch: padded to a bucket and run through the traced program (few
    # compiled shapes, no re-tracing in a warm process; rows are independent)
    batch, flat = qa.shape[:-1], qa.reshape((-1, qa.shape[-1]))
    b = flat.shape[0]
    mask, codes = _pose_codes_traced(robot, envelope, pad_rows(flat, bucket(b)))
    # sliced as NumPy: an eager slice of a JAX array compiles a program per shape
    return np.asarray(mask)[:b].reshape(batch), np.asarray(codes)[:b].reshape(batch)


_pose_codes_traced = traced("pose-codes", _pose_codes, custom_calls=(_NATIVE_TARGET,), prepare=_native_available)


def describe_reasons(code: int) -> list[str]:
    """Names of the checks set in a :func:`pose_ok` reason code."""
    return [name for bit, name in _REASON_NAMES.items() if int(code) & bit]


def _reach_bounds(robot: Robot) -> np.ndarray:
    """(n,) R_j: bound on the distance of any checked point from joint axis j [m]."""
    t = np.linalg.norm(np.asarray(robot.placements)[:, :3, 3], axis=1)
    tool = float(np.linalg.norm(np.asarray(robot.tool)[:3, 3]))
    down = np.concatenate([np.cumsum(t[::-1])[::-1][1:], [0.0]])  # sum_{k>j} |t_k|
    return down + tool


def path_samples(q_from, q_to, path_step: float):
    """Number of samples N of the moveJ path: ``ceil(max|Δq| / path_step) + 1`` (>= 2)."""
    dq = np.abs(np.asarray(q_to, dtype=np.float64) - np.asarray(q_from, dtype=np.float64))
    return int(max(2, math.ceil(float(np.max(dq)) / path_step - 1e-12) + 1))


def path_excursion_bound(robot: Robot, q_from, q_to, n_samples: int) -> float:
    r"""D/2: the farthest any checked point gets from the nearest path sample [m].

    .. math:: D = \sum_j \frac{|q_{to,j} - q_{from,j}|}{N - 1} R_j
    """
    dq = np.abs(np.asarray(q_to, dtype=np.float64) - np.asarray(q_from, dtype=np.float64))
    return float(0.5 * np.sum(dq / (n_samples - 1) * _reach_bounds(robot)))


#: path samples evaluated per jitted call (one compilation; long paths take several calls)
_CHUNK = 256


@jax.jit
def _path_points(robot: Robot, q_from, dq, s, wires):
    """Path points (k, n+1, 3) and wire distances (k, W) at path parameters s."""
    pts, tcp = _points_and_tcp(robot, q_from[None, :] + s[:, None] * dq[None, :])
    return pts, _wire_distances(wires, tcp)


@jax.jit
def _first_chunk(robot: Robot, q_from, dq, s, L, wires):
    """Path points and wire distances of the first chunk, and J_N at the target (one dispatch)."""
    j = jacobian_base(robot, q_from + dq)
    jn = jnp.concatenate([j[:3] / L, j[3:]], axis=0)
    pts, dist = _path_points(robot, q_from, dq, s, wires)
    return pts, jn, dist


_CONSTS: dict = {}


def _robot_consts(robot: Robot):
    """numpy copies of the robot's limits and reach bounds (cached per robot object)."""
    key = id(robot)
    hit = _CONSTS.get(key)
    if hit is not None and hit[0] is robot:
        return hit[1]
    consts = (
        np.asarray(robot.lower, dtype=np.float64),
        np.asarray(robot.upper, dtype=np.float64),
        float(np.min(np.asarray(robot.velocity_max))),
        _reach_bounds(robot),
    )
    if len(_CONSTS) > 16:
        _CONSTS.clear()
    _CONSTS[key] = (robot, consts)
    return consts


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:.4g}" for x in np.asarray(v).reshape(-1)) + "]"


def check_motion(robot: Robot, envelope: Envelope, q_from, q_to, speed, acc, payload_kg) -> None:
    """Accept a moveJ from ``q_from`` to ``q_to``, or raise SafetyError with the reason.

    Checks, in order: finite inputs, speed, acceleration, payload, target joint limits
    (with margin), target singularity (σ_min of J_N), then table clearance of every
    joint-frame origin and the TCP and the TCP workspace box along the densely sampled
    joint-space path (module docstring: N samples, limits tightened by the excursion
    bound D/2, so the whole continuous path is covered).

    Parameters
    ----------
    q_from, q_to : (n,) current and target joint positions [rad]
    speed, acc : joint speed [rad/s] and acceleration [rad/s^2] of the moveJ
    payload_kg : mass carried by the flange during the motion [kg]

    Raises
    ------
    SafetyError
        ``safety (<check>): <what, which joint/point, value, limit>``; ``err.check``
        is the check's name.
    """
    n = robot.n_joints
    env = envelope
    try:
        qf = np.asarray(q_from, dtype=np.float64).reshape(-1)
        qt = np.asarray(q_to, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise _refuse("invalid_target", "joint positions are not numeric") from None
    for name, v in (("current q", qf), ("target q", qt)):
        if v.shape != (n,):
            raise _refuse("invalid_target", f"{name} has {v.size} values, the robot has {n} joints")
        if not np.all(np.isfinite(v)):
            j = int(np.argmax(~np.isfinite(v))) + 1
            raise _refuse("invalid_target", f"{name} of joint {j} is not finite ({v[j - 1]})")
    values = []
    for name, v in (("speed", speed), ("acceleration", acc), ("payload", payload_kg)):
        try:
            x = float(v) if not isinstance(v, (bool, str, bytes)) else math.nan
        except (TypeError, ValueError):
            x = math.nan
        if not math.isfinite(x):
            raise _refuse(name, f"{name} {v!r} is not a finite number")
        if x < 0 or (x == 0 and name != "payload"):
            raise _refuse(name, f"{name} {x!r} must be positive")
        values.append(x)
    speed, acc, payload_kg = values
    lower, upper, vmax, reach = _robot_consts(robot)
    cap = min(env.speed_cap, vmax)
    if speed > cap:
        which = "the envelope's speed_cap" if env.speed_cap <= vmax else "the robot's velocity_max"
        raise _refuse("speed", f"joint speed {speed:.4g} rad/s is over {which} {cap:.4g} rad/s")
    if acc > env.acc_cap:
        raise _refuse("acceleration", f"joint acceleration {acc:.4g} rad/s^2 is over the cap {env.acc_cap:.4g} rad/s^2")
    if payload_kg > robot.payload_max:
        raise _refuse(
            "payload",
            f"payload {payload_kg:.4g} kg is over the robot's rating {robot.payload_max:.4g} kg"
            + (" (rating unknown: robot.payload_max = 0)" if robot.payload_max == 0 else ""),
        )
    lo = lower + env.joint_margin
    hi = upper - env.joint_margin
    bad = np.flatnonzero((qt < lo) | (qt > hi))
    if bad.size:
        j = int(bad[0])
        raise _refuse(
            "joint_limits",
            f"joint {j + 1} target {qt[j]:.4f} rad is outside [{lo[j]:.4f}, {hi[j]:.4f}] rad "
            f"(limits with a {env.joint_margin:g} rad margin)",
        )

    n_s = path_samples(qf, qt, env.path_step)
    dq = qt - qf
    tight = float(0.5 * np.sum(np.abs(dq) / (n_s - 1) * reach))  # path_excursion_bound
    wires = np.asarray(_wire_rows(env.wires))
    # a wire's attachment point lies |o| beyond the TCP: its excursion bound adds |o| per joint
    tight_wire = tight + 0.5 * float(np.sum(np.abs(dq))) / (n_s - 1) * np.linalg.norm(wires[:, 3:6], axis=1)
    s_all = np.linspace(0.0, 1.0, n_s)
    for start in range(0, n_s, _CHUNK):
        s = s_all[start : start + _CHUNK]
        s_pad = np.concatenate([s, np.full(_CHUNK - s.size, s[-1])])
        if start == 0:
            pts, jn, dist = _first_chunk(robot, qf, dq, s_pad, env.L, wires)
            sig = float(np.linalg.svd(np.asarray(jn), compute_uv=False)[-1])
            if not sig >= env.sigma_min:
                raise _refuse(
                    "singularity",
                    f"target is near-singular: sigma_min(J_N) = {sig:.4g} < {env.sigma_min:g} (L = {env.L:g} m) "
                    f"at q = {_fmt(qt)} rad",
                )
        else:
            pts, dist = _path_points(robot, qf, dq, s_pad, wires)
        _check_path_chunk(env, np.asarray(pts)[: s.size], s, qt, tight, n)
        _check_wire_chunk(env, wires, np.asarray(dist)[: s.size], s, qt, tight_wire)
    return None


def _check_wire_chunk(env: Envelope, wires, dist, s, qt, tight_wire):
    """Refuse the first path sample where a wire leaves its range (dist (k, W), limits tightened per wire)."""
    if not wires.shape[0]:
        return
    out = (dist < wires[:, 6] + tight_wire) | (dist > wires[:, 7] - tight_wire)
    if np.any(out):
        k, i = np.argwhere(out)[0]
        raise _refuse(
            "wire_range",
            f"wire potentiometer {env.wire_names[i]!r}: anchor-to-attachment distance {dist[k, i]:.5f} m leaves its "
            f"measuring range [{wires[i, 6]:g}, {wires[i, 7]:g}] m (path margin {tight_wire[i]:.6f}) "
            f"at s = {s[k]:.6f} of the moveJ path to q = {_fmt(qt)} rad",
        )


def _check_path_chunk(env: Envelope, pts, s, qt, tight, n):
    """Refuse the first path sample (pts (k, n+1, 3) at path parameters s) out of bounds."""
    z = pts[..., 2]
    zlim = env.table_z + env.clearance + tight
    below = z < zlim
    below[:, 0] = False  # joint frame 1's origin is on joint 1's axis: fixed to the base
    if np.any(below):
        k, i = np.argwhere(below)[0]
        what = "TCP" if i == n else f"joint-frame {i + 1} origin"
        raise _refuse(
            "table",
            f"{what} at z = {z[k, i]:.5f} m is below the table limit {env.table_z + env.clearance:.4f} m "
            f"(table_z {env.table_z:g} + clearance {env.clearance:g} + path margin {tight:.6f}) "
            f"at s = {s[k]:.6f} of the moveJ path to q = {_fmt(qt)} rad",
        )
    tcp = pts[:, -1, :]
    blo, bhi = np.asarray(env.box_lo) + tight, np.asarray(env.box_hi) - tight
    out = (tcp < blo) | (tcp > bhi)
    if np.any(out):
        k, a = np.argwhere(out)[0]
        raise _refuse(
            "workspace_box",
            f"TCP {'xyz'[a]} = {tcp[k, a]:.5f} m is outside the workspace box [{env.box_lo[a]:g}, {env.box_hi[a]:g}] m "
            f"(path margin {tight:.6f}) at s = {s[k]:.6f} of the moveJ path to q = {_fmt(qt)} rad",
        )


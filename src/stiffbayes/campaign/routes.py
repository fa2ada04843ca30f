"""Poses and routes of a campaign: the home pose, the candidate pool, safe moveJ routes.

Every candidate pose passes :func:`stiffbayes.hardware.safety.pose_ok` and has a straight
moveJ path from home that stays above the table and inside the workspace box
(:func:`reachable_from`), so that it can be reached directly or through home;
:func:`plan_route` picks the waypoints of each motion (direct, else via home) that
:func:`stiffbayes.hardware.safety.check_motion` accepts. :mod:`stiffbayes.campaign.loop` uses them
and re-exports these names.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from stiffbayes.errors import ConfigurationError, SafetyError
from stiffbayes.hardware.safety import (
    _reach_bounds,
    _wire_distances,
    _wire_rows,
    check_motion,
    describe_reasons,
    pose_ok,
)

__all__ = ["UR_HOME", "home_pose", "reachable_from", "candidate_pool", "nearest_equivalent", "plan_route"]

#: the UR "home" pose: upper arm up, forearm forward, wrist down [rad]
UR_HOME = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)
#: refusals that stop the campaign at once (they would refuse every experiment)
_FATAL_CHECKS = ("not_armed", "payload", "speed", "acceleration")


# ============================================================ poses and routes
def home_pose(robot, envelope, home=None) -> np.ndarray:
    """The home pose: ``home`` if given, the UR home for a UR robot, else the safe pose
    nearest to the middle of the joint ranges (out of 4096 seeded candidates)."""
    from stiffbayes.design.proposals import candidate_poses

    n = robot.n_joints
    if home is None and robot.name.lower().startswith("ur") and n == 6:
        home = UR_HOME
    if home is not None:
        h = np.asarray(home, dtype=np.float64).reshape(-1)
        if h.shape != (n,):
            raise ConfigurationError(f"home pose: expected {n} joint values, got {h.size}")
        ok, code = pose_ok(robot, envelope, np.repeat(h[None], _POSE_BATCH, axis=0))  # the pool's batch shape: one compilation
        if not bool(np.asarray(ok)[0]):
            raise SafetyError(f"home pose {np.round(h, 4).tolist()} rad fails the safety envelope ({', '.join(describe_reasons(int(np.asarray(code)[0])))})")
        return h
    q = candidate_poses(robot, envelope, 4096, seed=0)
    mid = 0.5 * (np.asarray(robot.lower) + np.asarray(robot.upper))
    return q[int(np.argmin(np.sum((q - mid) ** 2, axis=1)))]


_PATH_SAMPLES = 192
#: batch of pose_ok calls (the batch stiffbayes.design.proposals.candidate_poses uses: shared compilation)
_POSE_BATCH = 1024


@jax.jit
def _path_ok_kernel(robot, z_min, box_lo, box_hi, reach, wires, q_from, q_to):
    from stiffbayes.kinematics.chain import joint_frames

    s = jnp.linspace(0.0, 1.0, _PATH_SAMPLES)

    def one(qt):
        dq = qt - q_from
        qs = q_from[None, :] + s[:, None] * dq[None, :]
        frames = joint_frames(robot, qs)
        tcp_pose = frames[:, -1] @ robot.tool
        tcp = tcp_pose[:, :3, 3]
        pts = jnp.concatenate([frames[:, :, :3, 3], tcp[:, None, :]], axis=1)
        tight = 0.5 * jnp.sum(jnp.abs(dq) / (_PATH_SAMPLES - 1) * reach)  # excursion bound D/2
        above = jnp.all(pts[..., 2] >= z_min + tight)
        inside = jnp.all((tcp >= box_lo + tight) & (tcp <= box_hi - tight))
        # wire potentiometers: the attachment point is |o| beyond the TCP (safety.check_motion)
        tight_w = tight + 0.5 * jnp.sum(jnp.abs(dq)) / (_PATH_SAMPLES - 1) * jnp.linalg.norm(wires[:, 3:6], axis=1)
        dist = _wire_distances(wires, tcp_pose)
        in_range = jnp.all((dist >= wires[:, 6] + tight_w) & (dist <= wires[:, 7] - tight_w))
        return above & inside & in_range

    return jax.lax.map(one, q_to, batch_size=32)


def reachable_from(robot, envelope, q_from, q_to) -> np.ndarray:
    r"""Whether the straight moveJ path q(s) = q_from + s (q_to − q_from) stays safe, (C,) bool.

    Every joint-frame origin and the TCP stay at z ≥ table_z + clearance, the TCP
    inside the workspace box and every ranged wire potentiometer inside its range at
    192 path samples, with the limits tightened by the
    excursion bound D/2 = ½ Σ_j |Δq_j| R_j / 191 (the farthest a point gets from the
    nearest sample; the argument of :mod:`stiffbayes.hardware.safety`), so an accepted path
    is safe everywhere. Batched (``lax.map``); the authoritative check of each
    commanded motion remains :func:`stiffbayes.hardware.safety.check_motion`.
    """
    q_to = np.atleast_2d(np.asarray(q_to, dtype=np.float64))
    env = envelope
    out = _path_ok_kernel(robot, float(env.table_z + env.clearance), jnp.asarray(env.box_lo), jnp.asarray(env.box_hi),
                          jnp.asarray(_reach_bounds(robot)), _wire_rows(env.wires), jnp.asarray(q_from, dtype=jnp.float64),
                          jnp.asarray(q_to))
    return np.asarray(out)


def candidate_pool(robot, envelope, home, n: int, *, seed: int = 0, span: float = math.pi) -> np.ndarray:
    """``n`` candidate poses that pass the envelope and are reachable straight from ``home``.

    Drawn uniformly in the joint limits (less ``joint_margin``) intersected with
    [home − span, home + span], filtered by :func:`stiffbayes.hardware.safety.pose_ok` and
    :func:`reachable_from`; fixed batch shapes (one compilation).
    """
    home = np.asarray(home, dtype=np.float64)
    lo = np.maximum(np.asarray(robot.lower) + envelope.joint_margin, home - span)
    hi = np.minimum(np.asarray(robot.upper) - envelope.joint_margin, home + span)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xCA4D]))
    kept, total, tried, batch = [], 0, 0, _POSE_BATCH
    while total < n:
        if tried > 200 * max(n, 1000):
            raise SafetyError(f"candidate_pool: only {total} of {tried} random poses are safe and reachable from home; widen the envelope")
        q = rng.uniform(lo, hi, size=(batch, robot.n_joints))
        ok = np.asarray(pose_ok(robot, envelope, q)[0])
        q = q[ok]
        if q.shape[0]:
            pad = np.concatenate([q, np.repeat(q[-1:], batch - q.shape[0], axis=0)])
            q = q[reachable_from(robot, envelope, home, pad)[: q.shape[0]]]
        kept.append(q)
        total += q.shape[0]
        tried += batch
    return np.concatenate(kept)[:n]


def nearest_equivalent(robot, q, ref, margin: float = 0.0) -> np.ndarray:
    """``q`` with each joint shifted by a multiple of 2π to lie closest to ``ref`` while
    inside the joint limits (less ``margin``): the same pose of a revolute arm (fk and
    Jacobian are 2π-periodic in every joint), usually a shorter, safer motion."""
    q, ref = np.asarray(q, dtype=np.float64), np.asarray(ref, dtype=np.float64)
    lo, hi = np.asarray(robot.lower) + margin, np.asarray(robot.upper) - margin
    shifted = q + 2 * np.pi * np.round((ref - q) / (2 * np.pi))
    for turn in (0.0, 2 * np.pi, -2 * np.pi):  # the closest shift that stays inside the limits
        cand = shifted + turn
        shifted = np.where((shifted < lo) | (shifted > hi), np.where((cand >= lo) & (cand <= hi), cand, shifted), shifted)
    return np.where((shifted >= lo) & (shifted <= hi), shifted, q)


def _route_candidates(q_now, target, home) -> list:
    """Waypoint sequences tried in order: direct, via home, via home and a base rotation
    at the home posture, via the target with its upper arm raised to the home posture."""
    n = target.size
    m1 = home.copy()
    m1[0] = target[0]  # the base turned to the target at the home posture
    m2 = target.copy()
    m2[1 : max(2, n // 2)] = home[1 : max(2, n // 2)]  # the target with shoulder/elbow at home
    return [[target], [home, target], [home, m1, target], [home, m2, target], [home, m1, m2, target]]


def plan_route(robot, envelope, q_now, q_target, home, *, speed: float, acc: float, payload_kg: float) -> list:
    """Waypoints to reach ``q_target`` whose every moveJ passes
    :func:`stiffbayes.hardware.safety.check_motion` (the first of :func:`_route_candidates` that
    does: direct, else through home and simple intermediate poses); SafetyError with
    the direct route's reason if none passes."""
    q_now = np.asarray(q_now, dtype=np.float64)
    target = np.asarray(q_target, dtype=np.float64)
    home = np.asarray(home, dtype=np.float64)
    first_error = None
    for route in _route_candidates(q_now, target, home):
        try:
            start = q_now
            for q in route:
                if not np.allclose(start, q, rtol=0, atol=1e-12):
                    check_motion(robot, envelope, start, q, speed, acc, payload_kg)
                start = q
        except SafetyError as err:
            first_error = first_error or err
            if getattr(err, "check", None) in _FATAL_CHECKS:
                raise
            continue
        return [np.asarray(q) for q in route if not np.allclose(q, q_now, rtol=0, atol=1e-12)] or [target]
    raise first_error

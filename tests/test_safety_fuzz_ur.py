"""Safety fuzz: 10^4 random moveJ targets through SafeRobot(URRobot(fake controller)).

The real ur_rtde client talks to the fake UR controller (its motions played 100 times
faster than real time). The proof is the controller's own command log: every moveJ
that reached it is re-checked here independently, with plain numpy on
``stiffbayes.joint_frames`` / ``fk`` (not with stiffbayes.hardware.safety): joint limits with
the margin, speed and acceleration caps, σ_min of the normalised Jacobian at the
target (J built from the joint frames: columns z_i × (p_tcp − p_i); z_i), and every
moving joint-frame origin and the TCP above the table and the TCP inside the
workspace box at every point of the joint-space path, sampled 5 times finer than
the safety layer samples it (0.001 rad of the leading joint), against the limits
*without* the safety layer's path margin. The number of logged moveJ equals the
number of targets the safety layer accepted; the controller's q_from of each move
is where the previous accepted move ended (the premise of the check).

Targets (seeded): a joint near its limit (inside the margin or past it, or just
clear of it), Gaussian jumps from the current pose (σ = 1.3 rad: table, box,
singularity), small steps with speeds or accelerations over the caps, and small
steps that are mostly accepted; the
envelope is a tight cell around the start pose so that most targets are refused
and the accepted ones are short.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

import stiffbayes
from stiffbayes.errors import SafetyError
from stiffbayes.hardware.envelope import default_envelope
from stiffbayes.hardware.safe_robot import SafeRobot
from stiffbayes.hardware.ur import URRobot
from stiffbayes.testing.fake_ur import FakeURController

N_TARGETS = 10_000
Q0 = np.array([0.3, -1.3, 1.9, -2.2, -1.5708, 0.2])
PATH_STEP = 0.001  # rad of the leading joint between two samples of the independent check


@pytest.fixture(scope="module")
def ur5():
    return stiffbayes.load_robot("ur5")


@pytest.fixture(scope="module")
def envelope(ur5):
    tcp = np.asarray(stiffbayes.fk(ur5, Q0))[:3, 3]
    return default_envelope(ur5, clearance=0.06, box_lo=tuple(tcp - [0.25, 0.25, 0.2]), box_hi=tuple(tcp + [0.25, 0.25, 0.25]),
                            sigma_min=0.08, speed_cap=0.5, acc_cap=1.0)


def _targets(rng, q, env, robot):
    """One random target, speed and acceleration from the current pose q."""
    kind = rng.random()
    v, a = env.speed_cap, env.acc_cap
    if kind < 0.30:  # a joint near or past its limit (inside the margin counts as past)
        qt = q + rng.normal(0.0, 0.5, 6)
        j = int(rng.integers(6))
        lim = float(robot.upper[j]) if rng.random() < 0.5 else float(robot.lower[j])
        qt[j] = lim - math.copysign(rng.uniform(-0.5, 1.5 * env.joint_margin), lim)
        return qt, v, a
    r = math.exp(rng.uniform(math.log(0.01), math.log(0.6)))
    if kind < 0.35:  # speed or acceleration over the caps
        if rng.random() < 0.5:
            v = rng.uniform(env.speed_cap, 4 * env.speed_cap)
        else:
            a = rng.uniform(env.acc_cap, 4 * env.acc_cap)
        return q + rng.uniform(-r, r, 6), v, a
    if kind < 0.99:  # a jump: mostly through the table, out of the box or near-singular
        return q + rng.normal(0.0, 1.3, 6), v, a
    return q + rng.uniform(-r, r, 6), v, a  # a small step, mostly accepted


def _jacobian_from_frames(robot, frames):
    """Geometric Jacobian (..., 6, n), base frame, from joint frames and the tool (numpy)."""
    axes = np.asarray(robot.axes)
    z = np.einsum("...nij,nj->...ni", frames[..., :3, :3], axes)
    p = frames[..., :3, 3]
    tcp = (frames[..., -1, :, :] @ np.asarray(robot.tool))[..., :3, 3]
    jv = np.cross(z, tcp[..., None, :] - p)
    return np.concatenate([np.swapaxes(jv, -1, -2), np.swapaxes(z, -1, -2)], axis=-2)


def _independent_check(robot, env, moves):
    """Every logged moveJ against the envelope, with numpy; returns the number of path samples."""
    lower, upper = np.asarray(robot.lower), np.asarray(robot.upper)
    q_from = np.array([m["q_from"] for m in moves])
    q_to = np.array([m["q"] for m in moves])
    speeds = np.array([m["speed"] for m in moves])
    accs = np.array([m["acceleration"] for m in moves])
    assert np.all(speeds <= env.speed_cap + 1e-12) and np.all(speeds > 0)
    assert np.all(accs <= env.acc_cap + 1e-12) and np.all(accs > 0)
    assert np.all(q_to >= lower + env.joint_margin - 1e-12) and np.all(q_to <= upper - env.joint_margin + 1e-12)
    # singularity at the target: sigma_min of J_N = [J_v / L; J_w]
    j = _jacobian_from_frames(robot, np.asarray(stiffbayes.joint_frames(robot, q_to)))
    jn = np.concatenate([j[:, :3] / env.L, j[:, 3:]], axis=1)
    sig = np.linalg.svd(jn, compute_uv=False)[:, -1]
    assert np.all(sig >= env.sigma_min), sig.min()
    # the whole joint-space path, densely
    pts = []
    for qf, qt in zip(q_from, q_to):
        m = int(math.ceil(np.max(np.abs(qt - qf)) / PATH_STEP)) + 1
        s = np.linspace(0.0, 1.0, max(m, 2))
        pts.append(qf[None, :] + s[:, None] * (qt - qf)[None, :])
    qs = np.concatenate(pts)
    frames = np.asarray(stiffbayes.joint_frames(robot, qs))
    tcp = np.asarray(stiffbayes.fk(robot, qs))[:, :3, 3]
    np.testing.assert_allclose(tcp, (frames[:, -1] @ np.asarray(robot.tool))[:, :3, 3], atol=1e-12)
    z_min = env.table_z + env.clearance
    z = np.concatenate([frames[:, 1:, 2, 3], tcp[:, 2:3]], axis=1)  # frame 1 is fixed to the base
    assert np.all(z >= z_min), (z.min(), z_min)
    assert np.all(tcp >= np.asarray(env.box_lo)) and np.all(tcp <= np.asarray(env.box_hi))
    return qs.shape[0]


def test_no_unsafe_motion_reaches_the_controller(tmp_path, ur5, envelope):
    log = tmp_path / "fuzz.jsonl"
    rng = np.random.default_rng(20240612)
    fast = dict(time_scale=100.0, min_scaled_motion_s=0.01, finish_delay_s=0.03)  # motions 100x faster
    with FakeURController(log_path=log, control_hz=500.0, initial_q=tuple(Q0), **fast) as fake:
        ur = URRobot(fake.host, frequency=500.0, speed_cap=envelope.speed_cap, acc_cap=envelope.acc_cap, command_timeout=3.0,
                     connect_timeout=3.0, poll_interval=0.002)
        safe = SafeRobot(ur, ur5, envelope, armed=True, is_real=True)
        accepted, refused, q = [], Counter(), Q0.copy()
        try:
            for _ in range(N_TARGETS):
                qt, v, a = _targets(rng, q, envelope, ur5)
                try:
                    safe.move_joints(qt, speed=v, acc=a)
                except SafetyError as err:
                    refused[err.check] += 1
                    continue
                accepted.append(qt)
                q = np.asarray(qt)
            q_end = ur.actual_q()
        finally:
            ur.close()
        moves = fake.commands("moveJ")
    # the fuzz exercised every check, and most targets were refused
    assert set(refused) >= {"joint_limits", "table", "workspace_box", "singularity", "speed", "acceleration"}, refused
    assert sum(refused.values()) + len(accepted) == N_TARGETS
    assert 100 <= len(accepted) <= 0.1 * N_TARGETS
    # exactly the accepted targets reached the controller, in order, and were reached
    assert len(moves) == len(accepted)
    np.testing.assert_array_equal(np.array([m["q"] for m in moves]), np.array(accepted))
    np.testing.assert_allclose(moves[0]["q_from"], Q0, atol=1e-12)
    for prev, m in zip(moves[:-1], moves[1:]):
        np.testing.assert_allclose(m["q_from"], prev["q"], atol=1e-9)
    np.testing.assert_allclose(q_end, accepted[-1], atol=1e-9)
    n_samples = _independent_check(ur5, envelope, moves)
    assert n_samples > 10 * len(moves)

"""The safety layer: every check, the path coverage, SafeRobot, and a 10^4-target fuzz.

Oracles: an independent plain-numpy re-implementation of every check built only on
``stiffbayes.fk`` / ``stiffbayes.joint_frames`` (Jacobian columns z_i x (p - p_i),
seed 000 eq. 117, from the frames), known UR5 singularities (wrist q5 = 0, elbow
q3 = 0), and dense path sampling for the excursion bound.
"""

import math
import re

import jax
import numpy as np
import pytest

import stiffbayes as sb
from stiffbayes.errors import ConfigurationError, SafetyError
from stiffbayes.hardware import safety
from stiffbayes.hardware.envelope import Envelope, default_envelope
from stiffbayes.hardware.safe_robot import SafeRobot

TOOL = 0.1  # m, a short cantilever on the flange


@pytest.fixture(scope="module")
def robot():
    return sb.load_robot("ur5", tool_length=TOOL)


@pytest.fixture(scope="module")
def env():
    # a tighter box than the default so that the box check is exercised
    return Envelope(box_lo=(-0.75, -0.7, 0.0), box_hi=(0.7, 0.75, 0.9))


HOME = np.array([0.0, -1.9, 1.6, -1.3, -1.57, 0.3])  # above the table, far from singularities


# ----------------------------------------------------------------- independent numpy checks
_JF = jax.jit(sb.joint_frames)
_FK = jax.jit(sb.fk)
_BLOCK = 4096  # fixed batch shape: one compilation of fk / joint_frames for the whole file


def frames_and_tcp(robot, q):
    """numpy joint frames (..., n, 4, 4) and TCP poses (..., 4, 4) in fixed-size blocks."""
    q = np.asarray(q, dtype=float)
    flat = q.reshape(-1, q.shape[-1])
    m = flat.shape[0]
    pad = np.concatenate([flat, np.zeros(((-m) % _BLOCK, flat.shape[1]))])
    fr = np.concatenate([np.asarray(_JF(robot, pad[i : i + _BLOCK])) for i in range(0, len(pad), _BLOCK)])
    tcp = np.concatenate([np.asarray(_FK(robot, pad[i : i + _BLOCK])) for i in range(0, len(pad), _BLOCK)])
    return fr[:m].reshape(q.shape[:-1] + fr.shape[1:]), tcp[:m].reshape(q.shape[:-1] + (4, 4))


def ind_points(robot, q):
    """(..., n+1, 3): joint-frame origins and the TCP, from joint_frames and fk."""
    fr, tcp = frames_and_tcp(robot, q)
    return np.concatenate([fr[..., :3, 3], tcp[..., None, :3, 3]], axis=-2)


def ind_sigma(robot, q, L):
    """sigma_min of [J_v / L; J_w], J built in numpy from the frames (eq. 117)."""
    fr, tcp = frames_and_tcp(robot, q)
    p_tcp = tcp[..., :3, 3]
    z = np.einsum("...nij,nj->...ni", fr[..., :3, :3], np.asarray(robot.axes))
    jv = np.cross(z, p_tcp[..., None, :] - fr[..., :3, 3])  # (..., n, 3)
    jn = np.concatenate([np.swapaxes(jv, -1, -2) / L, np.swapaxes(z, -1, -2)], axis=-2)
    return np.linalg.svd(jn, compute_uv=False)[..., -1]


def ind_static_codes(robot, env, q):
    q = np.asarray(q, dtype=float)
    finite = np.all(np.isfinite(q), axis=-1)
    qs = np.where(finite[..., None], q, 0.0)
    lo, hi = np.asarray(robot.lower) + env.joint_margin, np.asarray(robot.upper) - env.joint_margin
    lim = np.any((qs < lo) | (qs > hi), axis=-1)
    pts = ind_points(robot, qs)
    table = np.any(pts[..., 1:, 2] < env.table_z + env.clearance, axis=-1)  # frame 1 is fixed
    tcp = pts[..., -1, :]
    box = np.any((tcp < np.array(env.box_lo)) | (tcp > np.array(env.box_hi)), axis=-1)
    sing = ind_sigma(robot, qs, env.L) < env.sigma_min
    codes = 1 * lim + 2 * table + 4 * box + 8 * sing
    return np.where(finite, codes, 16)


def ind_path_clearance(robot, env, q_from, q_to, s):
    """Signed worst clearance (m) of table and box at path parameters s (M, S)."""
    q = q_from[:, None, :] + s[..., None] * (q_to - q_from)[:, None, :]
    pts = ind_points(robot, q)  # (M, S, n+1, 3)
    table = pts[..., 1:, 2] - (env.table_z + env.clearance)  # >= 0 is safe; frame 1 is fixed
    tcp = pts[..., -1, :]
    box = np.minimum(tcp - np.array(env.box_lo), np.array(env.box_hi) - tcp)
    return np.minimum(table.min(axis=(-1, -2)), box.min(axis=(-1, -2)))


# ----------------------------------------------------------------- envelope and pose_ok
def test_envelope_defaults_and_config(robot):
    e = Envelope()
    assert (e.table_z, e.clearance, e.sigma_min, e.L, e.path_step) == (0.0, 0.05, 0.02, 0.8488, 0.005)
    assert e.z_min == pytest.approx(0.05)
    e2 = Envelope.from_config({"clearance": 0.08, "box_lo": [-0.5, -0.5, 0], "speed_cap": 0.3})
    assert e2.clearance == 0.08 and e2.box_lo == (-0.5, -0.5, 0.0) and e2.speed_cap == 0.3
    assert e2.box_hi == e.box_hi
    with pytest.raises(ConfigurationError, match="unknown key 'sigma'"):
        Envelope.from_config({"sigma": 0.1})
    with pytest.raises(ConfigurationError, match="'box_hi'"):
        Envelope.from_config({"box_hi": [1.0, 1.0]})
    with pytest.raises(ConfigurationError, match="'speed_cap'"):
        Envelope.from_config({"speed_cap": -1.0})
    with pytest.raises(ConfigurationError, match="'path_step'"):
        Envelope.from_config({"path_step": "fine"})
    with pytest.raises(ConfigurationError, match="box_lo"):
        Envelope.from_config({"box_lo": [2.0, 0, 0]})
    d = default_envelope(robot)
    # the sampled reach of a UR5 with a 0.1 m tool: more than the bare arm's 0.85 m
    assert 0.9 < d.L < 1.15 and d.box_hi[0] > d.L
    assert Envelope.from_config({}, robot=robot) == d


def test_pose_ok_matches_independent_check(robot, env):
    rng = np.random.default_rng(3)
    q = rng.uniform(-2 * np.pi - 0.2, 2 * np.pi + 0.2, (1500, 6))
    q[::7] = rng.uniform(-np.pi, np.pi, (len(q[::7]), 6))
    q[5, 2] = np.nan
    mask, codes = safety.pose_ok(robot, env, q)
    want = ind_static_codes(robot, env, q)
    np.testing.assert_array_equal(np.asarray(codes), want)
    np.testing.assert_array_equal(np.asarray(mask), want == 0)
    # each check fires somewhere and some poses pass
    for bit in (1, 2, 4, 8, 16):
        assert np.any(want & bit), bit
    assert np.mean(want == 0) > 0.05
    assert safety.describe_reasons(int(codes[5])) == ["nonfinite"]
    assert safety.describe_reasons(3) == ["joint_limits", "table"]
    # batched over leading dims
    m2, c2 = safety.pose_ok(robot, env, q[:24].reshape(2, 3, 4, 6))
    assert m2.shape == (2, 3, 4)
    np.testing.assert_array_equal(np.asarray(c2).reshape(-1), want[:24])


def test_sigma_min_known_singularities(robot):
    rng = np.random.default_rng(5)
    q = rng.uniform(-np.pi, np.pi, (64, 6))
    s = np.asarray(safety.sigma_min_normalised(robot, q, 0.85))
    np.testing.assert_allclose(s, ind_sigma(robot, q, 0.85), rtol=1e-9, atol=1e-12)
    wrist = q.copy()
    wrist[:, 4] = 0.0  # UR5: axes 4 and 6 parallel
    elbow = q.copy()
    elbow[:, 2] = 0.0  # UR5: forearm stretched in line with the upper arm
    assert np.max(np.asarray(safety.sigma_min_normalised(robot, wrist, 0.85))) < 1e-10
    assert np.max(np.asarray(safety.sigma_min_normalised(robot, elbow, 0.85))) < 1e-10
    assert np.min(s) > 1e-6


# ----------------------------------------------------------------- check_motion, one check at a time
def _refusal(robot, env, q_from, q_to, speed=0.3, acc=0.5, payload=1.0):
    with pytest.raises(SafetyError) as info:
        safety.check_motion(robot, env, q_from, q_to, speed, acc, payload)
    return info.value


def test_each_check_refuses_with_a_reason(robot, env):
    assert safety.pose_ok(robot, env, HOME)[0]
    assert safety.check_motion(robot, env, HOME, HOME + 0.05, 0.3, 0.5, 1.9) is None
    err = _refusal(robot, env, HOME, HOME, speed=0.6)
    assert err.check == "speed" and "0.6 rad/s" in str(err) and "\n" not in str(err)
    assert _refusal(robot, env, HOME, HOME, acc=1.5).check == "acceleration"
    err = _refusal(robot, env, HOME, HOME, payload=5.5)
    assert err.check == "payload" and "5.5 kg" in str(err) and "5 kg" in str(err)
    tgt = HOME.copy()
    tgt[2] = 2 * np.pi - 0.01  # inside the hard limit, inside the margin
    err = _refusal(robot, env, HOME, tgt)
    assert err.check == "joint_limits" and "joint 3" in str(err)
    tgt = HOME.copy()
    tgt[4] = 0.0
    err = _refusal(robot, env, HOME, tgt)
    assert err.check == "singularity" and "sigma_min" in str(err)
    tgt = HOME.copy()
    tgt[3] = np.nan
    err = _refusal(robot, env, HOME, tgt)
    assert err.check == "invalid_target" and "joint 4" in str(err)
    assert _refusal(robot, env, HOME, HOME[:5]).check == "invalid_target"
    # elbow down into the table
    tgt = HOME.copy()
    tgt[1] = -0.2
    err = _refusal(robot, env, HOME, tgt)
    assert err.check == "table" and "below the table" in str(err)
    # stretched out beyond the box in x
    tgt = np.array([0.0, -0.6, 0.4, -1.3, -1.57, 0.3])
    assert ind_static_codes(robot, env, tgt) == 4
    err = _refusal(robot, env, HOME, tgt)
    assert err.check == "workspace_box" and "TCP x" in str(err)
    for bad in (math.nan, -1.0, 0.0, "fast", True):
        assert _refusal(robot, env, HOME, HOME, speed=bad).check == "speed"
    zero_rated = robot.replace(payload_max=0.0)
    assert "rating unknown" in str(_refusal(zero_rated, env, HOME, HOME, payload=0.1))


def test_path_between_two_safe_poses_can_be_unsafe(robot, env):
    """Both ends pass pose_ok, but the straight joint-space path dips below the table."""
    rng = np.random.default_rng(11)
    a = rng.uniform(-np.pi, np.pi, (4000, 6))
    b = rng.uniform(-np.pi, np.pi, (4000, 6))
    ok_a, _ = safety.pose_ok(robot, env, a)
    ok_b, _ = safety.pose_ok(robot, env, b)
    both = np.flatnonzero(np.asarray(ok_a) & np.asarray(ok_b))
    assert both.size > 20
    s = np.linspace(0, 1, 41)[1:-1]
    worst = ind_path_clearance(robot, env, a[both], b[both], np.broadcast_to(s, (both.size, s.size)))
    i = both[np.argmin(worst)]
    assert worst.min() < -0.05  # a clear violation mid-path
    err = _refusal(robot, env, a[i], b[i])
    assert err.check in ("table", "workspace_box")
    m = re.search(r"at s = ([0-9.]+)", str(err))
    assert m and 0.0 < float(m.group(1)) < 1.0


def test_path_excursion_bound_is_sound(robot):
    """Every point of the continuous path is within D/2 of the nearest sample."""
    rng = np.random.default_rng(2)
    for k in range(4):
        qf = rng.uniform(-np.pi, np.pi, 6)
        qt = qf + rng.uniform(-2.0, 2.0, 6) * (k + 1) / 2
        step = 0.05  # coarse, so that the excursions are large and few samples are needed
        n_s = safety.path_samples(qf, qt, step)
        assert n_s == math.ceil(np.max(np.abs(qt - qf)) / step) + 1
        bound = safety.path_excursion_bound(robot, qf, qt, n_s)
        # 19 extra points inside every interval between consecutive samples
        seg = np.arange(n_s - 1)[:, None] + np.linspace(0, 1, 21)[None, :]
        s = seg / (n_s - 1)
        pts = ind_points(robot, qf + s[..., None] * (qt - qf))  # (n_s-1, 21, 7, 3)
        d_lo = np.linalg.norm(pts - pts[:, :1], axis=-1)
        d_hi = np.linalg.norm(pts - pts[:, -1:], axis=-1)
        nearest = np.minimum(d_lo, d_hi).max()
        assert nearest <= bound + 1e-12
        assert nearest > 0.2 * bound  # and the bound is not absurdly loose
    # the documented worst case for a bare UR5: path_step/2 * sum_j R_j <= 7.2 mm
    bare = sb.load_robot("ur5")
    worst = safety.path_excursion_bound(bare, np.zeros(6), np.full(6, 1.0), safety.path_samples(0, np.ones(6), 0.005))
    assert 0.007 < worst < 0.0072


# ----------------------------------------------------------------- SafeRobot
class RecordingBackend:
    """A backend that records every motion it receives and then 'is' at the target."""

    def __init__(self, q0):
        self.q = np.array(q0, dtype=float)
        self.moves = []  # (q_from, q_to, speed, acceleration)
        self.loads = []
        self.stopped = 0

    def actual_q(self):
        return self.q.copy()

    def move_joints(self, q, speed, acceleration):
        self.moves.append((self.q.copy(), np.array(q, dtype=float), speed, acceleration))
        self.q = np.array(q, dtype=float)

    def apply_load(self, load):
        self.loads.append(load)

    def remove_load(self):
        self.loads.append(None)

    def stop(self):
        self.stopped += 1


class PlainBackend:
    def __init__(self, q0):
        self.q = np.array(q0, dtype=float)
        self.moves = []

    def actual_q(self):
        return self.q

    def move_joints(self, q):
        self.moves.append(np.array(q))
        self.q = np.array(q)


class Mass:
    def __init__(self, kg):
        self.payload_kg = kg
        self.label = f"{kg} kg"


def test_safe_robot_arming_payload_and_logging(robot, env):
    log = []
    real = RecordingBackend(HOME)
    sr = SafeRobot(real, robot, env, armed=False, is_real=True, on_refusal=log.append)
    with pytest.raises(SafetyError, match=r"robot not armed: pass --armed") as info:
        sr.move_joints(HOME + 0.01)
    assert info.value.check == "not_armed" and real.moves == [] and len(log) == 1
    sr.stop()
    assert real.stopped == 1  # stopping is never refused
    armed = SafeRobot(real, robot, env, armed=True, is_real=True, on_refusal=log.append, tool_payload_kg=0.4)
    armed.move_joints(HOME + 0.01)
    assert len(real.moves) == 1 and real.moves[0][2] == env.speed_cap and real.moves[0][3] == env.acc_cap
    armed.apply_load(Mass(1.904))
    assert armed.payload_kg == pytest.approx(2.304)
    with pytest.raises(SafetyError, match="payload"):
        armed.apply_load(Mass(4.8))
    assert len(real.loads) == 1 and len(log) == 2
    armed.move_joints(HOME, speed=0.2, acc=0.3)
    assert real.moves[-1][2:] == (0.2, 0.3)
    armed.remove_load()
    assert armed.payload_kg == pytest.approx(0.4)
    # a simulated backend needs no arming; a backend without speed keywords still works
    plain = PlainBackend(HOME)
    sim = SafeRobot(plain, robot, env, armed=False, is_real=False)
    sim.move_joints(HOME - 0.02)
    np.testing.assert_allclose(plain.moves[0], HOME - 0.02)
    with pytest.raises(SafetyError, match="joint 1"):
        sim.move_joints(HOME + np.array([7.0, 0, 0, 0, 0, 0]))
    assert len(plain.moves) == 1 and sim.refusals[-1][0] == "joint_limits"


def test_fuzz_10k_targets_never_reach_the_backend_unsafe(robot, env):
    rng = np.random.default_rng(2024)
    backend = RecordingBackend(HOME)
    log = []
    sr = SafeRobot(backend, robot, env, armed=True, is_real=True, on_refusal=log.append)
    n = 10_000
    kind = rng.choice(4, size=n, p=[0.55, 0.27, 0.15, 0.03])
    attempts = []  # (q_to, speed, acc, payload, accepted, message)
    for k in range(n):
        cur = backend.q
        if kind[k] == 0:
            tgt = cur + rng.normal(0.0, 0.35, 6)
        elif kind[k] == 1:
            tgt = rng.uniform(-np.pi, np.pi, 6)
        elif kind[k] == 2:
            tgt = rng.uniform(-2 * np.pi - 0.3, 2 * np.pi + 0.3, 6)
        else:
            tgt = cur.copy()
            tgt[rng.integers(6)] = np.nan
        speed = rng.uniform(0.02, 0.5) if rng.random() < 0.95 else rng.uniform(0.5, 1.0)
        acc = rng.uniform(0.05, 1.0) if rng.random() < 0.95 else rng.uniform(1.0, 2.0)
        sr.tool_payload_kg = rng.uniform(0.0, 5.0) if rng.random() < 0.96 else rng.uniform(5.0, 8.0)
        try:
            sr.move_joints(tgt, speed=speed, acc=acc)
            attempts.append((tgt, speed, acc, sr.tool_payload_kg, True, None))
        except SafetyError as err:
            attempts.append((tgt, speed, acc, sr.tool_payload_kg, False, str(err)))

    accepted = [a for a in attempts if a[4]]
    refused = [a for a in attempts if not a[4]]
    # refused motions never reached the backend; accepted ones reached it once, in order
    assert len(backend.moves) == len(accepted)
    for (qf, qt, sp, ac), a in zip(backend.moves, accepted):
        np.testing.assert_array_equal(qt, a[0])
        assert (sp, ac) == (a[1], a[2])
    assert log == [a[5] for a in refused]
    checks = [c for c, _ in sr.refusals]
    for name in ("speed", "acceleration", "payload", "joint_limits", "singularity", "table", "workspace_box", "invalid_target"):
        assert checks.count(name) >= 10, (name, checks.count(name))
    assert len(accepted) > 1500

    # independent re-verification of every recorded motion
    qf = np.array([m[0] for m in backend.moves])
    qt = np.array([m[1] for m in backend.moves])
    sp = np.array([m[2] for m in backend.moves])
    ac = np.array([m[3] for m in backend.moves])
    pl = np.array([a[3] for a in accepted])
    assert np.all(sp <= min(env.speed_cap, float(np.min(robot.velocity_max))))
    assert np.all(ac <= env.acc_cap) and np.all(pl <= robot.payload_max)
    lo, hi = np.asarray(robot.lower) + env.joint_margin, np.asarray(robot.upper) - env.joint_margin
    assert np.all((qt >= lo) & (qt <= hi))
    assert np.all(ind_sigma(robot, qt, env.L) >= env.sigma_min)
    # path: endpoints and 22 random points per motion (off the checker's grid)
    s = np.concatenate([np.zeros((len(qt), 1)), np.ones((len(qt), 1)), rng.uniform(0, 1, (len(qt), 22))], axis=1)
    worst = ind_path_clearance(robot, env, qf, qt, s)
    assert worst.min() >= 0.0, worst.min()

    # refusals are genuine: endpoint checks exactly, path checks at the reported point
    # (violated up to the reported conservative path margin)
    q_cur = HOME.copy()
    ref_iter = iter(sr.refusals)
    singular, path_from, path_to, path_s, path_margin = [], [], [], [], []
    for a in attempts:
        if a[4]:
            q_cur = a[0]
            continue
        check, msg = next(ref_iter)
        tgt = a[0]
        if check == "invalid_target":
            assert not np.all(np.isfinite(tgt))
        elif check == "speed":
            assert a[1] > env.speed_cap
        elif check == "acceleration":
            assert a[2] > env.acc_cap
        elif check == "payload":
            assert a[3] > robot.payload_max
        elif check == "joint_limits":
            assert np.any((tgt < lo) | (tgt > hi))
        elif check == "singularity":
            singular.append(tgt)
        else:
            assert check in ("table", "workspace_box"), check
            path_from.append(q_cur)
            path_to.append(tgt)
            path_s.append(float(re.search(r"at s = ([0-9.]+)", msg).group(1)))
            path_margin.append(float(re.search(r"path margin ([0-9.]+)", msg).group(1)))
    assert np.all(ind_sigma(robot, np.array(singular), env.L) < env.sigma_min)
    c = ind_path_clearance(robot, env, np.array(path_from), np.array(path_to), np.array(path_s)[:, None])
    assert np.all(c < np.array(path_margin) + 1e-5), np.max(c - np.array(path_margin))


# ----------------------------------------------------------------- wire potentiometer range
def _wire_env(env, anchor, offset, lo, hi):
    from stiffbayes.mechanics.sensors import PointTracker, WirePotentiometer

    wire = WirePotentiometer(anchor, offset, 1e-5, range_m=(lo, hi))
    return env.with_wire_ranges({"wire": wire, "other": PointTracker((0.0, 0.0, 0.0), 1e-5)})


def _wire_distance(robot, q, anchor, offset):
    t = np.asarray(_FK(robot, np.atleast_2d(q)))
    return np.linalg.norm(t[:, :3, :3] @ np.asarray(offset) + t[:, :3, 3] - np.asarray(anchor), axis=1)


def test_wire_range_in_pose_ok_and_check_motion(robot, env):
    from stiffbayes.mechanics.sensors import PointTracker, WirePotentiometer

    offset = np.array([0.0, 0.05, 0.1])
    # joint 1 sweeps the attachment point on a circle about the base axis; with the anchor
    # on the far side of that axis, in the plane of the point at q1 = 0, the distance is
    # largest at q1 = 0, between two poses (q1 = ±1.2) that are equally far from it
    q0 = HOME.copy()
    q0[0] = 0.0
    t0 = np.asarray(_FK(robot, q0[None]))[0]
    p0 = t0[:3, :3] @ offset + t0[:3, 3]
    anchor = np.array([-0.5 * p0[0], -0.5 * p0[1], 0.0])
    qa, qb = q0.copy(), q0.copy()
    qa[0], qb[0] = -1.2, 1.2
    s = np.linspace(0.0, 1.0, 2001)
    d_path = _wire_distance(robot, qa[None] + s[:, None] * (qb - qa)[None], anchor, offset)
    d_ends = max(d_path[0], d_path[-1])
    assert d_path.max() > d_ends + 0.02 and d_path.min() > 0.05
    # a range holding both end poses but not the path between them
    hi = 0.5 * (d_ends + d_path.max())
    wenv = _wire_env(env, anchor, offset, 0.05, hi)
    assert wenv.wire_names == ("wire",) and len(wenv.wires) == 1  # the tracker declares no range
    ok, code = safety.pose_ok(robot, wenv, np.stack([qa, qb]))
    assert np.asarray(ok).all()
    with pytest.raises(SafetyError, match=r"safety \(wire_range\): wire potentiometer 'wire': anchor-to-attachment distance") as exc:
        safety.check_motion(robot, wenv, qa, qb, 0.3, 0.5, 0.0)
    assert exc.value.check == "wire_range"
    # the refused sample is really out of range (beyond hi minus the path margin)
    d_bad = float(re.search(r"distance ([0-9.]+) m", str(exc.value)).group(1))
    assert d_bad > hi - 0.01
    # a range wide enough for the whole path (and its margin) lets it through
    safety.check_motion(robot, _wire_env(env, anchor, offset, 0.05, d_path.max() + 0.02), qa, qb, 0.3, 0.5, 0.0)
    # a pose whose wire is out of range is refused by pose_ok with the wire bit, and as a target
    tight = _wire_env(env, anchor, offset, 0.05, d_ends - 0.05)
    ok, code = safety.pose_ok(robot, tight, np.stack([qa, HOME]))
    assert not bool(np.asarray(ok)[0]) and int(np.asarray(code)[0]) & safety.REASON_WIRE
    assert "wire_range" in safety.describe_reasons(int(np.asarray(code)[0]))
    # without declared ranges nothing changes
    assert env.with_wire_ranges({"t": PointTracker((0, 0, 0), 1e-5)}).wires == ()
    with pytest.raises(ConfigurationError, match="range_m"):
        WirePotentiometer(anchor, offset, 1e-5, range_m=(0.5, 0.2))

"""Experiment design: criteria against brute force, nested MC against exact EIG, safety.

Oracles: explicit Gaussian updates Σ' = (Σ⁻¹ + Gᵀ R⁻¹ G)⁻¹ with NumPy inverses, the
design matrix of ``sensors.design_matrix`` with ``loads.wrench_base`` (an independent
path to H), the exact EIG ½ log det(I + R^-1/2 G Σ Gᵀ R^-1/2) of a linear-Gaussian
model, exhaustive search for the D-optimal design, and ``safety.pose_ok``.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stiffbayes.campaign.rig import Task, load_rig
from stiffbayes.design import criteria
from stiffbayes.design import proposals as D
from stiffbayes.errors import ConfigurationError, SafetyError
from stiffbayes.hardware.safety import pose_ok
from stiffbayes.kinematics.robots import load_robot
from stiffbayes.mechanics.loads import ForcePull, HangingMass, wrench_base
from stiffbayes.mechanics.sensors import PointTracker, WirePotentiometer, design_matrix

RIG_PATH = Path(__file__).resolve().parents[1] / "examples" / "rig_sim.toml"


@pytest.fixture(scope="module")
def rig():
    return load_rig(RIG_PATH)


@pytest.fixture(scope="module")
def tiny():
    """UR5, two sensors (4 rows), two loads, four poses, five draws, a full Σ."""
    robot = load_robot("ur5")
    sensors = {"t": PointTracker((0.1, 0.0, 0.05), 2e-5), "w": WirePotentiometer((0.6, 0.2, 0.1), (0.0, 0.0, 0.0), 1e-5)}
    loads = [HangingMass(3.0, (0.3, 0.0, 0.0)), ForcePull(50.0, (0.0, 1.0, 0.0), (0.0, 0.0, 0.05))]
    rng = np.random.default_rng(0)
    q = rng.uniform(-2, 2, (4, 6))
    draws = np.log(np.asarray(robot.nominal_stiffness)) + 0.4 * rng.standard_normal((5, 6))
    a = rng.standard_normal((6, 6))
    cov = 0.1 * a @ a.T / 6 + 0.05 * np.eye(6)
    return robot, sensors, loads, q, draws, cov


def _brute(kind, robot, sensors, loads, q, draws, cov, task_h=None):
    """Explicit Σ' = inv(inv(Σ) + Gᵀ R⁻¹ G) per candidate, load and draw; averaged over draws."""
    out = np.zeros((len(q), len(loads)))
    red = np.zeros((len(q), len(loads), q.shape[1]))
    r = np.diag(np.concatenate([np.full(s.n_components, float(s.sigma) ** 2) for s in sensors.values()]))
    r_inv, r_isqrt = np.linalg.inv(r), np.diag(1.0 / np.sqrt(np.diag(r)))
    for c, l in itertools.product(range(len(q)), range(len(loads))):
        w = np.asarray(wrench_base(robot, loads[l], q[c]))
        h = np.concatenate([np.asarray(design_matrix(robot, s, q[c], w)) for s in sensors.values()])
        vals = []
        for th in draws:
            x = np.exp(-th)
            g = -h * x[None]
            post = np.linalg.inv(np.linalg.inv(cov) + g.T @ r_inv @ g)
            red[c, l] += (np.diag(cov) - np.diag(post)) / len(draws)
            if kind == "A":
                vals.append(np.trace(cov) - np.trace(post))
            elif kind == "D":
                vals.append(0.5 * np.linalg.slogdet(np.eye(len(r)) + r_isqrt @ g @ cov @ g.T @ r_isqrt)[1])
            elif kind == "worst":
                vals.append(np.max(np.diag(cov)) - np.max(np.diag(post)))
            else:
                gt = -task_h * x[None]
                vals.append(np.trace(gt @ cov @ gt.T) - np.trace(gt @ post @ gt.T))
        out[c, l] = np.mean(vals)
    return out, red


@pytest.mark.parametrize("kind", ["A", "D", "worst", "task"])
def test_criteria_equal_brute_force(tiny, kind):
    robot, sensors, loads, q, draws, cov = tiny
    task = Task(q=np.array([0.0, -1.2, 1.5, -1.9, -1.57, 0.0]), wrench=np.array([0.0, 0.0, -50.0, 0.0, 0.0, 0.0]))
    task_h = np.asarray(design_matrix(robot, PointTracker((0.0, 0.0, 0.0), 1.0), task.q, task.wrench))  # δp_TCP = J_v diag(Jᵀw) x
    crit = D.get_criterion(kind, task=task) if kind == "task" else D.CRITERIA[kind]
    got = crit(draws, robot, sensors, q, loads, cov=cov)
    want, red = _brute(kind, robot, sensors, loads, q, draws, cov, task_h)
    assert got.shape == (4, 2)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=0)
    if kind == "A":  # per-joint reductions sum to A and equal diag(Σ - Σ')
        per = D.variance_reduction(draws, robot, sensors, q, loads, cov=cov)
        np.testing.assert_allclose(per, red, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(per.sum(-1), got, rtol=1e-12)


def test_design_matrices_match_sensor_module(tiny):
    robot, sensors, loads, q, _, _ = tiny
    h = D.design_matrices(robot, sensors, q, loads, whiten=False)
    for c, l in itertools.product(range(len(q)), range(len(loads))):
        w = np.asarray(wrench_base(robot, loads[l], q[c]))
        want = np.concatenate([np.asarray(design_matrix(robot, s, q[c], w)) for s in sensors.values()])
        np.testing.assert_allclose(h[c, l], want, rtol=1e-12, atol=1e-15)


def test_spd_inverse_is_exact():
    rng = np.random.default_rng(3)
    for m in (1, 4):
        a = rng.standard_normal((7, m, m))
        s = a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(m)
        inv, logdet = criteria._spd_inverse_logdet(jnp.asarray(s))
        np.testing.assert_allclose(np.asarray(inv), np.linalg.inv(s), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(logdet), np.linalg.slogdet(s)[1], rtol=1e-12, atol=1e-12)


def test_nested_mc_equals_exact_eig_on_linear_gaussian_model():
    rng = np.random.default_rng(1)
    g = rng.standard_normal((2, 3))
    cov = np.diag([0.5, 1.0, 0.3])
    mu = np.array([0.1, -0.2, 0.3])
    exact = float(D.linear_gaussian_eig(g, cov, np.ones(2)))
    n_outer, n_inner = 1000, 2000
    est, se = D.nested_mc_eig(
        lambda th: jnp.asarray(g) @ th,
        rng.multivariate_normal(mu, cov, n_outer),
        rng.multivariate_normal(mu, cov, n_inner),
        rng.standard_normal((n_outer, 2)),
    )
    assert 0.3 < exact < 2.0
    assert abs(est - exact) < 4 * se, (est, exact, se)


def test_linearised_eig_equals_nested_mc_on_nearly_linear_model(tiny):
    """With a narrow posterior (sd 0.03 in log k) H exp(-θ) is linear-Gaussian to ~1e-3."""
    robot, _, loads, q, _, _ = tiny
    sensors = {"t": PointTracker((0.1, 0.0, 0.05), 2e-6)}  # a precise tracker: EIG ~ 0.4-2 nats
    rng = np.random.default_rng(1)
    th0 = np.log(np.asarray(robot.nominal_stiffness))
    draws = th0 + 0.03 * rng.standard_normal((4000, 6))
    lin = D.criterion_d(draws[:64], robot, sensors, q[:3], loads, cov=np.diag(np.full(6, 0.03**2)))
    est, se = D.criterion_eig(draws, robot, sensors, q[:3], loads, n_outer=1000, n_inner=2000, return_se=True, seed=3)
    assert np.all(lin > 0.2) and np.all(lin < 3.0)
    assert np.all(np.abs(est - lin) < 4 * se + 0.02), (est, lin, se)


def test_candidate_poses_pass_the_envelope_and_give_up_clearly(rig):
    q = D.candidate_poses(rig.robot, rig.envelope, 300, seed=5)
    assert q.shape == (300, 6)
    assert np.all(np.asarray(pose_ok(rig.robot, rig.envelope, q)[0]))
    assert np.all(q >= np.asarray(rig.robot.lower)) and np.all(q <= np.asarray(rig.robot.upper))
    with pytest.raises(SafetyError, match=r"only \d+ of 1024 random poses pass the safety envelope, 1000 needed"):
        D.candidate_poses(rig.robot, rig.envelope, 1000, seed=0, max_tries=1000)


def test_unexcitable_joints_reported(rig):
    assert D.unexcitable_joints(rig) == ()  # masses + horizontal pulls: every joint observable
    masses_only = [i for i, l in enumerate(rig.loads) if isinstance(l, HangingMass)]
    import dataclasses

    hang = dataclasses.replace(rig, loads=tuple(rig.loads[i] for i in masses_only), load_names=tuple(rig.load_names[i] for i in masses_only))
    assert D.unexcitable_joints(hang) == (0,)  # UR5 joint 1: a weight has no moment about a vertical axis
    rng = np.random.default_rng(0)
    draws = np.log(np.asarray(rig.robot.nominal_stiffness)) + 0.5 * rng.standard_normal((200, 6))
    prop = D.next_experiment(draws, hang, n_candidates=64, seed=0, refine=False)
    assert prop.unexcitable == (0,)
    assert "cannot excite joint(s) 1" in prop.why
    # with an uncorrelated Σ no experiment of this rig reduces Var(log k_1) at all
    q = D.candidate_poses(rig.robot, rig.envelope, 64, seed=0)
    red = D.variance_reduction(draws, hang.robot, hang.sensors, q, list(hang.loads), cov=np.diag(np.full(6, 0.25)))
    assert np.max(np.abs(red[..., 0])) < 1e-12 * np.max(red)
    assert np.all(red[..., 1:].max(axis=(0, 1)) > 1e-3)


def test_refine_improves_and_stays_inside(rig):
    rng = np.random.default_rng(2)
    draws = np.log(np.asarray(rig.robot.nominal_stiffness)) + 0.3 * rng.standard_normal((200, 6))
    q0 = D.candidate_poses(rig.robot, rig.envelope, 2, seed=11)
    li = np.array([0, 4])
    cov = D.posterior_covariance(draws)
    q1, ok = D.refine("A", draws[:16], rig.robot, rig.sensors, q0, list(rig.loads), li, rig.envelope, cov=cov)
    assert np.all(np.asarray(pose_ok(rig.robot, rig.envelope, q1)[0]))
    assert np.all(q1 >= np.asarray(rig.robot.lower)) and np.all(q1 <= np.asarray(rig.robot.upper))
    assert np.all(np.abs(q1 - q0) <= 0.3 + 1e-9)
    s0 = np.array([D.criterion_a(draws[:16], rig.robot, rig.sensors, q0[i], [rig.loads[li[i]]], cov=cov)[0, 0] for i in range(2)])
    s1 = np.array([D.criterion_a(draws[:16], rig.robot, rig.sensors, q1[i], [rig.loads[li[i]]], cov=cov)[0, 0] for i in range(2)])
    assert np.all(s1[ok] >= s0[ok] * (1 - 1e-9))
    assert np.any(s1[ok] > s0[ok] * 1.01)  # it does move uphill
    np.testing.assert_array_equal(q1[~ok], q0[~ok])  # a refined pose outside the envelope is discarded


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1), sd=st.floats(0.02, 1.5))
def test_no_proposed_pose_ever_fails_the_envelope(rig, seed, sd):
    crit = "A"
    rng = np.random.default_rng(seed)
    draws = np.log(np.asarray(rig.robot.nominal_stiffness)) + sd * rng.standard_normal((16, 6))
    prop = D.next_experiment(draws, rig, criterion=crit, n_candidates=64, n_draws=16, seed=seed, n_refine=2)
    ok, code = pose_ok(rig.robot, rig.envelope, prop.q[None])
    assert bool(np.asarray(ok)[0]), int(np.asarray(code)[0])
    assert rig.loads[prop.load_index] is prop.load and np.isfinite(prop.score)
    assert prop.criterion == crit and prop.why.startswith(f"criterion {crit} =")


def test_next_experiment_picks_the_best_candidate(rig):
    rng = np.random.default_rng(4)
    draws = np.log(np.asarray(rig.robot.nominal_stiffness)) + 0.3 * rng.standard_normal((16, 6))
    q = D.candidate_poses(rig.robot, rig.envelope, 64, seed=9)
    prop = D.next_experiment(draws, rig, candidates=q, refine=False, n_draws=16)
    scores = D.criterion_a(draws, rig.robot, rig.sensors, q, list(rig.loads))
    c, l = np.unravel_index(np.argmax(scores), scores.shape)
    np.testing.assert_array_equal(prop.q, q[c])
    assert prop.load_index == l and prop.score == pytest.approx(scores[c, l], rel=1e-12)
    assert prop.variance_reduction.sum() == pytest.approx(prop.score, rel=1e-9)
    d = prop.to_dict()
    assert d["q_deg"] == pytest.approx(np.rad2deg(q[c]).tolist()) and d["load_name"] == rig.load_names[l]
    with pytest.raises(ConfigurationError, match="criterion"):
        D.next_experiment(draws, rig, criterion="E")


def test_offline_design_is_d_optimal(rig):
    from stiffbayes.inference.priors import default_prior

    prior = default_prior(rig.robot)
    mean = np.asarray(prior.log_k_mean)
    cov0 = np.diag(np.asarray(prior.log_k_sd) ** 2)
    n_cand = 6
    des = D.offline_design(rig.robot, rig, 2, prior, n_candidates=n_cand, seed=3)
    q = D.candidate_poses(rig.robot, rig.envelope, n_cand, seed=3)
    h = D.design_matrices(rig.robot, rig.sensors, q, list(rig.loads)) * np.exp(-mean)
    info = np.einsum("clai,claj->clij", h, h).reshape(-1, 6, 6)
    m0 = np.linalg.inv(cov0)
    best = max(np.linalg.slogdet(m0 + info[i] + info[j])[1] for i, j in itertools.combinations_with_replacement(range(len(info)), 2))
    chosen = [np.flatnonzero(np.all(q == des.q[k], axis=1))[0] * rig.n_loads + des.load_indices[k] for k in range(2)]
    assert des.log_det == pytest.approx(np.linalg.slogdet(m0 + info[chosen[0]] + info[chosen[1]])[1], rel=1e-12)
    assert des.log_det >= des.log_det_greedy - 1e-12
    assert des.log_det <= best + 1e-9 and des.log_det >= best - 1e-6 * abs(best)  # exchange reaches the optimum here
    one = D.offline_design(rig.robot, rig, 1, prior, n_candidates=n_cand, seed=3)  # greedy with N = 1 is exact
    assert one.log_det == pytest.approx(max(np.linalg.slogdet(m0 + f)[1] for f in info), rel=1e-12)


def test_bad_inputs_are_refused(tiny, rig):
    robot, sensors, loads, q, draws, cov = tiny
    with pytest.raises(ConfigurationError, match="sigma"):
        D.criterion_a(draws, robot, {"t": PointTracker((0, 0, 0), None)}, q, loads, cov=cov)
    with pytest.raises(ConfigurationError, match=r"'draws'.*\(S, 6\)"):
        D.criterion_a(draws[:, :5], robot, sensors, q, loads, cov=cov)
    with pytest.raises(ConfigurationError, match="'q'"):
        D.criterion_d(draws, robot, sensors, q[:, :4], loads, cov=cov)
    with pytest.raises(ConfigurationError, match="needs a task"):
        D.criterion_task(draws, robot, sensors, q, loads, cov=cov)

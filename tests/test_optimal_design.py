"""The optimal approximate design (stiffbayes.design.optimal), the plan strategy and the
worst-relative-width criterion."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest

import stiffbayes  # noqa: F401  (float64)
from stiffbayes.campaign.config import DEMO_RIG
from stiffbayes.campaign.rig import rig_from_dict
from stiffbayes.design import optimal as O
from stiffbayes.errors import ConfigurationError


@pytest.fixture(scope="module")
def rig():
    return rig_from_dict(DEMO_RIG, where="demo rig")


def _diagonal_case(seed=0, n=3, k=15):
    rng = np.random.default_rng(seed)
    a = rng.uniform(1.0, 10.0, k)
    jj = np.arange(k) % n
    f = np.zeros((k, n, n))
    f[np.arange(k), jj, jj] = a
    p = np.diag(rng.uniform(0.5, 2.0, n))
    return f, p, a, jj


def test_target_log_sd_is_the_rule_width():
    from scipy.stats import norm

    s = O.target_log_sd(0.10, 0.95)
    assert np.sinh(norm.ppf(0.975) * s) == pytest.approx(0.10, rel=1e-12)
    assert s == pytest.approx(0.0509, abs=1e-4)
    with pytest.raises(ConfigurationError):
        O.target_log_sd(0.1, 1.5)


def test_diagonal_information_has_the_analytic_optimum():
    """Each candidate informs one joint: N* = Σ_j (1/s² − p_j) / max a_j, on the best candidate per joint."""
    f, p, a, jj = _diagonal_case()
    s = 0.1
    d = O.optimal_design(f, p, s)
    best = np.array([np.flatnonzero(jj == j)[np.argmax(a[jj == j])] for j in range(3)])
    expected = np.sum((1 / s**2 - np.diag(p)) / a[best])
    assert d.n_experiments == pytest.approx(expected, rel=1e-6)
    assert sorted(d.support.tolist()) == sorted(best.tolist())
    np.testing.assert_allclose(d.u[best], (1 / s**2 - np.diag(p)) / a[best], rtol=1e-5)
    np.testing.assert_allclose(d.variances, s**2, rtol=1e-6)  # every constraint active
    # the certificate: a duality gap over the whole pool, and the equivalence theorem
    assert abs(d.gap) <= 1e-5 * d.n_experiments  # (slightly negative: the primal is feasible to the solver tolerance)
    assert d.lower_bound <= expected * (1 + 1e-7)  # a valid bound on the true optimum
    assert d.max_sensitivity == pytest.approx(1.0, abs=1e-4)


def test_minimax_at_fixed_n_is_analytic_and_the_bisection_is_monotone():
    f, p, a, jj = _diagonal_case(1)
    s, n_exp = 0.1, 40.0
    t, w = O.minimax_design(f, p, n_exp, target_sd=s)
    best = np.array([a[jj == j].max() for j in range(3)])
    tau = (n_exp + np.sum(np.diag(p) / best)) / np.sum(1 / best)  # equalised precision
    assert t == pytest.approx(1 / (tau * s**2), rel=1e-6)
    # bisection on N: the minimax value decreases with N, and its root is N* of optimal_design
    n_bis, hist = O.bisect_n(f, p, s, rtol=1e-7)
    hist = sorted(hist)
    vals = [v for _, v in hist]
    assert all(v2 <= v1 + 1e-9 for v1, v2 in zip(vals, vals[1:]))
    assert n_bis == pytest.approx(O.optimal_design(f, p, s).n_experiments, rel=1e-5)


def test_correlated_pool_column_generation_matches_the_full_sdp():
    """Rank-one, correlated candidates: the restricted + certified solve equals the bisection
    of the whole-pool SDP, and the efficient rounding gives integers summing to ⌈N*⌉."""
    rng = np.random.default_rng(3)
    n, k = 4, 60
    v = rng.normal(size=(k, n))
    v[:, 1] += 0.9 * v[:, 2]  # joints 2 and 3 correlated in most candidates
    f = np.einsum("ki,kj->kij", v, v)
    p = 0.5 * np.eye(n)
    s = np.array([0.1, 0.08, 0.1, 0.12])
    d = O.optimal_design(f, p, s, start=1, add=2)
    assert d.rounds > 1  # the first restricted set was not enough: columns were added
    assert abs(d.gap) <= 1e-4 * d.n_experiments and d.max_sensitivity <= 1 + 1e-4
    assert np.all(d.variances <= s**2 * (1 + 1e-5))
    n_bis, _ = O.bisect_n(f, p, s, rtol=1e-7)
    assert d.n_experiments == pytest.approx(n_bis, rel=1e-4)
    counts = d.rounded()
    assert counts.sum() == int(np.ceil(d.n_experiments)) and np.all(counts[np.setdiff1d(np.arange(k), d.support)] == 0)
    # a joint left out of 'joints' is not constrained: fewer experiments
    assert O.optimal_design(f, p, s, joints=[0, 1, 2]).n_experiments < d.n_experiments


def test_infeasible_and_trivial_targets():
    f, p, _, _ = _diagonal_case()
    f[:, 2, 2] = 0.0  # nothing informs joint 3
    with pytest.raises(ConfigurationError, match="cannot be met"):
        O.optimal_design(f, p, 0.1)
    assert O.optimal_design(f, p, 0.1, joints=[0, 1]).n_experiments > 0
    assert O.optimal_design(f, p, 10.0).n_experiments == 0.0  # the prior already meets it


def test_demo_rig_limit_is_about_six(rig):
    from stiffbayes.campaign.routes import candidate_pool, home_pose
    from stiffbayes.inference.priors import default_prior

    pool = candidate_pool(rig.robot, rig.envelope, home_pose(rig.robot, rig.envelope), 256, seed=0)
    lk = np.log(np.asarray(rig.robot.nominal_stiffness))
    d = O.design_limit(rig, pool, lk, default_prior(rig.robot))
    assert 4.0 < d.n_experiments < 9.0
    assert d.gap < 1e-3 and d.max_sensitivity < 1 + 1e-4
    # more noise (a worse rig) needs more experiments; the bound is the optimum's, not one design's
    f = O.information_matrices(O._pool_matrices(rig, pool), lk)
    p = np.diag(1 / np.asarray(default_prior(rig.robot).log_k_sd) ** 2 * np.ones(6))
    assert O.optimal_design(f / 4, p, O.target_log_sd(0.1)).n_experiments > 3 * d.n_experiments


def test_worst_rel_has_the_common_signature_and_chases_the_blocking_joint(rig):
    from stiffbayes.design.criteria import CRITERIA, criterion_a
    from stiffbayes.mechanics.loads import ForcePull, HangingMass

    crit = CRITERIA["worst_rel"]
    assert list(inspect.signature(crit).parameters)[:5] == list(inspect.signature(criterion_a).parameters)[:5]
    rng = np.random.default_rng(0)
    lk = np.log(np.asarray(rig.robot.nominal_stiffness))
    sd = np.array([0.5, 0.04, 0.04, 0.04, 0.04, 0.04])  # joint 1 alone blocks the stop
    draws = lk + sd * rng.standard_normal((400, 6))
    q = np.array([[0.3, -1.2, 1.4, -1.8, -1.5, 0.2]])
    loads = [HangingMass(mass=2.5, offset_tool=(0.45, 0.0, 0.0)), ForcePull(80.0, (1.0, 0.0, 0.0), (0.0, 0.0, 0.05)),
             HangingMass(mass=0.25, offset_tool=(0.45, 0.0, 0.0))]
    s = crit(draws, rig.robot, rig.sensors, q, loads)
    assert s.shape == (1, 3) and np.all(np.isfinite(s))
    assert s[0, 1] > 3 * s[0, 0]  # the pull moves joint 1 (a hanging mass cannot): the rule's blocker
    assert s[0, 0] > s[0, 2]  # ten times the mass, more information
    # once every joint meets the target the criterion has (almost) nothing left to gain
    tight = lk + 0.02 * rng.standard_normal((400, 6))
    assert np.max(crit(tight, rig.robot, rig.sensors, q, loads)) < 0.05 * s[0, 1]


def test_next_experiment_plan_exposes_the_plan(rig):
    from stiffbayes.campaign.routes import candidate_pool, home_pose
    from stiffbayes.design.proposals import next_experiment
    from stiffbayes.hardware.safety import pose_ok

    pool = candidate_pool(rig.robot, rig.envelope, home_pose(rig.robot, rig.envelope), 256, seed=1)
    rng = np.random.default_rng(1)
    draws = np.log(np.asarray(rig.robot.nominal_stiffness)) + 0.5 * rng.standard_normal((500, 6))
    prop = next_experiment(draws, rig, candidates=pool, plan=True, refine=False)
    assert prop.criterion == "plan" and prop.plan_n_remaining > 1
    assert prop.plan_weights.sum() == pytest.approx(prop.plan_n_remaining, rel=1e-2)
    # the next experiment first (the exact plan's pick, O.PLAN_PICK), then the measure by weight
    assert np.all(np.diff(prop.plan_weights[1:]) <= 0) and prop.score == pytest.approx(prop.plan_weights[0])
    np.testing.assert_array_equal(prop.q, prop.plan_q[0])
    assert prop.load_index == prop.plan_load_index[0]
    assert np.all(np.asarray(pose_ok(rig.robot, rig.envelope, prop.plan_q)[0]))
    assert prop.plan_gap < 1e-3
    d = prop.to_dict()
    assert len(d["plan"]["weights"]) == len(prop.plan_weights) and "experiments still needed" in d["why"]


def test_plan_strategy_campaign_stops_with_the_truth_inside(tmp_path, rig):
    from stiffbayes.campaign import loop as C
    from stiffbayes.inference.priors import Prior

    prior = Prior(np.log(np.asarray(rig.robot.nominal_stiffness)), 0.5)
    rng = np.random.default_rng(5)
    k_true = np.exp(rng.normal(np.asarray(prior.log_k_mean), 0.5))
    st = C.CampaignSettings(strategy="plan", target=0.15, max_experiments=25, seed=2, n_candidates=256, laplace_draws=500, refine=False,
                            final_method="laplace")
    cfg = C.CampaignConfig(rig=rig, settings=st, prior=prior, simulation={"k_true": k_true.tolist(), "seed": 11}, source="test")
    res = C.run_campaign(cfg, tmp_path / "plan.db", progress=False)
    assert res.stopped_reason == "target" and res.reached_target and res.n_experiments < 25
    s = res.summary(0.99)
    assert np.all((s.ci_low.to_numpy() <= k_true) & (k_true <= s.ci_high.to_numpy()))
    from stiffbayes.campaign.store import CampaignStore

    with CampaignStore(tmp_path / "plan.db", create=False) as store:
        crit = store.experiments().criterion.tolist()
    assert set(crit) == {"plan"}


def test_worst_rel_equals_brute_force():
    """φ(Σ) − mean_s φ(Σ'_s) with explicit NumPy inverses and the sensor module's H (an independent path)."""
    from stiffbayes.design.criteria import WORST_REL_BETA, criterion_worst_rel, target_log_sd
    from stiffbayes.kinematics.robots import load_robot
    from stiffbayes.mechanics.loads import ForcePull, HangingMass, wrench_base
    from stiffbayes.mechanics.sensors import PointTracker, design_matrix

    robot = load_robot("ur5")
    sensor = PointTracker((0.1, 0.0, 0.05), 2e-5)
    loads = [HangingMass(3.0, (0.3, 0.0, 0.0)), ForcePull(50.0, (0.0, 1.0, 0.0), (0.0, 0.0, 0.05))]
    rng = np.random.default_rng(0)
    q = rng.uniform(-2, 2, (3, 6))
    draws = np.log(np.asarray(robot.nominal_stiffness)) + 0.3 * rng.standard_normal((5, 6))
    a = rng.standard_normal((6, 6))
    cov = 0.02 * a @ a.T / 6 + 0.01 * np.eye(6)
    s2 = target_log_sd(0.12, 0.9) ** 2

    def phi(v):
        return np.logaddexp(0.0, np.logaddexp.reduce(0.5 * WORST_REL_BETA * np.log(v / s2))) / WORST_REL_BETA

    want = np.zeros((3, 2))
    for c in range(3):
        for l in range(2):
            h = np.asarray(design_matrix(robot, sensor, q[c], np.asarray(wrench_base(robot, loads[l], q[c])))) / 2e-5
            post = [np.linalg.inv(np.linalg.inv(cov) + (h * np.exp(-th)).T @ (h * np.exp(-th))) for th in draws]
            want[c, l] = phi(np.diag(cov)) - np.mean([phi(np.diag(p)) for p in post])
    got = criterion_worst_rel(draws, robot, {"t": sensor}, q, loads, cov=cov, target=0.12, prob=0.9)
    np.testing.assert_allclose(got, want, rtol=1e-8)


def _small_case(seed, k=7, n=3):
    """Rank-2 information of k candidates on n joints, a weak prior."""
    rng = np.random.default_rng(seed)
    g = rng.standard_normal((k, 2, n)) * rng.uniform(0.5, 3.0, (k, 1, 1))
    return np.einsum("kai,kaj->kij", g, g), 0.5 * np.eye(n)


def _brute_force_exact(f, p, s, n_max=10):
    """The fewest integer experiments meeting every target, by enumerating all multisets."""
    import itertools

    k = f.shape[0]
    for total in range(n_max + 1):
        for combo in itertools.combinations_with_replacement(range(k), total):
            c = np.bincount(np.array(combo, dtype=int), minlength=k).astype(float)
            if np.all(np.diag(np.linalg.inv(p + np.einsum("k,kij->ij", c, f))) <= s**2 * (1 + 1e-9)):
                return total
    return None


def test_exact_design_meets_the_targets_with_the_fewest_experiments():
    """Rounding + repair + exchange reaches the brute-force integer optimum on small pools,
    and every exact design needs at least ⌈N*⌉ experiments."""
    for seed in range(1, 8):
        f, p = _small_case(seed)
        s = 0.25
        d = O.optimal_design(f, p, s)
        c = O.exact_design(f, p, s, design=d, pairs=True)
        assert c.dtype.kind == "i" and np.all(c >= 0)
        var = np.diag(np.linalg.inv(p + np.einsum("k,kij->ij", c.astype(float), f)))
        assert np.all(var <= s**2 * (1 + 1e-9)), seed
        best = _brute_force_exact(f, p, s)
        assert best is not None and math.ceil(d.n_experiments - 1e-9) <= best
        assert c.sum() == best, (seed, c.sum(), best, d.n_experiments)


def test_exact_design_of_a_diagonal_case_is_the_sum_of_ceilings():
    f, p, a, jj = _diagonal_case(seed=3)
    s = 0.1
    c = O.exact_design(f, p, s)
    need = [math.ceil((1 / s**2 - p[j, j]) / a[jj == j].max() - 1e-12) for j in range(3)]
    assert c.sum() == sum(need)
    for j in range(3):  # all of a joint's experiments on its best candidate
        best = np.flatnonzero(jj == j)[np.argmax(a[jj == j])]
        assert c[best] == need[j]


def test_plan_pick_exact_measures_the_exact_plan_first(rig):
    from stiffbayes.campaign.routes import candidate_pool, home_pose

    pool = candidate_pool(rig.robot, rig.envelope, home_pose(rig.robot, rig.envelope), 128, seed=2)
    rng = np.random.default_rng(4)
    draws = np.log(np.asarray(rig.robot.nominal_stiffness)) + 0.4 * rng.standard_normal((400, 6))
    ex, f = O.plan_design(draws, rig, pool, pick="exact")
    wt, _ = O.plan_design(draws, rig, pool, pick="weight")
    assert wt.counts is None and np.all(np.diff(wt.u[wt.support]) <= 0)
    assert ex.n_experiments == pytest.approx(wt.n_experiments, rel=1e-9)  # the same measure, another order
    assert ex.counts is not None and ex.counts[ex.support[0]] > 0
    assert set(ex.support[1:].tolist()) <= set(wt.support.tolist())
    assert ex.counts.sum() >= math.ceil(ex.n_experiments - 1e-9)
    with pytest.raises(ConfigurationError, match="pick"):
        O.plan_design(draws, rig, pool, pick="largest")

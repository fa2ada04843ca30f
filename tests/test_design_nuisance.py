"""Design with a nuisance load factor marginalised (issue 12 part 4), against the exact Gaussian update.

Oracle: the new experiment's load factor ε ~ N(0, s²) appended to θ as an extra
parameter (G_aug = [G_s, μ_s], Σ_aug = diag(Σ, s²)), the exact linear-Gaussian
posterior covariance Σ'_aug = (Σ_aug⁻¹ + G_augᵀ G_aug)⁻¹ (whitened; in Woodbury form), and the criterion
taken on its stiffness block; for D the mutual information of y and θ with ε
integrated out. Tolerance 1e-9 relative (float64 algebra, different factorisations).
"""

import numpy as np
import pytest

from stiffbayes.design import criteria as C
from stiffbayes.kinematics.robots import load_robot
from stiffbayes.mechanics.loads import HangingMass
from stiffbayes.mechanics.sensors import PoseTracker


@pytest.fixture(scope="module")
def setup():
    robot = load_robot("ur5")
    rng = np.random.default_rng(7)
    sensors = {"t": PoseTracker(offset_tool=np.array([0.1, 0.0, 0.05]), sigma=2e-5)}
    loads = [HangingMass(mass=2.5, offset_tool=np.array([0.3, 0.0, 0.0]))]
    q = rng.uniform(-2.0, 2.0, size=(5, 6))
    draws = np.log(np.array([8e4, 8e4, 3e4, 1.2e4, 1.2e4, 1.2e4])) + 0.2 * rng.standard_normal((16, 6))
    return robot, sensors, loads, q, draws


def _oracle(kind, h, draws, cov, s):
    """(C, L) averaged over the draws, by the augmented exact update."""
    c, l, m, n = h.shape
    out = np.zeros((c, l))
    for i in range(c):
        for j in range(l):
            vals = []
            for d in draws:
                x = np.exp(-d)
                g = -h[i, j] * x[None, :]
                mu = h[i, j] @ x
                if kind == "D":
                    a = np.eye(m) + g @ cov @ g.T + s * s * np.outer(mu, mu)
                    b = 1.0 + s * s * mu @ mu
                    vals.append(0.5 * (np.linalg.slogdet(a)[1] - np.log(b)))
                    continue
                ga = np.concatenate([g, mu[:, None]], axis=1)
                sa = np.zeros((n + 1, n + 1))
                sa[:n, :n], sa[n, n] = cov, s * s
                # Σ'_aug = Σ_a − Σ_a G_aᵀ (I + G_a Σ_a G_aᵀ)⁻¹ G_a Σ_a (Woodbury: s = 0 allowed)
                post = (sa - sa @ ga.T @ np.linalg.solve(np.eye(m) + ga @ sa @ ga.T, ga @ sa))[:n, :n]
                vals.append(np.trace(cov) - np.trace(post) if kind == "A" else np.max(np.diag(cov)) - np.max(np.diag(post)))
            out[i, j] = np.mean(vals)
    return out


@pytest.mark.parametrize("kind", ["A", "D", "worst"])
def test_load_factor_marginalised_equals_the_augmented_exact_update(setup, kind):
    robot, sensors, loads, q, draws = setup
    cov = np.cov(draws, rowvar=False)
    h = C.design_matrices(robot, sensors, q, loads)  # whitened
    fn = {"A": C.criterion_a, "D": C.criterion_d, "worst": C.criterion_worst}[kind]
    for s in (0.0, 0.03, 0.3):
        got = fn(draws, robot, sensors, q, loads, cov=cov, load_sd=s)
        want = _oracle(kind, h, draws, cov, s)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * np.max(np.abs(want)))


def test_an_uncertain_load_teaches_less_and_the_ranking_can_change(setup):
    robot, sensors, loads, q, draws = setup
    cov = np.cov(draws, rowvar=False)
    exact = C.criterion_a(draws, robot, sensors, q, loads, cov=cov)
    vague = C.criterion_a(draws, robot, sensors, q, loads, cov=cov, load_sd=0.05)
    assert np.all(vague < exact)  # information about k is lost to the unknown load size
    red = C.variance_reduction(draws, robot, sensors, q, loads, cov=cov, load_sd=0.05)
    np.testing.assert_allclose(red.sum(-1), vague, rtol=1e-9)


def test_load_sd_must_be_a_non_negative_number(setup):
    from stiffbayes.errors import ConfigurationError

    robot, sensors, loads, q, draws = setup
    with pytest.raises(ConfigurationError, match="load_sd"):
        C.criterion_a(draws, robot, sensors, q, loads, load_sd=-0.1)


def _campaign(tmp_path, rig, seed, n_exp, **settings):
    """A simulated adaptive campaign (Laplace updates, no refinement): its (store path, experiments)."""
    from stiffbayes.campaign import loop as L
    from stiffbayes.campaign.store import CampaignStore

    effects = settings.pop("simulation", {})
    sim = L.simulation_from_dict({"truth_seed": seed, "seed": seed, **effects}, rig.robot, "test")
    s = L.CampaignSettings(strategy="adaptive", target=1e-4, max_experiments=n_exp, seed=seed, n_candidates=128, laplace_draws=200,
                           final_method="laplace", refine=False, **settings)
    path = tmp_path / f"c{len(list(tmp_path.iterdir()))}.db"
    L.run_campaign(L.CampaignConfig(rig=rig, settings=s, simulation=sim, source="test"), path, progress=False)
    with CampaignStore(path, create=False) as st:
        return path, st.experiments()


def test_a_campaign_with_the_loads_nuisance_designs_with_it(tmp_path):
    """The campaign passes its model's load-factor sd to the design: same seed, same
    posterior at the first adaptive step, a lower (marginalised) score."""
    from stiffbayes.campaign.rig import rig_from_dict

    rig = rig_from_dict({
        "robot": "ur5",
        "sensors": {"tracker": {"type": "point_tracker", "offset": [0.2, 0.0, 0.1], "sigma": 2e-5}},
        "loads": {"mass": {"type": "hanging_mass", "mass": 2.5, "offset": [0.45, 0.0, 0.0]}},
        "safety": {"table_z": 0.0, "box_lo": [-1.0, -1.0, 0.0], "box_hi": [1.0, 1.0, 1.1], "sigma_min": 0.05},
    }, where="test rig")
    scores = {nuisance: float(_campaign(tmp_path, rig, 5, 1, criterion="A", nuisance=nuisance)[1].score.iloc[0])
              for nuisance in ((), ("loads",))}
    assert 0.0 < scores[("loads",)] < scores[()]


# ------------------------------------------------- fixture geometry marginalised
def _moved(sensors, g):
    """The sensors with their geometry moved by g, by the public constructors (not with_geometry)."""
    from stiffbayes.mechanics.sensors import WirePotentiometer

    out, i = {}, 0
    for name, s in sensors.items():
        if isinstance(s, WirePotentiometer):
            out[name] = WirePotentiometer(np.asarray(s.anchor_base) + g[i + 3:i + 6], np.asarray(s.offset_tool) + g[i:i + 3], float(s.sigma))
            i += 6
        else:
            out[name] = type(s)(offset_tool=np.asarray(s.offset_tool) + g[i:i + 3], sigma=float(s.sigma))
            i += 3
    return out


def _fixture_oracle(robot, sensors, q, loads, draws, cov_aug, task_h):
    """Every criterion (C, L) by the exact augmented update; ∂H̃/∂g by central differences (step 1e-6)."""
    n = draws.shape[1]
    p = cov_aug.shape[0] - n
    h = C.design_matrices(robot, sensors, q, loads)
    step = 1e-6
    dh = np.stack([(C.design_matrices(robot, _moved(sensors, step * e), q, loads) - C.design_matrices(robot, _moved(sensors, -step * e), q, loads))
                   / (2 * step) for e in np.eye(p)], -1)  # (C, L, M, n, p)
    cov = cov_aug[:n, :n]
    out = {k: np.zeros(h.shape[:2]) for k in ("A", "D", "worst", "task")}
    red = np.zeros(h.shape[:2] + (n,))
    for i, j in np.ndindex(*h.shape[:2]):
        vals = {k: [] for k in out}
        for d in draws:
            x = np.exp(-d)
            g = np.concatenate([-h[i, j] * x[None, :], np.einsum("mnp,n->mp", dh[i, j], x)], axis=1)
            m = g.shape[0]
            post = (cov_aug - cov_aug @ g.T @ np.linalg.solve(np.eye(m) + g @ cov_aug @ g.T, g @ cov_aug))[:n, :n]
            gt = -task_h * x[None, :]
            vals["A"].append(np.trace(cov) - np.trace(post))
            vals["D"].append(0.5 * (np.linalg.slogdet(cov)[1] - np.linalg.slogdet(post)[1]))  # I(y; θ) = ½ log |Σ_θ| / |Σ'_θ|
            vals["worst"].append(np.max(np.diag(cov)) - np.max(np.diag(post)))
            vals["task"].append(np.trace(gt @ cov @ gt.T) - np.trace(gt @ post @ gt.T))
            red[i, j] += (np.diag(cov) - np.diag(post)) / len(draws)
        for k in out:
            out[k][i, j] = np.mean(vals[k])
    return out, red


@pytest.fixture(scope="module")
def fixture_setup():
    from stiffbayes.mechanics.sensors import PointTracker, WirePotentiometer

    robot = load_robot("ur5")
    rng = np.random.default_rng(11)
    sensors = {"t": PointTracker((0.1, 0.0, 0.05), 2e-5), "w": WirePotentiometer((0.6, 0.2, 0.1), (0.0, 0.02, 0.0), 1e-5)}
    loads = [HangingMass(mass=2.5, offset_tool=np.array([0.3, 0.0, 0.0])), HangingMass(mass=5.0, offset_tool=np.array([0.0, 0.2, 0.0]))]
    q = rng.uniform(-2.0, 2.0, size=(3, 6))
    n, p = 6, 9
    draws = np.log(np.array([8e4, 8e4, 3e4, 1.2e4, 1.2e4, 1.2e4])) + 0.2 * rng.standard_normal((8, n))
    a = rng.standard_normal((n + p, n + p))
    scale = np.concatenate([np.full(n, 0.2), np.full(p, 0.002)])  # log k and metres
    cov_aug = (scale[:, None] * (a @ a.T / (n + p) + 0.3 * np.eye(n + p)) * scale[None, :])
    return robot, sensors, loads, q, draws, cov_aug


def test_fixture_marginalised_equals_the_exact_augmented_update(fixture_setup):
    """Joint Σ of (θ, δg), correlated: A, D, worst, task and the per-joint reductions
    against the dense exact update with ∂H̃/∂g by finite differences (rtol 1e-6)."""
    from stiffbayes.campaign.rig import Task
    from stiffbayes.mechanics.sensors import PointTracker, design_matrix

    robot, sensors, loads, q, draws, cov_aug = fixture_setup
    task = Task(q=np.array([0.0, -1.2, 1.5, -1.9, -1.57, 0.0]), wrench=np.array([0.0, 0.0, -50.0, 0.0, 0.0, 0.0]))
    task_h = np.asarray(design_matrix(robot, PointTracker((0.0, 0.0, 0.0), 1.0), task.q, task.wrench))
    want, red = _fixture_oracle(robot, sensors, q, loads, draws, cov_aug, task_h)
    for kind in ("A", "D", "worst", "task"):
        crit = C.get_criterion(kind, task=task) if kind == "task" else C.CRITERIA[kind]
        got = crit(draws, robot, sensors, q, loads, cov=cov_aug)
        np.testing.assert_allclose(got, want[kind], rtol=1e-6, err_msg=kind)
    got = C.variance_reduction(draws, robot, sensors, q, loads, cov=cov_aug)
    np.testing.assert_allclose(got, red, rtol=1e-6, atol=1e-9 * np.max(red))


def test_an_uncertain_fixture_teaches_less_and_exact_geometry_is_today(fixture_setup):
    robot, sensors, loads, q, draws, cov_aug = fixture_setup
    n = draws.shape[1]
    cov = cov_aug[:n, :n]
    exact = C.criterion_a(draws, robot, sensors, q, loads, cov=cov)
    none = np.zeros_like(cov_aug)
    none[:n, :n] = cov  # δg known exactly: the same as today's criterion
    for fn in (C.criterion_a, C.criterion_d, C.criterion_worst_rel):
        np.testing.assert_allclose(fn(draws, robot, sensors, q, loads, cov=none), fn(draws, robot, sensors, q, loads, cov=cov), rtol=1e-10)
    vague = none.copy()
    vague[n:, n:] = np.eye(cov_aug.shape[0] - n) * 0.003 ** 2  # independent 3 mm tolerances
    assert np.all(C.criterion_a(draws, robot, sensors, q, loads, cov=vague) < exact)
    assert np.all(C.criterion_d(draws, robot, sensors, q, loads, cov=vague) < C.criterion_d(draws, robot, sensors, q, loads, cov=cov))


def test_a_joint_covariance_of_the_wrong_size_is_refused(fixture_setup):
    from stiffbayes.errors import ConfigurationError

    robot, sensors, loads, q, draws, cov_aug = fixture_setup
    with pytest.raises(ConfigurationError, match=r"argument 'cov': expected a finite \(6, 6\) or \(15, 15\)"):
        C.criterion_a(draws, robot, sensors, q, loads, cov=cov_aug[:10, :10])
    with pytest.raises(ConfigurationError, match="criterion 'eig'"):
        C.criterion_eig(np.tile(draws, (2, 1)), robot, sensors, q, loads, cov=cov_aug)
    with pytest.raises(ConfigurationError, match="argument 'fixture'"):
        C.joint_covariance(draws, np.zeros((3, 9)))


def test_a_campaign_with_the_fixture_nuisance_designs_with_it(tmp_path):
    """The campaign marginalises its model's fixture geometry in the design: the first
    step (prior tolerances, 2 mm offset) scores lower than with an exact fixture, and
    the later steps use the Laplace state's joint draws of (θ, δg)."""
    from stiffbayes.campaign import loop as L
    from stiffbayes.campaign.rig import rig_from_dict
    from stiffbayes.campaign.store import CampaignStore
    from stiffbayes.inference.priors import default_prior

    rig = rig_from_dict({
        "robot": "ur5",
        "sensors": {"wire": {"type": "wire_potentiometer", "anchor": [0.9, -0.2, 0.3], "offset": [0.0, 0.0, 0.05], "sigma": 1e-5},
                    "tracker": {"type": "point_tracker", "offset": [0.2, 0.0, 0.1], "sigma": 2e-5}},
        "loads": {"mass": {"type": "hanging_mass", "mass": 2.5, "offset": [0.45, 0.0, 0.0]},
                  "pull": {"type": "force_pull", "force": 60.0, "direction": [0.0, 1.0, 0.0], "offset": [0.0, 0.0, 0.05]}},
        "safety": {"table_z": 0.0, "box_lo": [-1.0, -1.0, 0.0], "box_hi": [1.0, 1.0, 1.1], "sigma_min": 0.05},
    }, where="test rig")
    scores, paths = {}, {}
    for nuisance in ((), ("fixture",)):
        paths[nuisance], exps = _campaign(tmp_path, rig, 5, 3, criterion="A", nuisance=nuisance)
        assert (exps.status == "measured").sum() == 3
        scores[nuisance] = exps.score.to_numpy(dtype=float)
    assert 0.0 < scores[("fixture",)][0] < scores[()][0]
    assert np.all(np.isfinite(scores[("fixture",)]))
    # the Laplace state's fixture draws: (S, 9) = wire offset + anchor, tracker offset, aligned with log k
    s = L.CampaignSettings(strategy="adaptive", laplace_draws=200, nuisance=("fixture",), seed=5)
    fitter = L._Fitter(rig, default_prior(rig.robot), s)
    prior_fix = fitter.fixture(0)
    assert prior_fix.shape == (200, 9) and 0.0015 < np.std(prior_fix[:, 0]) < 0.0025  # 2 mm offset tolerance
    with CampaignStore(paths[("fixture",)], create=False) as st:
        frame, _ = st.readings_table()
    draws, _ = fitter.update(frame, 3)
    post = fitter.fixture(3)
    assert post.shape == (200, 9) and np.all(np.isfinite(post))
    assert np.allclose(post, fitter.state.posterior().fixture_draws())


# ------------------------------------------------------- the hd model's design
@pytest.fixture(scope="module")
def hd_setup():
    """UR5 with a point tracker, a light and a heavy mass, hd draws around the catalogue priors."""
    from stiffbayes.inference.models import hd_prior_draws
    from stiffbayes.mechanics.sensors import PointTracker

    robot = load_robot("ur5")
    rng = np.random.default_rng(3)
    sensors = {"t": PointTracker((0.1, 0.0, 0.05), 2e-5)}
    loads = [HangingMass(mass=1.0, offset_tool=np.array([0.3, 0.0, 0.0])), HangingMass(mass=8.0, offset_tool=np.array([0.3, 0.0, 0.0]))]
    q = rng.uniform(-2.0, 2.0, size=(3, 6))
    n = 6
    draws = np.log(np.asarray(robot.nominal_stiffness)) + 0.2 * rng.standard_normal((12, n))
    hd = hd_prior_draws(robot, 12, rng)
    a = rng.standard_normal((5 * n, 5 * n))
    scale = np.concatenate([np.full(n, 0.2), np.full(2 * n, 0.3), np.full(2 * n, 0.5)])
    cov = scale[:, None] * (a @ a.T / (5 * n) + 0.3 * np.eye(5 * n)) * scale[None, :]
    return robot, sensors, loads, q, draws, hd, cov


def _hd_readings(robot, sensors, q, load, phi):
    """y(φ) (M,) of the hd model at one pose and load: S̃ [φ(τ_g + Jᵀw) − φ(τ_g)], φ = (θ, r1, r3, t1, t2) (5n,)."""
    from stiffbayes.inference.models import hd_curve
    from stiffbayes.mechanics.elastostatics import gravity_torques
    from stiffbayes.mechanics.joints import hd_differential
    from stiffbayes.mechanics.loads import wrench_base
    from stiffbayes.mechanics.sensors import sensor_jacobian
    from stiffbayes.kinematics.chain import jacobian_base

    n = robot.n_joints
    p = np.asarray(phi).reshape(5, n)
    s = np.concatenate([np.asarray(sensor_jacobian(robot, sen, q)) / float(sen.sigma) for sen in sensors.values()])
    tau_w = np.asarray(jacobian_base(robot, q)).T @ np.asarray(wrench_base(robot, load, q))
    dphi = np.asarray(hd_differential(hd_curve(*p), np.asarray(gravity_torques(robot, q)), tau_w))
    return s @ dphi


def test_hd_design_equals_the_exact_augmented_update_of_the_hd_readings(hd_setup):
    """The hd model's criteria against the exact update with G by central differences of
    the hd readings themselves (rtol 1e-5): A and D on the slopes block (T1, T2
    marginalised), worst and the per-joint reductions on K2 (the whole curve marginalised)."""
    robot, sensors, loads, q, draws, hd, cov = hd_setup
    n = 6
    got = {k: C.CRITERIA[k](draws, robot, sensors, q, loads, cov=cov, hd=hd) for k in ("A", "D", "worst")}
    red_got = C.variance_reduction(draws, robot, sensors, q, loads, cov=cov, hd=hd)
    want = {k: np.zeros((3, 2)) for k in got}
    red = np.zeros((3, 2, n))
    c_t = cov[:n, :n]
    cond = cov[3 * n:, 3 * n:] - cov[3 * n:, :3 * n] @ np.linalg.solve(cov[:3 * n, :3 * n], cov[:3 * n, 3 * n:])
    for i, j in np.ndindex(3, 2):
        vals = {k: [] for k in got}
        for s in range(draws.shape[0]):
            phi = np.concatenate([draws[s], hd[s].reshape(-1)])
            step = 1e-6
            g = np.stack([(_hd_readings(robot, sensors, q[i], loads[j], phi + step * e) - _hd_readings(robot, sensors, q[i], loads[j], phi - step * e))
                          / (2 * step) for e in np.eye(5 * n)], -1)
            m = g.shape[0]
            full = cov - cov @ g.T @ np.linalg.solve(np.eye(m) + g @ cov @ g.T, g @ cov)
            post, b = full[:n, :n], 3 * n  # K2 block; the slopes block (log K2, log K1/K2, log K3/K2) of A and D
            vals["A"].append(np.trace(cov[:b, :b]) - np.trace(full[:b, :b]))
            vals["D"].append(0.5 * (np.linalg.slogdet(cov[:b, :b])[1] - np.linalg.slogdet(full[:b, :b])[1]))
            vals["worst"].append(np.max(np.diag(c_t)) - np.max(np.diag(post)))
            red[i, j] += (np.diag(c_t) - np.diag(post)) / draws.shape[0]
            f = g[:, 3 * n:]
            assert np.isfinite(np.linalg.slogdet(np.eye(m) + f @ cond @ f.T)[1])
        for k in got:
            want[k][i, j] = np.mean(vals[k])
    for k in got:
        np.testing.assert_allclose(got[k], want[k], rtol=1e-5, err_msg=k)
    np.testing.assert_allclose(red_got, red, rtol=1e-5, atol=1e-8 * np.max(red))


def test_hd_design_needs_its_joint_covariance_and_aligned_draws(hd_setup):
    from stiffbayes.errors import ConfigurationError

    robot, sensors, loads, q, draws, hd, cov = hd_setup
    with pytest.raises(ConfigurationError, match="argument 'cov': the hd model needs the joint covariance"):
        C.criterion_a(draws, robot, sensors, q, loads, hd=hd)
    with pytest.raises(ConfigurationError, match=r"argument 'hd': expected finite \(12, 4, 6\)"):
        C.criterion_a(draws, robot, sensors, q, loads, cov=cov, hd=hd[:5])
    with pytest.raises(ConfigurationError, match=r"argument 'cov': expected a finite \(30, 30\) or \(33, 33\)"):
        C.criterion_a(draws, robot, sensors, q, loads, cov=cov[:6, :6], hd=hd)
    with pytest.raises(ConfigurationError, match="criterion 'task'"):
        C.criterion_task(draws, robot, sensors, q, loads, cov=cov, hd=hd, task=(q[0], np.ones(6)))


def test_hd_design_weighs_light_loads_up_against_heavy_ones(hd_setup):
    """The hd design scores a load by where its torque window lies on the curve: relative
    to the 8 kg mass, the 1 kg mass (a window inside the low-torque slopes) is worth more
    than the linear-spring design says, on every candidate pose."""
    robot, sensors, loads, q, draws, hd, cov = hd_setup
    for kind in ("A", "D"):
        lin = C.CRITERIA[kind](draws, robot, sensors, q, loads)
        hdm = C.CRITERIA[kind](draws, robot, sensors, q, loads, cov=cov, hd=hd)
        assert np.all(hdm[:, 0] / hdm[:, 1] > lin[:, 0] / lin[:, 1]), kind


def test_a_campaign_of_the_hd_model_designs_with_its_curve(tmp_path):
    """model = "hd": the design gets the curve's draws (priors before the first experiment,
    the Laplace state's after), aligned with the log-k draws."""
    from stiffbayes.campaign import loop as L
    from stiffbayes.campaign.rig import rig_from_dict
    from stiffbayes.campaign.store import CampaignStore
    from stiffbayes.inference.priors import default_prior

    rig = rig_from_dict({
        "robot": "ur5",
        "sensors": {"tracker": {"type": "point_tracker", "offset": [0.2, 0.0, 0.1], "sigma": 2e-5}},
        "loads": {"light": {"type": "hanging_mass", "mass": 1.0, "offset": [0.45, 0.0, 0.0]},
                  "heavy": {"type": "hanging_mass", "mass": 5.0, "offset": [0.45, 0.0, 0.0]}},
        "safety": {"table_z": 0.0, "box_lo": [-1.0, -1.0, 0.0], "box_hi": [1.0, 1.0, 1.1], "sigma_min": 0.05},
    }, where="test rig")
    path, exps = _campaign(tmp_path, rig, 2, 3, criterion="D", model="hd", simulation={"harmonic_drive": True})
    with CampaignStore(path, create=False) as st:
        frame, _ = st.readings_table()
    assert (exps.status == "measured").sum() == 3 and np.all(np.isfinite(exps.score.to_numpy(dtype=float)))
    fitter = L._Fitter(rig, default_prior(rig.robot), L.CampaignSettings(strategy="adaptive", laplace_draws=200, model="hd", seed=2))
    prior_hd = fitter.hd(0)
    assert prior_hd.shape == (200, 4, 6) and 0.25 < np.std(prior_hd[:, 0]) < 0.35  # the catalogue prior's 0.3 on log K1/K2
    fitter.update(frame, 3)
    post = fitter.hd(3)
    assert post.shape == (200, 4, 6)
    np.testing.assert_allclose(post, fitter.state.posterior().hd_draws())
    assert L._Fitter(rig, default_prior(rig.robot), L.CampaignSettings(strategy="adaptive")).hd(0) is None  # vjm: no curve

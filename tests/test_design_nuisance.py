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


def test_a_campaign_with_the_loads_nuisance_designs_with_it(tmp_path):
    """The campaign passes its model's load-factor sd to the design: same seed, same
    posterior at the first adaptive step, a lower (marginalised) score."""
    from stiffbayes.campaign import loop as L
    from stiffbayes.campaign.rig import rig_from_dict
    from stiffbayes.campaign.store import CampaignStore

    rig = rig_from_dict({
        "robot": "ur5",
        "sensors": {"tracker": {"type": "point_tracker", "offset": [0.2, 0.0, 0.1], "sigma": 2e-5}},
        "loads": {"mass": {"type": "hanging_mass", "mass": 2.5, "offset": [0.45, 0.0, 0.0]}},
        "safety": {"table_z": 0.0, "box_lo": [-1.0, -1.0, 0.0], "box_hi": [1.0, 1.0, 1.1], "sigma_min": 0.05},
    }, where="test rig")
    sim = L.simulation_from_dict({"truth_seed": 5, "seed": 5}, rig.robot, "test")
    scores = {}
    for nuisance in ((), ("loads",)):
        s = L.CampaignSettings(strategy="adaptive", criterion="A", target=1e-4, max_experiments=1, seed=5, n_candidates=128,
                               laplace_draws=200, final_method="laplace", refine=False, nuisance=nuisance)
        path = tmp_path / f"c{len(nuisance)}.db"
        L.run_campaign(L.CampaignConfig(rig=rig, settings=s, simulation=sim, source="test"), path, progress=False)
        with CampaignStore(path, create=False) as st:
            exps = st.experiments()
        scores[nuisance] = float(exps.score.iloc[0])
    assert 0.0 < scores[("loads",)] < scores[()]

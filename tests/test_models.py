"""The models a fit can choose (issue 12 part 3): vjm unchanged, hd, links, nuisance, --compare, bracket.

Data come from the realistic simulator (stiffbayes.hardware.sim with the effects of
stiffbayes.hardware.sim_effects at their documented sizes): the oracle is the truth the
simulator was given. Fits are Laplace (fast); the compare fits use its importance
resampling, so that LOO sees posterior draws.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import stiffbayes  # noqa: F401  (float64)
from stiffbayes.cli import main
from stiffbayes.data.examples import example_table_path
from stiffbayes.data.table import make_dataset, write_table
from stiffbayes.errors import ConfigurationError
from stiffbayes.inference.fits import fit


def run(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def _simulate(effects, n=8, seed=0, sigma=1e-5):
    """A UR5 data set: n random poses x (a 5 kg mass on a 0.3 m arm, an 80 N pull), a pose tracker."""
    from stiffbayes.design.protocols import random_design
    from stiffbayes.hardware.envelope import default_envelope
    from stiffbayes.hardware.sim import SimulatedRobot
    from stiffbayes.hardware.sim_effects import realistic_effects
    from stiffbayes.kinematics.robots import load_robot
    from stiffbayes.mechanics.loads import ForcePull, HangingMass, wrench_base
    from stiffbayes.mechanics.sensors import PoseTracker, differential

    rob = load_robot("ur5")
    k = np.asarray(rob.nominal_stiffness, dtype=np.float64)
    real = realistic_effects(rob, k)
    sim = SimulatedRobot(rob, k, seed=seed, effects={key: real[key] for key in effects} or None)
    sensor = PoseTracker(np.array([0.1, 0.0, 0.0]), sigma)
    backend = sim.sensor(sensor, sigma=sigma, name="pose")
    loads = {"mass": HangingMass(5.0, np.array([0.3, 0.0, 0.0])), "pull": ForcePull(80.0, np.array([1.0, 0.0, 0.0]))}
    q_rows, w_rows, values = [], [], []
    for q in random_design(rob, n, seed=seed, envelope=default_envelope(rob)):
        for ld in loads.values():
            unloaded, loaded = sim.measure(q, ld, backend)
            qa = sim.actual_q()
            q_rows.append(qa)
            w_rows.append(np.asarray(wrench_base(rob, ld, qa)))
            values.append(np.asarray(differential(sensor, unloaded, loaded)))
    ds = make_dataset("ur5", {"pose": sensor}, np.array(q_rows), np.array(w_rows), {"pose": np.array(values)}, loads=loads)
    return ds, k


def _ratios(post, k):
    d = post.to_dict(0.95)
    med = np.array([j["median"] for j in d["joints"]]) / k
    inside = np.array([j["ci_low"] <= kj <= j["ci_high"] for j, kj in zip(d["joints"], k)])
    return med, inside


@pytest.fixture(scope="module")
def hd_data():
    return _simulate(["harmonic_drive"], n=16)


@pytest.fixture(scope="module")
def links_data():
    return _simulate(["links"])


# ------------------------------------------------------------------ vjm unchanged
def test_vjm_is_bit_identical_to_before():
    # reference numbers of the code before the models landed (same data, same seed)
    post = fit(example_table_path("thesis_like"), method="laplace", num_chains=1, num_samples=200, seed=3, progress=False)
    lk = np.asarray(post.idata.posterior["log_k"].values)
    assert float(lk.sum()) == 12435.652559094622
    assert float(lk[0, 7, 2]) == 11.08396713712483
    assert float(np.asarray(post.idata.log_likelihood["obs"].values).sum()) == 105509.56621382516
    assert post.info["model"] == "vjm" and post.info["nuisance"] == []
    # and the default is vjm: the same draws with the model named
    again = fit(example_table_path("thesis_like"), method="laplace", num_chains=1, num_samples=200, seed=3, progress=False,
                model="vjm")
    assert np.array_equal(np.asarray(again.idata.posterior["log_k"].values), lk)


# ------------------------------------------------------------------ hd
def test_hd_recovers_the_middle_slope_where_vjm_is_biased(hd_data):
    ds, k = hd_data
    vjm, _ = _ratios(fit(ds, method="laplace", num_chains=1, num_samples=1000, seed=0, progress=False), k)
    hd_post = fit(ds, method="laplace", model="hd", num_chains=1, num_samples=1000, seed=0, progress=False, importance=True)
    hd, inside = _ratios(hd_post, k)
    # vjm reads the three-slope curve as one spring: 20-35 % low (the shoulder, preloaded by
    # gravity up to K3, 3 %)
    assert (vjm < 0.85).sum() >= 5 and np.all(vjm < 0.98), vjm
    print("vjm", vjm)
    # hd's K2 within 8 % on every joint (0.93-1.04 here; the base joint, without gravity
    # preload, sits in the K1 segment and sees K2 least). Its intervals are too narrow:
    # 2-4 of 6 hold the truth on such data sets; the coverage is for the later study.
    print("hd", hd, inside)
    assert np.all(np.abs(hd - 1.0) < 0.08), hd
    assert np.mean(np.abs(hd - 1.0)) < 0.25 * np.mean(np.abs(vjm - 1.0))
    # the curve's shape is learnt: K1/K2 near the simulated 0.65 on the joints the loads bend
    r1 = np.exp(np.median(np.asarray(hd_post.idata.posterior["hd_log_r1"].values).reshape(-1, 6), axis=0))
    assert np.all(np.abs(r1 - 0.65) < 0.1), r1


# ------------------------------------------------------------------ links
def test_links_recovers_k_where_vjm_is_biased(links_data):
    ds, k = links_data
    vjm, _ = _ratios(fit(ds, method="laplace", num_chains=1, num_samples=1000, seed=0, progress=False), k)
    links, inside = _ratios(fit(ds, method="laplace", model="links", num_chains=1, num_samples=1000, seed=0, progress=False), k)
    # vjm gives the links' bending to the big joints (their k 20-40 % low)
    assert np.all(vjm[:3] < 0.85), vjm
    assert np.all(np.abs(links - 1.0) < 0.03), links
    assert inside.sum() >= 5, (links, inside)


# ------------------------------------------------------------------ compare
def test_compare_prefers_the_generating_model(hd_data, tmp_path, capsys):
    ds, _ = hd_data
    table, _ = write_table(ds, tmp_path / "hd.csv")
    code, out, err = run(["fit", str(table), "--method", "laplace", "--samples", "1000", "--chains", "1", "--compare", "vjm,hd",
                          "--json"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert doc["preferred"] == "hd"
    rows = {r["model"]: r for r in doc["compare"]}
    assert rows["hd"]["rank"] == 0 and rows["vjm"]["elpd_diff"] > 2 * rows["vjm"]["dse"]  # 3370 ± 692 here
    code, text, err = run(["fit", str(table), "--method", "laplace", "--samples", "1000", "--chains", "1", "--compare", "vjm,hd"],
                          capsys)
    assert code == 0 and "preferred model: hd" in text
    # one model's fit: named in the JSON, checked against its own predictions: hd fits the hd
    # data, vjm (the same table) does not
    code, out, err = run(["fit", str(table), "--method", "laplace", "--samples", "2000", "--chains", "1", "--model", "hd", "--json"],
                         capsys)
    doc = json.loads(out)
    assert code == 0 and doc["model"] == "hd" and "checks_skipped" not in doc
    assert doc["checks"]["misfit"] is False, doc["checks"]["reasons"]
    code, out, err = run(["fit", str(table), "--method", "laplace", "--samples", "400", "--chains", "1", "--json"], capsys)
    assert code == 0 and json.loads(out)["checks"]["misfit"] is True


def test_predictive_moments_of_vjm_are_h_x_and_of_nuisance_models_their_own():
    """The traced model's means (what the checks use for every model) against closed forms:
    vjm's H x, and the 'loads' nuisance's per-experiment factor times H x."""
    from stiffbayes.inference.idata import predictive_moments
    from stiffbayes.inference.model import design_from_dataset
    from stiffbayes.inference.models import attach_model
    from stiffbayes.inference.potential import _Config
    from stiffbayes.inference.priors import default_prior
    from stiffbayes.kinematics.robots import load_robot

    ds, k = _simulate([], n=4, seed=3)
    prior = default_prior(load_robot("ur5"))
    design = design_from_dataset(ds, prior)
    rng = np.random.default_rng(0)
    lk = np.log(k)[None] + 0.05 * rng.standard_normal((3, k.size))
    rows = design.rows()
    hx = np.exp(-lk) @ np.asarray(design.H)[rows].T
    mu, sig = predictive_moments(design, prior, _Config(), {"log_k": lk})
    np.testing.assert_allclose(mu, hx, rtol=1e-12)
    np.testing.assert_allclose(sig, np.broadcast_to(np.asarray(design.sigma)[rows], mu.shape), rtol=1e-12)
    d2 = attach_model(design, ds.arrays(), dict(ds.meta.sensors), nuisance=("loads",))
    e = int(np.asarray(design.experiment).max()) + 1
    lf = np.exp(0.03 * rng.standard_normal((3, e)))
    mu2, _ = predictive_moments(d2, prior, _Config(nuisance=("loads",)), {"log_k": lk, "load_factor": lf})
    np.testing.assert_allclose(mu2, hx * lf[:, np.asarray(design.experiment)[rows]], rtol=1e-10)


def test_compare_on_ideal_data_does_not_prefer_a_richer_model():
    from stiffbayes.inference.compare import compare_models

    ds, _ = _simulate([], n=6, seed=1)
    res = compare_models(ds, ("vjm", "links"), num_chains=1, num_samples=1000, seed=0)
    assert res["preferred"] == "vjm" or res["tie"], res["compare"]


# ------------------------------------------------------------------ nuisance
def test_nuisance_terms_fit_and_keep_k(hd_data):
    ds, k = _simulate([], n=6, seed=2)
    base, _ = _ratios(fit(ds, method="laplace", num_chains=1, num_samples=500, seed=0, progress=False), k)
    post = fit(ds, method="laplace", nuisance="loads,drift,fixture", num_chains=1, num_samples=500, seed=0, progress=False)
    med, _ = _ratios(post, k)
    assert np.all(np.abs(med - 1.0) < 0.05), med
    assert {"load_factor", "drift_a", "drift_b", "fixture"} <= set(post.idata.posterior.data_vars)
    assert post.info["nuisance"] == ["loads", "drift", "fixture"]
    assert np.all(np.abs(base - 1.0) < 0.05)


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("argv, words", [
    (["--model", "spring"], "option --model: must be one of vjm, hd, links"),
    (["--model", "hd", "--hd-ratios", "1.4,1.3"], "K1 > K3"),
    (["--nuisance", "fixture", "--fixture-tol", "offset_sd=-0.001"], "offset_sd must be a number >= 0"),
    (["--nuisance", "wind"], "unknown term 'wind'"),
    (["--compare", "vjm"], "at least two different models"),
    (["--model", "hd", "--method", "exact-linear"], "fits the vjm model only"),
])
def test_bad_model_options_are_one_line_errors(argv, words, tmp_path, capsys):
    code, out, err = run(["fit", str(example_table_path("thesis_like")), "--method", "laplace", *argv], capsys)
    assert code == 2 and words in err and len(err.strip().splitlines()) == 1, err


def test_campaign_settings_check_the_model():
    from stiffbayes.campaign.config import CampaignSettings

    s = CampaignSettings(model="hd", nuisance=["drift"], bracket=True)
    assert s.nuisance == ("drift",) and CampaignSettings.from_dict(s.to_dict()) == s
    with pytest.raises(ConfigurationError, match="'model': must be one of"):
        CampaignSettings.from_dict({"model": "spring"})
    with pytest.raises(ConfigurationError, match="'bracket' must be true or false"):
        CampaignSettings(bracket="yes")


# ------------------------------------------------------------------ bracket
def test_bracket_cancels_a_linear_drift(tmp_path):
    from stiffbayes.campaign import loop as C
    from stiffbayes.campaign.rig import rig_from_dict
    from stiffbayes.campaign.store import CampaignStore

    rig = rig_from_dict({
        "name": "drift-rig", "robot": "ur5",
        "sensors": {"tracker": {"type": "point_tracker", "offset": [0.2, 0.0, 0.1], "sigma": 2e-5}},
        "loads": {"pull": {"type": "force_pull", "force": 80.0, "direction": [1.0, 0.0, 0.0], "offset": [0.0, 0.0, 0.05]}},
        "safety": {"table_z": 0.0, "clearance": 0.05, "box_lo": [-1.0, -1.0, 0.0], "box_hi": [1.0, 1.0, 1.1], "sigma_min": 0.05},
    }, where="test rig")

    def readings(bracket, drift, model="vjm"):
        s = C.CampaignSettings(strategy="random", target=1e-4, max_experiments=3, seed=5, n_candidates=64, laplace_draws=100,
                               final_method="laplace", bracket=bracket, model=model)
        sim = C.simulation_from_dict({"truth_seed": 5, "seed": 5, **({"drift_per_s": drift} if drift else {})}, rig.robot, "t")
        path = tmp_path / f"c_{bracket}_{drift}_{model}.db"
        res = C.run_campaign(C.CampaignConfig(rig=rig, settings=s, simulation=sim, source="t"), path, progress=False)
        assert res.posterior.info["model"] == model  # the loop's Laplace updates fit the campaign's model
        with CampaignStore(path, create=False) as st:
            frame, _ = st.readings_table()
            assert st.campaign()["config"]["campaign"]["bracket"] is bracket
        return frame["value"].to_numpy()

    clean = readings(False, 0.0)
    drift = 2.0  # σ per second: 60 σ over a 30 s load change
    single, bracketed = readings(False, drift), readings(True, drift)
    sigma = 2e-5
    # one read each side: every reading carries rate x 30 s (tens of σ); bracketed: only noise
    assert np.max(np.abs(single - clean)) > 10 * sigma
    assert np.max(np.abs(bracketed - clean)) < 6 * sigma
    # [campaign] model = "links" reaches the updates and the final fit
    assert np.array_equal(readings(True, drift, model="links"), bracketed)
    # the protocol travels with the exported table (column bracket = 1) and reads back
    from stiffbayes.campaign.export import export_table
    from stiffbayes.data.table import read_table

    table, _ = export_table(tmp_path / f"c_True_{drift}_vjm.db", tmp_path / "bracketed.csv")
    back = read_table(table)
    assert list(back.frame["bracket"].unique()) == [1] and np.allclose(back.frame["value"], bracketed)
    table, _ = export_table(tmp_path / f"c_False_{drift}_vjm.db", tmp_path / "single.csv")
    assert "bracket" not in read_table(table).frame.columns

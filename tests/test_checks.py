"""The model checks (stiffbayes.inference.checks): false alarms, power, naming, wiring.

Data: the linear model of a UR5 with a point tracker (half force pulls, half hanging
masses at random poses, σ known), from experiments/model_checks_calibration.py's
simulator, and misspecifications made here: a load 10 % heavier than the table says
on half the experiments, a deflection quadratic in the joint torque, one 20 σ outlier,
joint 2 softening with its gravity torque. The fits are the fast exact-linear and
Laplace paths; the 200-set calibration itself is the script (results/model_checks.json).
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

import stiffbayes as sb
from stiffbayes.inference import checks as CK
from stiffbayes.inference.fits import fit
from stiffbayes.inference.posterior import Posterior
from stiffbayes.inference.priors import default_prior

_SPEC = importlib.util.spec_from_file_location("model_checks_calibration", Path(__file__).resolve().parents[1] / "experiments" / "model_checks_calibration.py")
CAL = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(CAL)


@pytest.fixture(scope="module")
def robot():
    return sb.load_robot("ur5")


@pytest.fixture(scope="module")
def prior(robot):
    return default_prior(robot, space="compliance")


def _fit(ds, prior, method="exact-linear", seed=0):
    return fit(ds, method=method, prior=prior, num_chains=1, num_samples=2000, seed=seed, progress=False)


# ----------------------------------------------------------------- the pieces
def test_ppc_rao_blackwell_equals_replicates():
    """The χ² tail average equals the replicate estimate P(T(y_rep) ≥ T(y)) within MC error."""
    rng = np.random.default_rng(0)
    s, m = 4000, 30
    mu = rng.normal(0, 0.3, (s, m))
    sigma = np.full(m, 1.0)
    y = rng.normal(0, 1.2, m)
    p, pg, t_obs = CK.ppc_chi2(y, mu, sigma, np.arange(m) % 2)
    t_rep = np.sum(rng.standard_normal((s, m)) ** 2, axis=1)
    p_mc = np.mean(t_rep >= t_obs)
    assert abs(p - p_mc) < 4 * np.sqrt(p * (1 - p) / s) + 1e-3
    assert set(pg) == {0, 1} and all(0 <= v <= 1 for v in pg.values())
    # Student-t replicates: a far-off y gives p ~ 0, a y at the mean p ~ 1
    p_far, _, _ = CK.ppc_chi2(np.full(m, 50.0), mu, sigma, likelihood="student_t")
    p_near, _, _ = CK.ppc_chi2(np.zeros(m), np.zeros((s, m)), sigma, likelihood="student_t")
    assert p_far < 1e-3 and p_near == 1.0


def test_outlier_threshold_is_bonferroni():
    m = 60
    z = CK.outlier_threshold(m)
    assert np.isclose(2 * m * stats.norm.sf(z), CK.ALPHA_OUTLIER)


# ------------------------------------------------------ false alarms and power
def test_well_specified_data_rarely_alarm(robot, prior):
    """60 well-specified data sets: misfit on ≤ 5 %, the χ² p-value spread around 1/2."""
    fired, ppc = 0, []
    for s in range(60):
        ds, _ = CAL.simulate(robot, 20, 500 + s)
        c = _fit(ds, prior, seed=s).checks
        fired += c["misfit"]
        ppc.append(c["ppc_p"])
        assert c["checkable"] and set(c["readings"]) >= {"experiment", "residual", "residual_loo", "pareto_k", "load", "gravity_torque"}
    ppc = np.asarray(ppc)
    assert fired <= 3, fired  # 5 % of 60
    assert 0.3 < np.median(ppc) < 0.7 and np.mean(ppc < 0.01) <= 0.025 and np.mean(ppc > 0.9) > 0.02


@pytest.mark.parametrize("kind", ["load_scale", "quadratic", "outlier"])
@pytest.mark.parametrize("method", ["exact-linear", "laplace"])
def test_misspecified_data_alarm(robot, prior, kind, method):
    for s in range(4):
        ds, _ = CAL.simulate(robot, 20, 900 + s, kind, sidecar_sigma=(method == "exact-linear"))
        c = _fit(ds, prior, method, seed=s).checks
        assert c["misfit"], (kind, method, s, c["reasons"])
        assert c["message"].startswith("the model does not fit the data: ")
        if method == "exact-linear":
            assert c["ppc_p"] < 1e-6


def test_outlier_names_its_experiment(robot, prior):
    for s in range(5):
        ds, truth = CAL.simulate(robot, 20, 700 + s, "outlier")
        c = _fit(ds, prior, seed=s).checks
        assert c["outliers"] == [truth["outlier_experiment"]], (s, c["outliers"], truth)
        assert f"experiment(s) {truth['outlier_experiment']}" in c["message"]
        i = int(np.argmax(np.abs(c["readings"]["residual_loo"])))
        assert c["readings"]["experiment"][i] == truth["outlier_experiment"]
        assert abs(c["readings"]["residual_loo"][i]) > 10


def test_outlier_ids_are_the_tables_experiment_ids(robot, prior):
    """Experiment ids that are not 0..E-1 come back as the table's ids."""
    ds, truth = CAL.simulate(robot, 20, 701, "outlier")
    frame = ds.frame.copy()
    frame["experiment"] = frame["experiment"] * 10 + 100
    ds2 = type(ds)(frame=frame, meta=ds.meta)
    c = _fit(ds2, prior).checks
    assert c["outliers"] == [truth["outlier_experiment"] * 10 + 100]


def test_diagnosis_names_joint_2_for_a_gravity_dependent_joint(robot, prior):
    for s in range(4):
        ds, _ = CAL.simulate(robot, 20, 300 + s, "gravity_joint2")
        c = _fit(ds, prior, seed=s).checks
        assert c["misfit"] and c["diagnosis"] is not None
        assert "gravity torque| of joint 2" in c["diagnosis"], c["diagnosis"]
        top = c["correlations"][0]
        assert top["joint"] == 2 and top["significant"] and top["r"] > 0
        assert c["diagnosis"] in c["message"]


def test_diagnosis_names_the_load_for_a_misscaled_load(robot, prior):
    for s in range(3):
        ds, _ = CAL.simulate(robot, 20, 41 + s, "load_scale")
        c = _fit(ds, prior, seed=s).checks
        assert c["diagnosis"] is not None and "load magnitude" in c["diagnosis"], c["diagnosis"]


def test_too_few_readings_give_no_verdict(robot, prior):
    ds, _ = CAL.simulate(robot, 4, 1, "outlier")  # 12 readings, 6 joints
    c = _fit(ds, prior).checks
    assert c["checkable"] is False and c["misfit"] is False and "too few" in c["note"]


# ------------------------------------------------------------------ wiring
def test_netcdf_round_trip_keeps_the_checks(robot, prior, tmp_path):
    ds, _ = CAL.simulate(robot, 20, 702, "outlier")
    post = _fit(ds, prior, "laplace")
    assert post.checks["misfit"] and "checks_wall_s" in post.info
    back = Posterior.from_netcdf(post.to_netcdf(tmp_path / "p.nc"))
    assert json.dumps(back.checks) == json.dumps(post.checks)
    assert back.to_dict()["checks"]["outliers"] == post.checks["outliers"]


def _cli(argv, capsys):
    from stiffbayes.cli import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


@pytest.fixture()
def table(tmp_path):
    from stiffbayes.data.examples import example_table_path

    src = example_table_path("thesis_like")
    shutil.copy(src, tmp_path / "data.csv")
    shutil.copy(src.with_suffix(".toml"), tmp_path / "data.toml")
    return tmp_path / "data.csv"


def test_cli_json_has_the_checks_and_the_human_output_says_misfit(table, capsys):
    code, out, _ = _cli(["fit", str(table), "--method", "laplace", "--json"], capsys)
    assert code == 0
    c = json.loads(out)["checks"]
    for key, typ in [("ppc_p", float), ("ppc_p_per_sensor", dict), ("pareto_k_max", float), ("outliers", list), ("misfit", bool)]:
        assert isinstance(c[key], typ), key
    assert "diagnosis" in c and c["misfit"] is False and c["outliers"] == []
    code, out, _ = _cli(["fit", str(table), "--method", "laplace"], capsys)
    assert code == 0 and sum("model checks: the model fits" in ln for ln in out.splitlines()) == 1
    # one reading 30 σ off: one MISFIT line naming its experiment
    import pandas as pd

    frame = pd.read_csv(table)
    frame.loc[7, "value"] += 30 * 2e-5
    frame.to_csv(table, index=False)
    code, out, _ = _cli(["fit", str(table), "--method", "laplace"], capsys)
    lines = [ln for ln in out.splitlines() if "MISFIT" in ln]
    assert code == 0 and len(lines) == 1 and f"experiment(s) {int(frame.loc[7, 'experiment'])}" in lines[0], out
    code, out, _ = _cli(["fit", str(table), "--method", "dumas", "--json"], capsys)
    doc = json.loads(out)
    assert doc["checks"] is None and "classical" in doc["checks_skipped"]


def test_store_keeps_checks_and_migrates_a_version_1_store(tmp_path):
    from stiffbayes.campaign.store import CampaignStore
    from stiffbayes.campaign.store_schema import SCHEMA_VERSION

    path = tmp_path / "s.db"
    with CampaignStore(path) as st:
        st.record_fit(1, "laplace", {"a": 1})
    # make it a version-1 store (no fit.checks) with a fit in it
    con = sqlite3.connect(path)
    con.execute("ALTER TABLE fit DROP COLUMN checks")
    for col in ("measured_wrench", "wrench_sd", "batch", "batch_order"):  # version 3's columns
        con.execute(f"ALTER TABLE experiment DROP COLUMN {col}")
    con.execute("PRAGMA user_version=1")
    con.commit()
    con.close()
    with CampaignStore(path) as st:
        assert [f["checks"] for f in st.fits()] == [None]
        st.record_fit(2, "nuts", {"a": 2}, checks={"misfit": True, "outliers": [3], "ppc_p": float("nan")})
        got = st.fits()
    assert got[1]["checks"] == {"misfit": True, "outliers": [3], "ppc_p": None}
    con = sqlite3.connect(path)
    assert con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 3
    cols = {r[1] for r in con.execute("PRAGMA table_info(experiment)")}
    assert {"measured_wrench", "wrench_sd", "batch", "batch_order"} <= cols
    con.close()


def test_campaign_stores_the_checks_of_every_fit(tmp_path):
    from stiffbayes.campaign import loop as C
    from stiffbayes.campaign.rig import rig_from_dict
    from stiffbayes.campaign.store import CampaignStore

    rig = rig_from_dict({
        "robot": "ur5",
        "sensors": {"tracker": {"type": "point_tracker", "offset": [0.2, 0.0, 0.1], "sigma": 2e-5},
                    "gauge": {"type": "dial_gauge", "axis": [0.0, 0.0, 1.0], "offset": [0.2, 0.0, 0.1], "sigma": 2e-6}},
        "loads": {"mass": {"type": "hanging_mass", "mass": 2.5, "offset": [0.45, 0.0, 0.0]},
                  "pull": {"type": "force_pull", "force": 80.0, "direction": [1.0, 0.0, 0.0], "offset": [0.0, 0.0, 0.05]}},
        "safety": {"box_lo": [-1.0, -1.0, 0.0], "box_hi": [1.0, 1.0, 1.1], "sigma_min": 0.05},
    }, where="checks rig")
    cfg = C.CampaignConfig(rig=rig, settings=C.CampaignSettings(strategy="random", target=1e-4, max_experiments=5, seed=3, n_candidates=256,
                                                              laplace_draws=400, final_method="laplace"),
                           simulation=C.simulation_from_dict({"truth_seed": 3, "seed": 3}, rig.robot, "sim"))
    res = C.run_campaign(cfg, tmp_path / "c.db", progress=False)
    with CampaignStore(tmp_path / "c.db", create=False) as st:
        fits = st.fits()
        ids = sorted(int(i) for i in st.experiments().experiment)
    # one Laplace fit per experiment; the final (Laplace) fit replaces the last one's row
    assert [f["step"] for f in fits] == list(range(1, 6)) and fits[-1]["posterior"] is not None
    assert all(isinstance(f["checks"], dict) and "misfit" in f["checks"] for f in fits)
    assert not fits[0]["checks"]["checkable"]  # 4 readings, 6 joints: no verdict
    final = fits[-1]["checks"]
    assert final["checkable"] and final["misfit"] is False  # the simulator's data fit (20 readings, 6 joints)
    assert set(final["ppc_p_per_sensor"]) == {"tracker", "gauge"}
    assert sorted(set(final["readings"]["experiment"])) == ids
    assert final["ppc_p"] == pytest.approx(res.posterior.checks["ppc_p"])


@pytest.mark.slow
def test_checks_of_the_exact_forward_model():
    """forward="exact": the means of at most EXACT_DRAWS draws through the exact equilibrium, PSIS residuals."""
    from stiffbayes.data.examples import example_info, example_table_path
    from stiffbayes.data.table import read_table
    from stiffbayes.inference.fits import dataset_check_context
    from stiffbayes.inference.model import design_from_dataset
    from stiffbayes.inference.potential import _Config
    from stiffbayes.inference.priors import prior_from_meta

    ds = read_table(example_table_path("thesis_like"))
    prior = prior_from_meta(ds.meta)
    design = design_from_dataset(ds, prior, forward="exact")
    k_true = np.asarray(example_info()["k_true_Nm_per_rad"])
    lk = np.log(k_true) + 0.01 * np.random.default_rng(0).standard_normal((1, 600, 6))
    c = CK.model_checks(design, {"log_k": lk}, _Config("normal", "exact"), prior=prior, **dataset_check_context(ds))
    assert c["n_draws"] == CK.EXACT_DRAWS and c["loo_residuals"] == "psis"
    assert c["checkable"] and not c["misfit"] and 0.05 < c["ppc_p"] <= 1
    # draws of a robot twice as stiff do not fit the readings
    lk_bad = lk + np.log(2.0)
    assert CK.model_checks(design, {"log_k": lk_bad}, _Config("normal", "exact"), prior=prior, **dataset_check_context(ds))["misfit"]


def test_diagnose_of_overflowed_draws_is_empty_not_a_crash():
    """A diverged fit's draws overflow (x = exp(-log k) = inf): the diagnosis has no regression to run."""
    from stiffbayes.inference.checks import diagnose

    rng = np.random.default_rng(0)
    r, g = rng.standard_normal(40), rng.standard_normal((40, 6))
    exp = np.repeat(np.arange(20), 2)
    covs = [("load", rng.standard_normal(20), None)]
    assert diagnose(r, g, np.ones(40), exp, covs) != []  # finite: a result
    g[3, 2] = np.inf
    assert diagnose(r, g, np.ones(40), exp, covs) == []

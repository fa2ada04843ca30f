"""Posterior: summary statistics, diagnostics and warnings, netCDF round trip, prediction."""

import json
import warnings

import arviz as az
import numpy as np
import pytest

import stiffbayes as sb
from stiffbayes.data import table as data
from stiffbayes.errors import ConfigurationError, DataError
from stiffbayes.inference.fits import fit
from stiffbayes.inference.posterior import ConvergenceWarning, Posterior, hdi
from stiffbayes.mechanics import loads, sensors

K_TRUE = np.array([1.2e5, 0.8e5, 4.0e4, 1.5e4, 0.9e4, 1.1e4])


def synthetic(log_k, *, diverging=None, method="nuts"):
    """A Posterior around given draws (chains, draws, n) of log k."""
    post = {"log_k": log_k, "k": np.exp(log_k)}
    groups = {"posterior": post}
    if diverging is not None:
        groups["sample_stats"] = {"diverging": diverging}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        idata = az.from_dict(**groups, coords={"joint": np.arange(1, log_k.shape[-1] + 1)}, dims={"log_k": ["joint"], "k": ["joint"]})
    return Posterior(idata, method=method)


@pytest.fixture(scope="module")
def good():
    rng = np.random.default_rng(0)
    lk = np.log(K_TRUE)[None, None] + np.array([0.05, 0.1, 0.02, 0.3, 0.01, 1.0]) * rng.standard_normal((4, 1000, 6))
    return synthetic(lk, diverging=np.zeros((4, 1000), bool))


def test_summary_statistics(good):
    df = good.summary(0.9, warn=False)
    k = good.k_draws()
    np.testing.assert_allclose(df["median"], np.median(k, 0))
    np.testing.assert_allclose(df["mean"], k.mean(0))
    np.testing.assert_allclose(df["sd"], k.std(0, ddof=1))
    np.testing.assert_allclose(df["ci_low"], np.quantile(k, 0.05, axis=0))
    np.testing.assert_allclose(df["ci_high"], np.quantile(k, 0.95, axis=0))
    np.testing.assert_allclose(df["rel_halfwidth"], (df["ci_high"] - df["ci_low"]) / (2 * df["median"]))
    ref = np.array([az.hdi(k[:, j], hdi_prob=0.9) for j in range(6)])
    np.testing.assert_allclose(np.c_[df["hdi_low"], df["hdi_high"]], ref, rtol=1e-12)
    # the HDI of a right-skewed (log-normal) posterior sits left of the equal-tailed one
    assert df["hdi_low"].iloc[5] < df["ci_low"].iloc[5] and df["hdi_high"].iloc[5] < df["ci_high"].iloc[5]
    rhat = az.rhat(good.idata, var_names=["log_k"])["log_k"].values
    np.testing.assert_allclose(df["r_hat"], rhat)
    assert df["r_hat"].max() < 1.01 and df["ess_bulk"].min() > 3000
    assert df.attrs["divergences"] == 0 and df.attrs["warnings"] == []
    assert list(df.columns) == [
        "joint", "median", "mean", "sd", "ci_low", "ci_high", "hdi_low", "hdi_high",
        "rel_halfwidth", "r_hat", "ess_bulk", "ess_tail", "identified",
    ]
    with pytest.raises(ConfigurationError, match="prob"):
        good.summary(1.5)


def test_hdi_of_a_uniform_is_its_shortest_window():
    x = np.linspace(0, 1, 1001)[:, None]
    lo, hi = hdi(x, 0.5)[0]
    assert abs((hi - lo) - 0.5) < 2e-3


def test_warnings_for_bad_chains():
    rng = np.random.default_rng(1)
    lk = np.log(K_TRUE)[None, None] + 0.1 * rng.standard_normal((4, 500, 6))
    lk[0] += 0.2  # one chain elsewhere: r_hat >> 1.01
    div = np.zeros((4, 500), bool)
    div[1, :7] = True
    bad = synthetic(lk, diverging=div)
    with pytest.warns(ConvergenceWarning) as rec:
        df = bad.summary()
    text = " ".join(df.attrs["warnings"])
    assert "r_hat" in text and "7 divergent" in text
    assert {str(r.message) for r in rec} == set(df.attrs["warnings"])
    assert bad.diagnostics()["converged"] is False and bad.diagnostics()["divergences"] == 7
    # a random walk: tiny ESS
    walk = np.log(K_TRUE)[None, None] + 0.01 * np.cumsum(rng.standard_normal((4, 500, 6)), axis=1)
    with pytest.warns(ConvergenceWarning) as rec:
        synthetic(walk).summary()
    assert any("effective sample size" in str(r.message) for r in rec)


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    robot = sb.load_robot("ur5")
    rng = np.random.default_rng(2)
    q = rng.uniform(-2.0, 2.0, (12, 6))
    pull = loads.ForcePull(40.0, (1.0, 0.4, 0.2), (0.2, 0.1, 0.0))
    w = np.asarray(loads.wrench_base(robot, pull, q))
    tr = sensors.PointTracker((0.1, 0.0, 0.05), sigma=2e-6)
    y = np.asarray(sensors.design_matrix(robot, tr, q, w)) @ (1 / K_TRUE) + 2e-6 * rng.standard_normal((12, 3))
    ds = data.make_dataset(robot, {"tracker": tr}, q, w, {"tracker": y})
    post = fit(ds, method="exact-linear", num_chains=1, num_samples=4000, seed=3)
    return post, robot, pull, tr


def test_idata_groups_and_dims(fitted):
    post, *_ = fitted
    groups = set(post.idata.groups())
    assert {"posterior", "observed_data", "log_likelihood"} <= groups
    assert post.idata.posterior["k"].dims == ("chain", "draw", "joint")
    assert post.idata.log_likelihood["obs"].shape == (1, 4000, 36)
    np.testing.assert_allclose(np.log(post.idata.posterior["k"].values), post.idata.posterior["log_k"].values)
    assert post.log_k_draws().shape == (4000, 6)


def test_netcdf_round_trip(fitted, tmp_path):
    post, robot, pull, tr = fitted
    path = tmp_path / "post.nc"
    post.to_netcdf(path)
    assert [p.name for p in tmp_path.iterdir()] == ["post.nc"]  # no temporary left
    back = Posterior.from_netcdf(path)
    assert back.method == "exact-linear" and back.robot.name == "ur5" and back.robot_ref == "ur5"
    assert list(back.sensors) == ["tracker"] and float(back.sensors["tracker"].sigma) == 2e-6
    np.testing.assert_array_equal(back.identified, post.identified)
    np.testing.assert_allclose(np.asarray(back.prior.log_k_mean), np.asarray(post.prior.log_k_mean))
    a, b = post.summary(warn=False), back.summary(warn=False)
    np.testing.assert_allclose(a.drop(columns="identified").to_numpy(float), b.drop(columns="identified").to_numpy(float), equal_nan=True)
    assert json.dumps(back.to_dict()) == json.dumps(post.to_dict())
    p1 = back.predict_deflection(np.zeros(6) + 0.3, pull, "tracker")
    p0 = post.predict_deflection(np.zeros(6) + 0.3, pull, "tracker")
    np.testing.assert_allclose(p1.median, p0.median)


def test_write_failure_leaves_nothing(fitted, tmp_path, monkeypatch):
    post, *_ = fitted
    with pytest.raises(ConfigurationError, match="does not exist"):
        post.to_netcdf(tmp_path / "missing" / "post.nc")

    def boom(path, *a, **k):
        with open(path, "wb") as fh:
            fh.write(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(post.idata, "to_netcdf", boom)
    with pytest.raises(ConfigurationError, match="No space left"):
        post.to_netcdf(tmp_path / "post.nc")
    assert list(tmp_path.iterdir()) == []


def test_from_netcdf_refuses_other_files(tmp_path):
    p = tmp_path / "x.nc"
    p.write_bytes(b"not a netcdf file")
    with pytest.raises(DataError, match="x.nc"):
        Posterior.from_netcdf(p)
    with pytest.raises(DataError, match="not found"):
        Posterior.from_netcdf(tmp_path / "none.nc")


def test_predict_deflection_is_the_posterior_predictive(fitted):
    post, robot, pull, tr = fitted
    q = np.random.default_rng(5).uniform(-1.5, 1.5, (3, 4, 6))
    pred = post.predict_deflection(q, pull, num_draws=4000)  # TCP screw, 6 components
    assert pred.median.shape == (3, 4, 6) and pred.prob == 0.95
    w = np.asarray(loads.wrench_base(robot, pull, q))
    H = np.asarray(sensors.design_matrix(robot, sensors.PoseTracker(), q, w))
    x = np.exp(-post.log_k_draws())
    # linear in x: the predictive mean is H E[x] (all 4000 draws used)
    np.testing.assert_allclose(pred.mean, H @ x.mean(0), rtol=1e-9, atol=1e-15)
    truth = H @ (1 / K_TRUE)
    inside = (pred.low <= truth) & (truth <= pred.high)
    assert inside.mean() > 0.8
    # the TCP deflection screw is J K^-1 J^T w (seed 000 eq. 69a)
    from stiffbayes.mechanics.elastostatics import compliance_cartesian

    c = np.asarray(compliance_cartesian(robot, q[0, 0], 1.0 / x.mean(0)))
    assert np.allclose(c @ w[0, 0], H[0, 0] @ (1.0 / (1.0 / x.mean(0))), rtol=1e-9)
    with pytest.raises(ConfigurationError, match="unknown sensor"):
        post.predict_deflection(q[0, 0], pull, "laser")


def test_draws_file_is_what_arviz_writes(tmp_path):
    """A fit's Draws write the netCDF file without ArviZ; ArviZ reads it back to the InferenceData of the same groups."""
    from stiffbayes.inference.idata import Draws

    rng = np.random.default_rng(4)
    lk = rng.normal(size=(2, 50, 6))
    groups = {
        "posterior": {"log_k": lk, "k": np.exp(lk), "sigma": rng.uniform(1, 2, (2, 50, 2)), "hd_shape": rng.normal(size=(2, 50, 3))},
        "sample_stats": {"diverging": rng.uniform(size=(2, 50)) < 0.1, "n_steps": rng.integers(1, 9, (2, 50))},
        "log_likelihood": {"obs": rng.normal(size=(2, 50, 7))},
        "observed_data": {"obs": rng.normal(size=7)},
    }
    coords = {"joint": np.arange(1, 7), "sensor": ["tracker", "gauge 2"], "reading": np.arange(7), "load_case": np.arange(0)}
    dims = {"log_k": ["joint"], "k": ["joint"], "sigma": ["sensor"], "obs": ["reading"]}
    d = Draws(groups, coords, dims, attrs={"stiffbayes": '{"method": "nuts"}'})
    d.write_netcdf(tmp_path / "d.nc")
    back, ref = az.from_netcdf(tmp_path / "d.nc"), d.to_inference_data()
    assert set(back.groups()) == set(ref.groups())
    for g in ref.groups():
        a, b = getattr(ref, g), getattr(back, g)
        assert set(a.data_vars) == set(b.data_vars)
        for v in a.data_vars:
            assert a[v].dims == b[v].dims and a[v].dtype == b[v].dtype, (g, v)
            np.testing.assert_array_equal(a[v].values, b[v].values)
        for c in a.coords:
            np.testing.assert_array_equal(a.coords[c].values, b.coords[c].values)
    assert back.posterior.attrs["stiffbayes"] == '{"method": "nuts"}'
    assert [str(s) for s in back.posterior["sigma"].coords["sensor"].values] == ["tracker", "gauge 2"]


def test_fit_never_imports_arviz(tmp_path):
    """A NUTS fit, its summary, checks and file need no ArviZ or scipy.stats (issue 11: ~1 s of import), and a
    warm one not even numpyro (its programs come from disk); .idata builds the InferenceData on demand."""
    import os
    import subprocess
    import sys

    code = (
        "import sys, tempfile, pathlib\n"
        "from stiffbayes.data.examples import example_table_path\n"
        "from stiffbayes.inference.fits import fit\n"
        "post = fit(example_table_path(), method='nuts', num_chains=2, num_samples=60, num_warmup=60, progress=False)\n"
        "post.to_dict(); post.to_netcdf(pathlib.Path(tempfile.mkdtemp()) / 'p.nc')\n"
        "assert post.checks is not None\n"
        "print(sorted(m for m in ('arviz', 'scipy.stats', 'xarray', 'optimistix', 'numpyro') if m in sys.modules))\n"
        "post.idata\n"
        "print('arviz' in sys.modules)\n"
    )
    env = dict(os.environ, STIFFBAYES_CACHE_DIR=str(tmp_path / "cache"))
    env.pop("STIFFBAYES_CACHE", None)
    cold, warm = (subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, env=env) for _ in range(2))
    assert cold.returncode == 0 and warm.returncode == 0, cold.stderr[-2000:] + warm.stderr[-2000:]
    assert cold.stdout.split("\n")[:2] == ["['numpyro']", "True"], cold.stdout  # tracing the programs needs numpyro
    assert warm.stdout.split("\n")[:2] == ["[]", "True"], warm.stdout

"""`stiffbayes fit` and `stiffbayes summary` on the shipped (simulated) table."""

import json
import shutil

import numpy as np
import pytest

from stiffbayes.cli import main
from stiffbayes.data.examples import example_info, example_table_path
from stiffbayes.data.table import read_table
from stiffbayes.inference.classical import fit_classical

JOINT_KEYS = ["joint", "median", "mean", "sd", "ci_low", "ci_high", "rel_halfwidth", "r_hat", "ess_bulk", "identified"]


def run(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


@pytest.fixture()
def table(tmp_path):
    src = example_table_path("thesis_like")
    shutil.copy(src, tmp_path / "data.csv")
    shutil.copy(src.with_suffix(".toml"), tmp_path / "data.toml")
    return tmp_path / "data.csv"


def test_exact_linear_json_and_summary(table, capsys):
    out = table.parent / "post.nc"
    code, stdout, _ = run(["fit", str(table), "--method", "exact-linear", "--out", str(out), "--seed", "1", "--json"], capsys)
    assert code == 0
    doc = json.loads(stdout)
    assert list(doc) == ["method", "joints", "sigma", "diagnostics", "checks"]
    assert doc["method"] == "exact-linear" and len(doc["joints"]) == 6
    assert all(list(j) == JOINT_KEYS for j in doc["joints"])
    assert [j["joint"] for j in doc["joints"]] == [1, 2, 3, 4, 5, 6]
    assert all(j["r_hat"] is None and j["identified"] is True for j in doc["joints"])
    assert doc["sigma"]["wire"] == {"inferred": False, "value": 2e-5}
    truth = example_info()["k_true_Nm_per_rad"]
    cover = [j["ci_low"] <= t <= j["ci_high"] for j, t in zip(doc["joints"], truth)]
    assert sum(cover) >= 5
    # summary of the written file gives the same numbers, and narrower intervals at --prob 0.5
    code, s95, _ = run(["summary", str(out), "--json"], capsys)
    assert code == 0 and json.loads(s95)["joints"] == doc["joints"]
    code, s50, _ = run(["summary", str(out), "--json", "--prob", "0.5"], capsys)
    j50 = json.loads(s50)["joints"]
    assert all(a["ci_high"] - a["ci_low"] < b["ci_high"] - b["ci_low"] for a, b in zip(j50, doc["joints"]))
    assert json.loads(s50)["diagnostics"]["prob"] == 0.5
    code, text, _ = run(["summary", str(out)], capsys)
    assert code == 0 and "method: exact-linear" in text and "joint" in text.splitlines()[1]


def test_dumas_matches_the_classical_module(table, capsys):
    out = table.parent / "dumas.nc"
    code, stdout, _ = run(["fit", str(table), "--method", "dumas", "--json", "--out", str(out)], capsys)
    assert code == 0
    doc = json.loads(stdout)
    ref = fit_classical(read_table(table), "dumas")
    np.testing.assert_allclose([j["median"] for j in doc["joints"]], ref.stiffness, rtol=1e-12)
    np.testing.assert_allclose([j["sd"] for j in doc["joints"]], ref.stiffness_sd, rtol=1e-12)
    assert all(j["r_hat"] is None and j["ess_bulk"] is None for j in doc["joints"])
    # the interval is the compliance's Gaussian interval mapped through k = 1/x
    x, sx = ref.compliance[2], np.sqrt(ref.compliance_cov[2, 2])
    assert abs(doc["joints"][2]["ci_low"] - 1 / (x + 1.959963984540054 * sx)) < 1e-9 * doc["joints"][2]["ci_low"]
    code, s2, _ = run(["summary", str(out), "--json"], capsys)
    assert code == 0 and json.loads(s2)["joints"] == doc["joints"]


def test_nuts_fit_table_output(table, capsys):
    out = table.parent / "nuts.nc"
    argv = ["fit", str(table), "--method", "nuts", "--chains", "4", "--samples", "500", "--warmup", "500", "--out", str(out), "--no-progress"]
    code, stdout, stderr = run(argv, capsys)
    assert code == 0 and out.exists()
    lines = stdout.splitlines()
    assert lines[0].startswith("method: nuts") and len([ln for ln in lines if ln.strip()[:1].isdigit()]) == 6
    assert "divergences: 0" in stdout
    assert sum(ln.startswith(("model checks:", "MISFIT:")) for ln in lines) == 1
    code, s, _ = run(["summary", str(out), "--json"], capsys)
    doc = json.loads(s)
    assert all(j["r_hat"] < 1.01 for j in doc["joints"])
    truth = example_info()["k_true_Nm_per_rad"]
    assert sum(j["ci_low"] <= t <= j["ci_high"] for j, t in zip(doc["joints"], truth)) >= 5


def _bad(table, capsys, argv, match):
    out = table.parent / "post.nc"
    before = sorted(p.name for p in table.parent.iterdir())
    code, stdout, stderr = run(["fit", str(table)] + argv + ["--out", str(out)], capsys)
    assert code == 2, stderr
    assert stderr.count("\n") == 1 and stderr.startswith("stiffbayes: error:") and match in stderr, stderr
    assert sorted(p.name for p in table.parent.iterdir()) == before  # nothing written


def test_bad_table_is_one_line_and_writes_nothing(table, capsys):
    text = table.read_text().splitlines()
    text[3] = text[3].replace(",wire,", ",wire,").rsplit(",", 1)[0] + ",abc"
    table.write_text("\n".join(text) + "\n")
    _bad(table, capsys, ["--method", "laplace"], "value")


def test_unknown_sensor_in_sidecar(table, capsys):
    side = table.with_suffix(".toml")
    side.write_text(side.read_text().replace("[sensors.wire]", "[sensors.laser]"))
    _bad(table, capsys, ["--method", "laplace"], "wire")


def test_negative_prior_width(table, capsys):
    side = table.with_suffix(".toml")
    side.write_text(side.read_text() + "\n[prior]\nlog_k_sd = -1.0\n")
    _bad(table, capsys, ["--method", "nuts"], "log_k_sd")


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--method", "mcmc"], "--method"),
        (["--method", "laplace", "--prob", "1.5"], "--prob"),
        (["--method", "laplace", "--likelihood", "cauchy"], "likelihood"),
        (["--method", "laplace", "--bogus"], "bogus"),
    ],
)
def test_bad_options(table, capsys, argv, match):
    _bad(table, capsys, argv, match)


def test_summary_of_a_missing_file(tmp_path, capsys):
    code, _, err = run(["summary", str(tmp_path / "none.nc")], capsys)
    assert code == 2 and "not found" in err

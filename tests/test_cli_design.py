"""`stiffbayes design`: the proposal from a posterior file and a rig, and exit 2 on bad input."""

from __future__ import annotations

import json
from pathlib import Path

import arviz as az
import numpy as np
import pytest

from stiffbayes.campaign.rig import load_rig
from stiffbayes.cli import main
from stiffbayes.hardware.safety import pose_ok
from stiffbayes.inference.posterior import Posterior

RIG_PATH = Path(__file__).resolve().parents[1] / "examples" / "rig_sim.toml"


@pytest.fixture(scope="module")
def post_nc(tmp_path_factory):
    """A posterior file written by the real Posterior.to_netcdf (draws around the nominal k)."""
    rig = load_rig(RIG_PATH)
    rng = np.random.default_rng(0)
    log_k = np.log(np.asarray(rig.robot.nominal_stiffness)) + 0.4 * rng.standard_normal((1, 100, 6))
    idata = az.from_dict(posterior={"log_k": log_k, "k": np.exp(log_k)}, dims={"log_k": ["joint"], "k": ["joint"]})
    path = tmp_path_factory.mktemp("post") / "post.nc"
    Posterior(idata, method="laplace", robot=rig.robot, sensors=rig.sensors, robot_ref="ur5").to_netcdf(path)
    return path


def _run(capsys, *args):
    with pytest.raises(SystemExit) as info:
        main([str(a) for a in args])
    out = capsys.readouterr()
    return info.value.code, out.out, out.err


def test_design_json_and_text(capsys, post_nc):
    base = ["design", post_nc, "--rig", RIG_PATH, "--n-candidates", "64", "--n-draws", "16", "--seed", "3", "--no-refine"]
    code, out, err = _run(capsys, *base, "--json")
    assert code in (0, None), err
    doc = json.loads(out)
    rig = load_rig(RIG_PATH)
    q = np.asarray(doc["q_rad"])
    assert q.shape == (6,) and bool(np.asarray(pose_ok(rig.robot, rig.envelope, q[None])[0])[0])
    np.testing.assert_allclose(doc["q_deg"], np.rad2deg(q))
    assert doc["criterion"] == "A" and doc["load_name"] == rig.load_names[doc["load_index"]]
    assert doc["score"] > 0 and doc["unexcitable_joints"] == [] and "informs most joint" in doc["why"]
    code, out, err = _run(capsys, *base)
    assert code in (0, None), err
    assert "q [rad]:" in out and "q [deg]:" in out and "score:" in out and "why: criterion A" in out


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--criterion", "E"], "option --criterion: must be one of A, D, eig, worst, worst_rel, task"),
        (["--n-candidates", "0"], "option --n-candidates: must be a positive integer"),
        (["--n-candidates", "many"], "stiffbayes design:"),
        (["--rig", "/nonexistent/rig.toml"], "/nonexistent/rig.toml: rig file not found"),
    ],
)
def test_bad_input_exits_2_with_one_line(capsys, post_nc, args, needle):
    base = ["design", post_nc, "--rig", RIG_PATH]
    code, out, err = _run(capsys, *base, *args)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("stiffbayes: error:") and needle in lines[0], err


def test_bad_posterior_file_exits_2(capsys, tmp_path):
    junk = tmp_path / "post.nc"
    junk.write_text("not netcdf")
    code, _, err = _run(capsys, "design", junk, "--rig", RIG_PATH)
    assert code == 2 and str(junk) in err and len(err.strip().splitlines()) == 1
    code, _, err = _run(capsys, "design", tmp_path / "missing.nc", "--rig", RIG_PATH)
    assert code == 2 and "missing.nc" in err


def test_design_of_a_posterior_with_fixture_and_load_nuisance_marginalises_them(capsys, tmp_path):
    """A fit with the fixture and loads terms: the file gives back its δg draws (the
    posterior's own), and `design` scores with both marginalised, lower than the same
    log-k draws with an exact fixture and exact loads."""
    from stiffbayes.inference.draws_file import read_design_draws

    rig = load_rig(RIG_PATH)
    rng = np.random.default_rng(1)
    log_k = np.log(np.asarray(rig.robot.nominal_stiffness)) + 0.4 * rng.standard_normal((1, 100, 6))
    z = rng.standard_normal((1, 100, 3))
    sd = [0.002, 0.002, 0.002]
    paths = {}
    for name, extra, info in (("plain", {}, {}), ("nuis", {"fixture": z}, {"nuisance": ["fixture", "loads"], "fixture_sd": sd})):
        idata = az.from_dict(posterior={"log_k": log_k, "k": np.exp(log_k), **extra}, dims={"log_k": ["joint"], "k": ["joint"]})
        paths[name] = tmp_path / f"{name}.nc"
        Posterior(idata, method="laplace", robot=rig.robot, sensors=rig.sensors, robot_ref="ur5", info=info).to_netcdf(paths[name])
    draws, fix, nuis = read_design_draws(paths["nuis"])
    np.testing.assert_allclose(fix, Posterior.from_netcdf(paths["nuis"]).fixture_draws())
    np.testing.assert_allclose(fix, z.reshape(100, 3) * 0.002)
    assert nuis == ("fixture", "loads") and read_design_draws(paths["plain"])[1:] == (None, ())
    score = {}
    for name, path in paths.items():
        code, out, err = _run(capsys, "design", path, "--rig", RIG_PATH, "--n-candidates", "64", "--n-draws", "16", "--seed", "3",
                              "--no-refine", "--json")
        assert code in (0, None), err
        score[name] = json.loads(out)["score"]
    assert 0.0 < score["nuis"] < score["plain"]

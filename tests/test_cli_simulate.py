"""``stiffbayes simulate``: writes a table that validates; bad input is one line, exit 2."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from stiffbayes.cli import main
from stiffbayes.data import table as data
from stiffbayes.mechanics import sensors

K = "1e5,1e5,5e4,1e4,1e4,1e4"


def _run(args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "stiffbayes", *args], cwd=cwd, capture_output=True, text=True, timeout=600
    )


def test_simulate_writes_a_valid_table(tmp_path):
    out = tmp_path / "data.csv"
    proc = _run(
        ["simulate", "ur5", "--stiffness", K, "--sensor", "point", "--sigma", "1e-9", "--n", "3", "--seed", "5",
         "--load", "mass:1.904@0.5,0,0", "--load", "pull:40@1,1,0", "--out", str(out)],
        tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    assert "wrote" in proc.stdout
    ds = data.read_table(out)  # validates table and sidecar
    assert (tmp_path / "data.toml").exists()
    arr = ds.arrays()
    assert arr.q.shape == (6, 6) and len(ds.frame) == 6 * 3  # 3 poses x 2 loads, 3 components
    tracker = ds.meta.sensors["tracker"]
    assert isinstance(tracker, sensors.PointTracker) and float(tracker.sigma) == 1e-9
    assert set(ds.meta.loads) == {"load1", "load2"}
    # the recorded wrench is the load's at the recorded pose: weight, then the pull
    np.testing.assert_allclose(arr.wrench[0, :3], [0.0, 0.0, -1.904 * 9.80665], rtol=1e-12)
    np.testing.assert_allclose(arr.wrench[1, :3], 40.0 * np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0), rtol=1e-12)
    # the exact simulator with gravity agrees with the linear model to ~1 % (σ = 1 nm)
    robot = ds.meta.robot
    h = np.asarray(sensors.design_matrix(robot, tracker, arr.q, arr.wrench))
    pred = np.einsum("emn,n->em", h, 1.0 / np.array([1e5, 1e5, 5e4, 1e4, 1e4, 1e4]))
    got = np.zeros_like(pred)
    got[arr.experiment, arr.component] = arr.value
    assert np.max(np.abs(got - pred)) < 0.02 * np.max(np.abs(pred))
    assert np.max(np.abs(pred)) > 1e-5  # deflections of tens of micrometres


@pytest.mark.parametrize(
    "args, words",
    [
        (["--stiffness", "1e5,1e5"], "--stiffness: expected 6 values"),
    ],
)
def test_bad_input_subprocess_one_line_exit_2(tmp_path, args, words):
    proc = _run(["simulate", "ur5", *args, "--out", str(tmp_path / "d.csv")], tmp_path)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("stiffbayes: error:") and words in lines[0]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "args, words",
    [
        (["--sensor", "laser"], "--sensor: must be one of"),
        (["--load", "mass:abc"], "--load 'mass:abc'"),
        (["--sigma", "-1"], "--sigma: must be >= 0"),
        (["--n", "2.5"], "--n: expected an integer"),
        (["--design", "optimal"], "--design"),
        (["--load", "pull:10@0,0,0"], "zero vector"),
        (["--load", "spring:3"], "expected 'thesis'"),
        (["--stiffness", "1e5,1e5,5e4,1e4,1e4,-1"], "must be > 0"),
        (["--bogus"], "No such option: --bogus"),
        (["--out", "nowhere/d.csv"], "does not exist"),
        (["--out", "d.txt"], ".csv or .parquet"),
    ],
)
def test_bad_input_in_process(tmp_path, capsys, monkeypatch, args, words):
    monkeypatch.chdir(tmp_path)
    argv = ["simulate", "ur5", "--stiffness", K, "--out", "d.csv", *args]
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err
    assert list(tmp_path.iterdir()) == []

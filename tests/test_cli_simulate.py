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


# ------------------------------------------------------------ realistic simulator (issue 12)
def _values(path):
    arr = data.read_table(path).arrays()
    return arr.value


def test_simulate_realistic_and_single_effects_in_process(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    base = ["simulate", "ur5", "--stiffness", K, "--sigma", "1e-9", "--n", "3", "--seed", "2", "--load", "pull:40@1,0,0"]
    for name, extra in (("ideal", []), ("real", ["--realistic"]), ("hd", ["--effects", "hd"]), ("hd2", ["--effects", "hd"])):
        with pytest.raises(SystemExit) as info:
            main([*base, *extra, "--out", f"{name}.csv"])
        assert info.value.code in (0, None)
    out = capsys.readouterr().out
    assert "simulated effects: drift_per_s, fixture, harmonic_drive, hysteresis, links" in out
    ideal, real, hd, hd2 = (_values(tmp_path / f"{n}.csv") for n in ("ideal", "real", "hd", "hd2"))
    np.testing.assert_array_equal(hd, hd2)  # seeded
    # the soft low-torque segment (K1 = 0.65 k) makes the arm more compliant than the ideal springs
    assert np.linalg.norm(hd) > 1.1 * np.linalg.norm(ideal)
    assert np.max(np.abs(real - ideal)) > 1e-6
    toml = tmp_path / "sim.toml"
    toml.write_text("[simulation]\nload_error_sd = 0.0\npull_bias = -0.1\n")
    with pytest.raises(SystemExit):
        main([*base, "--simulation", str(toml), "--out", "bias.csv"])
    np.testing.assert_allclose(_values(tmp_path / "bias.csv"), 0.9 * ideal, rtol=0.01, atol=1e-9)


@pytest.mark.parametrize(
    "extra, toml, words",
    [
        (["--effects", "hd,backlash"], None, "--effects: unknown effect 'backlash'"),
        ([], "[simulation]\nbacklash = 1\n", "unknown effect key 'backlash'"),
        ([], "[simulation.fixture]\noffset_sd = -0.002\n", "key 'fixture.offset_sd' must be >= 0"),
        ([], "[simulation.harmonic_drive]\nk1 = [2e5,2e5,2e5,2e5,2e5,2e5]\nk2 = [1e5,1e5,1e5,1e5,1e5,1e5]\n"
             "k3 = [3e5,3e5,3e5,3e5,3e5,3e5]\nt1 = [1,1,1,1,1,1]\nt2 = [2,2,2,2,2,2]\n", "'harmonic_drive.k1' must be <= 'k2'"),
    ],
)
def test_bad_effects_are_one_line_errors(tmp_path, capsys, monkeypatch, extra, toml, words):
    monkeypatch.chdir(tmp_path)
    if toml is not None:
        (tmp_path / "sim.toml").write_text(toml)
        extra = [*extra, "--simulation", "sim.toml"]
    with pytest.raises(SystemExit) as info:
        main(["simulate", "ur5", "--stiffness", K, "--n", "2", "--out", "d.csv", *extra])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err
    assert not (tmp_path / "d.csv").exists()


def test_simulate_realistic_subprocess(tmp_path):
    out = tmp_path / "data.csv"
    proc = _run(["simulate", "ur5", "--stiffness", K, "--sensor", "wire", "--design", "thesis", "--n", "3", "--realistic",
                 "--out", str(out)], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "simulated effects" in proc.stdout
    data.read_table(out)

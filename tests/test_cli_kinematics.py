"""CLI of the kinematics area: robots, fk, jacobian, dexterity; bad input -> one line, exit 2.

Most calls run ``stiffbayes.cli.main`` in-process (cheap); two run the real console
script and ``python -m stiffbayes`` as subprocesses.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import stiffbayes as sb
from stiffbayes.cli import main

SCRIPT = Path(sys.executable).with_name("stiffbayes")


def run(argv, capsys):
    try:
        main(argv)
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    out, err = capsys.readouterr()
    return code, out, err


def test_robots_lists_every_builtin(capsys):
    code, out, _ = run(["robots"], capsys)
    assert code == 0
    for name in sb.list_robots():
        assert name in out


def test_fk_and_jacobian_json_equal_the_api(capsys):
    q_deg = [10.0, -40.0, 70.0, 20.0, 30.0, -50.0]
    robot = sb.load_robot("ur5")
    code, out, _ = run(["fk", "ur5", "--q", ",".join(map(str, q_deg)), "--deg", "--json"], capsys)
    assert code == 0
    doc = json.loads(out)
    np.testing.assert_allclose(doc["T_base_tcp"], np.asarray(sb.fk(robot, np.deg2rad(q_deg))), atol=1e-15)
    code, out, _ = run(["jacobian", "panda", "--q", "0.1 -0.5 0.2 -2.0 0.3 1.5 0.4", "--json", "--frame", "tool"], capsys)
    assert code == 0
    doc = json.loads(out)
    q = np.array([0.1, -0.5, 0.2, -2.0, 0.3, 1.5, 0.4])
    np.testing.assert_allclose(doc["J_tool"], np.asarray(sb.jacobian_tool(sb.load_robot("panda"), q)), atol=1e-15)
    code, out, _ = run(["fk", "irb1400", "--q", "0,0,0,0,0,0"], capsys)
    assert code == 0 and "0.955000000" in out and "1.195000000" in out


@pytest.mark.parametrize(
    "argv, pattern",
    [
        (["fk", "ur5", "--q", "1,2,3"], "option --q: expected 6 values, got 3"),
        (["fk", "ur5", "--q", "1,2,x,4,5,6"], "option --q: cannot parse"),
        (["fk", "ur5", "--q", "1,2,nan,4,5,6"], "option --q: values must be finite"),
        (["fk", "ur5"], "option --q: required"),
        (["jacobian", "ur6", "--q", "0,0,0,0,0,0"], "unknown robot 'ur6'"),
        (["jacobian", "ur5", "--q", "0,0,0,0,0,0", "--frame", "world"], "option --frame"),
        (["fk", "missing.toml", "--q", "0"], "missing.toml: robot file not found"),
        (["dexterity", "ur5"], "option --out: required"),
    ],
)
def test_bad_input_one_line_exit_2(argv, pattern, capsys):
    code, out, err = run(argv, capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("stiffbayes: error:") and pattern in lines[0], err
    assert "Traceback" not in err


def test_dexterity_writes_png_and_zones(tmp_path, capsys):
    png, zj = tmp_path / "map.png", tmp_path / "zones.json"
    code, out, err = run(["dexterity", "ur5", "--out", str(png), "--json", str(zj), "--n", "31", "--length", "0.8488"], capsys)
    assert code == 0, err
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads(zj.read_text())
    assert doc["robot"] == "ur5" and doc["joints"] == [2, 3] and doc["length_m"] == 0.8488
    assert len(doc["zones"]) >= 1 and all(z["peak"] >= doc["threshold"] for z in doc["zones"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.png", "zones.json"]
    # an error leaves nothing behind (no half-written file, no temp file)
    bad = tmp_path / "bad"
    bad.mkdir()
    code, _, err = run(["dexterity", "ur5", "--out", str(bad / "m.png"), "--joints", "2,2", "--length", "1"], capsys)
    assert code == 2 and "option --joints" in err
    code, _, err = run(["dexterity", "ur5", "--out", str(bad / "nodir" / "m.png"), "--n", "31", "--length", "0.8488"], capsys)
    assert code == 2 and "cannot write" in err
    assert list(bad.iterdir()) == []


def test_console_script_and_module_subprocess(tmp_path):
    ok = subprocess.run([str(SCRIPT), "fk", "ur5", "--q", "0,0,0,0,0,0", "--json"], capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    np.testing.assert_allclose(json.loads(ok.stdout)["position_m"], [-0.81725, -0.19145, -0.005491], atol=1e-12)
    bad = subprocess.run([sys.executable, "-m", "stiffbayes", "jacobian", "ur5", "--q", "1,2"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2
    assert bad.stderr.strip() == "stiffbayes: error: option --q: expected 6 values, got 2"
    assert bad.stdout == ""


def test_the_console_entry_exits_quickly_but_like_a_normal_exit(tmp_path):
    # stiffbayes.cli.run ends with os._exit after main(): the status, the streams and the
    # atexit handlers must be as a normal interpreter exit leaves them
    code = ("import atexit, sys\n"
            "atexit.register(lambda: print('atexit ran', file=sys.stderr))\n"
            "sys.argv = ['stiffbayes'] + sys.argv[1:]\n"
            "from stiffbayes.cli import run\n"
            "run()\n")
    ok = subprocess.run([sys.executable, "-c", code, "fk", "ur5", "--q", "0,0,0,0,0,0", "--json"],
                        capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0 and json.loads(ok.stdout)["position_m"]  # the whole document, flushed
    assert ok.stderr.strip().endswith("atexit ran")
    bad = subprocess.run([sys.executable, "-c", code, "fk", "ur5", "--q", "1,2"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and bad.stdout == ""
    assert bad.stderr.splitlines() == ["stiffbayes: error: option --q: expected 6 values, got 2", "atexit ran"]

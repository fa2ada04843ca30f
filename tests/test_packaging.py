"""Packaging: pyproject.toml declares ranges, requirements/lock.txt holds the tested set.

- every dependency has a floor and a ceiling, and the ceiling is the next release that
  may break the API (next major; next minor for 0.x, the caret rule), unless exempted
  here with its reason;
- the lock pins every package exactly, and each of pyproject's requirements (runtime,
  extras, build system) is in it at a version its range allows: editing a range without
  `make lock` fails here;
- the environment that `make` built (.venv) holds the lock's versions;
- `make smoke-ranges` (CI runs it after `make test`): the package installed from its
  ranges alone, resolved fresh by pip into a new venv with an isolated build, runs
  the smoke subset (fk against the DH closed form, the compiled kernel against this
  environment's Jacobian, a CLI fit of the shipped table, ``--help``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements" / "lock.txt"

#: requirements without a ceiling, and why
NO_CEILING = {
    "xarray": "calendar versions (YYYY.MM.N) mark no compatibility break to cap at",
    "flatbuffers": "calendar versions (YY.MM.DD) mark no compatibility break to cap at",
    "setuptools": "build backend only; it keeps old setup.py/pyproject builds working across majors",
    "wheel": "build tool only",
}


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _requirements() -> list[tuple[str, Requirement]]:
    """(where, requirement) for every requirement pyproject.toml declares."""
    meta = _pyproject()
    out = [("build-system", Requirement(r)) for r in meta["build-system"]["requires"]]
    out += [("dependencies", Requirement(r)) for r in meta["project"]["dependencies"]]
    for extra, reqs in meta["project"]["optional-dependencies"].items():
        out += [(f"extra {extra!r}", Requirement(r)) for r in reqs]
    return out


def _lock() -> dict[str, list[Requirement]]:
    """Name -> the lock's entries for it (several where markers split a package)."""
    pins: dict[str, list[Requirement]] = {}
    for line in LOCK.read_text().splitlines():
        if not line.strip() or line.startswith(("#", " ", "-")):
            continue
        req = Requirement(line)
        pins.setdefault(canonicalize_name(req.name), []).append(req)
    return pins


def _pinned(req: Requirement) -> Version:
    (spec,) = req.specifier
    return Version(spec.version)


def test_every_requirement_has_a_floor_and_the_next_breaking_release_as_ceiling():
    for where, req in _requirements():
        name = canonicalize_name(req.name)
        ops = {s.operator: Version(s.version) for s in req.specifier}
        assert "==" not in ops, f"{where}: {req} is an exact pin; pins belong in {LOCK.name}"
        if name in NO_CEILING:
            assert "<" not in ops and "<=" not in ops, f"{where}: {req} has a ceiling, but NO_CEILING lists it"
            continue
        assert set(ops) == {">=", "<"}, f"{where}: {req} needs the form '>=tested,<next_breaking'"
        floor, ceiling = ops[">="], ops["<"]
        expected = (floor.major + 1,) if floor.major >= 1 else (0, floor.minor + 1)
        assert ceiling.release == expected, (
            f"{where}: {req}: the ceiling after {floor} is {'.'.join(map(str, expected))} "
            "(next major; next minor for 0.x)"
        )


def test_the_lock_pins_every_requirement_inside_its_range():
    pins = _lock()
    for name, entries in pins.items():
        for req in entries:
            assert [s.operator for s in req.specifier] == ["=="], f"{LOCK.name}: {req} is not an exact pin"
    for where, req in _requirements():
        entries = pins.get(canonicalize_name(req.name))
        assert entries, f"{where}: {req.name} is missing from {LOCK.name}: run `make lock`"
        for entry in entries:
            assert req.specifier.contains(_pinned(entry), prereleases=True), (
                f"{LOCK.name} pins {entry}, outside {where}'s {req}: run `make lock`"
            )


def test_the_lock_header_says_how_to_regenerate_it():
    head = LOCK.read_text().splitlines()[:3]
    assert any("make lock" in line for line in head), head
    assert "lock:" in (ROOT / "Makefile").read_text()


@pytest.mark.skipif(
    Path(sys.prefix).resolve() != (ROOT / ".venv").resolve(),
    reason="checks the environment that `make` builds (.venv) only",
)
def test_make_installed_the_locked_versions():
    wrong = []
    for name, entries in _lock().items():
        for req in entries:
            if req.marker is not None and not req.marker.evaluate():
                continue
            try:
                have = metadata.version(name)
            except metadata.PackageNotFoundError:
                have = None
            if have is None or Version(have) != _pinned(req):
                wrong.append(f"{name} {have} (lock: {_pinned(req)})")
    assert not wrong, f".venv differs from {LOCK.name}, run `make install`: " + ", ".join(wrong)


# -- the fresh install from the ranges ------------------------------------------------

#: runs inside the fresh venv, prints one JSON object
_SMOKE = r"""
import json, sys
import numpy as np
import stiffbayes as sb
from stiffbayes.data.examples import example_info, example_table_path
from stiffbayes.kinematics import _native
import rtde_control, serial  # the ur and serial extras

robot = sb.load_robot("ur5")
q = np.array([[0.0] * 6, [0.3, -1.2, 1.0, -0.4, 1.1, 0.2]])
print(json.dumps({
    "file": sb.__file__,
    "fk": np.asarray(sb.fk(robot, q)).tolist(),
    "J": np.asarray(sb.jacobian_base(robot, q)).tolist(),
    "native": _native.available(),
    "table": str(example_table_path()),
    "k_true": example_info()["k_true_Nm_per_rad"],
}))
"""


def _run(cmd, cwd, env, what):
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=780, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, f"{what} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc.stdout, time.monotonic() - t0


@pytest.mark.skipif(
    os.environ.get("STIFFBAYES_SMOKE_RANGES") != "1",
    reason="the fresh install from the ranges runs with STIFFBAYES_SMOKE_RANGES=1 (`make smoke-ranges`; .ci/run sets it)",
)
def test_fresh_install_from_the_ranges_runs_the_smoke_subset(tmp_path):
    # the files a source distribution holds, without the editable build's artefacts
    src = tmp_path / "stiffbayes-src"
    src.mkdir()
    for name in ("pyproject.toml", "setup.py", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    shutil.copytree(ROOT / "src", src / "src", ignore=shutil.ignore_patterns("*.so", "__pycache__", "*.egg-info"))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env["STIFFBAYES_NATIVE"] = "1"
    venv = tmp_path / "venv"
    py, bin_ = venv / "bin" / "python", venv / "bin"
    times = {}
    _, times["venv"] = _run([sys.executable, "-m", "venv", str(venv)], tmp_path, env, "python -m venv")
    # a current pip (the one ensurepip bundles may predate the wheel cache's format)
    _, times["pip"] = _run([str(py), "-m", "pip", "install", "-q", "--upgrade", "pip"], tmp_path, env, "pip upgrade")
    # no lock, no --no-build-isolation: pip resolves pyproject's ranges and builds the
    # wheel (and its kernel) in an isolated environment from [build-system].requires
    _, times["install"] = _run(
        [str(py), "-m", "pip", "install", "-q", f"{src}[ur,serial]"], tmp_path, env, "pip install from the ranges"
    )
    freeze, _ = _run([str(py), "-m", "pip", "freeze"], tmp_path, env, "pip freeze")
    out, times["smoke"] = _run([str(py), "-c", _SMOKE], tmp_path, env, "smoke script")
    got = json.loads(out.splitlines()[-1])
    assert Path(got["file"]).is_relative_to(venv), got["file"]  # the fresh install, not the source tree

    # fk at q = 0 from the UR5's DH table: x = a2 + a3, y = -(d4 + d6), z = d1 - d5
    fk = np.asarray(got["fk"])
    np.testing.assert_allclose(fk[0, :3, 3], [-0.425 - 0.39225, -(0.10915 + 0.0823), 0.089159 - 0.09465], atol=1e-12)
    import stiffbayes as sb

    robot = sb.load_robot("ur5")
    q = np.array([[0.0] * 6, [0.3, -1.2, 1.0, -0.4, 1.1, 0.2]])
    np.testing.assert_allclose(fk, np.asarray(sb.fk(robot, q)), atol=1e-12)
    np.testing.assert_allclose(np.asarray(got["J"]), np.asarray(sb.jacobian_base(robot, q)), atol=1e-12)
    if shutil.which("c++") or shutil.which("g++"):
        assert got["native"], "the isolated build did not compile the kernel against jaxlib's headers"

    help_out, _ = _run([str(bin_ / "stiffbayes"), "--help"], tmp_path, env, "stiffbayes --help")
    assert "fit" in help_out and "campaign" in help_out
    post = tmp_path / "post.nc"
    fit_out, times["fit"] = _run(
        [str(bin_ / "stiffbayes"), "fit", got["table"], "--method", "exact-linear", "--json", "--out", str(post)],
        tmp_path, env, "stiffbayes fit --method exact-linear",
    )
    fit = json.loads(fit_out)
    assert fit["method"] == "exact-linear" and post.stat().st_size > 0
    assert [j["joint"] for j in fit["joints"]] == [1, 2, 3, 4, 5, 6]
    for j, k in zip(fit["joints"], got["k_true"]):
        assert j["ci_low"] < k < j["ci_high"], (j, k)

    # what the ranges resolved to, next to the lock (shown by `make smoke-ranges`)
    locked = {n: [str(_pinned(r)) for r in rs] for n, rs in _lock().items()}
    moved = []
    for line in freeze.splitlines():
        if "==" in line:
            name, version = line.split("==", 1)
            pins = locked.get(canonicalize_name(name))
            if pins and version not in pins:
                moved.append(f"{name} {'/'.join(pins)} -> {version}")
    print("fresh install from the ranges: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items()))
    print("releases newer than the lock: " + (", ".join(moved) or "none"))
    shutil.rmtree(venv)  # about 1 GB; kept when the test fails, for a look

"""The persistent compilation cache (stiffbayes._cache) and a light ``import stiffbayes``.

Every check that writes to a cache runs in a subprocess with its own
``STIFFBAYES_CACHE_DIR`` (a temporary folder), so the user's cache is never touched.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stiffbayes import _cache

EXE = str(Path(sys.executable).with_name("stiffbayes"))


def _env(**kw):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("STIFFBAYES_CACHE", "JAX_"))}
    env.update({k: str(v) for k, v in kw.items()})
    return env


def _py(code: str, env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)


def test_import_and_help_load_neither_jax_nor_numpyro(tmp_path):
    code = ("import sys, stiffbayes, stiffbayes.cli\n"
            "heavy = [m for m in ('jax', 'numpyro', 'arviz', 'jaxlib', 'pinocchio') if m in sys.modules]\n"
            "assert not heavy, heavy\n"
            "print(len(stiffbayes.__all__))")
    p = _py(code, _env(STIFFBAYES_CACHE_DIR=tmp_path))
    assert p.returncode == 0, p.stderr
    assert int(p.stdout) > 50
    p = subprocess.run([EXE, "--help"], env=_env(STIFFBAYES_CACHE_DIR=tmp_path), capture_output=True, text=True)
    assert p.returncode == 0 and "cache" in p.stdout


def test_first_computing_name_enables_float64(tmp_path):
    p = _py("import stiffbayes as sb\nimport numpy as np\n"
            "T = sb.fk(sb.load_robot('ur5'), np.zeros(6))\nprint(T.dtype)", _env(STIFFBAYES_CACHE_DIR=tmp_path))
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "float64"


def test_cache_location_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("STIFFBAYES_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert _cache.cache_root() == tmp_path / "xdg" / "stiffbayes" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert _cache.cache_root() == tmp_path / "home" / ".cache" / "stiffbayes" / "jax"
    monkeypatch.setenv("STIFFBAYES_CACHE_DIR", str(tmp_path / "mine"))
    assert _cache.cache_root() == tmp_path / "mine"
    for off in ("0", "false", "OFF", "no"):
        monkeypatch.setenv("STIFFBAYES_CACHE", off)
        assert not _cache.cache_enabled()
    monkeypatch.setenv("STIFFBAYES_CACHE", "1")
    assert _cache.cache_enabled()


def test_cache_folder_names_versions_cpu_and_kernel():
    from importlib.metadata import version

    name = _cache.cache_dir().name
    assert f"jax{version('jax')}" in name and f"jaxlib{version('jaxlib')}" in name
    assert f"stiffbayes{version('stiffbayes')}" in name
    assert f"-cpu{_cache._cpu_fingerprint()}-" in name and name.endswith(f"-k{_cache._kernel_hash()}")
    assert len(_cache._cpu_fingerprint()) == 12


def _fit(table: Path, out: Path, env) -> subprocess.CompletedProcess:
    return subprocess.run([EXE, "fit", str(table), "--method", "nuts", "--chains", "2", "--samples", "200",
                           "--warmup", "200", "--seed", "3", "--no-progress", "--out", str(out)],
                          env=env, capture_output=True, text=True, timeout=600)


def _draws(path: Path) -> np.ndarray:
    import arviz as az

    idata = az.from_netcdf(path)
    return np.asarray(idata.posterior["log_k"].values)


@pytest.mark.slow
def test_draws_are_bit_identical_with_the_cache_cold_warm_and_off(tmp_path):
    from stiffbayes.data.examples import example_table_path

    table = example_table_path("thesis_like")
    cache = tmp_path / "cache"
    on = _env(STIFFBAYES_CACHE_DIR=cache)
    runs = {}
    for name, env in (("cold", on), ("warm", on), ("off", _env(STIFFBAYES_CACHE_DIR=cache, STIFFBAYES_CACHE=0))):
        before = sum(1 for f in cache.rglob("*") if f.is_file()) if cache.exists() else 0
        p = _fit(table, tmp_path / f"{name}.nc", env)
        assert p.returncode == 0, p.stderr
        after = sum(1 for f in cache.rglob("*") if f.is_file())
        runs[name] = (_draws(tmp_path / f"{name}.nc"), after - before)
    assert runs["cold"][1] > 0  # the cold run filled the cache
    assert runs["warm"][1] == 0  # the warm run compiled nothing new
    assert runs["off"][1] == 0  # off writes nothing
    np.testing.assert_array_equal(runs["cold"][0], runs["warm"][0])
    np.testing.assert_array_equal(runs["cold"][0], runs["off"][0])


def test_unwritable_cache_is_one_warning_line(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    p = _py("import stiffbayes as sb, numpy as np\nprint(float(sb.fk(sb.load_robot('ur5'), np.zeros(6))[0, 3]))",
            _env(STIFFBAYES_CACHE_DIR=blocker / "sub"))
    assert p.returncode == 0, p.stderr
    assert abs(float(p.stdout) + 0.81725) < 1e-12
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("stiffbayes: warning: compilation cache") and "not writable" in lines[0]


def test_a_full_disk_is_one_warning_line_and_the_run_goes_on(tmp_path):
    code = (
        "import errno\n"
        "from jax._src import lru_cache\n"
        "import stiffbayes as sb, numpy as np\n"
        "r = sb.load_robot('ur5')\n"  # the cache configured (its atomic put installed): then every write fails
        "def put(self, key, value):\n"
        "    raise OSError(errno.ENOSPC, 'No space left on device')\n"
        "lru_cache.LRUCache.put = put\n"
        "a = sb.fk(r, np.zeros(6)); b = sb.jacobian_base(r, np.zeros((3, 6))); c = sb.joint_frames(r, np.zeros(6))\n"
        "print(float(a[0, 3]), b.shape)\n"
    )
    p = _py(code, _env(STIFFBAYES_CACHE_DIR=tmp_path / "c"))
    assert p.returncode == 0, p.stderr
    assert p.stdout.split()[0] == "-0.81725"
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, p.stderr
    assert lines[0].startswith("stiffbayes: warning: the compilation cache could not be written")
    assert "No space left" in lines[0]


def test_cache_entries_are_written_atomically(tmp_path):
    """An entry appears whole or not at all: a write that fails before its rename leaves
    neither the entry nor its temporary file (a reader never sees a half-written executable)."""
    code = (
        "import os, pathlib\n"
        "import stiffbayes as sb\n"
        "sb.load_robot('ur5')\n"
        "import jax\n"
        "from jax._src import lru_cache\n"
        "assert getattr(lru_cache.LRUCache.put, '_stiffbayes', False)\n"
        "c = lru_cache.LRUCache(jax.config.jax_compilation_cache_dir, max_size=-1)\n"
        "c.put('k1', b'x' * 1000)\n"
        "real = os.replace\n"
        "def broken(a, b): raise OSError('killed before the rename')\n"
        "os.replace = broken\n"
        "try:\n"
        "    c.put('k2', b'y' * 1000)\n"
        "except OSError:\n"
        "    pass\n"
        "os.replace = real\n"
        "d = pathlib.Path(jax.config.jax_compilation_cache_dir)\n"
        "print(sorted(p.name for p in d.iterdir() if p.name.startswith(('k1', 'k2', '.k'))), c.get('k1') == b'x' * 1000)\n"
    )
    p = _py(code, _env(STIFFBAYES_CACHE_DIR=tmp_path / "c"))
    assert p.returncode == 0, p.stderr
    assert p.stdout.split("]")[0] + "]" == "['k1-cache']" and p.stdout.strip().endswith("True"), p.stdout


def test_cache_info_and_clear(tmp_path):
    env = _env(STIFFBAYES_CACHE_DIR=tmp_path / "c")
    p = _py("import stiffbayes as sb, numpy as np\nsb.fk(sb.load_robot('ur5'), np.zeros(6))", env)
    assert p.returncode == 0, p.stderr
    info = json.loads(subprocess.run([EXE, "cache", "info", "--json"], env=env, capture_output=True, text=True).stdout)
    assert info["enabled"] and info["root"] == str(tmp_path / "c") and info["entries"] > 0
    assert info["folders"][0]["folder"] == info["current"]
    human = subprocess.run([EXE, "cache", "info"], env=env, capture_output=True, text=True).stdout
    assert "compilation cache: on" in human and info["current"] in human
    p = subprocess.run([EXE, "cache", "clear"], env=env, capture_output=True, text=True)
    assert p.returncode == 0 and "cleared" in p.stdout
    info = json.loads(subprocess.run([EXE, "cache", "info", "--json"], env=env, capture_output=True, text=True).stdout)
    assert info["entries"] == 0
    off = _env(STIFFBAYES_CACHE_DIR=tmp_path / "c", STIFFBAYES_CACHE="0")
    p = _py("import stiffbayes as sb, numpy as np\nsb.fk(sb.load_robot('ur5'), np.zeros(6))", off)
    assert p.returncode == 0
    info = json.loads(subprocess.run([EXE, "cache", "info", "--json"], env=off, capture_output=True, text=True).stdout)
    assert not info["enabled"] and info["entries"] == 0


def test_memo_is_keyed_by_content_and_survives_a_damaged_file(monkeypatch, tmp_path):
    """_traces.memo: the same facts are computed once, a changed argument is a new key, a damaged file is recomputed."""
    from stiffbayes import _traces

    monkeypatch.setenv("STIFFBAYES_CACHE_DIR", str(tmp_path / "c"))
    monkeypatch.delenv("STIFFBAYES_CACHE", raising=False)
    monkeypatch.setattr(_traces, "_memory", {})
    calls = []

    def fn(a, b):
        calls.append(1)
        return [float(np.sum(a)), int(b)]

    assert _traces.memo("t", fn, np.arange(3.0), np.int64(2)) == [3.0, 2]
    assert _traces.memo("t", fn, np.arange(3.0), np.int64(2)) == [3.0, 2] and len(calls) == 1
    assert _traces.memo("t", fn, np.arange(4.0), np.int64(2)) == [6.0, 2] and len(calls) == 2  # other content
    files = list((tmp_path / "c").rglob("memo/t-*.json"))
    assert len(files) == 2
    monkeypatch.setattr(_traces, "_memory", {})  # a new process: read from disk
    assert _traces.memo("t", fn, np.arange(3.0), np.int64(2)) == [3.0, 2] and len(calls) == 2
    for f in files:
        f.write_text("{not json")
    monkeypatch.setattr(_traces, "_memory", {})
    assert _traces.memo("t", fn, np.arange(3.0), np.int64(2)) == [3.0, 2] and len(calls) == 3  # recomputed
    monkeypatch.setenv("STIFFBAYES_CACHE", "0")
    monkeypatch.setattr(_traces, "_memory", {})
    assert _traces.memo("t", fn, np.arange(5.0), np.int64(1)) == [10.0, 1] and len(calls) == 4
    assert len(list((tmp_path / "c").rglob("memo/t-*.json"))) == 2  # nothing written with the cache off

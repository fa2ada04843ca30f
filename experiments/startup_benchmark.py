"""Startup benchmark: what a user waits for, with an empty compilation cache and a warm one.

Runs the real command line as subprocesses, in one run, first with an empty cache
(``STIFFBAYES_CACHE_DIR`` = a fresh temporary folder) and then again with the folder
the first pass filled (warm):

- ``stiffbayes --help``
- ``stiffbayes fit data.csv --method nuts`` (60 readings: 20 point-tracker experiments,
  4 chains x (1000 warm-up + 1000 draws))
- ``stiffbayes fit data.csv --method laplace``
- ``stiffbayes design post.nc --rig examples/rig_sim.toml --n-candidates 1024``
- ``stiffbayes demo --seed 0``

and, for reference, the same commands with the cache off (``STIFFBAYES_CACHE=0``) when
``--with-off`` is given. Warm commands run ``--repeat`` times (default 3) and report the
median (all runs are in the JSON). ``demo-empty`` is the demo alone on a cache folder of
its own, empty: the cold demo a new user meets (the pass's "cold" demo runs after the
cold fit and design, which share executables with it); the cold-demo target is judged on it. The table (``simulate``) is made once before timing.
Targets (issue 11, 2-core CPU): warm fit nuts <= 3 s, warm design <= 2 s, warm demo
<= 25 s, cold demo <= 60 s, ``--help`` <= 1 s.

Run: ``.venv/bin/python experiments/startup_benchmark.py`` -> prints a table and writes
``experiments/results/startup_benchmark.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
EXE = str(Path(sys.executable).with_name("stiffbayes"))
TARGETS = {"help": ("warm", 1.0), "fit-nuts": ("warm", 3.0), "design": ("warm", 2.0), "demo": ("warm", 25.0),
           "demo-empty": ("cold", 60.0)}


def _run(args, env, cwd) -> tuple[float, str]:
    t0 = time.perf_counter()
    p = subprocess.run([EXE, *args], env=env, cwd=cwd, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"startup_benchmark: {' '.join(args)} failed ({p.returncode}): {p.stderr.strip()[-400:]}")
    return dt, p.stdout


def _entries(cache: Path) -> int:
    return sum(1 for f in cache.rglob("*") if f.is_file()) if cache.exists() else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--with-off", action="store_true", help="also time every command with STIFFBAYES_CACHE=0")
    ap.add_argument("--repeat", type=int, default=3, help="warm runs of each command (the median is reported)")
    ap.add_argument("--out", default=str(RESULTS / "startup_benchmark.json"))
    args = ap.parse_args(argv)
    load_start = os.getloadavg()
    work = Path(tempfile.mkdtemp(prefix="sb-startup-"))
    cache = work / "cache"
    env = dict(os.environ, STIFFBAYES_CACHE_DIR=str(cache), PYTHONUNBUFFERED="1")
    env.pop("STIFFBAYES_CACHE", None)
    off = dict(env, STIFFBAYES_CACHE="0")
    # the table: made once, with the cache off (its compilations would warm the cache)
    _run(["simulate", "ur5", "--stiffness", "1.2e5,0.8e5,4e4,1.5e4,0.9e4,1.1e4", "--sensor", "point", "--sigma", "2e-5",
          "--design", "random", "--n", "20", "--seed", "1", "--out", str(work / "data.csv")], off, work)
    rig = str(ROOT / "examples" / "rig_sim.toml")
    commands = {
        "help": ["--help"],
        "fit-nuts": ["fit", str(work / "data.csv"), "--method", "nuts", "--out", str(work / "post.nc"), "--no-progress"],
        "fit-laplace": ["fit", str(work / "data.csv"), "--method", "laplace", "--out", str(work / "post_laplace.nc")],
        "design": ["design", str(work / "post.nc"), "--rig", rig, "--n-candidates", "1024"],
        "demo": ["demo", "--seed", "0", "--out", str(work / "demo")],
    }
    rows = {}
    for phase, e in (("cold", env), ("warm", env)) + ((("off", off),) if args.with_off else ()):
        for name, cmd in commands.items():
            before = _entries(cache)
            times = [_run(cmd, e, work)[0] for _ in range(1 if phase == "cold" else max(1, args.repeat))]
            dt = float(sorted(times)[len(times) // 2])
            rows.setdefault(name, {})[phase] = round(dt, 2)
            if len(times) > 1:
                rows[name][f"{phase}_runs"] = [round(t, 2) for t in times]
            if phase != "off":
                rows[name][f"{phase}_new_cache_files"] = _entries(cache) - before
            print(f"{phase:5s} {name:12s} {dt:7.2f} s" + (f"  (runs {', '.join(f'{t:.2f}' for t in times)})" if len(times) > 1 else ""),
                  flush=True)
    empty = work / "cache-empty"
    dt, _ = _run(commands["demo"][:-1] + [str(work / "demo-empty")], dict(env, STIFFBAYES_CACHE_DIR=str(empty)), work)
    rows["demo-empty"] = {"cold": round(dt, 2), "cold_new_cache_files": _entries(empty)}
    print(f"cold  {'demo-empty':12s} {dt:7.2f} s  ({_entries(empty)} cache files)", flush=True)
    checks = {}
    for key, (phase, limit) in TARGETS.items():
        name = key
        value = rows[name][phase]
        checks[key] = {"phase": phase, "seconds": value, "target_s": limit, "met": bool(value <= limit)}
    print()
    print(f"{'command':12s} {'cold [s]':>9s} {'warm [s]':>9s}" + (f" {'off [s]':>9s}" if args.with_off else ""))
    for name, r in rows.items():
        print(f"{name:12s} {r['cold']:9.2f} {r.get('warm', float('nan')):9.2f}" + (f" {r.get('off', float('nan')):9.2f}" if args.with_off else ""))
    print()
    for key, c in checks.items():
        print(f"target {key:10s} {c['seconds']:6.2f} s <= {c['target_s']:5.1f} s : {'met' if c['met'] else 'MISSED'}")
    out = {
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "load_avg_start": load_start, "load_avg": os.getloadavg()},
        "cache_files": _entries(cache),
        "cache_bytes": sum(f.stat().st_size for f in cache.rglob("*") if f.is_file()),
        "seconds": rows,
        "targets": checks,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

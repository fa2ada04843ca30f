"""Speed of `next_experiment`: 10^4 candidate poses x all load cases x 64 draws.

Target (issue 5): <= 1 s on the 2-core CPU after compilation. Measures, after one
warm-up call of each (compilation excluded), the median over repeats of

- ``next_experiment``          candidates drawn + envelope-filtered, scored, best 4 refined
- ``next_experiment_norefine`` the same without gradient refinement
- ``next_experiment_pool``     candidates given (a campaign's fixed pool), with refinement
- ``score_<criterion>``        the batched criterion alone (C x L x S evaluations)
- ``candidate_poses``          drawing 10^4 safe poses (``safety.pose_ok`` filter)

with wall-clock and process CPU time, the machine's load average (the CPU is shared:
wall time under load overstates the idle figure; CPU time / cores is a lower bound),
and writes ``experiments/results/design_scoring_benchmark.json``.

Run:  .venv/bin/python experiments/design_scoring_benchmark.py [--repeats 5] [--candidates 10000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import jax
import numpy as np

import stiffbayes
from stiffbayes.campaign.rig import load_rig
from stiffbayes.design import proposals as D

ROOT = Path(__file__).resolve().parents[1]


def _time(fn, repeats: int) -> dict:
    fn(0)  # warm-up: compilation
    walls, cpus = [], []
    for r in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn(r + 1)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return {"wall_s_median": statistics.median(walls), "wall_s_min": min(walls), "cpu_s_median": statistics.median(cpus), "wall_s": walls, "cpu_s": cpus}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--candidates", type=int, default=10_000)
    ap.add_argument("--draws", type=int, default=64)
    ap.add_argument("--rig", default=str(ROOT / "examples" / "rig_sim.toml"))
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results" / "design_scoring_benchmark.json"))
    args = ap.parse_args()

    rig = load_rig(args.rig)
    robot = rig.robot
    rng = np.random.default_rng(0)
    # a posterior-like cloud of log-k draws: 4000 draws, sd 0.3 around the nominal stiffness
    draws = np.log(np.asarray(robot.nominal_stiffness)) + 0.3 * rng.standard_normal((4000, robot.n_joints))
    cov = D.posterior_covariance(draws)
    sub = draws[: args.draws]
    c = args.candidates
    pool = D.candidate_poses(robot, rig.envelope, c, seed=123)
    loads = list(rig.loads)
    load_before = os.getloadavg()

    results = {}
    results["next_experiment"] = _time(lambda s: D.next_experiment(draws, rig, n_candidates=c, n_draws=args.draws, seed=s), args.repeats)
    results["next_experiment_norefine"] = _time(lambda s: D.next_experiment(draws, rig, n_candidates=c, n_draws=args.draws, seed=s, refine=False), args.repeats)
    results["next_experiment_pool"] = _time(lambda s: D.next_experiment(draws, rig, candidates=pool, n_draws=args.draws, seed=s), args.repeats)
    for kind in ("A", "D", "worst"):
        results[f"score_{kind}"] = _time(lambda s, k=kind: D._linear(k, sub, robot, rig.sensors, pool, loads, cov, 128), args.repeats)
    results["candidate_poses"] = _time(lambda s: D.candidate_poses(robot, rig.envelope, c, seed=1000 + s), args.repeats)

    m_rows = sum(s.n_components for s in rig.sensors.values())
    doc = {
        "benchmark": "next_experiment over candidates x load cases x draws (after compilation)",
        "target_s": 1.0,
        "n_candidates": c,
        "n_loads": rig.n_loads,
        "n_draws": args.draws,
        "n_rows_M": m_rows,
        "evaluations": c * rig.n_loads * args.draws,
        "criterion": "A",
        "rig": str(Path(args.rig).relative_to(ROOT)) if Path(args.rig).is_relative_to(ROOT) else args.rig,
        "results": results,
        "machine": {
            "cpu_count": os.cpu_count(),
            "loadavg_before": load_before,
            "loadavg_after": os.getloadavg(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "jax": jax.__version__,
            "stiffbayes": stiffbayes.__version__,
        },
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2))
    print(f"{c} candidates x {rig.n_loads} loads x {args.draws} draws = {doc['evaluations']:.3g} evaluations (M = {m_rows} rows)")
    print(f"load average {load_before[0]:.1f} -> {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (shared machine: wall time overstates the idle figure)")
    for name, r in results.items():
        print(f"  {name:26s} wall median {r['wall_s_median']:.3f} s (min {r['wall_s_min']:.3f})  cpu {r['cpu_s_median']:.3f} s")
    verdict = "meets" if results["next_experiment"]["wall_s_median"] <= 1.0 else "misses"
    print(f"next_experiment {verdict} the 1 s target here; wrote {out}")


if __name__ == "__main__":
    main()

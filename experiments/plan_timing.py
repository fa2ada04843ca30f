"""Time the planning step: ``next_experiment(..., plan=True)`` on 1024 candidate poses × 6 loads, 64 draws.

The rig is ``examples/rig_sim.toml`` (a UR5 with a laser tracker and six load cases).
Each call builds the pool's design matrices, averages the information over 64 posterior
draws, solves the optimal approximate design (column generation + Clarabel, certified
by its duality gap) and returns the plan. Timed after one warm-up call (compilation
excluded), for a prior-wide posterior (sd 0.5 on log k, the first step) and a narrow
one (sd 0.08, mid-campaign), with each next-experiment rule
(:data:`stiffbayes.design.optimal.PLAN_PICK`: "exact" rounds the measure to an exact
design first, "weight" takes the largest weight). Target: ≤ 2 s on the 2-core CPU.

    python experiments/plan_timing.py      # writes experiments/results/plan_timing.json
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

import stiffbayes  # noqa: F401  (float64)
from stiffbayes.campaign.rig import load_rig
from stiffbayes.campaign.routes import candidate_pool, home_pose
from stiffbayes.design import optimal
from stiffbayes.design.proposals import next_experiment

ROOT = Path(__file__).resolve().parent.parent


def main(repeats: int = 5) -> int:
    rig = load_rig(ROOT / "examples" / "rig_sim.toml")
    pool = candidate_pool(rig.robot, rig.envelope, home_pose(rig.robot, rig.envelope), 1024, seed=0)
    lk = np.log(np.asarray(rig.robot.nominal_stiffness))
    rng = np.random.default_rng(0)
    out = {"benchmark": "plan_timing", "rig": rig.name, "n_candidates": int(pool.shape[0]), "n_loads": rig.n_loads, "n_draws": 64,
           "target_s": 2.0, "machine": {"python": sys.version.split()[0], "platform": platform.platform(), "cpus": os.cpu_count(),
                                         "loadavg_start": list(os.getloadavg())}, "cases": {}}
    for name, sd in (("prior_sd_0.5", 0.5), ("posterior_sd_0.08", 0.08)):
        draws = lk + sd * rng.standard_normal((1000, lk.size))
        for pick in ("exact", "weight"):
            optimal.PLAN_PICK = pick
            next_experiment(draws, rig, candidates=pool, plan=True, refine=False, n_draws=64)  # warm-up (compilation)
            walls, props = [], []
            for r in range(repeats):
                t0 = time.perf_counter()
                props.append(next_experiment(draws, rig, candidates=pool, plan=True, refine=False, n_draws=64, seed=r))
                walls.append(time.perf_counter() - t0)
            p = props[-1]
            key = name if pick == "exact" else f"{name}_pick_weight"
            out["cases"][key] = {"pick": pick, "wall_s": walls, "median_wall_s": float(np.median(walls)), "n_remaining": p.plan_n_remaining,
                                 "duality_gap": p.plan_gap, "support": len(p.plan_weights), "loadavg": list(os.getloadavg())}
            print(f"{name} pick={pick}: median {np.median(walls):.2f} s (min {min(walls):.2f}, max {max(walls):.2f}); plan N* = "
                  f"{p.plan_n_remaining:.2f}, gap {p.plan_gap:.1e}, {len(p.plan_weights)} support points", flush=True)
    optimal.PLAN_PICK = "exact"
    out["machine"]["loadavg_end"] = list(os.getloadavg())
    out["within_target"] = all(c["median_wall_s"] <= 2.0 for c in out["cases"].values())
    path = ROOT / "experiments" / "results" / "plan_timing.json"
    path.write_text(json.dumps(out, indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

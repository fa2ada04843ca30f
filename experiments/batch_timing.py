"""Timing of one load-batch proposal: a batch of 8 poses from 1024 candidates x the rig's loads, 64 draws.

Target (issue 14): <= 2 s on the 2-core CPU. The machine is shared (up to 8 sessions on
2 cores): the load average is recorded beside the figures; the median of ``--repeats``
warm calls is the figure (the first call, which compiles, is reported apart).

    python experiments/batch_timing.py --repeats 5

Writes ``experiments/results/batch_timing.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

import stiffbayes  # noqa: F401
from stiffbayes.campaign.config import demo_config
from stiffbayes.campaign.routes import candidate_pool, home_pose
from stiffbayes.design.batches import propose_batch

RESULTS = Path(__file__).resolve().parent / "results"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--n-candidates", type=int, default=1024)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--n-draws", type=int, default=64)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    rig = demo_config(0).rig
    home = home_pose(rig.robot, rig.envelope, None)
    pool = candidate_pool(rig.robot, rig.envelope, home, args.n_candidates, seed=0)
    rng = np.random.default_rng(0)
    # a posterior after a few experiments: the prior's draws (the widest case for the route check is the same)
    draws = rng.normal(np.log(np.asarray(rig.robot.nominal_stiffness)), 0.5, (1000, rig.robot.n_joints))
    doc = {"benchmark": "batch_timing", "n_candidates": args.n_candidates, "n_loads": rig.n_loads, "batch_size": args.batch_size,
           "n_draws": args.n_draws, "target_s": 2.0, "rules": {}}
    load0 = list(os.getloadavg())
    for rule, criterion in (("greedy", "A"), ("greedy", "worst_rel"), ("plan", "worst_rel")):
        times, sizes = [], []
        for i in range(args.repeats + 1):
            t0 = time.perf_counter()
            b = propose_batch(draws, rig, pool, q_start=home, batch_size=args.batch_size, n_draws=args.n_draws, seed=i, criterion=criterion,
                              rule=rule)
            times.append(time.perf_counter() - t0)
            sizes.append(b.size)
        key = f"{rule}-{criterion}"
        doc["rules"][key] = {"first_s": times[0], "median_warm_s": float(np.median(times[1:])), "warm_s": times[1:], "batch_sizes": sizes,
                             "within_target": bool(np.median(times[1:]) <= 2.0)}
        print(f"{key:18s}: first call {times[0]:.2f} s (compiles), warm median {np.median(times[1:]):.2f} s over {args.repeats} "
              f"(batch sizes {sizes}); load average {os.getloadavg()[0]:.2f}", flush=True)
    doc["machine"] = {"python": sys.version.split()[0], "platform": platform.platform(), "cpus": os.cpu_count(), "loadavg_before": load0,
                      "loadavg_after": list(os.getloadavg()), "note": "shared machine: 2 cores, up to 8 concurrent sessions"}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "batch_timing.json").write_text(json.dumps(doc, indent=1))
    print(f"wrote {args.out / 'batch_timing.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

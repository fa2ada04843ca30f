"""Refinement check: ``design.refine`` against SciPy's bounded L-BFGS-B on the same objective.

For several pools of random safe candidates (the simulated rig of ``examples/rig_sim.toml``,
draws of a posterior fitted to the startup benchmark's table) and each linear criterion,
the best ``--top`` (pose, load) pairs are refined twice, inside the same box
[max(lower + margin, q0 − 0.3), min(upper − margin, q0 + 0.3)]:

- by :func:`stiffbayes.design.refine.refine_candidates` (Adam on central differences, 40 steps);
- by ``scipy.optimize.minimize(method="L-BFGS-B")`` with numerical gradients on the criterion
  of one candidate (:func:`stiffbayes.design.criteria._linear`), an independent optimiser.

It prints, per pool and criterion, the score before, after ours and after SciPy's (each
refined pose re-scored by the criterion, the envelope's verdict ignored: this compares the
optimisers), and writes ``experiments/results/refine_check.json``. Ours should reach
SciPy's score to a fraction of a per cent of the gain.

    .venv/bin/python experiments/refine_check.py [--pools 3] [--top 8]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"


def _posterior(work: Path) -> Path:
    exe = [sys.executable, "-m", "stiffbayes"]
    subprocess.run(exe + ["simulate", "ur5", "--stiffness", "1.2e5,0.8e5,4e4,1.5e4,0.9e4,1.1e4", "--sensor", "point", "--sigma", "2e-5",
                          "--design", "random", "--n", "20", "--seed", "1", "--out", str(work / "data.csv")], check=True, capture_output=True)
    subprocess.run(exe + ["fit", str(work / "data.csv"), "--method", "nuts", "--out", str(work / "post.nc"), "--no-progress"],
                   check=True, capture_output=True)
    return work / "post.nc"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pools", type=int, default=3)
    ap.add_argument("--top", type=int, default=8)
    ap.add_argument("--candidates", type=int, default=256)
    ap.add_argument("--out", default=str(RESULTS / "refine_check.json"))
    args = ap.parse_args(argv)
    from scipy.optimize import minimize

    from stiffbayes.campaign.rig import load_rig
    from stiffbayes.design import criteria as C
    from stiffbayes.design import refine as R
    from stiffbayes.design.proposals import candidate_poses
    from stiffbayes.design.refine import refine_candidates
    from stiffbayes.inference.draws_file import read_log_k_draws

    rig = load_rig(ROOT / "examples" / "rig_sim.toml")
    with tempfile.TemporaryDirectory() as tmp:
        draws = read_log_k_draws(_posterior(Path(tmp)))
    sub = draws[np.random.default_rng(0).choice(draws.shape[0], 64, replace=False)]
    cov = np.cov(sub.T)
    loads = list(rig.loads)
    rows = []
    for pool in range(args.pools):
        q = candidate_poses(rig.robot, rig.envelope, args.candidates, seed=pool)
        for kind in ("A", "D"):
            s0 = C._linear(kind, sub, rig.robot, rig.sensors, q, loads, cov, args.candidates)
            tc, tl = np.unravel_index(np.argsort(-s0, axis=None)[: args.top], s0.shape)

            def score(qi, li):
                return float(C._linear(kind, sub, rig.robot, rig.sensors, np.asarray(qi)[None], [loads[li]], cov, 1)[0, 0])

            t = time.perf_counter()
            ours, _ = refine_candidates(kind, sub, rig.robot, rig.sensors, q[tc], loads, tl, rig.envelope, cov=cov)
            t_ours = time.perf_counter() - t
            # refine_candidates puts back the starting pose where the refined one leaves the
            # envelope; compare the optimisers on every candidate: re-run without that filter
            d, sens, _, q0, force, offset, cc = C._prepare(sub, rig.robot, rig.sensors, q[tc], loads, cov)
            ctx = C._context(kind, d, cc)
            lo, hi = R._refine_box(rig.robot, rig.envelope, q0)
            raw = np.asarray(R._refine_program(kind, 40)(rig.robot, sens, force, offset, ctx, q0, tl.astype(np.int32), lo, hi))
            t = time.perf_counter()
            ref = []
            for i in range(len(tc)):
                res = minimize(lambda x, li=int(tl[i]): -score(x, li), q0[i], method="L-BFGS-B", bounds=list(zip(lo[i], hi[i])),
                               options={"maxiter": 60})
                ref.append(res.x)
            t_scipy = time.perf_counter() - t
            before = s0[tc, tl]
            s_ours = np.array([score(raw[i], int(tl[i])) for i in range(len(tc))])
            s_scipy = np.array([score(ref[i], int(tl[i])) for i in range(len(tc))])
            gain_ours, gain_scipy = s_ours - before, s_scipy - before
            row = {"pool": pool, "criterion": kind, "best_before": float(before.max()), "best_ours": float(s_ours.max()),
                   "best_scipy": float(s_scipy.max()), "mean_gain_ours": float(gain_ours.mean()), "mean_gain_scipy": float(gain_scipy.mean()),
                   "ours_at_least_scipy": int(np.sum(s_ours >= s_scipy - 1e-9 * np.abs(s_scipy))), "n": int(len(tc)),
                   "kept_by_envelope": int(np.sum(np.any(ours != q[tc], axis=1))), "seconds_ours": t_ours, "seconds_scipy": t_scipy}
            rows.append(row)
            print(f"pool {pool} {kind}: best {row['best_before']:.6g} -> ours {row['best_ours']:.6g}, scipy {row['best_scipy']:.6g}; "
                  f"mean gain ours {row['mean_gain_ours']:.4g} scipy {row['mean_gain_scipy']:.4g}; "
                  f"ours >= scipy on {row['ours_at_least_scipy']}/{row['n']}", flush=True)
    ratio = [r["mean_gain_ours"] / r["mean_gain_scipy"] for r in rows if r["mean_gain_scipy"] > 0]
    summary = {"rows": rows, "mean_gain_ratio_ours_over_scipy": float(np.mean(ratio)) if ratio else None,
               "min_gain_ratio": float(np.min(ratio)) if ratio else None}
    print(f"gain ours / scipy: mean {summary['mean_gain_ratio_ours_over_scipy']:.3f}, min {summary['min_gain_ratio']:.3f}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

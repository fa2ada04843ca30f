"""The plan strategy against the information limit (issue 17), without the full design benchmark.

Per replicate r (the design benchmark's seeding: truth log k ~ N(log k_nominal, 0.5²)
from ``SeedSequence([seed, r])``, candidate pool seeded r, simulator seeded 1000 + r):

- the **limit** N*: the optimal *approximate* design over the pool × the rig's loads at
  the true k with the campaign's prior (:func:`stiffbayes.design.optimal.design_limit`),
  a lower bound on any design's count, relaxed to real numbers of experiments;
- the **exact limit**: the fewest *integer* experiments found that meet every joint's
  width at the true k (:func:`stiffbayes.design.optimal.exact_design`, rounding + repair
  + exchanges + two-for-one; an upper bound on the integer optimum, ⌈N*⌉ a lower one);
- campaigns with the ``plan`` strategy (the real loop, Laplace updates, as in
  experiments/design_benchmark.py), for each next-experiment rule ``--picks``
  (:data:`stiffbayes.design.optimal.PLAN_PICK`: "exact", "weight" = the earlier rule).

Prints, per pick, the median experiments to ±10 %, the median of n / N* and of
n / exact limit, and the coverage of the final 95 % intervals; writes
``experiments/results/plan_limit.json``. The replicates run through
experiments/_replicates.py (``--workers``, ``--serial``, ``--scheduler``).

    python experiments/plan_limit.py --replicates 20 --picks exact,weight [--rig demo|path.toml]
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

if str(Path(__file__).resolve().parent) not in sys.path:  # _replicates.py lies beside this script
    sys.path.insert(0, str(Path(__file__).resolve().parent))
import _replicates  # noqa: E402

_replicates.pin_threads()

import numpy as np  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def _rig(spec: str):
    from stiffbayes.campaign import loop as C
    from stiffbayes.campaign.rig import load_rig, rig_from_dict

    return rig_from_dict(C.DEMO_RIG, where="demo rig") if spec == "demo" else load_rig(spec)


def _truth(prior, seed: int, rep: int) -> np.ndarray:
    rng = np.random.default_rng(np.random.SeedSequence([seed, rep]))
    return rng.normal(np.asarray(prior.log_k_mean), np.asarray(prior.log_k_sd))


def limits(rig_spec: str, prior_sd: float, target: float, n_candidates: int, seed: int, rep: int) -> dict:
    """N* and the exact limit of replicate ``rep`` at its true k."""
    from stiffbayes.campaign.routes import candidate_pool, home_pose
    from stiffbayes.design import optimal as O
    from stiffbayes.design.proposals import unexcitable_joints
    from stiffbayes.inference.priors import Prior

    rig = _rig(rig_spec)
    prior = Prior(np.log(np.asarray(rig.robot.nominal_stiffness)), prior_sd)
    lk = _truth(prior, seed, rep)
    pool = candidate_pool(rig.robot, rig.envelope, home_pose(rig.robot, rig.envelope, None), n_candidates, seed=rep)
    joints = [j for j in range(rig.robot.n_joints) if j not in unexcitable_joints(rig)]
    t0 = time.perf_counter()
    f = O.information_matrices(O._pool_matrices(rig, pool), lk)
    p = np.diag(1.0 / np.broadcast_to(np.asarray(prior.log_k_sd, dtype=np.float64), (rig.robot.n_joints,)) ** 2)
    s = O.target_log_sd(target, 0.95)
    d = O.optimal_design(f, p, s, joints=joints)
    counts = O.exact_design(f, p, s, joints=joints, design=d, pairs=True)
    return {"replicate": rep, "limit": d.n_experiments, "limit_gap": d.gap, "exact_limit": int(counts.sum()),
            "exact_support": int(np.count_nonzero(counts)), "approx_support": int(d.support.size), "wall_s": time.perf_counter() - t0}


def campaign(rig_spec: str, prior_sd: float, target: float, n_candidates: int, seed: int, max_experiments: int, pick: str, rep: int,
             log: str | None = None) -> dict:
    """One plan campaign of replicate ``rep`` with next-experiment rule ``pick``."""
    from stiffbayes.campaign import loop as C
    from stiffbayes.design import optimal as O
    from stiffbayes.inference.priors import Prior

    O.PLAN_PICK = pick  # the rule under test (a module setting of this worker process)
    rig = _rig(rig_spec)
    prior = Prior(np.log(np.asarray(rig.robot.nominal_stiffness)), prior_sd)
    lk = _truth(prior, seed, rep)
    settings = C.CampaignSettings(target=target, max_experiments=max_experiments, seed=rep, n_candidates=n_candidates,
                                  laplace_draws=1000, refine=False, final_method="laplace", strategy="plan")
    cfg = C.CampaignConfig(rig=rig, settings=settings, prior=prior, simulation={"k_true": np.exp(lk).tolist(), "seed": int(1000 + rep)},
                           source="plan_limit")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        res = C.run_campaign(cfg, Path(d) / "plan.db", progress=False)
    fs = res.summary()
    k = np.exp(lk)
    row = {"replicate": rep, "pick": pick, "experiments_to_target": res.experiments_to_target(), "n_experiments": res.n_experiments,
           "covered": [bool(fs["ci_low"].iloc[j] <= k[j] <= fs["ci_high"].iloc[j]) for j in res.identifiable],
           "wall_s": time.perf_counter() - t0}
    if log:
        with open(log, "a") as fh:
            fh.write(json.dumps(row) + "\n")
    return row


def _task(args, picks, i):
    rep, which = divmod(i, len(picks) + 1)
    rep += args.rep_start
    if which == 0:
        return ("limit", limits(args.rig, args.prior_sd, args.target, args.n_candidates, args.seed, rep))
    return ("run", campaign(args.rig, args.prior_sd, args.target, args.n_candidates, args.seed, args.max_experiments, picks[which - 1], rep,
                            log=args.log))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--replicates", type=int, default=20)
    ap.add_argument("--rep-start", type=int, default=0)
    ap.add_argument("--picks", default="exact,weight")
    ap.add_argument("--rig", default="demo")
    ap.add_argument("--prior-sd", type=float, default=0.5)
    ap.add_argument("--target", type=float, default=0.10)
    ap.add_argument("--n-candidates", type=int, default=1024)
    ap.add_argument("--max-experiments", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--log", default=None, help="append each campaign's row to this JSON-lines file as it finishes")
    ap.add_argument("--out", type=Path, default=RESULTS / "plan_limit.json")
    _replicates.add_arguments(ap)
    args = ap.parse_args(argv)
    picks = [p.strip() for p in args.picks.split(",") if p.strip()]
    t0 = time.perf_counter()
    opts = _replicates.options(args)
    out = _replicates.map_replicates(functools.partial(_task, args, picks), range(args.replicates * (len(picks) + 1)),
                                     progress="plan_limit", **opts)
    lim = {r["replicate"]: r for kind, r in out if kind == "limit"}
    runs = [r for kind, r in out if kind == "run"]
    from scipy.stats import binom

    summary = {}
    for pick in picks:
        rs = [r for r in runs if r["pick"] == pick]
        n = np.array([math.inf if r["experiments_to_target"] is None else r["experiments_to_target"] for r in rs], float)
        ratio = np.array([n_i / lim[r["replicate"]]["limit"] for n_i, r in zip(n, rs)])
        ratio_exact = np.array([n_i / lim[r["replicate"]]["exact_limit"] for n_i, r in zip(n, rs)])
        cov = [c for r in rs for c in r["covered"]]
        band = [float(binom.ppf(0.025, len(cov), 0.95) / len(cov)), float(binom.ppf(0.975, len(cov), 0.95) / len(cov))]
        summary[pick] = {"replicates": len(rs), "median_experiments_to_target": float(np.median(n)), "median_ratio_to_limit": float(np.median(ratio)),
                         "median_ratio_to_exact_limit": float(np.median(ratio_exact)), "coverage": float(np.mean(cov)), "coverage_band_95": band,
                         "median_wall_s": float(np.median([r["wall_s"] for r in rs]))}
    lv = np.array([v["limit"] for v in lim.values()])
    ev = np.array([v["exact_limit"] for v in lim.values()])
    doc = {"benchmark": "plan_limit", "settings": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
           "replicates_ran": _replicates.describe(opts), "median_limit": float(np.median(lv)), "median_exact_limit": float(np.median(ev)),
           "median_exact_over_limit": float(np.median(ev / lv)), "summary": summary, "limits": list(lim.values()), "runs": runs,
           "loadavg_end": list(os.getloadavg()), "wall_s": time.perf_counter() - t0}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1))
    print(f"{args.rig}: limit N* median {np.median(lv):.2f}; exact limit median {np.median(ev):.1f} "
          f"(median exact / N* = {np.median(ev / lv):.2f})")
    for pick, sm in summary.items():
        print(f"plan pick={pick:7s} median n {sm['median_experiments_to_target']:.1f}, n/N* {sm['median_ratio_to_limit']:.2f}, "
              f"n/exact {sm['median_ratio_to_exact_limit']:.2f}, coverage {sm['coverage']:.3f} (band {sm['coverage_band_95'][0]:.3f}-"
              f"{sm['coverage_band_95'][1]:.3f}), campaign {sm['median_wall_s']:.0f} s")
    print(f"wrote {args.out} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

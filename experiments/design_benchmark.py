"""Design benchmark: how many experiments each strategy needs to reach ±10 % on every joint.

Replicate simulated campaigns (``stiffbayes.campaign.loop.run_campaign``, the real loop with
its store, safety layer and simulated robot) per strategy:

- ``adaptive-A``, ``adaptive-D``: :func:`stiffbayes.design.proposals.next_experiment` with
  criterion A (expected reduction of Σ Var(log k)) or D (linearised EIG) on the
  current Laplace posterior;
- ``random``: a uniformly random candidate pose and load;
- ``offline``: the classical batch D-optimal design at the prior mean (greedy + exchange);
- ``thesis``: the thesis's protocol (seed 000 §5.2: θ1 = 0, wrist at 45°, dexterity
  zones, one hanging mass) with the rig's closest load;
- ``oracle``: greedy criterion A linearised at the *true* stiffness (a reference the
  adaptive design cannot beat by much);
- ``adaptive-worst_rel``: the greedy step with the stopping rule's own criterion
  (smooth worst relative width, :func:`stiffbayes.design.criteria.criterion_worst_rel`);
- ``plan``: after every reading the optimal approximate design of the experiments still
  needed under the current posterior (:mod:`stiffbayes.design.optimal`), its
  largest-weight candidate measured next;
- ``batched-plan``, ``batched-A``, ``batched-worst_rel``: load batches
  (:mod:`stiffbayes.campaign.batch_plan`): the load hung once per batch of up to
  ``--batch-size`` poses, visited along a nearest-neighbour + 2-opt tour in moveJ time;
  the batch is the optimal approximate design's support under the load with the most
  planned experiments per second (``plan``), or poses chosen greedily for the criterion
  per second of the rig's cost model (``A``, ``worst_rel``).

Wall time: every campaign runs on clocked backends (:mod:`stiffbayes.campaign.sim_clock`):
each motion, settle, reading and load change advances a simulated clock by the rig's cost
model (:mod:`stiffbayes.design.cost`; ``--load-change-s`` sets the load change, 60 s by
default), and each replicate reports the simulated time at which the target was
reached (``time_to_target_s``) beside the count. The per-experiment strategies hang
and unhook the load at every experiment (what the loop does), the batched ones once
per batch.

Beside the counts, each replicate reports **the limit**: N* of the optimal approximate
design (:func:`stiffbayes.design.optimal.design_limit`) over the replicate's own
candidate pool × the rig's loads, at the *true* stiffness with the campaign's prior —
the fewest experiments any design drawing from that pool could need (relaxed to real
counts; its duality gap is recorded); and each strategy's ratio n / limit, and whether
the final 95 % intervals cover the truth (per joint; the binomial band of the
coverage is reported beside it).

Rigs (``--rigs``, comma-separated): ``demo`` (below) and rig TOML files, e.g.
``examples/rig_ur10_pose.toml`` (a UR10 with a 6-DoF pose tracker, 6-9 kg masses and
150 N pulls).

Each replicate draws the true stiffness from the prior, log k ~ N(log k_nominal,
prior_sd²) (default prior_sd = 0.5, the campaign's prior too), on the rig of
``stiffbayes demo`` (laser tracker 0.2 m off the wrist axis, σ = 20 µm; 2.5 kg on
0.45 m cantilevers, 4.5 kg at the flange, 80 N pulls). Updates are Laplace only.
Reported per strategy: experiments until every joint's 95 % interval is within ±10 %
of its median (censored at ``--max-experiments``: a campaign that never gets there
counts as +inf in the median), and the final log-k RMSE against the truth.

Targets: median(adaptive) ≤ 0.5 × median(random) and ≤ 1.2 × median(oracle).

Writes ``experiments/results/design_benchmark.json`` (``--tag T``: ``design_benchmark_T.json``) and the ``.png`` (one
row of panels per rig).

    python experiments/design_benchmark.py --replicates 20 --rigs demo,examples/rig_ur10_pose.toml \
        --strategies adaptive-A,oracle,adaptive-worst_rel,plan

    # wall time (issue 14): the demo rig and the thesis's wire-potentiometer rig, 60 s load change
    # (writes design_benchmark_time.json / .png; split a run with --rep-start, join with --merge)
    python experiments/design_benchmark.py --replicates 20 --rigs demo,examples/rig.toml --no-limit --tag time \
        --strategies adaptive-A,batched-plan,random,thesis,oracle --load-change-s 60

``--time-demo`` instead times ``stiffbayes demo`` (a fresh process, compilation
included; target: under 3 minutes on the 2-core CPU) and writes
``experiments/results/demo_timing.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import stiffbayes  # noqa: F401  (float64)
from stiffbayes.campaign import loop as C
from stiffbayes.campaign.rig import load_rig, rig_from_dict
from stiffbayes.errors import SafetyError
from stiffbayes.inference.priors import Prior

STRATEGIES = {
    "adaptive-A": dict(strategy="adaptive", criterion="A"),
    "adaptive-D": dict(strategy="adaptive", criterion="D"),
    "random": dict(strategy="random"),
    "offline": dict(strategy="offline"),
    "thesis": dict(strategy="thesis"),
    "oracle": dict(strategy="oracle", criterion="A"),
    "adaptive-worst_rel": dict(strategy="adaptive", criterion="worst_rel"),
    "plan": dict(strategy="plan"),
    "batched-plan": dict(strategy="batched", criterion="worst_rel", batch_rule="plan"),
    "batched-A": dict(strategy="batched", criterion="A", batch_rule="greedy"),
    "batched-worst_rel": dict(strategy="batched", criterion="worst_rel", batch_rule="greedy"),
}
RESULTS = Path(__file__).resolve().parent / "results"


def run_one(rig, prior, name: str, rep: int, args, workdir: Path) -> dict:
    robot = rig.robot
    rng = np.random.default_rng(np.random.SeedSequence([args.seed, rep]))
    log_k_true = rng.normal(np.asarray(prior.log_k_mean), np.asarray(prior.log_k_sd))
    from stiffbayes.campaign.backends import make_backends
    from stiffbayes.campaign.sim_clock import clocked

    settings = C.CampaignSettings(target=args.target, max_experiments=args.max_experiments, seed=rep, n_candidates=args.n_candidates,
                                  laplace_draws=args.laplace_draws, refine=False, final_method="laplace", batch_size=args.batch_size,
                                  **STRATEGIES[name])
    sim = {"k_true": [float(v) for v in np.exp(log_k_true)], "seed": int(1000 + rep)}
    cfg = C.CampaignConfig(rig=rig, settings=settings, prior=prior, simulation=sim, source="benchmark")
    store = workdir / f"{name}-{rep}.db"
    t0 = time.perf_counter()
    backends = clocked(make_backends(cfg, C.home_pose(rig.robot, rig.envelope, settings.home)), rig)
    try:
        res = C.run_campaign(cfg, store, progress=False, backends=backends)
    except SafetyError as err:  # e.g. a fixed protocol whose poses the rig's envelope refuses 20 times in a row
        return {"rig": rig.name, "strategy": name, "replicate": rep, "experiments_to_target": None, "time_to_target_s": None,
                "clock_s": float(backends.robot.clock_s), "done_s": list(backends.robot.loaded_at_s), "covered": [], "n_experiments": None,
                "n_refused": None, "rmse_log_k": math.nan, "final_max_halfwidth": math.inf, "experiments_to_target_joints_2_to_n": None,
                "history_n": [0], "history_max_halfwidth": [math.inf], "history": [[math.inf] * rig.robot.n_joints], "k_true": sim["k_true"],
                "wall_s": time.perf_counter() - t0, "stopped": " ".join(str(err).split())}
    wall = time.perf_counter() - t0
    clock = backends.robot
    for suffix in ("", "-wal", "-shm"):
        p = Path(str(store) + suffix)
        if p.exists():
            p.unlink()
    mean_log_k = res.posterior.log_k_draws().mean(axis=0)
    n_target = res.experiments_to_target()
    fs = res.summary()
    k_true = np.exp(log_k_true)
    covered = [bool(fs["ci_low"].iloc[j] <= k_true[j] <= fs["ci_high"].iloc[j]) for j in res.identifiable]
    done_s = list(clock.loaded_at_s)  # the simulated time at which each measured experiment was done
    return {
        "rig": rig.name,
        "strategy": name,
        "time_to_target_s": None if n_target is None or n_target > len(done_s) else float(done_s[n_target - 1]),
        "clock_s": float(clock.clock_s),
        "done_s": done_s,
        "covered": covered,
        "replicate": rep,
        "experiments_to_target": n_target,
        "n_experiments": res.n_experiments,
        "n_refused": res.n_refused,
        "rmse_log_k": float(np.sqrt(np.mean((mean_log_k - log_k_true) ** 2))),
        "final_max_halfwidth": float(np.max(res.history[-1])),
        "experiments_to_target_joints_2_to_n": _first_below(res.history_n, res.history[:, 1:], args.target),
        "history_n": res.history_n.tolist(),
        "history_max_halfwidth": np.max(res.history, axis=1).tolist(),
        "history": res.history.tolist(),
        "k_true": sim["k_true"],
        "wall_s": wall,
    }


def limit_one(rig, prior, rep: int, args) -> dict:
    """The limit of replicate ``rep``: N* over its candidate pool at the true stiffness."""
    from stiffbayes.campaign.routes import candidate_pool, home_pose
    from stiffbayes.design.optimal import design_limit
    from stiffbayes.design.proposals import unexcitable_joints

    rng = np.random.default_rng(np.random.SeedSequence([args.seed, rep]))
    log_k_true = rng.normal(np.asarray(prior.log_k_mean), np.asarray(prior.log_k_sd))
    home = home_pose(rig.robot, rig.envelope, None)
    pool = candidate_pool(rig.robot, rig.envelope, home, args.n_candidates, seed=rep)  # the campaign's pool (seed = replicate)
    t0 = time.perf_counter()
    joints = [j for j in range(rig.robot.n_joints) if j not in unexcitable_joints(rig)]
    d = design_limit(rig, pool, log_k_true, prior, target=args.target, joints=joints)
    return {"rig": rig.name, "replicate": rep, "limit": d.n_experiments, "limit_ceil": int(math.ceil(d.n_experiments - 1e-9)), "gap": d.gap,
            "support": int(d.support.size), "max_sensitivity": d.max_sensitivity, "wall_s": time.perf_counter() - t0}


def _simulated(rig, load_change_s):
    """The rig on the simulator (a hardware rig file's ``[hardware]`` replaced) with the given load-change time."""
    import dataclasses

    from stiffbayes.design.cost import cost_from_dict

    table = rig.cost.to_dict() | {"load_change_s": float(load_change_s)}
    cost = cost_from_dict(table, load_names=rig.load_names, speed=rig.envelope.speed_cap, acc=rig.envelope.acc_cap, where=f"{rig.source} [cost]")
    return dataclasses.replace(rig, hardware={"robot": "sim"}, cost=cost)


def _first_below(hist_n, hist, target):
    """First experiment count at which every column of ``hist`` is <= target (None: never)."""
    ok = np.all(np.asarray(hist) <= target, axis=1)
    return int(np.asarray(hist_n)[np.argmax(ok)]) if ok.any() else None


def _median_censored(values, cap) -> float:
    v = np.array([math.inf if x is None else float(x) for x in values])
    return float(np.median(v))


def summarise(rows, limits, args) -> dict:
    from scipy.stats import binom

    out = {}
    lim = {r["replicate"]: r["limit"] for r in limits}
    for name in STRATEGIES:
        rs = [r for r in rows if r["strategy"] == name]
        if not rs:
            continue
        n = [r["experiments_to_target"] for r in rs]
        reached = [x for x in n if x is not None]
        ratios = [math.inf if r["experiments_to_target"] is None else r["experiments_to_target"] / lim[r["replicate"]] for r in rs if r["replicate"] in lim]
        cov = [c for r in rs for c in r["covered"]]
        band = (binom.ppf(0.025, len(cov), 0.95) / len(cov), binom.ppf(0.975, len(cov), 0.95) / len(cov)) if cov else (None, None)
        out[name] = {
            "replicates": len(rs),
            "reached_target": len(reached),
            "median_experiments_to_target": _median_censored(n, args.max_experiments),
            "median_experiments_to_target_joints_2_to_n": _median_censored([r["experiments_to_target_joints_2_to_n"] for r in rs], args.max_experiments),
            "mean_experiments_if_reached": float(np.mean(reached)) if reached else None,
            "median_ratio_to_limit": float(np.median(ratios)) if ratios else None,
            "ratio_of_medians": (_median_censored(n, args.max_experiments) / float(np.median(list(lim.values())))) if lim else None,
            "coverage": float(np.mean(cov)) if cov else None,
            "coverage_band_95": list(band),
            "coverage_inside_band": None if not cov else bool(band[0] <= np.mean(cov) <= band[1]),
            "median_rmse_log_k": float(np.nanmedian([r["rmse_log_k"] for r in rs])),
            "mean_rmse_log_k": float(np.nanmean([r["rmse_log_k"] for r in rs])),
            "median_wall_s": float(np.median([r["wall_s"] for r in rs])),
            "median_time_to_target_s": _median_censored([r.get("time_to_target_s") for r in rs], None),
            "median_time_to_target_h": _median_censored([r.get("time_to_target_s") for r in rs], None) / 3600.0,
            # a campaign that never reached the target took at least its whole clock: a lower bound
            "median_time_to_target_lower_bound_s": float(np.median([r["time_to_target_s"] if r.get("time_to_target_s") is not None
                                                                     else r.get("clock_s", math.inf) for r in rs])),
        }
    return out


def _ratio(a, b):
    if a is None or b is None or not math.isfinite(a):
        return None
    if not math.isfinite(b):
        return 0.0
    return a / b


def figure(per_rig, args, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 4.4 * len(per_rig)), layout="constrained")
    cap = args.max_experiments
    rng = np.random.default_rng(0)
    for k, (rig_name, doc) in enumerate(per_rig.items()):
        rows, summary, limits = doc["rows"], doc["summary"], doc["limits"]
        lim = {r["replicate"]: r["limit"] for r in limits}
        ax1, ax2 = fig.add_subplot(len(per_rig), 2, 2 * k + 1), fig.add_subplot(len(per_rig), 2, 2 * k + 2)
        names = [n for n in STRATEGIES if n in summary]
        for i, name in enumerate(names):
            n = np.array([cap + 3 if r["experiments_to_target"] is None else r["experiments_to_target"] for r in rows if r["strategy"] == name], float)
            ax1.scatter(i + rng.uniform(-0.18, 0.18, n.size), n, s=14, alpha=0.7)
            med = summary[name]["median_experiments_to_target"]
            ax1.hlines(min(med, cap + 3), i - 0.3, i + 0.3, color="k", lw=2)
            ratio = summary[name]["median_ratio_to_limit"]
            ax1.text(i, min(med, cap + 3), f" {med:g} ({ratio:.2f}x)" if ratio is not None and math.isfinite(ratio) else f" {med:g}",
                     fontsize=7, va="bottom")
        if lim:
            lv = np.array(list(lim.values()))
            ax1.axhspan(np.quantile(lv, 0.25), np.quantile(lv, 0.75), color="tab:green", alpha=0.15)
            ax1.axhline(np.median(lv), color="tab:green", lw=1.5, label=f"limit N* at the true k (median {np.median(lv):.1f})")
            ax1.legend(fontsize=7, loc="upper left")
        ax1.set_xticks(range(len(names)), names, rotation=20)
        ax1.set_ylabel(f"experiments until every joint is ±{100 * args.target:g}%")
        ax1.set_title(f"{rig_name}: {summary[names[0]]['replicates']} replicates per strategy (bar: median; (ratio): median n / limit)", fontsize=9)
        grid = np.arange(1, cap + 1)
        for name in names:
            curves = []
            for r in (r for r in rows if r["strategy"] == name):
                hn, hh = np.asarray(r["history_n"]), np.asarray(r["history_max_halfwidth"])
                c = np.interp(grid, hn, hh, right=np.nan)
                c[grid > hn.max()] = hh[-1] if r["experiments_to_target"] is not None else np.nan
                curves.append(c)
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                ax2.plot(grid, 100 * np.nanmedian(np.array(curves), axis=0), label=name)
        ax2.axhline(100 * args.target, color="k", ls="--", lw=1)
        ax2.set_yscale("log")
        ax2.set_xlim(0, min(cap, 3 * max(1.0, max((s["median_experiments_to_target"] for s in summary.values() if math.isfinite(s["median_experiments_to_target"])), default=cap))))
        ax2.set_xlabel("measured experiments")
        ax2.set_ylabel("widest joint's half-width [%] (median)")
        ax2.legend(fontsize=8)
    fig.savefig(path, dpi=110)


def time_demo(args) -> int:
    """Run ``stiffbayes demo`` in a fresh process; record its wall time and outcome."""
    import subprocess

    script = Path(sys.executable).with_name("stiffbayes")
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "stiffbayes"]
    load0 = list(os.getloadavg())
    with tempfile.TemporaryDirectory() as d:
        env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
        t0 = time.perf_counter()
        proc = subprocess.run(cmd + ["demo", "--seed", str(args.seed), "--out", d, "--no-progress"], capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t0
        from stiffbayes.campaign.store import CampaignStore

        with CampaignStore(Path(d) / "store.db", create=False) as st:
            n = int((st.experiments().status == "measured").sum())
    doc = {"benchmark": "demo_timing", "command": "stiffbayes demo --seed %d" % args.seed, "wall_s": wall, "target_s": 180.0,
           "within_target": wall < 180.0, "returncode": proc.returncode, "reached_target": "reached" in proc.stdout and "NOT reached" not in proc.stdout,
           "n_experiments": n, "loadavg_before": load0, "loadavg_after": list(os.getloadavg()), "cpus": os.cpu_count(),
           "stdout_tail": proc.stdout[-1500:]}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "demo_timing.json").write_text(json.dumps(doc, indent=1))
    print(proc.stdout[-1500:])
    print(f"stiffbayes demo: {wall:.1f} s wall ({n} experiments, target {'reached' if doc['reached_target'] else 'NOT reached'}); "
          f"load average before {load0[0]:.2f}; wrote {args.out / 'demo_timing.json'}")
    return 0 if proc.returncode == 0 else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--replicates", type=int, default=20)
    ap.add_argument("--max-experiments", type=int, default=60)
    ap.add_argument("--target", type=float, default=0.10)
    ap.add_argument("--prior-sd", type=float, default=0.5, help="log-sd of the prior the truth is drawn from (and the campaign's prior)")
    ap.add_argument("--n-candidates", type=int, default=1024)
    ap.add_argument("--laplace-draws", type=int, default=1000)
    ap.add_argument("--strategies", default=",".join(STRATEGIES))
    ap.add_argument("--rep-start", type=int, default=0, help="first replicate (to split a run over processes)")
    ap.add_argument("--merge", default="", help="comma-separated design_benchmark.json files of separate runs: summarise them together")
    ap.add_argument("--rigs", default="demo", help="comma-separated: 'demo' and/or rig TOML paths (e.g. examples/rig_ur10_pose.toml)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--load-change-s", type=float, default=60.0, help="the rigs' load change time [s] (their [cost] table otherwise)")
    ap.add_argument("--batch-size", type=int, default=8, help="poses per load batch of the batched strategies")
    ap.add_argument("--tag", default="", help="write design_benchmark_TAG.json/.png (e.g. 'time'), keeping the other results")
    ap.add_argument("--no-limit", action="store_true", help="skip the limit N* (the optimal design at the true k) per replicate")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--time-demo", action="store_true", help="only time `stiffbayes demo` (writes demo_timing.json)")
    args = ap.parse_args(argv)
    if args.time_demo:
        return time_demo(args)
    if args.merge:
        rows, limits, rig_names = [], [], []
        for f in args.merge.split(","):
            d = json.loads(Path(f).read_text())
            rows += d["rows"]
            if "rigs" in d:
                limits += [lim for v in d["rigs"].values() for lim in v["limits"]]
            else:  # a design_benchmark.partial.json of a run still going (or stopped)
                limits += d["limits"]
            for r in d["rows"]:
                if r["rig"] not in rig_names:
                    rig_names.append(r["rig"])
        args.replicates = len({(r["rig"], r["replicate"]) for r in limits})
        args.out.mkdir(parents=True, exist_ok=True)
        return report(rows, limits, rig_names, args, time.perf_counter())
    names = [s.strip() for s in args.strategies.split(",") if s.strip()]
    unknown = [s for s in names if s not in STRATEGIES]
    if unknown:
        ap.error(f"unknown strategy {unknown[0]!r} (known: {', '.join(STRATEGIES)})")
    rigs = []
    for spec in (x.strip() for x in args.rigs.split(",") if x.strip()):
        rig = rig_from_dict(C.DEMO_RIG, where="demo rig") if spec == "demo" else load_rig(spec)
        rig = _simulated(rig, args.load_change_s)
        rigs.append(rig)
    args.out.mkdir(parents=True, exist_ok=True)
    rows, limits, t0 = [], [], time.perf_counter()
    partial = args.out / "design_benchmark.partial.json"
    with tempfile.TemporaryDirectory() as d:
        for rig in rigs:
            prior = Prior(np.log(np.asarray(rig.robot.nominal_stiffness)), args.prior_sd)
            for rep in range(args.rep_start, args.rep_start + args.replicates):
                lim = limit_one(rig, prior, rep, args) if not args.no_limit else {"rig": rig.name, "replicate": rep, "limit": math.nan,
                                                                                   "gap": math.nan, "support": 0, "wall_s": 0.0}
                limits.append(lim)
                print(f"[{time.perf_counter() - t0:7.0f} s] {rig.name} rep {rep:2d}: limit N* = {lim['limit']:.2f} (gap {lim['gap']:.1e}, "
                      f"{lim['support']} support points, {lim['wall_s']:.2f} s)", flush=True)
                for name in names:
                    r = run_one(rig, prior, name, rep, args, Path(d))
                    rows.append(r)
                    print(f"[{time.perf_counter() - t0:7.0f} s] {rig.name} {name:18s} rep {rep:2d}: to target {r['experiments_to_target']} "
                          f"({(r['experiments_to_target'] or math.inf) / lim['limit']:.2f}x), covered {sum(r['covered'])}/{len(r['covered'])}, "
                          f"{r['wall_s']:.1f} s", flush=True)
                    partial.write_text(json.dumps({"rows": rows, "limits": limits}, indent=1))
    return report(rows, limits, [rig.name for rig in rigs], args, t0)


def report(rows, limits, rig_names, args, t0) -> int:
    """Summaries per rig, the JSON and the figure (also for ``--merge`` of separate runs)."""
    per_rig = {}
    for rig_name in rig_names:
        rr = [r for r in rows if r["rig"] == rig_name]
        ll = [r for r in limits if r["rig"] == rig_name]
        summary = summarise(rr, ll, args)
        base = summary.get("adaptive-A", {}).get("median_experiments_to_target")
        checks = {"median_limit": float(np.median([r["limit"] for r in ll])), "median_limit_gap": float(np.median([r["gap"] for r in ll]))}
        for name, sm in summary.items():
            checks[f"{name}_not_worse_than_adaptive-A"] = None if base is None else bool(sm["median_experiments_to_target"] <= base)
        rnd, orc = summary.get("random", {}).get("median_experiments_to_target"), summary.get("oracle", {}).get("median_experiments_to_target")
        if base is not None:
            checks["adaptive_over_random"] = _ratio(base, rnd)
            checks["adaptive_over_oracle"] = _ratio(base, orc)
        t_base = summary.get("adaptive-A", {}).get("median_time_to_target_s")
        for name, sm in summary.items():
            if name.startswith("batched") and t_base is not None:
                # random's median is censored when half its campaigns miss the target: its lower
                # bound (the clock at the end of the budget) gives an upper bound of the ratio
                t_rnd = summary.get("random", {}).get("median_time_to_target_lower_bound_s")
                r_base = _ratio(sm["median_time_to_target_s"], t_base)
                r_rnd = _ratio(sm["median_time_to_target_s"], t_rnd)
                r_n = _ratio(sm["median_experiments_to_target"], base)
                checks[f"{name}_time_over_adaptive-A"] = r_base
                # paired by replicate (same truth, same pool), where both reached the target
                ta = {r["replicate"]: r.get("time_to_target_s") for r in rr if r["strategy"] == "adaptive-A"}
                pairs = [(r["time_to_target_s"] / ta[r["replicate"]], r["experiments_to_target"]) for r in rr if r["strategy"] == name
                         and r.get("time_to_target_s") is not None and ta.get(r["replicate"]) is not None]
                checks[f"{name}_paired_time_ratio_median"] = float(np.median([q for q, _ in pairs])) if pairs else None
                checks[f"{name}_paired_replicates"] = len(pairs)
                checks[f"{name}_time_over_random_at_most"] = r_rnd
                checks[f"{name}_experiments_over_adaptive-A"] = r_n
                checks[f"{name}_meets_time_targets"] = bool(r_base is not None and r_base <= 0.6 and (t_rnd is None or (r_rnd is not None and r_rnd <= 0.25))
                                                            and r_n is not None and r_n <= 1.5)
        per_rig[rig_name] = {"summary": summary, "checks": checks, "limits": ll, "rows": rr}
    doc = {
        "benchmark": "design_benchmark",
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "rigs": {k: {kk: vv for kk, vv in v.items() if kk != "rows"} for k, v in per_rig.items()},
        "machine": {"python": sys.version.split()[0], "platform": platform.platform(), "cpus": os.cpu_count(),
                    "loadavg_end": list(os.getloadavg())},
        "wall_s": time.perf_counter() - t0,
        "rows": rows,
    }
    first = next(iter(per_rig.values()))
    doc["summary"], doc["checks"], doc["rig"] = first["summary"], first["checks"], next(iter(per_rig))
    stem = "design_benchmark" + (f"_{args.tag}" if args.tag else "")
    (args.out / f"{stem}.json").write_text(json.dumps(doc, indent=1))
    figure(per_rig, args, args.out / f"{stem}.png")
    (args.out / "design_benchmark.partial.json").unlink(missing_ok=True)
    for rig_name, pr in per_rig.items():
        print(f"\n{rig_name}: limit N* median {pr['checks']['median_limit']:.2f} (duality gap median {pr['checks']['median_limit_gap']:.1e})")
        print(f"{'strategy':19s} {'reached':>8s} {'median n':>9s} {'n/limit':>8s} {'time [h]':>9s} {'coverage':>9s} {'band':>13s} {'median rmse':>12s}")
        for name, sm in pr["summary"].items():
            sm = {k: (math.nan if v is None else v) for k, v in sm.items()}  # None: no interval to cover (a stopped campaign)
            b = [math.nan if v is None else v for v in sm["coverage_band_95"]]
            print(f"{name:19s} {sm['reached_target']:>4d}/{sm['replicates']:<3d} {sm['median_experiments_to_target']:>9.1f} "
                  f"{sm['median_ratio_to_limit'] if sm['median_ratio_to_limit'] is not None else math.nan:>8.2f} {sm['median_time_to_target_h']:>9.3f} "
                  f"{sm['coverage']:>9.3f} {b[0]:>6.3f}-{b[1]:.3f} {sm['median_rmse_log_k']:>12.4f}")
        print("checks: " + ", ".join(f"{k} = {v:.3g}" if isinstance(v, float) else f"{k} = {v}" for k, v in pr["checks"].items() if "time" in k or "experiments_over" in k))
    print(f"wrote {args.out / (stem + '.json')} and {args.out / (stem + '.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

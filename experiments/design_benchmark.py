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
  adaptive design cannot beat by much).

Each replicate draws the true stiffness from the prior, log k ~ N(log k_nominal,
prior_sd²) (default prior_sd = 0.5, the campaign's prior too), on the rig of
``stiffbayes demo`` (laser tracker 0.2 m off the wrist axis, σ = 20 µm; 2.5 kg on
0.45 m cantilevers, 4.5 kg at the flange, 80 N pulls). Updates are Laplace only.
Reported per strategy: experiments until every joint's 95 % interval is within ±10 %
of its median (censored at ``--max-experiments``: a campaign that never gets there
counts as +inf in the median), and the final log-k RMSE against the truth.

Targets: median(adaptive) ≤ 0.5 × median(random) and ≤ 1.2 × median(oracle).

Writes ``experiments/results/design_benchmark.json`` and ``design_benchmark.png``.

    python experiments/design_benchmark.py --replicates 20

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
from stiffbayes.campaign.rig import rig_from_dict
from stiffbayes.inference.priors import Prior

STRATEGIES = {
    "adaptive-A": dict(strategy="adaptive", criterion="A"),
    "adaptive-D": dict(strategy="adaptive", criterion="D"),
    "random": dict(strategy="random"),
    "offline": dict(strategy="offline"),
    "thesis": dict(strategy="thesis"),
    "oracle": dict(strategy="oracle", criterion="A"),
}
RESULTS = Path(__file__).resolve().parent / "results"


def run_one(rig, prior, name: str, rep: int, args, workdir: Path) -> dict:
    robot = rig.robot
    rng = np.random.default_rng(np.random.SeedSequence([args.seed, rep]))
    log_k_true = rng.normal(np.asarray(prior.log_k_mean), np.asarray(prior.log_k_sd))
    settings = C.CampaignSettings(target=args.target, max_experiments=args.max_experiments, seed=rep, n_candidates=args.n_candidates,
                                  laplace_draws=args.laplace_draws, refine=False, final_method="laplace", **STRATEGIES[name])
    sim = {"k_true": [float(v) for v in np.exp(log_k_true)], "seed": int(1000 + rep)}
    cfg = C.CampaignConfig(rig=rig, settings=settings, prior=prior, simulation=sim, source="benchmark")
    store = workdir / f"{name}-{rep}.db"
    t0 = time.perf_counter()
    res = C.run_campaign(cfg, store, progress=False)
    wall = time.perf_counter() - t0
    for suffix in ("", "-wal", "-shm"):
        p = Path(str(store) + suffix)
        if p.exists():
            p.unlink()
    mean_log_k = res.posterior.log_k_draws().mean(axis=0)
    n_target = res.experiments_to_target()
    return {
        "strategy": name,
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


def _first_below(hist_n, hist, target):
    """First experiment count at which every column of ``hist`` is <= target (None: never)."""
    ok = np.all(np.asarray(hist) <= target, axis=1)
    return int(np.asarray(hist_n)[np.argmax(ok)]) if ok.any() else None


def _median_censored(values, cap) -> float:
    v = np.array([math.inf if x is None else float(x) for x in values])
    return float(np.median(v))


def summarise(rows, args) -> dict:
    out = {}
    for name in STRATEGIES:
        rs = [r for r in rows if r["strategy"] == name]
        if not rs:
            continue
        n = [r["experiments_to_target"] for r in rs]
        reached = [x for x in n if x is not None]
        out[name] = {
            "replicates": len(rs),
            "reached_target": len(reached),
            "median_experiments_to_target": _median_censored(n, args.max_experiments),
            "median_experiments_to_target_joints_2_to_n": _median_censored([r["experiments_to_target_joints_2_to_n"] for r in rs], args.max_experiments),
            "mean_experiments_if_reached": float(np.mean(reached)) if reached else None,
            "median_rmse_log_k": float(np.median([r["rmse_log_k"] for r in rs])),
            "mean_rmse_log_k": float(np.mean([r["rmse_log_k"] for r in rs])),
            "median_wall_s": float(np.median([r["wall_s"] for r in rs])),
        }
    return out


def _ratio(a, b):
    if a is None or b is None or not math.isfinite(a):
        return None
    if not math.isfinite(b):
        return 0.0
    return a / b


def figure(rows, summary, args, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 4.6), layout="constrained")
    ax1, ax2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    names = [n for n in STRATEGIES if n in summary]
    cap = args.max_experiments
    rng = np.random.default_rng(0)
    for i, name in enumerate(names):
        n = np.array([cap + 3 if r["experiments_to_target"] is None else r["experiments_to_target"] for r in rows if r["strategy"] == name], float)
        ax1.scatter(i + rng.uniform(-0.18, 0.18, n.size), n, s=14, alpha=0.7)
        med = summary[name]["median_experiments_to_target"]
        ax1.hlines(min(med, cap + 3), i - 0.3, i + 0.3, color="k", lw=2)
    ax1.axhline(cap, color="grey", ls=":", lw=1)
    ax1.text(len(names) - 0.5, cap + 3, "never (censored)", fontsize=8, ha="right", va="bottom")
    ax1.set_xticks(range(len(names)), names, rotation=20)
    ax1.set_ylabel(f"experiments until every joint is ±{100 * args.target:g}%")
    ax1.set_title(f"{summary[names[0]]['replicates']} replicates per strategy (bar: median)", fontsize=10)
    for name in names:
        rs = [r for r in rows if r["strategy"] == name]
        grid = np.arange(1, cap + 1)
        curves = []
        for r in rs:
            hn, hh = np.asarray(r["history_n"]), np.asarray(r["history_max_halfwidth"])
            c = np.interp(grid, hn, hh, right=np.nan)
            c[grid > hn.max()] = hh[-1] if r["experiments_to_target"] is not None else np.nan
            curves.append(c)
        with np.errstate(all="ignore"):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                ax2.plot(grid, 100 * np.nanmedian(np.array(curves), axis=0), label=name)
    ax2.axhline(100 * args.target, color="k", ls="--", lw=1)
    ax2.set_yscale("log")
    ax2.set_xlabel("measured experiments")
    ax2.set_ylabel("widest joint's half-width [%] (median over replicates)")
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
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--time-demo", action="store_true", help="only time `stiffbayes demo` (writes demo_timing.json)")
    args = ap.parse_args(argv)
    if args.time_demo:
        return time_demo(args)
    names = [s.strip() for s in args.strategies.split(",") if s.strip()]
    unknown = [s for s in names if s not in STRATEGIES]
    if unknown:
        ap.error(f"unknown strategy {unknown[0]!r} (known: {', '.join(STRATEGIES)})")
    rig = rig_from_dict(C.DEMO_RIG, where="demo rig")
    prior = Prior(np.log(np.asarray(rig.robot.nominal_stiffness)), args.prior_sd)
    args.out.mkdir(parents=True, exist_ok=True)
    rows, t0 = [], time.perf_counter()
    partial = args.out / "design_benchmark.partial.json"
    with tempfile.TemporaryDirectory() as d:
        for rep in range(args.replicates):
            for name in names:
                r = run_one(rig, prior, name, rep, args, Path(d))
                rows.append(r)
                print(f"[{time.perf_counter() - t0:7.0f} s] {name:11s} rep {rep:2d}: to target {r['experiments_to_target']}, "
                      f"rmse {r['rmse_log_k']:.3f}, {r['wall_s']:.1f} s", flush=True)
                partial.write_text(json.dumps({"rows": rows}, indent=1))
    summary = summarise(rows, args)
    adaptive = min(summary[n]["median_experiments_to_target"] for n in ("adaptive-A", "adaptive-D") if n in summary) if any(
        n in summary for n in ("adaptive-A", "adaptive-D")) else None
    rnd = summary.get("random", {}).get("median_experiments_to_target")
    orc = summary.get("oracle", {}).get("median_experiments_to_target")
    checks = {
        "adaptive_over_random": _ratio(adaptive, rnd),
        "adaptive_over_oracle": _ratio(adaptive, orc),
    }
    checks["target_adaptive_le_half_random"] = None if checks["adaptive_over_random"] is None else checks["adaptive_over_random"] <= 0.5
    checks["target_adaptive_le_1.2_oracle"] = None if checks["adaptive_over_oracle"] is None else checks["adaptive_over_oracle"] <= 1.2
    doc = {
        "benchmark": "design_benchmark",
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "rig": C.DEMO_RIG["name"],
        "machine": {"python": sys.version.split()[0], "platform": platform.platform(), "cpus": os.cpu_count(),
                    "loadavg_end": list(os.getloadavg())},
        "wall_s": time.perf_counter() - t0,
        "summary": summary,
        "checks": checks,
        "rows": rows,
    }
    (args.out / "design_benchmark.json").write_text(json.dumps(doc, indent=1))
    figure(rows, summary, args, args.out / "design_benchmark.png")
    partial.unlink(missing_ok=True)
    print(f"\n{'strategy':12s} {'reached':>8s} {'median n':>9s} {'n (j2..)':>9s} {'median rmse':>12s}")
    for name, s in summary.items():
        print(f"{name:12s} {s['reached_target']:>4d}/{s['replicates']:<3d} {s['median_experiments_to_target']:>9.1f} "
              f"{s['median_experiments_to_target_joints_2_to_n']:>9.1f} {s['median_rmse_log_k']:>12.4f}")
    print(f"adaptive / random = {checks['adaptive_over_random']}, adaptive / oracle = {checks['adaptive_over_oracle']}")
    print(f"wrote {args.out / 'design_benchmark.json'} and {args.out / 'design_benchmark.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

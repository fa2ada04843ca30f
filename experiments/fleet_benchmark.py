"""Fleet benchmark: what a fleet prior saves on a new robot, whether the population is recovered, whether wear is flagged.

Per seed (a hidden UR5 population, relative spread 15 %, :mod:`stiffbayes.fleet.simulate`):

1. **Fleet**: 12 robots drawn from it, each a simulated campaign (the real loop on the rig
   of ``stiffbayes demo``, adaptive criterion A, default prior, ±10 %, Laplace final fit:
   the fast path); the population model fitted by NUTS on their Gaussian summaries
   (:mod:`stiffbayes.fleet.population`). Recorded: does the 95 % interval of μ_j cover the
   hidden μ_j (every joint), of τ_j the hidden τ_j.
2. **A 13th robot** drawn from the population (``typical``) and one drawn 3 population sd
   away on every joint (``far``: z_j = ±3, random signs): a campaign with the default
   prior (log k ~ N(log k_nominal, log² 10)), with the fleet prior (the predictive of
   step 1) and with the fleet prior's sd doubled (``fleet_x2``); same noise and candidate
   seeds. Recorded: experiments until every joint is within ±10 % (95 %), and whether the
   final intervals cover the truth, per joint.
3. **Wear**: 4 more robots (2 ageing: one seeded random joint losing 15 % over 3 years; 2
   unaged), each measured at t = 0 and t = 3 y by campaigns to ±5 % (the precision the
   rule needs, :mod:`stiffbayes.fleet.wear`); flagged: P(drop > 5 %) > 0.95.

Targets: median over seeds of n(fleet)/n(default) ≤ 0.6 (typical robot) with the fleet
prior's intervals covering at the nominal rate; μ covered on every joint; every aged
joint flagged and no unaged joint flagged (≥ 20 seeds).

The ratio has a floor that no fleet prior can go under (:func:`information_bound`, in the
JSON's ``information_arithmetic`` and ``notes``): the stop rule asks every joint for a
log-k sd s_t = asinh(0.10)/1.96 = 0.0509, the exact population's sd at a 15 % spread is
τ = 0.149, so the data must still bring 1 − (s_t/τ)² = 88 % of the final precision:
n(fleet)/n(default) ≥ 0.884 in the linear-Gaussian limit; 0.6 needs a spread ≤ 8.1 %.
Each seed's JSON keeps the population fit's input (``population.records``,
``wear_records``: the campaigns' Gaussian summaries) and its settings.

    python experiments/fleet_benchmark.py --seeds 20 --jobs 2

writes ``experiments/results/fleet_benchmark.json`` and ``fleet_benchmark.png``; per-seed
results go to ``--work`` (default ``/tmp/fleet_benchmark``) first, so that a run cut short
keeps its seeds and ``--summarize`` rebuilds the summary from them.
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

RESULTS = Path(__file__).resolve().parent / "results"
ARMS = ("default", "fleet", "fleet_x2")


def run_seed(seed: int, args) -> dict:
    import stiffbayes  # noqa: F401
    from stiffbayes.campaign.config import DEMO_RIG
    from stiffbayes.campaign.loop import run_campaign
    from stiffbayes.campaign.rig import rig_from_dict
    from stiffbayes.fleet.population import _record_dict, fit_population, load_records
    from stiffbayes.fleet.simulate import campaign_config, draw_robots, hidden_population, simulate_fleet
    from stiffbayes.fleet.wear import wear_table

    t0 = time.perf_counter()
    rig = rig_from_dict(DEMO_RIG, where="demo rig")
    out = {"seed": seed}
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        man = simulate_fleet(d / "fleet", n_robots=args.robots, seed=seed, spread=args.spread, rig=rig, target=0.10)
        recs = load_records(d / "fleet")
        pop = fit_population(recs, num_warmup=args.warmup, num_samples=args.samples, num_chains=args.chains, seed=seed)
        mu_true, tau_true = (np.asarray(man["population"][k]) for k in ("mu", "tau"))
        lo, hi = pop.interval("mu")
        tlo, thi = pop.interval("tau")
        out["population"] = {"mu_true": mu_true.tolist(), "mu_low": lo.tolist(), "mu_high": hi.tolist(),
                             "mu_covered": ((lo <= mu_true) & (mu_true <= hi)).tolist(), "tau_true": tau_true.tolist(),
                             "tau_low": tlo.tolist(), "tau_high": thi.tolist(), "tau_covered": ((tlo <= tau_true) & (tau_true <= thi)).tolist(),
                             "pred_mean": pop.predictive()[0].tolist(), "pred_sd": pop.predictive()[1].tolist(), "info": pop.info,
                             "fleet_experiments": [c["experiments"] for c in man["campaigns"]],
                             "records": [_record_dict(r) for r in recs]}  # the fit's input: a refit needs no campaign
        out["fleet_wall_s"] = time.perf_counter() - t0
        # ---- the 13th robot and the far one
        mu, tau = hidden_population(rig.robot, spread=args.spread, seed=seed)
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x13]))
        robots = {"typical": draw_robots(mu, tau, 1, z=rng.standard_normal((1, mu.size)))[0],
                  "far": draw_robots(mu, tau, 1, z=3.0 * rng.choice([-1.0, 1.0], (1, mu.size)))[0]}
        priors = {"default": None, "fleet": pop.prior(), "fleet_x2": pop.prior(inflate=2.0)}
        out["new"] = []
        for kind, log_k in robots.items():
            for arm, prior in priors.items():
                cfg = campaign_config(rig, np.exp(log_k), noise_seed=7000 + seed, seed=seed, prior=prior, target=0.10, max_experiments=60)
                res = run_campaign(cfg, d / f"{kind}-{arm}.db", progress=False)
                fs = res.summary()
                k = np.exp(log_k)
                cov = [bool(fs["ci_low"].iloc[j] <= k[j] <= fs["ci_high"].iloc[j]) for j in range(k.size)]
                m = res.posterior.log_k_draws().mean(axis=0)
                out["new"].append({"robot": kind, "prior": arm, "experiments_to_target": res.experiments_to_target(), "n_experiments": res.n_experiments,
                                   "reached_target": bool(res.reached_target), "covered": cov, "error_log_k": (m - log_k).tolist(),
                                   "z": ((log_k - mu) / tau).tolist()})
        out["new_wall_s"] = time.perf_counter() - t0 - out["fleet_wall_s"]
        # ---- wear
        if args.wear:
            t1 = time.perf_counter()
            wman = simulate_fleet(d / "wear", n_robots=4, n_aged=2, loss=0.15, years=3.0, seed=10_000 + seed, spread=args.spread, rig=rig,
                                  target=args.wear_target, max_experiments=150,
                                  population=(mu, tau), robot_prefix=f"wear-s{seed}")
            wrecs = load_records(d / "wear")
            wt = wear_table(wrecs, pop, drop=args.drop, prob=0.95)
            aged = {r["robot_id"]: r["aged_joint"] for r in wman["robots"]}
            rows = []
            for r in wt.itertuples(index=False):
                aj = aged.get(r.robot_id)
                rows.append({"robot_id": r.robot_id, "joint": int(r.joint), "aged": aj == r.joint, "robot_aged": aj is not None,
                             "drop_median": r.drop_median, "p_drop": r.p_drop, "flagged": bool(r.flagged), "informed": bool(r.informed)})
            out["wear"] = rows
            out["wear_records"] = [_record_dict(r) for r in wrecs]
            out["wear_experiments"] = [c["experiments"] for c in wman["campaigns"]]
            out["wear_settings"] = {"campaign_target": args.wear_target, "drop": args.drop, "loss": 0.15, "years": 3.0}
            out["wear_wall_s"] = time.perf_counter() - t1
    out["wall_s"] = time.perf_counter() - t0
    out["settings"] = {"warmup": args.warmup, "samples": args.samples, "chains": args.chains, "robots": args.robots, "spread": args.spread}
    return out


def _worker(seeds, args, work: Path):
    for s in seeds:
        p = work / f"seed{s:03d}.json"
        if p.is_file():
            continue
        res = run_seed(s, args)
        p.write_text(json.dumps(res))
        print(f"seed {s}: {res['wall_s']:.0f} s", flush=True)


def summarize(work: Path, args) -> dict:
    seeds = [json.loads(p.read_text()) for p in sorted(work.glob("seed*.json"))]
    cap = 60

    def n_of(r):
        return math.inf if r["experiments_to_target"] is None else r["experiments_to_target"]

    summ = {"seeds": len(seeds)}
    for kind in ("typical", "far"):
        rows = {arm: [next(x for x in s["new"] if x["robot"] == kind and x["prior"] == arm) for s in seeds] for arm in ARMS}
        d = {}
        for arm in ARMS:
            n = np.array([n_of(r) for r in rows[arm]], float)
            cov = np.array([r["covered"] for r in rows[arm]], bool)
            d[arm] = {"median_experiments": float(np.median(n)), "experiments": [None if math.isinf(v) else int(v) for v in n],
                      "coverage": float(cov.mean()), "coverage_per_joint": cov.mean(axis=0).tolist(),
                      "rms_error_log_k": float(np.sqrt(np.mean(np.square([r["error_log_k"] for r in rows[arm]]))))}
            if arm != "default":
                ratio = np.array([n_of(a) / n_of(b) for a, b in zip(rows[arm], rows["default"])])
                d[arm]["median_ratio_to_default"] = float(np.median(ratio))
                d[arm]["ratio_of_medians"] = float(np.median(n) / np.median([n_of(r) for r in rows["default"]]))
        ncov = cov.size
        d["coverage_band_95"] = _binom_band(ncov, 0.95)
        summ[kind] = d
    mu_cov = np.array([s["population"]["mu_covered"] for s in seeds], bool)
    tau_cov = np.array([s["population"]["tau_covered"] for s in seeds], bool)
    summ["population"] = {"mu_covered_all_joints_fraction": float(mu_cov.all(axis=1).mean()), "mu_coverage_per_joint": mu_cov.mean(axis=0).tolist(),
                          "mu_coverage": float(mu_cov.mean()), "tau_coverage": float(tau_cov.mean()),
                          "max_r_hat": float(max(s["population"]["info"].get("r_hat_max", np.nan) for s in seeds)),
                          "r_hat_max_per_seed": [float(s["population"]["info"].get("r_hat_max", np.nan)) for s in seeds],
                          "ess_min": float(min(s["population"]["info"].get("ess_min", np.nan) for s in seeds)),
                          "divergences": int(sum(s["population"]["info"].get("divergences", 0) for s in seeds))}
    wear = [r for s in seeds for r in s.get("wear", [])]
    if wear:
        aged = [r for r in wear if r["aged"]]
        unaged_robot = [r for r in wear if not r["robot_aged"]]
        other_aged = [r for r in wear if r["robot_aged"] and not r["aged"]]
        summ["wear"] = {"seeds": sum(1 for s in seeds if s.get("wear")), "aged_joints": len(aged), "aged_flagged": sum(r["flagged"] for r in aged),
                        "unaged_robot_joints": len(unaged_robot), "unaged_robot_flagged": sum(r["flagged"] for r in unaged_robot),
                        "aged_robot_other_joints": len(other_aged), "aged_robot_other_flagged": sum(r["flagged"] for r in other_aged),
                        "aged_p_drop_min": float(min(r["p_drop"] for r in aged)), "aged_drop_median": float(np.median([r["drop_median"] for r in aged])),
                        "drop_threshold": args.drop, "campaign_target": args.wear_target,
                        "median_campaign_experiments": float(np.median([e for s in seeds for e in s.get("wear_experiments", [])]))}
    t = summ["typical"]
    summ["checks"] = {
        "fleet_ratio_le_0.6": t["fleet"]["median_ratio_to_default"] <= 0.6,
        "fleet_coverage_in_band": t["coverage_band_95"][0] <= t["fleet"]["coverage"],
        "mu_covered_every_joint_every_seed": bool(mu_cov.all()),
        "every_aged_joint_flagged": bool(wear) and summ["wear"]["aged_flagged"] == summ["wear"]["aged_joints"],
        "no_unaged_robot_joint_flagged": bool(wear) and summ["wear"]["unaged_robot_flagged"] == 0,
    }
    pred_sd = np.array([s["population"]["pred_sd"] for s in seeds])
    bound = information_bound(0.10, args.spread, float(np.median(pred_sd)))
    summ["information_arithmetic"] = bound
    notes = ["fast paths: every campaign's final fit is the loop's Laplace approximation (final_method='laplace', sigma known); "
             "the population model is NUTS (numpyro, chains vectorised) on the campaigns' Gaussian posterior summaries",
             f"seeds run: {len(seeds)} (asked: see settings; the command below reruns and extends them, --summarize rebuilds)",
             bound["note"]]
    mixed = sorted({json.dumps(s.get("settings")) for s in seeds})
    if len(mixed) > 1:
        notes.append(f"WARNING: the seeds were run with different settings: {mixed}")
    return {"benchmark": "fleet_benchmark", "notes": notes, "settings": {k: v for k, v in vars(args).items() if k != "summarize"}, "summary": summ,
            "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "loadavg_end": list(os.getloadavg())},
            "rows": seeds}


def information_bound(target: float, spread: float, pred_sd: float, prob: float = 0.95, default_sd: float = math.log(10.0)) -> dict:
    r"""The least n(fleet)/n(default) a prior can give, from the campaign's own stop rule.

    The stop rule (:func:`stiffbayes.campaign.results.relative_halfwidths`, ``target_reached``):
    every identifiable joint's h = (k_hi − k_lo) / (2 k_med) ≤ target, the equal-tailed
    ``prob`` interval of k. For a Gaussian log-k posterior of sd s, k_med = e^m and
    k_hi/lo = e^{m ± z s} (z = Φ⁻¹((1 + prob)/2)), so h = sinh(z s): the rule is
    s ≤ s_t = asinh(target) / z. In the linear-Gaussian limit (each experiment adds the
    same Fisher information I to the joint that decides the stop), a campaign from a prior
    of sd s_p needs n = (1/s_t² − 1/s_p²) / I, so against the default prior (sd log 10)

    .. math:: n_{fleet}/n_{default} = (1/s_t^2 - 1/s_p^2) / (1/s_t^2 - 1/s_0^2),

    evaluated at s_p = τ = sqrt(log(1 + spread²)) (a population known exactly: the best any
    fleet prior can do) and at the fleet prior actually used (the predictive sd, which adds
    Var μ and the uncertainty of τ). Also the spread at which this bound is ``0.6``.
    """
    from scipy.stats import norm

    z = float(norm.ppf(0.5 + prob / 2))
    s_t = math.asinh(target) / z
    tau = math.sqrt(math.log1p(spread**2))

    def ratio(sp):
        return (1 / s_t**2 - 1 / sp**2) / (1 / s_t**2 - 1 / default_sd**2)

    # the prior sd at which ratio = 0.6, and the spread of k it is
    sp06 = 1.0 / math.sqrt(1 / s_t**2 - 0.6 * (1 / s_t**2 - 1 / default_sd**2))
    out = {"stop_rule": f"every identifiable joint: (k_hi - k_lo) / (2 k_med) <= {target:g}, equal-tailed {prob:g} interval",
           "z": z, "s_t": s_t, "s_t_naive_target_over_z": target / z, "tau_true": tau, "median_predictive_sd": pred_sd,
           "bound_known_population": ratio(tau), "bound_fleet_prior_used": ratio(pred_sd),
           "data_share_of_final_precision_known_population": 1 - s_t**2 / tau**2,
           "prior_sd_for_ratio_0.6": sp06, "spread_for_ratio_0.6": math.sqrt(math.expm1(sp06**2))}
    out["note"] = (f"information bound from the stop rule h = sinh(z s) <= {target:g}: s_t = asinh({target:g})/{z:.4f} = {s_t:.5f} in log k; "
                   f"a prior of sd s_p leaves the data (1/s_t^2 - 1/s_p^2) of the precision, so n_fleet/n_default >= "
                   f"{ratio(tau):.3f} with the population known exactly (s_p = tau = {tau:.4f}, spread {100 * spread:g} %) and "
                   f"{ratio(pred_sd):.3f} with the fleet prior used (median predictive sd {pred_sd:.4f}); the target 0.6 needs "
                   f"s_p <= {sp06:.4f}, a spread of {100 * out['spread_for_ratio_0.6']:.1f} % (linear-Gaussian limit, constant "
                   "information per experiment; integer experiment counts scatter a per-seed ratio around it)")
    return out


def _binom_band(n, p):
    from scipy.stats import binom

    return [float(binom.ppf(0.025, n, p) / n), float(binom.ppf(0.975, n, p) / n)]


def figure(doc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = doc["summary"]
    seeds = doc["rows"]
    fig, ax = plt.subplots(1, 4, figsize=(17, 4.2))
    for i, kind in enumerate(("typical", "far")):
        data = [[np.nan if v is None else v for v in s[kind][arm]["experiments"]] for arm in ARMS]
        ax[i].boxplot([np.asarray(x)[np.isfinite(x)] for x in data], tick_labels=[f"{a}\ncov {100 * s[kind][a]['coverage']:.0f}%" for a in ARMS])
        for j, x in enumerate(data):
            ax[i].plot(np.full(len(x), j + 1) + np.linspace(-0.15, 0.15, len(x)), x, "o", ms=3, alpha=0.6)
        ax[i].set_title(f"{kind} new robot: experiments to ±10 %")
        ax[i].set_ylabel("experiments")
    mu = np.array([[(r["population"]["mu_low"][j], r["population"]["mu_high"][j], r["population"]["mu_true"][j]) for j in range(6)] for r in seeds])
    for j in range(6):
        c = mu[:, j, 2]
        ax[2].vlines(j + np.linspace(-0.3, 0.3, len(seeds)), mu[:, j, 0] - c, mu[:, j, 1] - c, color=f"C{j}", alpha=0.7)
    ax[2].axhline(0, color="k", lw=0.8)
    ax[2].set_title("95 % interval of μ_j − hidden μ_j (per seed)")
    ax[2].set_xticks(range(6), [f"j{j + 1}" for j in range(6)])
    wear = [r for x in seeds for r in x.get("wear", [])]
    if wear:
        for lab, sel, col in (("aged joint (−15 %)", lambda r: r["aged"], "C3"), ("other joints, aged robots", lambda r: r["robot_aged"] and not r["aged"], "C1"),
                              ("unaged robots", lambda r: not r["robot_aged"], "C0")):
            v = [r["drop_median"] for r in wear if sel(r)]
            p = [r["p_drop"] for r in wear if sel(r)]
            ax[3].plot(v, p, "o", ms=3, color=col, label=lab, alpha=0.7)
        ax[3].axhline(0.95, color="k", ls="--", lw=0.8)
        ax[3].set_xlabel("posterior median drop")
        ax[3].set_ylabel(f"P(drop > {100 * s['wear']['drop_threshold']:.0f} %)")
        ax[3].legend(fontsize=7)
        ax[3].set_title("wear flags")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--seed-start", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--robots", type=int, default=12)
    ap.add_argument("--spread", type=float, default=0.15)
    ap.add_argument("--warmup", type=int, default=1000)
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--wear", type=int, default=1, help="1: run the wear part (0: skip)")
    ap.add_argument("--wear-target", type=float, default=0.05)
    ap.add_argument("--drop", type=float, default=0.05)
    ap.add_argument("--work", type=Path, default=Path("/tmp/fleet_benchmark"))
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--summarize", action="store_true", help="only rebuild the JSON and figure from --work")
    args = ap.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if not args.summarize:
        seeds = list(range(args.seed_start, args.seed_start + args.seeds))
        if args.jobs > 1:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            procs = [ctx.Process(target=_worker, args=(seeds[i:: args.jobs], args, args.work)) for i in range(args.jobs)]
            for p in procs:
                p.start()
            for p in procs:
                p.join()
        else:
            _worker(seeds, args, args.work)
    doc = summarize(args.work, args)
    doc["wall_s"] = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    doc["settings"] = {k: str(v) if isinstance(v, Path) else v for k, v in doc["settings"].items()}
    (args.out / "fleet_benchmark.json").write_text(json.dumps(doc, indent=1))
    figure(doc, args.out / "fleet_benchmark.png")
    print(json.dumps(doc["summary"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Frequentist checks of the Bayesian fits on replicate simulations.

1. **Coverage**: a fixed truth (the shipped data set's k), a fixed design (UR5, point
   tracker at (0.1, 0, 0.05) m, 20 horizontal 40 N pulls + 20 hanging 4 kg masses = 120
   readings, σ = 1e-5 m known), N replicate data sets. The noise-free readings come
   from the exact simulator (:class:`stiffbayes.hardware.sim.SimulatedRobot`, gravity
   on, σ = 0), and each replicate adds N(0, σ²) to every differential reading — the
   distribution the simulated sensor produces (σ/√2 on each of the two absolute
   readings). The fit uses the default prior and the *linear* model (so the check
   includes the linearisation error). The 95 % equal-tailed interval of each joint
   must cover the truth in a fraction inside the 99 % binomial band of Bin(N, 0.95).
2. **Concentration**: the mean relative half-width and the mean |log(median / truth)|
   for 5..160 experiments (exact-linear, 50 replicates each): both shrink like 1/√N.
3. **Uninformed joint**: the tracked point on joint 6's axis: k6 is flagged not
   identified and its posterior sd of log k stays the prior's (log 10).

Usage::

    .venv/bin/python experiments/coverage.py [--n 200] [--methods nuts,laplace,exact-linear]
        [--out experiments/results]

writes ``coverage.json`` and ``coverage.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
K_TRUE = np.array([1.3e5, 9.0e4, 6.0e4, 1.6e4, 1.2e4, 1.0e4])
SIGMA = 1e-5


def exact_readings(n_exp: int, *, seed: int = 7, offset=(0.1, 0.0, 0.05)):
    """Noise-free exact differential readings of the coverage design: a Dataset."""
    import stiffbayes as sb
    from stiffbayes.data import table as data
    from stiffbayes.hardware.sim import SimulatedRobot
    from stiffbayes.mechanics import loads, sensors

    robot = sb.load_robot("ur5")
    rng = np.random.default_rng(seed)
    q = rng.uniform(-2.2, 2.2, (n_exp, 6))
    pull = loads.ForcePull(40.0, (1.0, 0.4, 0.2), (0.2, 0.1, 0.0))
    mass = loads.HangingMass(4.0, (0.3, 0.0, 0.1))
    sim = SimulatedRobot(robot, K_TRUE, seed=seed)
    tr0 = sensors.PointTracker(offset, sigma=0.0)
    vals, ws = [], []
    for i in range(n_exp):
        ld = pull if i % 2 == 0 else mass
        u, l = sim.measure(q[i], ld, tr0)
        vals.append(np.asarray(sensors.differential(tr0, u, l)))
        ws.append(np.asarray(loads.wrench_base(robot, ld, q[i])))
    tr = sensors.PointTracker(offset, sigma=SIGMA)
    return data.make_dataset(robot, {"tracker": tr}, q, np.array(ws), {"tracker": np.array(vals)}, loads={"pull": pull, "mass": mass})


def replicate_designs(ds, n: int, seed: int):
    """The design of ``ds`` and n noisy replicates of its values: (design, prior, values (n, m))."""
    from stiffbayes.inference.model import design_from_dataset
    from stiffbayes.inference.priors import default_prior

    prior = default_prior(ds.meta.robot)
    design = design_from_dataset(ds, prior)
    y0 = np.asarray(design.value)[design.rows()]
    noise = SIGMA * np.random.default_rng(seed).standard_normal((n, y0.size))
    return design, prior, y0[None] + noise


def coverage(method: str, n: int, seed: int, prob: float = 0.95, nuts=None):
    from stiffbayes.inference.fits import sample_design

    design, prior, ys = replicate_designs(exact_readings(40), n, seed)
    sizes = (nuts or dict(num_chains=4, num_samples=500, num_warmup=500)) if method in ("nuts", "emcee") else dict(num_chains=1, num_samples=4000)
    lo_q, hi_q = (1 - prob) / 2, (1 + prob) / 2
    hits = np.zeros((n, 6), bool)
    widths = np.zeros((n, 6))
    t0 = time.perf_counter()
    for i in range(n):
        samples, _, _ = sample_design(design.with_values(ys[i]), prior, method=method, seed=seed + i, **sizes)
        k = np.exp(samples["log_k"].reshape(-1, 6))
        lo, med, hi = np.quantile(k, [lo_q, 0.5, hi_q], axis=0)
        hits[i] = (lo <= K_TRUE) & (K_TRUE <= hi)
        widths[i] = (hi - lo) / (2 * med)
    from scipy import stats

    band = stats.binom.interval(0.99, n, prob)
    count = hits.sum(0)
    return {
        "method": method,
        "n_replicates": n,
        "prob": prob,
        "covered": count.tolist(),
        "rate": (count / n).tolist(),
        "band_99": [int(band[0]), int(band[1])],
        "inside_band": bool(np.all((count >= band[0]) & (count <= band[1]))),
        "mean_rel_halfwidth": widths.mean(0).tolist(),
        "wall_s": time.perf_counter() - t0,
    }


def concentration(sizes=(5, 10, 20, 40, 80, 160), n_rep: int = 50, seed: int = 11):
    """Mean relative half-width and error vs the number of experiments (exact-linear)."""
    from stiffbayes.inference.fits import sample_design

    full = exact_readings(max(sizes), seed=13)
    out = []
    for e in sizes:
        from stiffbayes.data import table as data

        sub = data.Dataset(frame=full.frame[full.frame.experiment < e].reset_index(drop=True), meta=full.meta)
        design, prior, ys = replicate_designs(sub, n_rep, seed + e)
        rel, err = [], []
        for i in range(n_rep):
            samples, _, _ = sample_design(design.with_values(ys[i]), prior, method="exact-linear", num_chains=1, num_samples=2000, seed=i)
            k = np.exp(samples["log_k"].reshape(-1, 6))
            lo, med, hi = np.quantile(k, [0.025, 0.5, 0.975], axis=0)
            rel.append((hi - lo) / (2 * med))
            err.append(np.abs(np.log(med / K_TRUE)))
        out.append({"n_experiments": e, "n_readings": 3 * e, "mean_rel_halfwidth": np.mean(rel, 0).tolist(), "mean_abs_log_error": np.mean(err, 0).tolist()})
    return out


def uninformed(seed: int = 3):
    """The tracked point on joint 6's axis: flag and prior width of k6 (NUTS)."""
    from stiffbayes.inference.fits import fit

    ds = exact_readings(20, offset=(0.0, 0.0, 0.05))
    post = fit(ds, method="nuts", num_chains=4, num_samples=500, num_warmup=500, seed=seed, progress=False)
    lk = post.log_k_draws()
    return {
        "identified": post.identified.tolist(),
        "posterior_sd_log_k6": float(lk[:, 5].std()),
        "prior_sd_log_k6": math.log(10.0),
        "posterior_mean_log_k6": float(lk[:, 5].mean()),
        "prior_mean_log_k6": float(np.log(np.asarray(ds.meta.robot.nominal_stiffness)[5])),
        "summary_identified_6": bool(post.summary(warn=False)["identified"].iloc[5]),
    }


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(11, 3.8))
    cov = res["coverage"]
    for i, c in enumerate(cov):
        x = np.arange(6) + 0.8 * i / max(len(cov), 1) - 0.3
        axs[0].bar(x, c["rate"], width=0.8 / max(len(cov), 1), label=c["method"])
        lo, hi = (b / c["n_replicates"] for b in c["band_99"])
        axs[0].hlines([lo, hi], x.min() - 0.1, x.max() + 0.1, colors="k", lw=0.6, linestyles=":")
    axs[0].axhline(0.95, color="k", lw=0.8)
    axs[0].set_ylim(0.8, 1.0)
    axs[0].set_xticks(range(6), [f"k{j}" for j in range(1, 7)])
    axs[0].set_ylabel("coverage of the 95 % interval")
    axs[0].legend(fontsize=8)
    conc = res["concentration"]
    n = np.array([c["n_readings"] for c in conc])
    w = np.array([c["mean_rel_halfwidth"] for c in conc])
    for j in range(6):
        axs[1].loglog(n, w[:, j], "o-", label=f"k{j + 1}")
    axs[1].loglog(n, w[0].mean() * np.sqrt(n[0] / n), "k--", label="∝ 1/√N")
    axs[1].set_xticks(n, [str(v) for v in n])
    axs[1].minorticks_off()
    axs[1].set_xlabel("readings")
    axs[1].set_ylabel("mean relative half-width (95 %)")
    axs[1].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--methods", default="nuts,laplace,exact-linear")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(RESULTS))
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {"k_true": K_TRUE.tolist(), "sigma": SIGMA, "coverage": []}
    for m in a.methods.split(","):
        c = coverage(m, a.n, a.seed)
        res["coverage"].append(c)
        print(f"{m:13s} covered {c['covered']} of {a.n} (99 % band {c['band_99']}): {'inside' if c['inside_band'] else 'OUTSIDE'}"
              f"  [{c['wall_s']:.0f} s]", flush=True)
    res["concentration"] = concentration()
    for c in res["concentration"]:
        print(f"{c['n_readings']:4d} readings: mean rel. half-width {np.round(c['mean_rel_halfwidth'], 3).tolist()}")
    res["uninformed"] = uninformed()
    u = res["uninformed"]
    print(f"uninformed joint 6: identified={u['identified'][5]}, posterior sd log k6 = {u['posterior_sd_log_k6']:.3f} "
          f"(prior {u['prior_sd_log_k6']:.3f})")
    w = np.array([c["mean_rel_halfwidth"] for c in res["concentration"]])
    n = np.array([c["n_readings"] for c in res["concentration"]])
    slope = np.polyfit(np.log(n), np.log(w.mean(1)), 1)[0]
    res["concentration_slope"] = float(slope)
    print(f"half-width ~ N^{slope:.2f} (1/sqrt(N): -0.5)")
    ok = all(c["inside_band"] for c in res["coverage"]) and not u["identified"][5] and abs(u["posterior_sd_log_k6"] / u["prior_sd_log_k6"] - 1) < 0.1
    res["all_pass"] = bool(ok)
    (out / "coverage.json").write_text(json.dumps(res, indent=1) + "\n")
    plot(res, out / "coverage.png")
    print(f"all checks pass: {ok}; wrote {out / 'coverage.json'} and {out / 'coverage.png'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

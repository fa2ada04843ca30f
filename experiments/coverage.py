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
        [--out experiments/results] [--workers N | --scheduler tcp://host:8786 | --serial]

runs the replicates of 1 and 2 on a local Dask cluster (one worker per core) unless
``--serial`` or ``--scheduler`` says otherwise (experiments/_replicates.py; the results
are bit-identical either way: ``replicates_sha256`` in the JSON); writes ``coverage.json`` and ``coverage.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

if str(Path(__file__).resolve().parent) not in sys.path:  # _replicates.py lies beside this script
    sys.path.insert(0, str(Path(__file__).resolve().parent))
import _replicates  # noqa: E402 - the replicate runner (serial, LocalCluster or a Dask scheduler)

_replicates.pin_threads()  # the workers' thread settings here too, before NumPy/JAX load: same bits serial or not

import numpy as np  # noqa: E402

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


def _coverage_replicate(design, prior, y0, method, sizes, seed, n, prob, i):
    """Replicate i of the coverage study: (covered (6,), relative half-width (6,)).

    Its noise is row i of the study's one (n, m) normal draw (seeded ``seed``) and its fit
    is seeded ``seed + i``: a function of i alone, wherever it runs.
    """
    from stiffbayes.inference.fits import sample_design

    noise = SIGMA * np.random.default_rng(seed).standard_normal((n, y0.size))[i]
    samples, _, _ = sample_design(design.with_values(y0 + noise), prior, method=method, seed=seed + i, **sizes)
    k = np.exp(samples["log_k"].reshape(-1, 6))
    lo, med, hi = np.quantile(k, [(1 - prob) / 2, 0.5, (1 + prob) / 2], axis=0)
    return (lo <= K_TRUE) & (K_TRUE <= hi), (hi - lo) / (2 * med)


def coverage(method: str, n: int, seed: int, prob: float = 0.95, nuts=None, replicates=None):
    """Coverage of the 95 % intervals over n replicates; ``replicates``: map_replicates options (serial)."""
    import functools

    from stiffbayes.inference.model import design_from_dataset
    from stiffbayes.inference.priors import default_prior

    ds = exact_readings(40)
    prior = default_prior(ds.meta.robot)
    design = design_from_dataset(ds, prior)
    y0 = np.asarray(design.value)[design.rows()]
    sizes = (nuts or dict(num_chains=4, num_samples=500, num_warmup=500)) if method in ("nuts", "emcee") else dict(num_chains=1, num_samples=4000)
    t0 = time.perf_counter()
    fn = functools.partial(_coverage_replicate, design, prior, y0, method, sizes, seed, n, prob)
    reps = _replicates.map_replicates(fn, range(n), **(replicates or {"serial": True}))
    hits = np.array([r[0] for r in reps]).reshape(n, 6)
    widths = np.array([r[1] for r in reps]).reshape(n, 6)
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
        "replicates_sha256": _replicates.digest(reps),
        "wall_s": time.perf_counter() - t0,
    }


def _concentration_replicate(designs, prior, y0s, seed, n_rep, sizes, flat):
    """Replicate ``flat = s * n_rep + i`` of the concentration study: (rel. half-width, |log error|)."""
    from stiffbayes.inference.fits import sample_design

    s, i = divmod(flat, n_rep)
    e, design, y0 = sizes[s], designs[s], y0s[s]
    y = y0 + SIGMA * np.random.default_rng(seed + e).standard_normal((n_rep, y0.size))[i]
    samples, _, _ = sample_design(design.with_values(y), prior, method="exact-linear", num_chains=1, num_samples=2000, seed=i)
    k = np.exp(samples["log_k"].reshape(-1, 6))
    lo, med, hi = np.quantile(k, [0.025, 0.5, 0.975], axis=0)
    return (hi - lo) / (2 * med), np.abs(np.log(med / K_TRUE))


def concentration(sizes=(5, 10, 20, 40, 80, 160), n_rep: int = 50, seed: int = 11, replicates=None):
    """Mean relative half-width and error vs the number of experiments (exact-linear)."""
    import functools

    from stiffbayes.data import table as data
    from stiffbayes.inference.model import design_from_dataset
    from stiffbayes.inference.priors import default_prior

    full = exact_readings(max(sizes), seed=13)
    prior = default_prior(full.meta.robot)
    designs, y0s = [], []
    for e in sizes:
        sub = data.Dataset(frame=full.frame[full.frame.experiment < e].reset_index(drop=True), meta=full.meta)
        designs.append(design_from_dataset(sub, prior))
        y0s.append(np.asarray(designs[-1].value)[designs[-1].rows()])
    fn = functools.partial(_concentration_replicate, designs, prior, y0s, seed, n_rep, tuple(sizes))
    reps = _replicates.map_replicates(fn, range(len(sizes) * n_rep), **(replicates or {"serial": True}))
    out = []
    for s, e in enumerate(sizes):
        rel = [r[0] for r in reps[s * n_rep:(s + 1) * n_rep]]
        err = [r[1] for r in reps[s * n_rep:(s + 1) * n_rep]]
        out.append({"n_experiments": e, "n_readings": 3 * e, "mean_rel_halfwidth": np.mean(rel, 0).tolist(), "mean_abs_log_error": np.mean(err, 0).tolist()})
    return out, _replicates.digest(reps)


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
    ap.add_argument("--name", default="coverage", help="stem of the JSON and PNG written (default coverage)")
    _replicates.add_arguments(ap)
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    opts = _replicates.options(a)
    res = {"k_true": K_TRUE.tolist(), "sigma": SIGMA, "replicates_ran": _replicates.describe(opts), "coverage": []}
    t_start = time.perf_counter()
    with _replicates.session(opts) as rep:
        for m in a.methods.split(","):
            c = coverage(m, a.n, a.seed, replicates=rep)
            res["coverage"].append(c)
            print(f"{m:13s} covered {c['covered']} of {a.n} (99 % band {c['band_99']}): {'inside' if c['inside_band'] else 'OUTSIDE'}"
                  f"  [{c['wall_s']:.0f} s]", flush=True)
        res["concentration"], res["concentration_sha256"] = concentration(replicates=rep)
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
    res["wall_s"] = time.perf_counter() - t_start
    print(f"study wall time {res['wall_s']:.1f} s ({res['replicates_ran']})")
    (out / f"{a.name}.json").write_text(json.dumps(res, indent=1) + "\n")
    plot(res, out / f"{a.name}.png")
    print(f"all checks pass: {ok}; wrote {out / (a.name + '.json')} and {out / (a.name + '.png')}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

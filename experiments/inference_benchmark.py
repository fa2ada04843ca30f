"""Inference benchmark (all in one run): NUTS vs emcee, fit-time scaling, Laplace latency.

Model: UR5, 6 joints, a point tracker at (0.1, 0, 0.05) m (σ = 2e-6 m known), half
horizontal 40 N pulls, half 4 kg hanging masses; linear forward model, default prior.

1. **NUTS vs emcee** on the same model and data (60 readings): effective samples per
   second, ESS = the smallest bulk ESS over the six log k_j (arviz; emcee's walkers as
   chains, cross-checked with emcee's autocorrelation time), time = the sampling wall
   time after compilation (the compile-inclusive figure is reported too).
   NUTS: 4 chains x (1000 warmup + 1000 draws), ``chain_method="vectorized"`` (one
   process; no ``set_host_device_count`` needed, which would have to run before JAX
   starts). emcee: 32 walkers x (1000 burn-in + 5000 steps), ``vectorize=True``.
2. **Full NUTS fit wall time** including compilation (the first fit in the process) for
   60 readings — target <= 20 s on the 2-core CPU — and the fit time (first call and
   cached) for 10, 100 and 1000 readings.
3. **Laplace update latency** after compilation: ``laplace_update`` adding one
   experiment (3 readings) at a time to a 30-experiment campaign (rows stay in one
   padded bucket) — target <= 50 ms.

Run: ``.venv/bin/python experiments/inference_benchmark.py`` -> prints the figures and
writes ``experiments/results/inference_benchmark.json``.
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

RESULTS = Path(__file__).resolve().parent / "results"
K_TRUE = np.array([1.2e5, 0.8e5, 4.0e4, 1.5e4, 0.9e4, 1.1e4])
SIGMA = 2e-6


def dataset(n_readings: int, seed: int = 0):
    import stiffbayes as sb
    from stiffbayes.data import table as data
    from stiffbayes.mechanics import loads, sensors

    robot = sb.load_robot("ur5")
    n_exp = max(1, int(np.ceil(n_readings / 3)))
    rng = np.random.default_rng(seed)
    q = rng.uniform(-2.2, 2.2, (n_exp, 6))
    pull = loads.ForcePull(40.0, (1.0, 0.4, 0.2), (0.2, 0.1, 0.0))
    mass = loads.HangingMass(4.0, (0.3, 0.0, 0.1))
    half = (n_exp + 1) // 2
    w = np.concatenate([np.asarray(loads.wrench_base(robot, pull, q[:half])), np.asarray(loads.wrench_base(robot, mass, q[half:]))])
    tr = sensors.PointTracker((0.1, 0.0, 0.05), sigma=SIGMA)
    y = np.asarray(sensors.design_matrix(robot, tr, q, w)) @ (1 / K_TRUE) + SIGMA * rng.standard_normal((n_exp, 3))
    y = y.reshape(-1)
    y[n_readings:] = np.nan  # exactly n_readings rows
    return data.make_dataset(robot, {"tracker": tr}, q, w, {"tracker": y.reshape(n_exp, 3)})


def min_ess(post) -> float:
    return float(post.summary(warn=False)["ess_bulk"].min())


def bench_nuts_vs_emcee(ds):
    from stiffbayes.inference.fits import fit

    out = {}
    t, c = time.perf_counter(), time.process_time()
    nuts = fit(ds, method="nuts", num_chains=4, num_samples=1000, num_warmup=1000, seed=1, progress=False)
    out["nuts_first_fit_wall_s"] = time.perf_counter() - t
    out["nuts_first_fit_cpu_s"] = time.process_time() - c  # CPU of this process (all its threads)
    t = time.perf_counter()
    nuts = fit(ds, method="nuts", num_chains=4, num_samples=1000, num_warmup=1000, seed=2, progress=False)
    out["nuts_cached_fit_wall_s"] = time.perf_counter() - t
    out["nuts_sampling_s"] = nuts.info["wall_s"]
    out["nuts_min_ess_bulk"] = min_ess(nuts)
    out["nuts_divergences"] = nuts.diagnostics()["divergences"]
    out["nuts_mean_leapfrog_steps"] = float(np.mean(nuts.idata.sample_stats["n_steps"].values))
    out["nuts_ess_per_s"] = out["nuts_min_ess_bulk"] / out["nuts_sampling_s"]
    out["nuts_ess_per_s_incl_compile"] = out["nuts_min_ess_bulk"] / out["nuts_first_fit_wall_s"]

    kw = dict(num_samples=5000, num_warmup=1000, progress=False)
    t = time.perf_counter()
    fit(ds, method="emcee", seed=3, **kw)
    out["emcee_first_fit_wall_s"] = time.perf_counter() - t
    em = fit(ds, method="emcee", seed=4, **kw)
    out["emcee_sampling_s"] = em.info["wall_s"]
    out["emcee_min_ess_bulk"] = min_ess(em)
    tau = em.info.get("autocorr_time_max")
    out["emcee_autocorr_time_max"] = tau
    out["emcee_ess_autocorr"] = (em.num_chains * em.num_draws / tau) if tau else None
    out["emcee_acceptance"] = em.info["acceptance_fraction"]
    out["emcee_ess_per_s"] = out["emcee_min_ess_bulk"] / out["emcee_sampling_s"]
    out["nuts_over_emcee_ess_per_s"] = out["nuts_ess_per_s"] / out["emcee_ess_per_s"]
    return out


def bench_scaling(sizes=(10, 100, 1000)):
    from stiffbayes.inference.fits import fit

    rows = []
    for m in sizes:
        ds = dataset(m, seed=m)
        r = {"n_readings": int(len(ds.frame))}
        for method in ("nuts", "laplace", "exact-linear"):
            kw = dict(num_chains=4, num_samples=1000, num_warmup=1000, progress=False)
            t = time.perf_counter()
            p = fit(ds, method=method, seed=0, **kw)
            first = time.perf_counter() - t
            t = time.perf_counter()
            p = fit(ds, method=method, seed=1, **kw)
            r[method] = {"first_s": first, "cached_s": time.perf_counter() - t, "sampler_s": p.info["wall_s"]}
            if method == "nuts":
                r[method]["min_ess_bulk"] = min_ess(p)
        rows.append(r)
    return rows


def bench_laplace_update(n_start=30, n_updates=10):
    from stiffbayes.data import table as data
    from stiffbayes.inference.laplace import laplace_start, laplace_update

    full = dataset(3 * (n_start + n_updates), seed=99)
    frame = full.frame
    st = laplace_start(data.Dataset(frame=frame[frame.experiment < n_start].reset_index(drop=True), meta=full.meta), num_draws=1000)
    parts = [data.Dataset(frame=frame[frame.experiment == n_start + i].reset_index(drop=True), meta=full.meta) for i in range(n_updates)]
    t = time.perf_counter()
    st = laplace_update(st, parts[0])  # warms the jitted row builder for a single experiment
    first = time.perf_counter() - t
    lat = []
    for p in parts[1:]:
        t = time.perf_counter()
        st = laplace_update(st, p)
        st.u_map.block_until_ready()
        lat.append(time.perf_counter() - t)
    t = time.perf_counter()
    st.posterior()
    post_s = time.perf_counter() - t
    return {
        "rows_after": st.design.n_rows,
        "padded_rows": st.design.n_padded,
        "first_update_s": first,
        "update_latency_ms_median": 1e3 * float(np.median(lat)),
        "update_latency_ms_max": 1e3 * float(np.max(lat)),
        "build_posterior_ms": 1e3 * post_s,
        "converged": bool(st.converged),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(RESULTS))
    a = ap.parse_args(argv)
    t_import = time.perf_counter()
    import jax

    import stiffbayes  # noqa: F401

    res = {
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "jax": jax.__version__, "device": str(jax.devices()[0])},
        "import_s": time.perf_counter() - t_import,
    }
    try:
        res["load_average_start"] = os.getloadavg()
    except OSError:
        pass
    ds60 = dataset(60)
    res["nuts_vs_emcee"] = r = bench_nuts_vs_emcee(ds60)
    print(f"NUTS full fit (4x1000+1000, 60 readings) incl. compile: {r['nuts_first_fit_wall_s']:.1f} s wall, "
          f"{r['nuts_first_fit_cpu_s']:.1f} s CPU (target <= 20 s wall); cached {r['nuts_cached_fit_wall_s']:.2f} s")
    print(f"NUTS : min ESS {r['nuts_min_ess_bulk']:.0f} in {r['nuts_sampling_s']:.2f} s -> {r['nuts_ess_per_s']:.0f} ESS/s "
          f"({r['nuts_ess_per_s_incl_compile']:.0f} incl. compile), divergences {r['nuts_divergences']}")
    print(f"emcee: min ESS {r['emcee_min_ess_bulk']:.0f} (autocorr: {r['emcee_ess_autocorr'] or float('nan'):.0f}) in {r['emcee_sampling_s']:.2f} s "
          f"-> {r['emcee_ess_per_s']:.0f} ESS/s, acceptance {r['emcee_acceptance']:.2f}")
    print(f"NUTS / emcee ESS per second: {r['nuts_over_emcee_ess_per_s']:.1f}x (target >= 5x)")
    res["scaling"] = rows = bench_scaling()
    for row in rows:
        print(f"{row['n_readings']:5d} readings: " + ", ".join(f"{m} {row[m]['first_s']:.1f} s first / {row[m]['cached_s']:.2f} s cached" for m in ("nuts", "laplace", "exact-linear")))
    res["laplace_update"] = lu = bench_laplace_update()
    print(f"Laplace update ({lu['rows_after']} rows, bucket {lu['padded_rows']}): median {lu['update_latency_ms_median']:.1f} ms, "
          f"max {lu['update_latency_ms_max']:.1f} ms (target <= 50 ms); building the Posterior {lu['build_posterior_ms']:.0f} ms")
    res["targets"] = {
        "nuts_ess_per_s_ge_5x_emcee": r["nuts_over_emcee_ess_per_s"] >= 5,
        "nuts_full_fit_le_20s": r["nuts_first_fit_wall_s"] <= 20,
        "laplace_update_le_50ms": lu["update_latency_ms_median"] <= 50,
    }
    try:
        res["load_average_end"] = os.getloadavg()
    except OSError:
        pass
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "inference_benchmark.json").write_text(json.dumps(res, indent=1) + "\n")
    print(f"targets: {res['targets']}; wrote {out / 'inference_benchmark.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Calibration of the model checks (stiffbayes.inference.checks): false alarms and power.

Simulates N well-specified linear data sets (UR5, a point tracker, half force pulls and
half hanging masses at random poses, Gaussian noise of known σ) and fits each with the
exact conjugate posterior (known σ) and with the Laplace approximation (σ inferred);
the rate at which ``checks["misfit"]`` fires is the false-alarm rate (target ≤ 5 %).
Then the power against misspecifications the linear-spring model does not have:

- ``load_scale``: the load of half the experiments is 10 % heavier than the table says;
- ``quadratic``: every joint deflects δq_j = x_j τ_j (1 + |τ_j| / τ_ref,j) with τ_ref,j
  the largest |τ_j| of the data set over 0.2 (a 20 % stiffening curve at the largest torque);
- ``outlier``: one reading 20 σ off;
- ``gravity_joint2``: joint 2 softens with its gravity torque, x_2 (1 + 0.3 (|τ_g,2| − mean) / sd).

Usage: ``python experiments/model_checks_calibration.py [N] [--power M] [--sigma-scale F]
[--out results/model_checks.json] [--workers N | --scheduler tcp://host:8786 | --serial]``
(the data sets are fitted on a local Dask cluster unless ``--serial``; each is seeded by
its index: the same results however they ran, experiments/_replicates.py); ``--timing --out results/model_checks_timing.json``
times a warm fit without and with the checks.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

if str(Path(__file__).resolve().parent) not in sys.path:  # _replicates.py lies beside this script
    sys.path.insert(0, str(Path(__file__).resolve().parent))
import _replicates  # noqa: E402 - the replicate runner (serial, LocalCluster or a Dask scheduler)

_replicates.pin_threads()  # the workers' thread settings here too, before NumPy/JAX load: same bits serial or not

import numpy as np  # noqa: E402

import stiffbayes as sb  # noqa: E402
from stiffbayes.data import table as data  # noqa: E402
from stiffbayes.inference.fits import fit  # noqa: E402
from stiffbayes.inference.priors import default_prior  # noqa: E402
from stiffbayes.kinematics.chain import jacobian_base  # noqa: E402
from stiffbayes.mechanics import loads, sensors  # noqa: E402
from stiffbayes.mechanics.elastostatics import gravity_torques  # noqa: E402

K_TRUE = np.array([1.2e5, 0.8e5, 4.0e4, 1.5e4, 0.9e4, 1.1e4])
SIGMA = 2e-6
KINDS = ("none", "load_scale", "quadratic", "outlier", "gravity_joint2")


def simulate(robot, n_exp, seed, kind="none", *, sigma=SIGMA, sidecar_sigma=True):
    """A data set of ``n_exp`` experiments (3 readings each) with misspecification ``kind``."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-2.2, 2.2, (n_exp, 6))
    pull = loads.ForcePull(40.0, (1.0, 0.4, 0.2), (0.2, 0.1, 0.0))
    mass = loads.HangingMass(4.0, (0.3, 0.0, 0.1))
    half = n_exp // 2
    w = np.concatenate([np.asarray(loads.wrench_base(robot, pull, q[:half])), np.asarray(loads.wrench_base(robot, mass, q[half:]))])
    tr = sensors.PointTracker((0.1, 0.0, 0.05), sigma=sigma if sidecar_sigma else None)
    w_true = w.copy()
    if kind == "load_scale":
        w_true[half:] *= 1.10
    tau = np.einsum("eki,ek->ei", np.asarray(jacobian_base(robot, q)), w_true)
    h = np.asarray(sensors.design_matrix(robot, tr, q, w_true))  # (E, 3, n) = A diag(tau)
    a = h / np.where(np.abs(tau) > 1e-12, tau, 1e-12)[:, None, :]
    x = np.broadcast_to(1.0 / K_TRUE, tau.shape).copy()
    if kind == "quadratic":
        ref = np.max(np.abs(tau), axis=0) / 0.2
        x = x * (1.0 + np.abs(tau) / ref)
    if kind == "gravity_joint2":
        tg = np.abs(np.asarray(gravity_torques(robot, q))[:, 1])
        x[:, 1] *= 1.0 + 0.3 * (tg - tg.mean()) / tg.std()
    y = np.einsum("ekn,en->ek", a, tau * x) + sigma * rng.standard_normal((n_exp, 3))
    truth = {}
    if kind == "outlier":
        i = int(rng.integers(y.size))
        y.reshape(-1)[i] += 20 * sigma
        truth["outlier_experiment"] = i // 3
    return data.make_dataset(robot, {"tracker": tr}, q, w, {"tracker": y}), truth


def _check_replicate(method, kind, n_exp, sigma, i):
    """Data set ``10_000 + i`` of one (method, misspecification): what its model checks said.

    Returns None when the fit refused the data set (e.g. exact-linear on a set that bounds
    no stiffness), else the misfit flag, diagnosis, χ² p, reasons, outliers, truth, wall time.
    """
    robot = sb.load_robot("ur5")
    prior = default_prior(robot, space="compliance")
    ds, truth = simulate(robot, n_exp, 10_000 + i, kind, sigma=sigma, sidecar_sigma=(method == "exact-linear"))
    t0 = time.perf_counter()
    try:
        post = fit(ds, method=method, prior=prior, num_chains=1, num_samples=2000, seed=i, progress=False)
    except sb.StiffbayesError:
        return None
    c = post.checks
    return {"wall": time.perf_counter() - t0, "misfit": bool(c["misfit"]), "diagnosis": c["diagnosis"], "ppc_p": float(c["ppc_p"]),
            "reasons": list(c["reasons"]), "outliers": list(c["outliers"]), "truth": truth}


def run(n_sets, n_exp=20, methods=("exact-linear", "laplace"), kinds=KINDS, n_power=None, sigma=SIGMA, replicates=None):
    """False-alarm rate and power; ``replicates``: keyword arguments of ``_replicates.map_replicates`` (serial)."""
    import functools

    out = {"n_experiments": n_exp, "readings": 3 * n_exp, "sigma": sigma, "results": {}}
    digests = []
    for method in methods:
        for kind in kinds:
            n = n_sets if kind == "none" else (n_power or n_sets)
            reps = _replicates.map_replicates(functools.partial(_check_replicate, method, kind, n_exp, sigma), range(n),
                                              **(replicates or {"serial": True}))
            digests.append(_replicates.digest([r and {k: v for k, v in r.items() if k != "wall"} for r in reps]))
            fired, reasons, ppc, wall, right, failed, diags = 0, {}, [], [], 0, 0, {}
            for c in reps:
                if c is None:
                    failed += 1
                    continue
                wall.append(c["wall"])
                fired += c["misfit"]
                if c["diagnosis"]:
                    lab = c["diagnosis"].split(" (r =")[0]
                    diags[lab] = diags.get(lab, 0) + 1
                ppc.append(c["ppc_p"])
                for r in c["reasons"]:
                    key = r.split(" p =")[0].split(" (")[0].split(" in experiment")[0].split(" with the")[0]
                    key = "".join(ch for ch in key if not ch.isdigit()).strip()
                    reasons[key] = reasons.get(key, 0) + 1
                if kind == "outlier":
                    right += c["outliers"] == [c["truth"]["outlier_experiment"]]
                if kind == "gravity_joint2":
                    right += bool(c["diagnosis"]) and "joint 2" in c["diagnosis"]
            n = n - failed
            res = {"n": n, "failed_fits": failed, "misfit_rate": fired / n, "reasons": reasons, "ppc_p_quantiles": np.quantile(ppc, [0.01, 0.05, 0.5]).tolist(),
                   "fit_wall_s_median": float(np.median(wall)),
                   "diagnoses": dict(sorted(diags.items(), key=lambda kv: -kv[1])[:3])}
            if kind in ("outlier", "gravity_joint2"):
                res["named_right"] = right / n
            out["results"][f"{method}/{kind}"] = res
            print(f"{method:13s} {kind:15s} n={n:4d} misfit rate {fired / n:6.3f}  {reasons}" + (f"  named right {right / n:.3f}" if "named_right" in res else "")
                  + f"  top diagnosis {next(iter(res['diagnoses']), None)}", flush=True)
    out["replicates_sha256"] = _replicates.digest(digests)
    return out


def timing(reps=7):
    """Warm wall time of a fit without and with the checks (same process, same design):
    Laplace (4000 draws) and NUTS (4 chains x 1000) on the shipped table."""
    from stiffbayes.data.examples import example_table_path
    from stiffbayes.data.table import read_table
    from stiffbayes.inference.fits import dataset_check_context, fit_design
    from stiffbayes.inference.model import design_from_dataset
    from stiffbayes.inference.priors import prior_from_meta

    ds = read_table(example_table_path("thesis_like"))
    prior = prior_from_meta(ds.meta)
    out = {}
    for method, kw, n in [("laplace", {}, reps), ("nuts", dict(num_chains=4, num_samples=1000, num_warmup=1000), max(3, reps // 2))]:
        res = {}
        for checks in (False, True, False, True):  # interleaved against drifting machine load
            ts = []
            for r in range(n):
                t0 = time.perf_counter()
                design = design_from_dataset(ds, prior)
                fit_design(design, prior, method=method, robot=ds.meta.robot, sensors=ds.meta.sensors, seed=r,
                           checks=dataset_check_context(ds) if checks else False, **kw)
                ts.append(time.perf_counter() - t0)
            res.setdefault("with" if checks else "without", []).extend(ts[1:])
        w, wo = float(np.median(res["with"])), float(np.median(res["without"]))
        out[method] = {"without_checks_s": wo, "with_checks_s": w, "ratio": w / wo}
        print(f"{method:8s} warm fit: {wo:.3f} s without checks, {w:.3f} s with, ratio {w / wo:.2f}", flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("n", nargs="?", type=int, default=200)
    ap.add_argument("--power", type=int, default=None, help="data sets per misspecification (default n)")
    ap.add_argument("--methods", default="exact-linear,laplace")
    ap.add_argument("--sigma-scale", type=float, default=1.0, help="noise sd as a multiple of 2e-6 m")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "model_checks.json"))
    ap.add_argument("--timing", action="store_true", help="only time a fit without and with the checks")
    _replicates.add_arguments(ap)
    a = ap.parse_args(argv)
    if a.timing:
        out = timing()
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(out, indent=2))
        print(f"wrote {a.out}")
        return
    opts = _replicates.options(a)
    with _replicates.session(opts) as rep:
        out = run(a.n, methods=tuple(a.methods.split(",")), n_power=a.power, sigma=SIGMA * a.sigma_scale, replicates=rep)
    out["replicates_ran"] = _replicates.describe(opts)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    sys.exit(main())

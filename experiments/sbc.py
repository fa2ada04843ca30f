"""Simulation-based calibration (Talts et al. 2018) of the stiffness fits.

For i = 1..N: draw θ_i from the prior, simulate readings y_i from the model (numpyro's
prior predictive of :func:`stiffbayes.inference.model.stiffness_model`), fit y_i, and record the
rank of θ_i among L (thinned, ~independent) posterior draws. If the fit computes the
posterior of the model correctly, every rank is uniform on {0..L}; each parameter's
rank histogram (B bins) is tested with a χ² test (p > 0.01 passes).

The design is fixed and realistic: a UR5, a point tracker at (0.1, 0, 0.05) m, 10
experiments (5 horizontal 40 N pulls, 5 hanging 4 kg masses), 30 readings; σ of the
tracker inferred.

Priors (stated): ``--prior default`` is the package default (log k_j ~ N(log k0_j,
log 10), σ ~ LogNormal(log 1e-5, 2.5)); ``--prior moderate`` (the default of this
script) narrows them to log k_j ~ N(log k0_j, 1) and σ ~ LogNormal(log 1e-5, 1), the
range of a real campaign (deflections of 1e-5..1e-3 m against a 1e-6..1e-4 m sensor).
For ``--method exact-linear`` the prior is the Gaussian compliance prior
(``space="compliance"``, σ known = 1e-5 m): its posterior is exactly conjugate.

Usage::

    .venv/bin/python experiments/sbc.py [--method nuts|laplace|exact-linear] [--n 100]
        [--draws 99] [--bins 10] [--seed 0] [--no-importance] [--out experiments/results]
        [--workers N | --scheduler tcp://host:8786 | --serial]

The data sets are fitted on a local Dask cluster (one worker per core) unless
``--serial`` or ``--scheduler`` says otherwise (experiments/_replicates.py); each is
seeded by its index, so the ranks are the same bit for bit however they ran.

writes ``sbc_<method>.json`` (per parameter: χ², p, counts; pass/fail) and
``sbc_<method>.png`` (rank histograms with the 99 % band of a uniform count).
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

RESULTS = Path(__file__).resolve().parent / "results"


def sbc_design(prior_kind: str = "moderate", *, sigma_known: float | None = None, n_exp: int = 10):
    """The fixed SBC design and its prior: (design, prior, robot)."""
    import stiffbayes as sb
    from stiffbayes.data import table as data
    from stiffbayes.inference.model import design_from_dataset
    from stiffbayes.inference.priors import default_prior
    from stiffbayes.mechanics import loads, sensors

    robot = sb.load_robot("ur5")
    rng = np.random.default_rng(12345)
    q = rng.uniform(-2.2, 2.2, (n_exp, 6))
    half = n_exp // 2
    pull = loads.ForcePull(40.0, (1.0, 0.4, 0.2), (0.2, 0.1, 0.0))
    mass = loads.HangingMass(4.0, (0.3, 0.0, 0.1))
    w = np.concatenate([np.asarray(loads.wrench_base(robot, pull, q[:half])), np.asarray(loads.wrench_base(robot, mass, q[half:]))])
    tr = sensors.PointTracker((0.1, 0.0, 0.05), sigma=sigma_known)
    ds = data.make_dataset(robot, {"tracker": tr}, q, w, {"tracker": np.zeros((n_exp, 3))})
    if prior_kind == "default":
        prior = default_prior(robot)
    elif prior_kind == "moderate":
        prior = default_prior(robot, log_k_sd=1.0, sigma_log_sd=1.0)
    elif prior_kind == "compliance":
        prior = default_prior(robot, log_k_sd=1.0, space="compliance")
    else:
        raise ValueError(f"unknown prior {prior_kind!r}")
    return design_from_dataset(ds, prior), prior, robot


def simulate(design, prior, n: int, seed: int):
    """n draws (θ, y) from the prior predictive: dict of arrays (n, ...)."""
    import jax
    import numpyro

    from stiffbayes.inference.model import stiffness_model
    from stiffbayes.inference.priors import compliance_moments

    if prior.space == "log_k":
        out = numpyro.infer.Predictive(stiffness_model, num_samples=n)(jax.random.PRNGKey(seed), design, prior)
        return {k: np.asarray(v) for k, v in out.items() if k in ("log_k", "sigma", "obs")}
    # compliance prior: x ~ N(m, v) truncated to x > 0, σ known (the exact-linear oracle)
    rng = np.random.default_rng(seed)
    m, sd = compliance_moments(prior)
    x = np.empty((n, m.size))
    for j in range(m.size):
        v = np.empty(0)
        while v.size < n:
            c = m[j] + sd[j] * rng.standard_normal(4 * n)
            v = np.concatenate([v, c[c > 0]])
        x[:, j] = v[:n]
    H = np.asarray(design.H)
    y = x @ H.T + np.asarray(design.sigma)[None] * rng.standard_normal((n, H.shape[0]))
    return {"log_k": -np.log(x), "obs": y}


def ranks_of(draws: np.ndarray, truth: np.ndarray, n_draws: int) -> np.ndarray:
    """Rank of ``truth`` (p,) among ``n_draws`` evenly thinned rows of ``draws`` (S, p)."""
    idx = np.linspace(0, draws.shape[0] - 1, n_draws).round().astype(int)
    return np.sum(draws[idx] < truth[None], axis=0)


def chi2_uniform(ranks: np.ndarray, n_draws: int, bins: int):
    """χ² test of uniform ranks in {0..n_draws}: (counts, statistic, p-value)."""
    from scipy import stats

    counts = np.histogram(ranks, bins=bins, range=(-0.5, n_draws + 0.5))[0]
    expected = ranks.size / bins
    chi2 = float(np.sum((counts - expected) ** 2 / expected))
    return counts, chi2, float(stats.chi2.sf(chi2, bins - 1))


def _sbc_replicate(design, prior, sims, method, sizes, n_draws, seed, i):
    """Data set i of SBC: (ranks, divergences, Pareto k̂ or None); its fit is seeded ``seed + 1000 + i``."""
    from stiffbayes.inference.fits import sample_design

    d = design.with_values(sims["obs"][i])
    samples, stats, info = sample_design(d, prior, method=method, seed=seed + 1000 + i, **sizes)
    draws = samples["log_k"].reshape(-1, design.n_joints)
    truth = sims["log_k"][i]
    if "sigma" in samples:
        draws = np.concatenate([draws, np.log(samples["sigma"].reshape(draws.shape[0], -1))], axis=1)
        truth = np.concatenate([truth, np.log(sims["sigma"][i])])
    div = int(np.sum(stats["diverging"])) if "diverging" in stats else 0
    return ranks_of(draws, truth, n_draws), div, info.get("laplace_psis_khat")


def run_sbc(method="nuts", *, n=100, n_draws=99, bins=10, seed=0, prior_kind=None, nuts=None, progress=False,
            sigma_known=None, fit_prior=None, importance=None, replicates=None):
    """Run SBC; returns a JSON-ready dict (module docstring).

    ``sigma_known``: the tracker's σ [m] is known (default: inferred, except for
    exact-linear: 1e-5). ``fit_prior``: fit with another prior than the one the data
    are drawn from (a negative control: the ranks must then fail). ``importance``:
    the Laplace fit's importance correction (None: its default, on when σ is
    inferred; False: the plain Gaussian approximation, whose σ ranks fail).
    ``replicates``: keyword arguments of ``_replicates.map_replicates`` (default: serial).
    """
    import functools

    if prior_kind is None:
        prior_kind = "compliance" if method == "exact-linear" else "moderate"
    if sigma_known is None and method == "exact-linear":
        sigma_known = 1e-5
    design, prior, _ = sbc_design(prior_kind, sigma_known=sigma_known)
    gen_prior, prior = prior, (prior if fit_prior is None else fit_prior)
    sims = simulate(design, gen_prior, n, seed)
    names = [f"log_k[{j + 1}]" for j in range(design.n_joints)] + [f"sigma[{s}]" for s in design.infer_names]
    nuts = dict(num_chains=4, num_samples=500, num_warmup=500) if nuts is None else nuts
    sizes = nuts if method in ("nuts", "emcee") else dict(num_chains=1, num_samples=max(1000, 10 * n_draws))
    if method == "laplace" and importance is not None:
        sizes = dict(sizes, importance=importance)
    t0 = time.perf_counter()
    fn = functools.partial(_sbc_replicate, design, prior, sims, method, sizes, n_draws, seed)
    reps = _replicates.map_replicates(fn, range(n), progress="SBC" if progress else None, **(replicates or {"serial": True}))
    ranks = np.array([r[0] for r in reps], dtype=int).reshape(n, len(names))
    divergences = sum(r[1] for r in reps)
    khats = [r[2] for r in reps if r[2] is not None]
    params = {}
    for j, nm in enumerate(names):
        counts, chi2, p = chi2_uniform(ranks[:, j], n_draws, bins)
        params[nm] = {"chi2": chi2, "p_value": p, "counts": counts.tolist(), "pass": p > 0.01}
    return {
        "method": method,
        "prior": prior_kind,
        "sigma_known": sigma_known,
        "fit_prior_differs": fit_prior is not None,
        "n_datasets": n,
        "n_draws": n_draws,
        "bins": bins,
        "seed": seed,
        "design": "UR5, point tracker (0.1, 0, 0.05) m, 5 pulls + 5 hanging masses, 30 readings",
        "sampler": sizes,
        "divergences_total": divergences,
        "laplace_importance": None if method != "laplace" else bool(khats),
        "psis_khat": None if not khats else {"median": float(np.median(khats)), "max": float(np.max(khats)),
                                              "above_0.7": int(np.sum(np.asarray(khats) > 0.7))},
        "wall_s": time.perf_counter() - t0,
        "replicates_sha256": _replicates.digest(reps),
        "parameters": params,
        "all_pass": all(v["pass"] for v in params.values()),
        "ranks": ranks.tolist(),
    }


def plot(result: dict, path: Path) -> None:
    """Rank histograms with the 99 % band of a uniform bin count."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy import stats

    params = result["parameters"]
    k = len(params)
    cols = 4
    rows = int(np.ceil(k / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False)
    n, bins = result["n_datasets"], result["bins"]
    lo, hi = stats.binom.interval(0.99, n, 1.0 / bins)
    for ax, (name, v) in zip(axes.flat, params.items()):
        ax.axhspan(lo, hi, color="0.85")
        ax.axhline(n / bins, color="0.5", lw=0.8)
        ax.bar(np.arange(bins), v["counts"], color="C0" if v["pass"] else "C3")
        ax.set_title(f"{name}  p={v['p_value']:.2f}", fontsize=9)
        ax.set_xticks([])
    for ax in list(axes.flat)[k:]:
        ax.axis("off")
    fig.suptitle(f"SBC ranks, {result['method']}, {n} data sets, prior '{result['prior']}'")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="nuts", choices=["nuts", "laplace", "exact-linear", "emcee"])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--draws", type=int, default=99)
    ap.add_argument("--bins", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--prior", default=None, choices=[None, "default", "moderate", "compliance"])
    ap.add_argument("--sigma-known", type=float, default=None, help="the tracker's sigma [m] is known (default: inferred)")
    ap.add_argument("--no-importance", action="store_true",
                    help="laplace: the plain Gaussian approximation, without the importance correction (a control)")
    ap.add_argument("--out", default=str(RESULTS))
    _replicates.add_arguments(ap)
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    opts = _replicates.options(a)
    with _replicates.session(opts) as rep:
        res = run_sbc(a.method, n=a.n, n_draws=a.draws, bins=a.bins, seed=a.seed, prior_kind=a.prior, progress=True,
                      sigma_known=a.sigma_known, importance=False if a.no_importance else None, replicates=rep)
    res["replicates_ran"] = _replicates.describe(opts)
    stem = (f"sbc_{a.method}" + (f"_{a.prior}" if a.prior else "") + ("_sigma_known" if a.sigma_known else "")
            + ("_no_importance" if a.no_importance else ""))
    (out / f"{stem}.json").write_text(json.dumps(res, indent=1) + "\n")
    plot(res, out / f"{stem}.png")
    for nm, v in res["parameters"].items():
        print(f"{nm:14s} chi2 = {v['chi2']:6.2f}  p = {v['p_value']:.3f}  {'ok' if v['pass'] else 'FAIL'}")
    if res["psis_khat"]:
        print(f"Pareto k of the importance correction: median {res['psis_khat']['median']:.2f}, max {res['psis_khat']['max']:.2f}, "
              f"{res['psis_khat']['above_0.7']} above 0.7")
    print(f"{res['method']}: {res['n_datasets']} data sets in {res['wall_s']:.1f} s, divergences {res['divergences_total']}, "
          f"all uniform (p > 0.01): {res['all_pass']}")
    print(f"wrote {out / (stem + '.json')} and {out / (stem + '.png')}")
    return 0 if res["all_pass"] else 1


if __name__ == "__main__":
    sys.exit(main())

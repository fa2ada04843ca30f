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

Models (``--model``, issue 12): ``vjm`` (above), ``hd`` (harmonic-drive three-slope
joints: log k is the middle slope K2, plus per joint log K1/K2, log K3/K2, log T1, log T2
with the catalogue priors of :data:`stiffbayes.inference.models.HD_PRIOR`) and ``links``
(vjm plus the two UR5 tubes, a log factor on each tube's compliance ~ N(0, 0.5²)). For
each, θ is drawn from that model's prior (the moderate log k and σ priors above, the
model's own priors for its extra sites), the readings from that model's own numpyro
program (prior predictive), and the fit is that model's. Every latent site is ranked
(log k, log σ, then the extra sites); ``primary_pass`` is the verdict on log k and σ,
``all_pass`` on every site (with p sites tested at 0.01 a calibrated fit still fails one
with chance 1 - 0.99^p, stated in the JSON as ``chance_one_fails_if_calibrated``).

Runs of record (experiments/results/sbc_<model>.json, NUTS, the posterior itself):

- ``--model links --n 200 --workers 2`` (4 chains x (500 warmup + 500), L = 99, 10 bins):
  232 s on 2 shared cores; every p > 0.29; R̂ ≤ 1.043, 209 divergences in 400k draws.
- ``--model hd --n 100 --draws 49 --bins 10 --chains 2 --warmup 400 --samples 250 --workers 2``
  (L = 49 of 500 draws): 3003 s on 2 shared cores (~60 s per fit; 4 x 1000 would take
  ~2 h). Every rank histogram passes (min p 0.055 over 31 sites, 0.086 over log k and σ),
  but the chains are poor: split R̂ > 1.05 in 43 of 100 data sets (max 2.5), smallest
  ESS < L in 43, divergences in 82 (1823 of 50k draws), ~82 leapfrog steps per draw. The
  pass is therefore weak evidence: the badly mixed directions are the curve's shape
  (prior-dominated on 10 experiments), where two stuck chains still rank uniformly. A
  longer run (4 x 1000, target acceptance 0.9) is the check still owed. The Laplace fit
  of hd, even importance corrected, is no posterior here: its Pareto k̂ is 1.2-2.9 on this
  design (1.2-1.9 on the demo rig's 30 experiments), so it is not used for SBC.

Usage::

    .venv/bin/python experiments/sbc.py [--method nuts|laplace|exact-linear] [--model vjm|hd|links] [--n 100]
        [--draws 99] [--bins 10] [--seed 0] [--no-importance] [--n-exp 10] [--chains 4] [--samples 500]
        [--warmup 500] [--target-accept 0.8] [--out experiments/results]
        [--workers N | --scheduler tcp://host:8786 | --serial]

The data sets are fitted on a local Dask cluster (one worker per core) unless
``--serial`` or ``--scheduler`` says otherwise (experiments/_replicates.py); each is
seeded by its index, so the ranks are the same bit for bit however they ran.

writes ``sbc_<method>.json`` (per parameter: χ², p, counts; pass/fail; for NUTS the chain
diagnostics: largest split R̂, smallest ESS, divergences) and ``sbc_<method>.png`` (rank
histograms with the 99 % band of a uniform count); ``--model hd|links``: ``sbc_<model>``
(NUTS) or ``sbc_<model>_<method>``.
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


def sbc_design(prior_kind: str = "moderate", *, sigma_known: float | None = None, n_exp: int = 10, model: str = "vjm"):
    """The fixed SBC design and its prior: (design, prior, robot); ``model`` other than vjm:
    the design carries that model's per-reading arrays (:func:`stiffbayes.inference.models.attach_model`)."""
    import stiffbayes as sb
    from stiffbayes.data import table as data
    from stiffbayes.inference.model import design_from_dataset
    from stiffbayes.inference.models import attach_model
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
    design = attach_model(design_from_dataset(ds, prior), ds.arrays(), dict(ds.meta.sensors), model=model)
    return design, prior, robot


def simulate(design, prior, n: int, seed: int, model: str = "vjm"):
    """n draws (θ, y) from the prior predictive of ``model``: dict of arrays (n, ...).

    The model's own generative program: numpyro's ``Predictive`` of
    :func:`~stiffbayes.inference.model.stiffness_model` with ``model=`` (for hd and links
    it samples their extra sites from their priors, then the readings).
    """
    import jax
    import numpyro

    from stiffbayes.inference.model import stiffness_model
    from stiffbayes.inference.models import EXTRA_SITES
    from stiffbayes.inference.priors import compliance_moments

    if prior.space == "log_k":
        out = numpyro.infer.Predictive(stiffness_model, num_samples=n)(jax.random.PRNGKey(seed), design, prior, model=model)
        return {k: np.asarray(v) for k, v in out.items() if k in ("log_k", "sigma", "obs") + EXTRA_SITES}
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


def extra_sites(sims: dict) -> list:
    """The model's own sites beyond log k and σ, in a fixed order (hd: curve shape; links: tube factors)."""
    from stiffbayes.inference.models import EXTRA_SITES

    return [s for s in EXTRA_SITES if s in sims]


def parameter_names(design, sims: dict) -> list:
    """Names of the ranked parameters: log k_j, σ of each inferred sensor, then each extra site's components."""
    names = [f"log_k[{j + 1}]" for j in range(design.n_joints)] + [f"sigma[{s}]" for s in design.infer_names]
    for site in extra_sites(sims):
        names += [f"{site}[{c + 1}]" for c in range(int(np.prod(sims[site].shape[1:])))]
    return names


def _sbc_replicate(design, prior, sims, method, sizes, n_draws, seed, model, i):
    """Data set i of SBC: (ranks, divergences, Pareto k̂ or None, chain diagnostics); its fit is seeded ``seed + 1000 + i``.

    Ranked: log k, log σ, and the model's extra sites (unconstrained reals already).
    Chain diagnostics (NUTS): the largest split R̂ and the smallest bulk ESS over the
    ranked parameters, and the mean number of leapfrog steps per draw.
    """
    from stiffbayes.inference.fits import sample_design

    d = design.with_values(sims["obs"][i])
    samples, stats, info = sample_design(d, prior, method=method, seed=seed + 1000 + i, model=model, **sizes)
    shape = samples["log_k"].shape[:2] if samples["log_k"].ndim == 3 else (1, samples["log_k"].shape[0])
    parts, truth = [samples["log_k"].reshape(shape + (-1,))], [sims["log_k"][i]]
    if "sigma" in samples:
        parts.append(np.log(samples["sigma"].reshape(shape + (-1,))))
        truth.append(np.log(sims["sigma"][i]))
    for site in extra_sites(sims):
        parts.append(np.asarray(samples[site]).reshape(shape + (-1,)))
        truth.append(np.asarray(sims[site][i]).reshape(-1))
    chains = np.concatenate(parts, axis=-1)  # (chains, draws, p)
    draws = chains.reshape(-1, chains.shape[-1])
    truth = np.concatenate(truth)
    div = int(np.sum(stats["diverging"])) if "diverging" in stats else 0
    diag = None
    if method == "nuts" and chains.shape[0] > 1:
        from numpyro.diagnostics import effective_sample_size, split_gelman_rubin

        diag = {"rhat_max": float(np.max(split_gelman_rubin(chains))), "ess_min": float(np.min(effective_sample_size(chains))),
                "steps_mean": float(np.mean(stats["n_steps"])) if "n_steps" in stats else None}
    return ranks_of(draws, truth, n_draws), div, info.get("laplace_psis_khat"), diag


def run_sbc(method="nuts", *, n=100, n_draws=99, bins=10, seed=0, prior_kind=None, nuts=None, progress=False,
            sigma_known=None, fit_prior=None, importance=None, replicates=None, model="vjm", n_exp=10, laplace_draws=None):
    """Run SBC; returns a JSON-ready dict (module docstring).

    ``sigma_known``: the tracker's σ [m] is known (default: inferred, except for
    exact-linear: 1e-5). ``fit_prior``: fit with another prior than the one the data
    are drawn from (a negative control: the ranks must then fail). ``importance``:
    the Laplace fit's importance correction (None: its default, on when σ is
    inferred; False: the plain Gaussian approximation, whose σ ranks fail).
    ``replicates``: keyword arguments of ``_replicates.map_replicates`` (default: serial).
    ``model``: "vjm" | "hd" | "links": θ from that model's prior, readings from its own
    generative program, the fit with that model. ``n_exp``: experiments of the design
    (half pulls, half masses; 3 readings each). ``laplace_draws``: Laplace draws per fit
    (default max(1000, 10 L)).
    """
    import functools

    if prior_kind is None:
        prior_kind = "compliance" if method == "exact-linear" else "moderate"
    if sigma_known is None and method == "exact-linear":
        sigma_known = 1e-5
    design, prior, _ = sbc_design(prior_kind, sigma_known=sigma_known, n_exp=n_exp, model=model)
    gen_prior, prior = prior, (prior if fit_prior is None else fit_prior)
    sims = simulate(design, gen_prior, n, seed, model=model)
    names = parameter_names(design, sims)
    primary = [nm for nm in names if nm.startswith(("log_k[", "sigma["))]
    nuts = dict(num_chains=4, num_samples=500, num_warmup=500) if nuts is None else nuts
    sizes = nuts if method in ("nuts", "emcee") else dict(num_chains=1, num_samples=laplace_draws or max(1000, 10 * n_draws))
    if method == "laplace" and importance is not None:
        sizes = dict(sizes, importance=importance)
    t0 = time.perf_counter()
    fn = functools.partial(_sbc_replicate, design, prior, sims, method, sizes, n_draws, seed, model)
    reps = _replicates.map_replicates(fn, range(n), progress="SBC" if progress else None, **(replicates or {"serial": True}))
    ranks = np.array([r[0] for r in reps], dtype=int).reshape(n, len(names))
    divergences = sum(r[1] for r in reps)
    khats = [r[2] for r in reps if r[2] is not None]
    diags = [r[3] for r in reps if r[3] is not None]
    params = {}
    for j, nm in enumerate(names):
        counts, chi2, p = chi2_uniform(ranks[:, j], n_draws, bins)
        params[nm] = {"chi2": chi2, "p_value": p, "counts": counts.tolist(), "pass": p > 0.01}
    chain = None
    if diags:
        rh = np.array([g["rhat_max"] for g in diags])
        es = np.array([g["ess_min"] for g in diags])
        st = [g["steps_mean"] for g in diags if g["steps_mean"] is not None]
        chain = {"rhat_max": float(rh.max()), "rhat_above_1.05": int(np.sum(rh > 1.05)), "ess_min": float(es.min()),
                 "ess_min_median": float(np.median(es)), "ess_below_n_draws": int(np.sum(es < n_draws)),
                 "leapfrog_steps_mean": float(np.mean(st)) if st else None,
                 "datasets_with_divergences": int(sum(r[1] > 0 for r in reps))}
    m_bonf = 1.0 - (1.0 - 0.01) ** len(names)
    return {
        "model": model,
        "method": method,
        "prior": prior_kind,
        "sigma_known": sigma_known,
        "fit_prior_differs": fit_prior is not None,
        "n_datasets": n,
        "n_draws": n_draws,
        "bins": bins,
        "seed": seed,
        "design": f"UR5, point tracker (0.1, 0, 0.05) m, {n_exp // 2} pulls + {n_exp - n_exp // 2} hanging masses, "
                  f"{3 * n_exp} readings",
        "sampler": sizes,
        "divergences_total": divergences,
        "chain_diagnostics": chain,
        "laplace_importance": None if method != "laplace" else bool(khats),
        "psis_khat": None if not khats else {"median": float(np.median(khats)), "max": float(np.max(khats)),
                                              "above_0.7": int(np.sum(np.asarray(khats) > 0.7))},
        "wall_s": time.perf_counter() - t0,
        "replicates_sha256": _replicates.digest(reps),
        "parameters": params,
        "all_pass": all(v["pass"] for v in params.values()),
        "primary_parameters": primary,
        "primary_pass": all(params[nm]["pass"] for nm in primary),
        "p_min": float(min(v["p_value"] for v in params.values())),
        "p_min_primary": float(min(params[nm]["p_value"] for nm in primary)),
        # with this many parameters tested at 0.01 each, a calibrated fit still fails one with this chance
        "chance_one_fails_if_calibrated": float(m_bonf),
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
    cols = 4 if k <= 16 else 6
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
    fig.suptitle(f"SBC ranks, model {result.get('model', 'vjm')}, {result['method']}, {n} data sets, prior '{result['prior']}'")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="nuts", choices=["nuts", "laplace", "exact-linear", "emcee"])
    ap.add_argument("--model", default="vjm", choices=["vjm", "hd", "links"],
                    help="the model whose prior, generative program and fit are calibrated")
    ap.add_argument("--n-exp", type=int, default=10, help="experiments of the design (half pulls, half masses)")
    ap.add_argument("--chains", type=int, default=4, help="NUTS chains")
    ap.add_argument("--samples", type=int, default=500, help="NUTS draws per chain")
    ap.add_argument("--warmup", type=int, default=500, help="NUTS warmup per chain")
    ap.add_argument("--target-accept", type=float, default=0.8, help="NUTS target acceptance")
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
        nuts = {"num_chains": a.chains, "num_samples": a.samples, "num_warmup": a.warmup, "target_accept_prob": a.target_accept}
        res = run_sbc(a.method, n=a.n, n_draws=a.draws, bins=a.bins, seed=a.seed, prior_kind=a.prior, progress=True,
                      sigma_known=a.sigma_known, importance=False if a.no_importance else None, replicates=rep,
                      model=a.model, n_exp=a.n_exp, nuts=nuts)
    res["replicates_ran"] = _replicates.describe(opts)
    # vjm: sbc_<method>...; hd / links: sbc_<model> for NUTS (the calibrated fit), sbc_<model>_<method> otherwise
    head = f"sbc_{a.method}" if a.model == "vjm" else f"sbc_{a.model}" + ("" if a.method == "nuts" else f"_{a.method}")
    stem = (head + (f"_{a.prior}" if a.prior else "") + ("_sigma_known" if a.sigma_known else "")
            + ("_no_importance" if a.no_importance else ""))
    (out / f"{stem}.json").write_text(json.dumps(res, indent=1) + "\n")
    plot(res, out / f"{stem}.png")
    for nm, v in res["parameters"].items():
        print(f"{nm:14s} chi2 = {v['chi2']:6.2f}  p = {v['p_value']:.3f}  {'ok' if v['pass'] else 'FAIL'}")
    if res["psis_khat"]:
        print(f"Pareto k of the importance correction: median {res['psis_khat']['median']:.2f}, max {res['psis_khat']['max']:.2f}, "
              f"{res['psis_khat']['above_0.7']} above 0.7")
    if res["chain_diagnostics"]:
        c = res["chain_diagnostics"]
        print(f"chains: R-hat max {c['rhat_max']:.3f} ({c['rhat_above_1.05']} data sets > 1.05), ESS min {c['ess_min']:.0f} "
              f"(median of minima {c['ess_min_median']:.0f}), leapfrog steps/draw {c['leapfrog_steps_mean']}")
    print(f"{res['model']} / {res['method']}: {res['n_datasets']} data sets in {res['wall_s']:.1f} s, divergences "
          f"{res['divergences_total']}, min p {res['p_min']:.3g} (log k and sigma: {res['p_min_primary']:.3g}), "
          f"all uniform (p > 0.01): {res['all_pass']}")
    print(f"wrote {out / (stem + '.json')} and {out / (stem + '.png')}")
    return 0 if res["all_pass"] else 1


if __name__ == "__main__":
    sys.exit(main())

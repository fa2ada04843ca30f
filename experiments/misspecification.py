"""Misspecification study (issue 12 part 5): what the vjm fit, the checks and --compare do on data
from effects the vjm model does not have.

For each effect of the realistic simulator (:mod:`stiffbayes.hardware.sim_effects`) at its
realistic magnitude (the numbers and their sources are in that module's docstring:
harmonic-drive three-slope curve K1 = 0.65 K2, K3 = 1.3 K2 split at catalogue torques;
an arc-minute lost-motion band; the UR5's two long links as aluminium tubes; fixture
errors offset 2 mm / anchor 3 mm; load error 1 % and a -3 % pulley loss; drift 1e-3 of
the reading per s; 1 % gross outliers of 20 σ), on the demo's rig (examples/rig_sim.toml:
a 20 µm point tracker, its masses and pulls) with 30 random safe poses, each replicate
records:

- the vjm fit (Laplace): relative bias of each joint's median, coverage of the truth by
  its 95 % interval, and ``checks.misfit`` (the power of the checks);
- for the effects a model of :mod:`stiffbayes.inference.models` represents (``hd`` for
  the harmonic drive, ``links`` for link compliance, the ``loads`` / ``drift`` /
  ``fixture`` nuisance terms for load errors, drift and fixture errors): the matching
  model's fit (Laplace) and its coverage, and which of the two PSIS-LOO prefers, judged
  as ``fit --compare`` does (:func:`stiffbayes.inference.compare.compare_models`:
  importance-resampled Laplace fits, PSIS-LOO with their repeated draws collapsed into
  weights, :func:`stiffbayes.inference.compare.loo`, the readings where PSIS is unreliable
  (k̂ > 0.7) refitted exactly, :func:`~stiffbayes.inference.compare.refined_loo`;
  ``--loo collapsed``: PSIS only, the rule before; ``--loo arviz``: az.loo on the draws
  as they are; the simplest model within ``TIE_SE`` dse of the best).

``--curve`` adds the detection power against effect size for the harmonic drive and the
links (the effect's departure from vjm scaled by :data:`CURVE_SCALES`, 0.1 ... 2; scale s
means K1/K2 = 1 - 0.35 s, K3/K2 = 1 + 0.30 s for the drive, and the tubes' compliance
1/EI times s for the links; the ``none`` effect is the point s = 0, the false-alarm rate).
It writes ``<out stem>.png`` beside the JSON: the rate at which ``checks.misfit`` fires
against s, with 95 % Clopper-Pearson intervals. The replicates of every scale share
their index's poses, stiffnesses and noise (common random numbers), so the curve is
smooth in s. ``--curve --no-compare`` is the power curve alone (vjm fits only).

Usage::

    python experiments/misspecification.py [--replicates N] [--curve] [--sigma-scale F]
        [--out experiments/results/misspecification.json] [--workers N | --scheduler URL | --serial]

Runs of record with the comparison by NUTS (2 chains x (500 + 500), exact refits):

- ``--effects links,harmonic_drive --replicates 100 --compare-method nuts --workers 2 --rows
  --out experiments/results/misspecification_compare_refit.json`` (5 321 s on 2 cores):
  --compare picks hd on 0.86 of the hd data sets, links on 0.90 of the links ones; the
  generating model leads by elpd in every one of the 200, and every miss is a tie
  (within 2 dse); hd's own coverage by NUTS 1.00 (600 intervals; the simulator's curve
  sits at the hd prior's medians), links' 0.955.
- ``--effects none --none-against hd --replicates 40 ...
  --out experiments/results/misspecification_false_preference_hd.json`` (2 825 s): on
  vjm's own data hd is preferred in 0 of 40 (ranked first in 4, by <= 1.8 elpd, <= 0.74 dse);
  ``--none-against links``: links in 0 of 40 (``..._false_preference_links.json``); without
  ``--compare-method nuts`` (importance-resampled Laplace), hd in 1 of 40, never more than
  3.9 elpd ahead (``..._false_preference_hd_laplace.json``).

Every replicate is seeded by its index (experiments/_replicates.py): the same results
however many workers run it. All fits are Laplace (importance-resampled for hd), the
fast path: NUTS on hd is ~180x slower (experiments/model_compare.py).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

if str(Path(__file__).resolve().parent) not in sys.path:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
import _replicates  # noqa: E402

_replicates.pin_threads()

import numpy as np  # noqa: E402

N_EXP = 30
EFFECTS = ("none", "harmonic_drive", "hysteresis", "links", "fixture", "load_error", "drift", "outliers")
#: the model (and nuisance terms) that represents each effect, where one does
MATCHING = {"harmonic_drive": ("hd", ()), "links": ("links", ()), "fixture": ("vjm", ("fixture",)),
            "load_error": ("vjm", ("loads",)), "drift": ("vjm", ("drift",))}
CURVE_SCALES = (0.1, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0)
CURVE_EFFECTS = ("harmonic_drive", "links")
RIG = Path(__file__).resolve().parents[1] / "examples" / "rig_sim.toml"


def _effects(robot, k, effect: str, scale: float = 1.0) -> dict:
    from stiffbayes.hardware.sim_effects import realistic_effects

    real = realistic_effects(robot, k)
    if effect == "none":
        return {}
    if effect == "harmonic_drive":
        hd = dict(real["harmonic_drive"])
        hd["k1"] = list(np.asarray(k) * (1.0 - 0.35 * scale))
        hd["k3"] = list(np.asarray(k) * (1.0 + 0.30 * scale))
        return {"harmonic_drive": hd}
    if effect == "links":
        tubes = [dict(t, e=float(t["e"]) / scale) for t in real["links"]]  # compliance x scale
        return {"links": tubes}
    if effect == "load_error":
        return {"load_error_sd": real["load_error_sd"], "pull_bias": real["pull_bias"]}
    if effect == "drift":
        return {"drift_per_s": real["drift_per_s"]}
    if effect == "outliers":
        return {"outlier_rate": real["outlier_rate"], "outlier_sd": real["outlier_sd"]}
    return {effect: real[effect]}


def simulate(i: int, effect: str, scale: float = 1.0, sigma_scale: float = 1.0):
    """(dataset, k_true) of replicate ``i``: 30 random safe poses, loads in turn, the rig's tracker."""
    from stiffbayes.campaign.rig import load_rig
    from stiffbayes.data.table import make_dataset
    from stiffbayes.design.protocols import random_design
    from stiffbayes.hardware.sim import SimulatedRobot
    from stiffbayes.mechanics.loads import wrench_base
    from stiffbayes.mechanics.sensors import differential

    rig = load_rig(RIG)
    rob = rig.robot
    rng = _replicates.replicate_rng(12, i)
    k = np.asarray(rob.nominal_stiffness, np.float64) * np.exp(0.2 * rng.standard_normal(rob.n_joints))
    seed = _replicates.replicate_seed(12, i)
    sim = SimulatedRobot(rob, k, seed=seed, effects=_effects(rob, k, effect, scale) or None)
    (name, sensor), = rig.sensors.items()
    sigma = float(sensor.sigma) * sigma_scale
    sensor = type(sensor)(sensor.offset_tool, sigma)
    backend = sim.sensor(sensor, sigma=sigma, name=name)
    q_rows, w_rows, values = [], [], []
    for e, q in enumerate(random_design(rob, N_EXP, seed=seed, envelope=rig.envelope)):
        ld = rig.loads[e % len(rig.loads)]
        unloaded, loaded = sim.measure(q, ld, backend)
        qa = sim.actual_q()
        q_rows.append(qa)
        w_rows.append(np.asarray(wrench_base(rob, ld, qa)))
        values.append(np.asarray(differential(sensor, unloaded, loaded)))
    loads = dict(zip(rig.load_names, rig.loads))
    ds = make_dataset("ur5", {name: sensor}, np.array(q_rows), np.array(w_rows), {name: np.array(values)}, loads=loads)
    return ds, k


def _summary(post, k):
    d = post.to_dict(0.95)
    med = np.array([j["median"] for j in d["joints"]])
    inside = [bool(j["ci_low"] <= kj <= j["ci_high"]) for j, kj in zip(d["joints"], k)]
    return {"bias": list(med / k - 1.0), "covered": inside}


def replicate(i: int, effect: str, scale: float = 1.0, sigma_scale: float = 1.0, compare: bool = True,
              loo_kind: str = "refit", compare_method: str = "laplace", chains: int = 2, draws: int = 500,
              none_against: str | None = None) -> dict:
    from stiffbayes.inference.fits import fit

    ds, k = simulate(i, effect, scale, sigma_scale)
    t0 = time.perf_counter()
    vjm = fit(ds, method="laplace", num_chains=1, num_samples=2000, seed=i, progress=False)
    out = {"effect": effect, "scale": scale, "index": i, "vjm": _summary(vjm, k), "vjm_wall_s": time.perf_counter() - t0,
           "misfit": bool(vjm.checks["misfit"]) if vjm.checks else None}
    matching = dict(MATCHING, none=(none_against, ())) if none_against else MATCHING
    if compare and effect in matching:  # effect "none" with --none-against: the false preference of that model
        model, nuisance = matching[effect]
        t0 = time.perf_counter()
        post = fit(ds, method="laplace", model=model, nuisance=nuisance, num_chains=1, num_samples=2000, seed=i, progress=False)
        out["matching"] = {"model": model, "nuisance": list(nuisance), **_summary(post, k), "wall_s": time.perf_counter() - t0,
                           "misfit": bool(post.checks["misfit"]) if post.checks else None}
        # which one PSIS-LOO prefers, judged as `fit --compare` judges it (inference.compare):
        # importance-resampled Laplace fits of both, the simplest within TIE_SE dse of the best
        import warnings

        import arviz as az

        from stiffbayes.inference.compare import TIE_SE, loo, refined_loo

        t1 = time.perf_counter()
        if compare_method == "nuts":  # as `fit --compare --method nuts --chains C --warmup D --samples D` does
            opts = {"vjm": {"method": "nuts", "num_chains": chains, "num_samples": draws, "num_warmup": draws, "seed": i}}
        else:
            opts = {"vjm": {"method": "laplace", "num_chains": 1, "num_samples": 2000, "seed": i, "importance": True}}
        opts["matching"] = {**opts["vjm"], "model": model, "nuisance": nuisance}
        fits = {nm: fit(ds, progress=False, **o) for nm, o in opts.items()}
        if compare_method == "nuts":
            out["compare_max_rhat"] = {nm: float(np.nanmax([j.get("r_hat", np.nan) for j in p.to_dict(0.95)["joints"]])) for nm, p in fits.items()}
            out["matching_nuts"] = _summary(fits["matching"], k)  # the matching model by NUTS (fit's default): its coverage too
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if loo_kind == "refit":  # fit --compare's: PSIS, unreliable readings refitted exactly (inference.compare.refined_loo)
                loos = {nm: refined_loo(ds, p, opts[nm]) for nm, p in fits.items()}
                out["compare_refits"] = {nm: int(v[1].size) for nm, v in loos.items()}
                cmp = az.compare({nm: v[0] for nm, v in loos.items()}, ic="loo")
            else:
                cmp = az.compare({nm: (loo(p.idata) if loo_kind == "collapsed" else p.idata) for nm, p in fits.items()}, ic="loo")
        out["compare_wall_s"] = time.perf_counter() - t1
        best = str(cmp.index[0])
        diff, dse = float(cmp.loc["vjm", "elpd_diff"]), float(cmp.loc["vjm", "dse"])
        out["prefers_matching"] = bool(best == "matching" and diff > TIE_SE * dse)
        out["elpd_diff_vjm"] = diff if best == "matching" else -float(cmp.loc["matching", "elpd_diff"])
        # why it loses when it loses: which ranked first, by how many dse, and how good each LOO was
        other = "vjm" if best == "matching" else "matching"
        out["compare_detail"] = {
            "best": best, "elpd_diff": float(cmp.loc[other, "elpd_diff"]), "dse": float(cmp.loc[other, "dse"]),
            **{f"{nm}_{key}": float(cmp.loc[nm, key]) for nm in fits for key in ("elpd_loo", "p_loo")},
            **{f"{nm}_loo_warning": bool(cmp.loc[nm, "warning"]) for nm in fits},
            **{f"{nm}_is_khat": fits[nm].info.get("laplace_psis_khat") for nm in fits},
            **{f"{nm}_is_ess": fits[nm].info.get("laplace_psis_ess") for nm in fits},
            **{f"{nm}_unique_draws": int(np.unique(np.asarray(fits[nm].idata.posterior["log_k"]).reshape(-1, 6), axis=0).shape[0])
               for nm in fits}}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for nm, p in fits.items():
                out["compare_detail"][f"{nm}_pareto_k_max"] = float(np.max(np.asarray(az.loo(p.idata, pointwise=True).pareto_k)))
    return out


class _Task:
    """One replicate of one cell (picklable, for the Dask workers)."""

    def __init__(self, cells, sigma_scale, compare, loo_kind="refit", compare_method="laplace", chains=2, draws=500,
                 none_against=None):
        self.cells, self.sigma_scale, self.compare, self.loo_kind = cells, sigma_scale, compare, loo_kind
        self.compare_method, self.chains, self.draws, self.none_against = compare_method, chains, draws, none_against

    def __call__(self, j: int):
        effect, scale, i = self.cells[j]
        return replicate(i, effect, scale, self.sigma_scale, self.compare, self.loo_kind, self.compare_method, self.chains, self.draws,
                         self.none_against)


def binomial_band(n: int, p: float = 0.95, level: float = 0.99) -> tuple[float, float]:
    """The central ``level`` band of a Binomial(n, p) proportion."""
    from scipy import stats

    lo, hi = stats.binom.interval(level, n, p)
    return float(lo / n), float(hi / n)


def aggregate(rows: list) -> dict:
    cells: dict = {}
    for r in rows:
        cells.setdefault((r["effect"], r["scale"]), []).append(r)
    out = []
    for (effect, scale), rs in sorted(cells.items(), key=lambda kv: (EFFECTS.index(kv[0][0]), kv[0][1])):
        cov = np.array([x["vjm"]["covered"] for x in rs], bool)
        bias = np.array([x["vjm"]["bias"] for x in rs])
        row = {"effect": effect, "scale": scale, "n": len(rs), "vjm_coverage": float(cov.mean()),
               "vjm_coverage_per_joint": list(cov.mean(0)), "vjm_median_abs_bias": list(np.median(np.abs(bias), 0)),
               "misfit_rate": float(np.mean([bool(x["misfit"]) for x in rs])),
               "vjm_wall_s": float(np.median([x["vjm_wall_s"] for x in rs]))}
        m = [x for x in rs if "matching" in x]
        if m:
            mc = np.array([x["matching"]["covered"] for x in m], bool)
            row.update(matching_model=m[0]["matching"]["model"], matching_nuisance=m[0]["matching"]["nuisance"],
                       matching_coverage=float(mc.mean()), matching_coverage_per_joint=list(mc.mean(0)),
                       matching_misfit_rate=float(np.mean([bool(x["matching"]["misfit"]) for x in m])),
                       prefers_matching_rate=float(np.mean([x["prefers_matching"] for x in m])),
                       matching_wall_s=float(np.median([x["matching"]["wall_s"] for x in m])))
            n_int = len(m) * len(m[0]["matching"]["covered"])
            row["coverage_band_99"] = binomial_band(n_int)
            mn = [x["matching_nuts"]["covered"] for x in m if "matching_nuts" in x]
            if mn:
                mn = np.array(mn, bool)
                row.update(matching_nuts_coverage=float(mn.mean()), matching_nuts_coverage_per_joint=list(mn.mean(0)))
        out.append(row)
    return {"cells": out}


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact binomial interval of a proportion k/n."""
    from scipy import stats

    a = 1.0 - level
    lo = 0.0 if k == 0 else float(stats.beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(stats.beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def power_curve(res: dict) -> dict:
    """effect -> rows (scale, n, misfit rate, 95 % interval), the ``none`` cell as scale 0."""
    cells = {(c["effect"], c["scale"]): c for c in res["cells"]}
    out = {}
    for effect in CURVE_EFFECTS:
        pts = sorted([c for (e, _), c in cells.items() if e == effect], key=lambda c: c["scale"])
        if ("none", 1.0) in cells:
            pts = [dict(cells["none", 1.0], scale=0.0)] + pts
        rows = []
        for c in pts:
            k = round(c["misfit_rate"] * c["n"])
            rows.append({"scale": c["scale"], "n": c["n"], "power": c["misfit_rate"], "ci95": clopper_pearson(k, c["n"])})
        # the smallest scale whose power reaches 0.9 (None: none does)
        reach = [r["scale"] for r in rows if r["power"] >= 0.9]
        out[effect] = {"points": rows, "scale_power_0.9": min(reach) if reach else None}
    return out


def plot_curve(curve: dict, path: Path, title: str) -> None:
    """Power of checks.misfit against effect scale, one line per effect."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    label = {"harmonic_drive": "harmonic drive (K1/K2 = 1-0.35 s, K3/K2 = 1+0.30 s)", "links": "link compliance (1/EI x s)"}
    for j, (effect, c) in enumerate(curve.items()):
        s = np.array([r["scale"] for r in c["points"]])
        pw = np.array([r["power"] for r in c["points"]])
        lo = np.array([r["ci95"][0] for r in c["points"]])
        hi = np.array([r["ci95"][1] for r in c["points"]])
        ax.plot(s, pw, "o-", color=f"C{j}", label=label.get(effect, effect))
        ax.fill_between(s, lo, hi, color=f"C{j}", alpha=0.2)
    ax.axhline(0.9, color="0.4", ls="--", lw=0.8)
    ax.axhline(0.05, color="0.4", ls=":", lw=0.8)
    ax.axvline(1.0, color="0.7", lw=0.8)
    ax.set_xlabel("effect scale s (1 = realistic magnitude, 0 = ideal springs)")
    ax.set_ylabel("P(checks.misfit fires)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--replicates", type=int, default=20)
    ap.add_argument("--curve", action="store_true", help="power against effect size for harmonic_drive and links")
    ap.add_argument("--effects", default=",".join(EFFECTS))
    ap.add_argument("--sigma-scale", type=float, default=1.0, help="the tracker's sigma times this (0.1: a 2 um sensor)")
    ap.add_argument("--no-compare", action="store_true")
    ap.add_argument("--loo", default="refit", choices=["refit", "collapsed", "arviz"],
                    help="LOO of the comparison: compare.refined_loo (default, as fit --compare: PSIS, readings with k > 0.7 refitted "
                         "exactly), compare.loo (PSIS only, the rule before) or az.loo on the raw draws")
    ap.add_argument("--compare-method", default="laplace", choices=["laplace", "nuts"],
                    help="the fits of the comparison: importance-resampled Laplace (fast) or NUTS (fit --compare's default method)")
    ap.add_argument("--compare-chains", type=int, default=2, help="NUTS chains of each compared fit (--compare-method nuts)")
    ap.add_argument("--compare-draws", type=int, default=500, help="NUTS warmup and draws per chain (--compare-method nuts)")
    ap.add_argument("--none-against", choices=["hd", "links"], default=None,
                    help="effect 'none' (vjm's own data) is compared with this model too: its prefers_matching_rate is "
                         "how often --compare wrongly prefers it (the tie rule's false preference)")
    ap.add_argument("--rows", action="store_true", help="keep every replicate's record in the JSON (rows)")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "misspecification.json"))
    _replicates.add_arguments(ap)
    a = ap.parse_args(argv)
    effects = [e.strip() for e in a.effects.split(",") if e.strip()]
    for e in effects:
        if e not in EFFECTS:
            ap.error(f"--effects: unknown effect {e!r} (known: {', '.join(EFFECTS)})")
    if a.curve:  # the curve's end points: ideal springs (s = 0) and the realistic magnitude (s = 1)
        effects += [e for e in ("none",) + CURVE_EFFECTS if e not in effects]
    cells = [(e, 1.0, i) for e in effects for i in range(a.replicates)]
    if a.curve:
        cells += [(e, s, i) for e in CURVE_EFFECTS for s in CURVE_SCALES if s != 1.0 for i in range(a.replicates)]
    opts = _replicates.options(a)
    t0 = time.perf_counter()
    rows = _replicates.map_replicates(_Task(cells, a.sigma_scale, not a.no_compare, a.loo, a.compare_method, a.compare_chains, a.compare_draws,
                                            a.none_against), range(len(cells)), **opts)
    res = aggregate(rows)
    res.update(replicates=a.replicates, n_experiments=N_EXP, sigma_scale=a.sigma_scale, wall_s=time.perf_counter() - t0,
               how=_replicates.describe(opts), digest=_replicates.digest(rows), compare=not a.no_compare, loo=a.loo,
               compare_method=a.compare_method, compare_chains=a.compare_chains, compare_draws=a.compare_draws,
               none_against=a.none_against)
    if a.curve:
        res["curve"] = power_curve(res)
    if a.rows:
        res["rows"] = rows
    for c in res["cells"]:
        line = (f"{c['effect']:>15s} x{c['scale']:<4g} n={c['n']:3d}  vjm coverage {c['vjm_coverage']:.2f}  "
                f"misfit {c['misfit_rate']:.2f}  |bias| max {max(c['vjm_median_abs_bias']):.3f}")
        if "matching_coverage" in c:
            line += (f"  | {c['matching_model']}{'+' + ','.join(c['matching_nuisance']) if c['matching_nuisance'] else ''}: "
                     f"coverage {c['matching_coverage']:.2f} (99% band {c['coverage_band_99'][0]:.2f}-{c['coverage_band_99'][1]:.2f}), "
                     f"LOO prefers it {c['prefers_matching_rate']:.2f}"
                     + (f", NUTS coverage {c['matching_nuts_coverage']:.2f}" if "matching_nuts_coverage" in c else ""))
        print(line)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1))
    print(f"wrote {a.out} ({res['wall_s']:.0f} s, {res['how']})")
    if a.curve:
        png = Path(a.out).with_suffix(".png")
        plot_curve(res["curve"], png, f"misfit power, demo rig, {N_EXP} experiments, sigma x {a.sigma_scale:g}, "
                                      f"{a.replicates} replicates per point")
        for effect, c in res["curve"].items():
            print(f"{effect}: " + ", ".join(f"s={r['scale']:g}: {r['power']:.2f}" for r in c["points"])
                  + f"  (power >= 0.9 from s = {c['scale_power_0.9']})")
        print(f"wrote {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

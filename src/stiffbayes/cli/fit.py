"""CLI commands of the inference area: ``stiffbayes fit`` and ``stiffbayes summary``.

``stiffbayes fit DATA [--meta data.toml] --method nuts|emcee|laplace|exact-linear|dumas|developed
--out post.nc --seed S [--json] [--prob P]`` fits a measurement table (CSV/Parquet with
its sidecar) and writes the result atomically (temporary file + ``os.replace``):
a posterior netCDF (:meth:`stiffbayes.inference.posterior.Posterior.to_netcdf`) for the Bayesian
methods, a small netCDF of the estimate and its covariance for the thesis's classical
methods (:func:`stiffbayes.inference.classical.fit_classical`). ``stiffbayes summary post.nc
[--prob P] [--json]`` prints the summary of such a file.

The JSON (both commands)::

    {"method": ..., "joints": [{"joint": 1, "median": ..., "mean": ..., "sd": ...,
      "ci_low": ..., "ci_high": ..., "rel_halfwidth": ..., "r_hat": ..., "ess_bulk": ...,
      "identified": true}, ...], "sigma": {...}, "diagnostics": {...},
     "checks": {"ppc_p": ..., "ppc_p_per_sensor": {...}, "pareto_k_max": ...,
      "outliers": [experiment ids], "misfit": false, "diagnosis": null, "message": null,
      "readings": {...}, ...}}

``checks`` are the model checks of :mod:`stiffbayes.inference.checks` (posterior
predictive χ² p-value, PSIS-LOO Pareto k̂, outliers, a residual diagnosis and the
``misfit`` verdict); the human output prints one ``MISFIT: ...`` line when the model
does not fit. The classical methods are not checked: ``checks`` is null and
``checks_skipped`` says why.

Stiffness in Nm/rad, the interval at ``--prob`` (default 0.95); null where a number does
not apply (r_hat and ess_bulk of the classical and iid methods' r_hat, values of a joint
that is not identified by a classical method). For the classical methods the interval is
the Gaussian confidence interval of the compliance x ± z sd(x) mapped through k = 1/x
(its upper end is null when x − z sd(x) ≤ 0), median = mean = the point estimate.

Models (issue 12, :mod:`stiffbayes.inference.models`): ``--model vjm|hd|links`` (vjm, the
virtual-joint model, is the default), ``--nuisance loads,drift,fixture`` (any model),
``--hd-ratios K1/K2,K3/K2`` (the hd curve's prior medians; K1 > K3 is refused),
``--fixture-tol offset_sd=M,anchor_sd=M,axis_sd=RAD`` (each ≥ 0). ``--compare
vjm,hd,links`` fits each (``--method``, default nuts; laplace is fast) and prints the
PSIS-LOO table (``arviz.compare``) and ``preferred model: NAME``; with ``--json``
``{"compare": [{"model", "rank", "elpd_loo", "p_loo", "elpd_diff", "se", "dse",
"weight", "warning", "wall_s"}, ...], "preferred": NAME, "tie": bool}``. Every model
is checked against its own predictions (the fit's model traced at each draw).

Bad input (a table that fails validation, a sidecar naming an unknown sensor, a prior
with a negative width, an unknown option value) ends in one line on stderr, exit 2, and
nothing is written.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from stiffbayes._io import atomic_write
from stiffbayes.cli._common import OneLineCommand, print_json, to_jsonable
from stiffbayes.errors import ConfigurationError, DataError

__all__ = ["register", "fit_command", "summary_command", "classical_to_dict", "BAYES_METHODS", "CLASSICAL_METHODS"]

BAYES_METHODS = ("nuts", "emcee", "laplace", "exact-linear")
CLASSICAL_METHODS = ("dumas", "developed")
_KIND_ATTR = "stiffbayes_kind"


def _prob(text: str) -> float:
    try:
        p = float(text)
    except ValueError:
        raise ConfigurationError(f"option --prob: expected a number in (0, 1), got {text!r}") from None
    if not 0.0 < p < 1.0:
        raise ConfigurationError(f"option --prob: must be in (0, 1), got {text!r}")
    return p


def _int(text: str, name: str, minimum: int) -> int:
    try:
        v = int(text)
    except ValueError:
        raise ConfigurationError(f"option {name}: expected an integer, got {text!r}") from None
    if v < minimum:
        raise ConfigurationError(f"option {name}: must be >= {minimum}, got {text!r}")
    return v


# ------------------------------------------------------------------ classical
def _z(prob: float) -> float:
    from statistics import NormalDist  # the stdlib's: scipy.stats costs ~0.5 s of import

    return float(NormalDist().inv_cdf(0.5 + prob / 2))


def _classical_joints(k, k_sd, x, x_var, identified, prob):
    z = _z(prob)
    out = []
    for j in range(k.shape[0]):
        ok = bool(identified[j]) and math.isfinite(k[j])
        lo = hi = rel = None
        if ok and math.isfinite(x_var[j]):
            sx = math.sqrt(max(x_var[j], 0.0))
            lo = 1.0 / (x[j] + z * sx) if x[j] + z * sx > 0 else None
            hi = 1.0 / (x[j] - z * sx) if x[j] - z * sx > 0 else None
            rel = (hi - lo) / (2.0 * k[j]) if (hi is not None and lo is not None) else None
        num = lambda v: float(v) if ok and math.isfinite(v) else None  # noqa: E731
        out.append(
            {
                "joint": j + 1,
                "median": num(k[j]),
                "mean": num(k[j]),
                "sd": num(k_sd[j]),
                "ci_low": lo,
                "ci_high": hi,
                "rel_halfwidth": rel,
                "r_hat": None,
                "ess_bulk": None,
                "identified": bool(identified[j]),
            }
        )
    return out


def classical_to_dict(result, prob: float = 0.95, sensors=None) -> dict:
    """The CLI JSON of a :class:`stiffbayes.inference.classical.ClassicalResult` (module docstring)."""
    x = np.asarray(result.compliance, dtype=np.float64)
    cov = np.asarray(result.compliance_cov, dtype=np.float64)
    joints = _classical_joints(np.asarray(result.stiffness), np.asarray(result.stiffness_sd), x, np.diag(cov), np.asarray(result.identified), prob)
    res = np.asarray(result.residuals)
    sigma = {name: {"inferred": False, "value": None if s.sigma is None else float(s.sigma)} for name, s in (sensors or {}).items()}
    diag = {
        "method": result.method,
        "prob": prob,
        "interval": "confidence (Gaussian in the compliance, mapped through k = 1/x)",
        "sigma_source": result.sigma_source,
        "dof": int(result.dof),
        "rms_residual": float(np.sqrt(np.mean(res**2))) if res.size else None,
        "notes": list(result.notes),
        "divergences": None,
        "warnings": [f"joint {j['joint']} not identified by the data" for j in joints if not j["identified"]],
    }
    return {"method": result.method, "joints": joints, "sigma": sigma, "diagnostics": diag}


def _classical_dataset(result, sensors):
    import xarray as xr

    n = len(result.stiffness)
    ds = xr.Dataset(
        {
            "stiffness": ("joint", np.asarray(result.stiffness, float)),
            "stiffness_sd": ("joint", np.asarray(result.stiffness_sd, float)),
            "compliance": ("joint", np.asarray(result.compliance, float)),
            "compliance_cov": (("joint", "joint_"), np.asarray(result.compliance_cov, float)),
            "identified": ("joint", np.asarray(result.identified).astype(np.int8)),
            "residuals": ("reading", np.asarray(result.residuals, float)),
        },
        coords={"joint": np.arange(1, n + 1), "joint_": np.arange(1, n + 1)},
    )
    from stiffbayes.mechanics.sensors import sensor_to_dict

    ds.attrs.update(
        {
            _KIND_ATTR: "classical",
            "method": result.method,
            "notes": json.dumps(list(result.notes)),
            "sigma_source": result.sigma_source,
            "dof": int(result.dof),
            "sensors": json.dumps({k: sensor_to_dict(s) for k, s in (sensors or {}).items()}),
        }
    )
    return ds


class _ClassicalFile:
    """A classical result read back from its netCDF (duck-types ClassicalResult)."""

    def __init__(self, ds):
        self.method = str(ds.attrs["method"])
        self.stiffness = ds["stiffness"].values
        self.stiffness_sd = ds["stiffness_sd"].values
        self.compliance = ds["compliance"].values
        self.compliance_cov = ds["compliance_cov"].values
        self.identified = ds["identified"].values.astype(bool)
        self.residuals = ds["residuals"].values
        self.notes = tuple(json.loads(ds.attrs.get("notes", "[]")))
        self.sigma_source = str(ds.attrs.get("sigma_source", "none"))
        self.dof = int(ds.attrs.get("dof", 0))
        from stiffbayes.mechanics.sensors import sensor_from_dict

        self.sensors = {k: sensor_from_dict(d) for k, d in json.loads(ds.attrs.get("sensors", "{}")).items()}


def _write_atomic(path: Path, write) -> None:
    """Write through ``write(tmp_path)`` to a temporary file, then os.replace."""
    atomic_write(path, write)


def _read_any(path: Path):
    """A Posterior or a _ClassicalFile from a file written by ``fit``."""
    import xarray as xr

    from stiffbayes.inference.posterior import Posterior

    if not path.exists():
        raise DataError(f"{path}: file not found")
    try:
        with xr.open_dataset(path, engine="h5netcdf") as root:
            kind = root.attrs.get(_KIND_ATTR)
            if kind == "classical":
                return _ClassicalFile(root.load())
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: not a netCDF file written by 'stiffbayes fit' ({type(exc).__name__})") from None
    return Posterior.from_netcdf(path)


# ------------------------------------------------------------------ printing
def _fmt(v, spec=".4g"):
    return "-" if v is None else format(v, spec)


def _print_table(doc: dict) -> None:
    d = doc["diagnostics"]
    prob = d.get("prob", 0.95)
    typer.echo(f"method: {doc['method']}   interval: {100 * prob:g} %   stiffness in Nm/rad")
    typer.echo(f"{'joint':>5} {'median':>11} {'mean':>11} {'sd':>10} {'ci_low':>11} {'ci_high':>11} {'±rel':>7} {'r_hat':>6} {'ess':>7}  note")
    for j in doc["joints"]:
        rel = "-" if j["rel_halfwidth"] is None else f"{100 * j['rel_halfwidth']:.1f}%"
        note = "" if j["identified"] else "NOT IDENTIFIED (prior only)" if doc["method"] in BAYES_METHODS else "NOT IDENTIFIED"
        typer.echo(
            f"{j['joint']:>5} {_fmt(j['median']):>11} {_fmt(j['mean']):>11} {_fmt(j['sd'], '.3g'):>10} {_fmt(j['ci_low']):>11} "
            f"{_fmt(j['ci_high']):>11} {rel:>7} {_fmt(j['r_hat'], '.3f'):>6} {_fmt(j['ess_bulk'], '.0f'):>7}  {note}"
        )
    for name, s in doc["sigma"].items():
        if s.get("inferred"):
            typer.echo(f"sigma[{name}] = {s['median']:.3g} ({_fmt(s['ci_low'], '.3g')} .. {_fmt(s['ci_high'], '.3g')}) inferred")
        else:
            typer.echo(f"sigma[{name}] = {s.get('value') if s.get('value') is not None else 'from the table'} (fixed)")
    if d.get("divergences") is not None:
        typer.echo(f"divergences: {d['divergences']}")
    for w in d.get("warnings", []):
        typer.echo(f"warning: {w}", err=True)
    _print_checks(doc)


def _print_checks(doc: dict) -> None:
    """One line on the model checks (issue 12); the misfit line names what the residuals point at."""
    c = doc.get("checks")
    if c is None:
        if doc.get("checks_skipped"):
            typer.echo(f"model checks: skipped ({doc['checks_skipped']})")
        return
    if c.get("misfit"):
        typer.echo(f"MISFIT: {c.get('message')}")
    else:
        typer.echo(f"model checks: the model fits (chi2 p = {_fmt(c.get('ppc_p'), '.2g')}, max Pareto k = "
                   f"{_fmt(c.get('pareto_k_max'), '.2f')}, no outliers)")


def _doc_of(obj, prob: float) -> dict:
    from stiffbayes.inference.posterior import Posterior

    if isinstance(obj, Posterior):
        return obj.to_dict(prob)
    return classical_to_dict(obj, prob, getattr(obj, "sensors", None))


# ------------------------------------------------------------------ commands
def fit_command(
    data: str = typer.Argument(..., help="Measurement table (.csv or .parquet); its sidecar .toml beside it."),
    meta: Optional[str] = typer.Option(None, "--meta", help="Sidecar TOML (default: <table>.toml beside the table)."),
    method: str = typer.Option("nuts", "--method", help="nuts | emcee | laplace | exact-linear | dumas | developed."),
    out: Optional[str] = typer.Option(None, "--out", help="Output netCDF (posterior, or the classical estimate)."),
    seed: str = typer.Option("0", "--seed", help="Random seed."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    prob: str = typer.Option("0.95", "--prob", help="Probability of the reported intervals."),
    chains: str = typer.Option("4", "--chains", help="MCMC chains (NUTS)."),
    samples: str = typer.Option("1000", "--samples", help="Draws per chain."),
    warmup: str = typer.Option("1000", "--warmup", help="Warmup (NUTS) / burn-in (emcee) steps."),
    likelihood: str = typer.Option("normal", "--likelihood", help="normal | student_t."),
    forward: str = typer.Option("linear", "--forward", help="linear | exact forward model."),
    load_scale_sd: Optional[str] = typer.Option(None, "--load-scale-sd", help="Log-sd of an uncertain load-magnitude factor."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show sampler progress on stderr."),
    model: str = typer.Option("vjm", "--model", help="vjm | hd (harmonic-drive curve) | links (vjm + compliant links)."),
    nuisance: Optional[str] = typer.Option(None, "--nuisance", help="Comma list of nuisance terms: loads,drift,fixture."),
    compare: Optional[str] = typer.Option(None, "--compare", help="Fit these models (e.g. vjm,hd,links) and compare their LOO."),
    hd_ratios: Optional[str] = typer.Option(None, "--hd-ratios", help="Prior medians K1/K2,K3/K2 of the hd curve (0.65,1.3)."),
    fixture_tol: Optional[str] = typer.Option(None, "--fixture-tol", help="Fixture tolerances offset_sd=M,anchor_sd=M,axis_sd=RAD (>= 0)."),
) -> None:
    """Fit a measurement table; write the posterior (or estimate) atomically with --out."""
    from stiffbayes.data.sidecar import read_meta
    from stiffbayes.data.table import read_table

    p = _prob(prob)
    s = _int(seed, "--seed", 0)
    if method not in BAYES_METHODS + CLASSICAL_METHODS:
        raise ConfigurationError(f"option --method: must be one of {' | '.join(BAYES_METHODS + CLASSICAL_METHODS)}, got {method!r}")
    out_path = Path(out) if out else None
    if out_path is not None and not out_path.parent.exists():
        raise ConfigurationError(f"option --out: folder {out_path.parent} does not exist")
    lss = None
    if load_scale_sd is not None:
        try:
            lss = float(load_scale_sd)
        except ValueError:
            raise ConfigurationError(f"option --load-scale-sd: expected a number, got {load_scale_sd!r}") from None
    model_opts = _model_options(model, nuisance, hd_ratios, fixture_tol, compare, method, forward)
    meta_obj = read_meta(Path(meta)) if meta else None
    dataset = read_table(Path(data), meta=meta_obj)
    if compare is not None:
        _compare(dataset, compare, model_opts, method, s, chains, samples, warmup, likelihood, lss, as_json)
        return
    if method in CLASSICAL_METHODS:
        from stiffbayes.inference.classical import fit_classical

        result = fit_classical(dataset, method)
        doc = classical_to_dict(result, p, dataset.meta.sensors)
        doc["checks"] = None
        doc["checks_skipped"] = f"method {method} is a classical estimate without a posterior predictive; fit a Bayesian method to check the model"
        if out_path is not None:
            ds = _classical_dataset(result, dataset.meta.sensors)
            _write_atomic(out_path, lambda tmp: ds.to_netcdf(tmp, engine="h5netcdf"))
    else:
        from stiffbayes.inference.fits import fit

        post = fit(
            dataset,
            method=method,
            num_chains=_int(chains, "--chains", 1),
            num_samples=_int(samples, "--samples", 1),
            num_warmup=_int(warmup, "--warmup", 0),
            seed=s,
            progress=progress and not as_json,
            likelihood=likelihood,
            forward=forward,
            load_scale_sd=lss,
            **model_opts,
        )
        if out_path is not None:
            post.to_netcdf(out_path)
        doc = post.to_dict(p)
        if model_opts["model"] != "vjm" or model_opts["nuisance"]:  # vjm's JSON stays as it was
            doc["model"], doc["nuisance"] = model_opts["model"], list(model_opts["nuisance"])
        if post.info.get("checks_skipped"):
            doc["checks_skipped"] = post.info["checks_skipped"]
    _emit(doc, as_json)


def _model_options(model, nuisance, hd_ratios, fixture_tol, compare, method, forward) -> dict:
    """The model keywords of :func:`stiffbayes.inference.fits.fit` from the options, checked (one line)."""
    from stiffbayes.inference.models import check_model

    ratios = None
    if hd_ratios is not None:
        try:
            ratios = tuple(float(v) for v in hd_ratios.split(","))
        except ValueError:
            raise ConfigurationError(f"option --hd-ratios: expected two numbers K1/K2,K3/K2, got {hd_ratios!r}") from None
    tol = None
    if fixture_tol is not None:
        tol = {}
        for part in [p for p in fixture_tol.split(",") if p.strip()]:
            key, eq, val = part.partition("=")
            try:
                tol[key.strip()] = float(val) if eq else None
            except ValueError:
                raise ConfigurationError(f"option --fixture-tol: {part.strip()!r} is not KEY=NUMBER") from None
            if tol[key.strip()] is None:
                raise ConfigurationError(f"option --fixture-tol: {part.strip()!r} is not KEY=NUMBER")
    try:
        model, nuis = check_model(model, nuisance or (), ratios, tol)
    except ConfigurationError as exc:  # name the option, not the Python argument
        text = str(exc)
        for arg, opt in (("model", "--model"), ("nuisance", "--nuisance"), ("hd_ratios", "--hd-ratios"),
                         ("fixture_tolerance", "--fixture-tol")):
            text = text.replace(f"argument '{arg}'", f"option {opt}")
        raise ConfigurationError(text) from None
    if (compare is not None or model != "vjm" or nuis) and method in CLASSICAL_METHODS + ("exact-linear",):
        raise ConfigurationError(f"option --method: {method} fits the vjm model only; use nuts, emcee or laplace with "
                                 + ("--compare" if compare is not None else f"--model {model}"))
    if (compare is not None or model != "vjm" or nuis) and forward != "linear":
        raise ConfigurationError("option --forward: the hd and links models and the nuisance terms are first order; use --forward linear")
    if compare is not None:
        from stiffbayes.inference.compare import parse_models

        parse_models(compare)
    return {"model": model, "nuisance": nuis, "hd_ratios": ratios, "fixture_tolerance": tol}


def _compare(dataset, models, opts, method, seed, chains, samples, warmup, likelihood, lss, as_json) -> None:
    """``fit --compare``: the LOO table of the models and the preferred one."""
    from stiffbayes.inference.compare import compare_models

    opts = {k: v for k, v in opts.items() if k != "model"}
    res = compare_models(dataset, models, method=method, seed=seed,
                         num_chains=_int(chains, "--chains", 1), num_samples=_int(samples, "--samples", 1),
                         num_warmup=_int(warmup, "--warmup", 0), likelihood=likelihood, load_scale_sd=lss, **opts)
    doc = {"compare": res["compare"], "preferred": res["preferred"], "tie": res["tie"], "method": method,
           "nuisance": list(opts.get("nuisance") or ())}
    if as_json:
        print_json(doc)
        return
    typer.echo(f"model comparison by PSIS-LOO ({method}; elpd: higher is better)")
    typer.echo(f"{'model':>6} {'rank':>4} {'elpd_loo':>11} {'p_loo':>8} {'elpd_diff':>10} {'se':>8} {'dse':>8} {'weight':>7}  warning")
    for r in res["compare"]:
        typer.echo(f"{r['model']:>6} {r['rank']:>4} {_fmt(r['elpd_loo'], '.2f'):>11} {_fmt(r['p_loo'], '.1f'):>8} "
                   f"{_fmt(r['elpd_diff'], '.2f'):>10} {_fmt(r['se'], '.2f'):>8} {_fmt(r['dse'], '.2f'):>8} "
                   f"{_fmt(r['weight'], '.2f'):>7}  {'Pareto k > 0.7' if r['warning'] else ''}"
                   + (f"{' ' if r['warning'] else ''}{r['refits']} reading(s) refitted exactly" if r.get("refits") else ""))
    typer.echo(f"preferred model: {res['preferred']}" + (" (others within two se of it)" if res["tie"] else ""))



def _emit(doc: dict, as_json: bool) -> None:
    if as_json:
        print_json(doc)
    else:
        _print_table(to_jsonable(doc))


def summary_command(
    path: str = typer.Argument(..., help="A netCDF file written by 'stiffbayes fit --out'."),
    prob: str = typer.Option("0.95", "--prob", help="Probability of the reported intervals."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Summarise a fit written by 'stiffbayes fit --out' (credible intervals at --prob)."""
    p = _prob(prob)
    obj = _read_any(Path(path))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        doc = _doc_of(obj, p)
    _emit(doc, as_json)


def register(app: typer.Typer) -> None:
    """Add this area's commands to ``app``."""
    app.command("fit", cls=OneLineCommand)(fit_command)
    app.command("summary", cls=OneLineCommand)(summary_command)


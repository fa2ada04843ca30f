r"""Which model fits the data: PSIS-LOO comparison of :mod:`stiffbayes.inference.models` (issue 12).

:func:`compare_models` fits every named model to one data set (the same prior, method
and nuisance terms) and ranks them by the expected log pointwise predictive density
of leave-one-out cross-validation, elpd_loo (Pareto-smoothed importance sampling of
each fit's pointwise log-likelihood, ``arviz.compare``). The preferred model is the
simplest (the order of :data:`~stiffbayes.inference.models.MODELS`: vjm, links, hd)
whose elpd_loo is within :data:`TIE_SE` standard errors of the difference (``dse``)
of the best one: a richer model must earn its parameters.

Importance-resampled Laplace draws repeat (hd's Laplace proposal keeps an importance ESS
of ~5-15 of 2000 draws, ~120 distinct ones, on the demo rig's 30 experiments). PSIS on
such draws fits its Pareto tail to ties: k̂ = ∞ and elpd_loo = NaN, and az.compare
then ranks the other model first (10 of the 20 misses of hd in 100 replicates,
experiments/misspecification.py). :func:`loo` therefore collapses the repeated draws
into distinct ones with their multiplicities n_u as weights, the same discrete
posterior, and smooths the LOO ratios n_u / p(y_i | θ_u) (Vehtari et al. 2024, PSIS
with weighted draws):

.. math:: \mathrm{elpd}_i = \log \sum_u \tilde w_{iu}\, p(y_i \mid \theta_u), \qquad
          \tilde w_{iu} = \mathrm{PSIS}\big(n_u / p(y_i \mid \theta_u)\big) \text{ normalised over } u

Draws without repeats (NUTS, emcee, plain Laplace) go to ``az.loo`` unchanged.

Where PSIS is unreliable (a reading with Pareto k̂ above the threshold ``good_k``, 0.7 for
large S) its elpd_i is recomputed exactly, by refitting the model without that reading
(:func:`refined_loo`, :func:`stiffbayes.inference.fits.exact_loo_points`; Vehtari, Gelman &
Gabry 2017 §2.1, what ``az.reloo`` does), for up to :data:`MAX_REFITS` readings a model.
An unreliable LOO inflates that model's elpd_loo and its dse: in the misspecification
study, 15 of the 24 comparisons that named vjm over the generating model had a vjm
reading with k̂ > 0.7. With the refits, NUTS fits still pick hd on 86 of 100 hd data sets:
every miss is the tie rule's (:data:`TIE_SE`), not an unreliable LOO.
"""

from __future__ import annotations

import math
import warnings

from stiffbayes.errors import ConfigurationError
from stiffbayes.inference.models import MODELS, check_model

__all__ = ["TIE_SE", "MAX_REFITS", "compare_models", "loo", "refined_loo", "parse_models"]

#: at most this many exact refits per model (readings with k̂ > good_k); more keep PSIS and its warning
MAX_REFITS = 10

#: a model within this many standard errors (dse) of the best one ties with it. Two: on
#: ideal data (experiments/model_compare.py) hd, nesting vjm, came out 4-6 elpd (1.3-1.6 dse)
#: ahead in 2 of 5 replicates (the importance-resampled Laplace draws it is judged on
#: repeat, p_loo is optimistic). It is what now limits --compare with NUTS fits
#: (experiments/results/misspecification_compare_refit.json, 100 replicates, exact refits):
#: on hd data hd leads vjm by > 4 elpd in all 100, but by 1.3-2.0 dse in the 14 it loses
#: (0.86 picked; 0.97 at 1.645 dse), links 0.90 (0.98); on vjm data hd is ahead in 4 of 40,
#: by <= 1.8 elpd and <= 0.74 dse (misspecification_false_preference_hd.json), links in 1 of
#: 40 by <= 0.36 dse; with Laplace fits hd is preferred in 1 of 40, 2 of 40 beyond 1.645 dse,
#: but never > 3.9 elpd ahead (misspecification_false_preference_hd_laplace.json)
TIE_SE = 2.0


def parse_models(text) -> tuple:
    """``"vjm,hd,links"`` (or a sequence) -> the model names, each checked, at least two."""
    names = [s.strip() for s in text.split(",")] if isinstance(text, str) else [str(s) for s in text]
    names = [s for s in names if s]
    for nm in names:
        check_model(nm)
    if len(set(names)) < 2 or len(set(names)) != len(names):
        raise ConfigurationError(f"option --compare: name at least two different models ({', '.join(MODELS)}), got {text!r}")
    return tuple(names)


def loo(idata):
    """PSIS-LOO of one fit's InferenceData (``log_likelihood`` group), repeated draws collapsed (module docstring).

    Returns an ArviZ ``ELPDData`` (what ``az.loo(idata, pointwise=True)`` returns; ``n_samples``
    counts the distinct draws), for ``az.compare``.
    """
    import arviz as az
    import numpy as np
    import xarray as xr
    from arviz.stats.stats_utils import ELPDData
    from scipy.special import logsumexp

    from stiffbayes.inference.psis import psislw

    var = next(iter(idata.log_likelihood.data_vars))
    da = idata.log_likelihood[var]
    obs_dims = [d for d in da.dims if d not in ("chain", "draw")]
    ll = np.asarray(da.transpose("chain", "draw", *obs_dims)).reshape(da.sizes["chain"] * da.sizes["draw"], -1)
    uniq, counts = np.unique(ll, axis=0, return_counts=True)
    if uniq.shape[0] == ll.shape[0]:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return az.loo(idata, pointwise=True)
    logw = np.log(counts / counts.sum())
    ratio = logw[None, :] - uniq.T  # (n, U): log n_u / p(y_i | θ_u), up to a constant
    lw, k = psislw(ratio - ratio.max(axis=1, keepdims=True))
    elpd_i = logsumexp(lw + uniq.T, axis=1)
    lppd = float(np.sum(logsumexp(logw[None, :] + uniq.T, axis=1)))
    n, u = elpd_i.size, uniq.shape[0]
    good_k = min(1.0 - 1.0 / np.log10(u), 0.7) if u > 10 else 0.7
    coords = {d: da.coords[d].values for d in obs_dims if d in da.coords}
    shape = [da.sizes[d] for d in obs_dims]
    loo_i = xr.DataArray(elpd_i.reshape(shape), dims=obs_dims, coords=coords, name="loo_i")
    pareto_k = xr.DataArray(np.asarray(k).reshape(shape), dims=obs_dims, coords=coords, name="pareto_shape")
    return ELPDData(data=[float(elpd_i.sum()), float((n * np.var(elpd_i)) ** 0.5), lppd - float(elpd_i.sum()), u, n,
                          bool(np.any(np.asarray(k) > good_k)), loo_i, pareto_k, "log", good_k],
                    index=["elpd_loo", "se", "p_loo", "n_samples", "n_data_points", "warning", "loo_i", "pareto_k", "scale",
                           "good_k"])


def refined_loo(dataset, post, fit_options: dict, *, max_refits: int = MAX_REFITS):
    """:func:`loo` of a fit, its unreliable readings (k̂ > good_k) replaced by exact refits.

    ``fit_options`` are the fit's own arguments (method, model, nuisance, sizes, seed, ...:
    :func:`stiffbayes.inference.fits.exact_loo_points`). Refitted readings get k̂ = 0 (as
    ``az.reloo`` sets them); elpd_loo, its se and p_loo = lppd − elpd_loo are recomputed,
    and the warning is cleared when no unreliable reading is left. More than
    ``max_refits`` unreliable readings, or a table of measured loads: the PSIS result as it is.

    Returns (ELPDData, the indices of the refitted readings).
    """
    import numpy as np

    from stiffbayes.inference.fits import exact_loo_points

    e = loo(post.idata)
    k = np.asarray(e.pareto_k).reshape(-1)
    bad = np.flatnonzero(~(k <= e.good_k))  # NaN and inf count as unreliable
    if bad.size == 0 or bad.size > int(max_refits):
        return e, np.zeros(0, np.int64)
    try:
        exact = exact_loo_points(dataset, bad, **fit_options)
    except ConfigurationError:  # measured loads: no single-reading LOO to refit
        return e, np.zeros(0, np.int64)
    lppd = float(e["elpd_loo"] + e["p_loo"])
    loo_i = e["loo_i"].copy()
    flat = np.asarray(loo_i).reshape(-1).copy()
    flat[bad] = exact
    loo_i.values = flat.reshape(loo_i.shape)
    pk = e["pareto_k"].copy()
    kk = np.asarray(pk).reshape(-1).copy()
    kk[bad] = 0.0
    pk.values = kk.reshape(pk.shape)
    out = e.copy()
    out["loo_i"], out["pareto_k"] = loo_i, pk
    out["elpd_loo"] = float(flat.sum())
    out["se"] = float((flat.size * np.var(flat)) ** 0.5)
    out["p_loo"] = lppd - float(flat.sum())
    out["warning"] = bool(np.any(kk > e.good_k))
    return out, bad


def compare_models(dataset, models=("vjm", "hd", "links"), *, method="laplace", refit: bool = True, **fit_options) -> dict:
    """Fit each model and compare their LOO (module docstring).

    Returns
    -------
    dict with ``compare``: one row per model, best first (``model``, ``rank``,
    ``elpd_loo``, ``p_loo``, ``elpd_diff``, ``se``, ``dse``, ``weight``, ``warning``,
    ``wall_s``, ``refits``: readings whose elpd was refitted exactly), ``preferred`` (a
    model name), ``tie`` (the preferred one is not the top-ranked one, or another is within
    the tie band) and ``posteriors`` (name -> Posterior). ``refit``: exact refits of the
    readings where PSIS is unreliable (:func:`refined_loo`; False: PSIS only).
    """
    import arviz as az
    import numpy as np

    from stiffbayes.data.table import load_dataset
    from stiffbayes.inference.fits import fit

    models = parse_models(models)
    dataset = load_dataset(dataset)
    if method == "laplace":
        # LOO needs draws of the posterior: the Laplace Gaussian of the hd curve's shape is
        # too wide in its weakly identified directions (p_loo ~ 1e4 on a 32-experiment set),
        # its Pareto-smoothed importance resampling (laplace_fit) is not (p_loo ~ 10)
        fit_options.setdefault("importance", True)
    posts = {}
    for nm in models:
        posts[nm] = fit(dataset, method=method, model=nm, progress=False, **fit_options)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loos = {nm: refined_loo(dataset, p, {"method": method, "model": nm, **fit_options}) if refit else (loo(p.idata), np.zeros(0))
                for nm, p in posts.items()}
        table = az.compare({nm: v[0] for nm, v in loos.items()}, ic="loo")
    rows = []
    for nm, r in table.iterrows():
        def num(v):
            return None if v is None or not math.isfinite(float(v)) else float(v)

        rows.append({"model": str(nm), "rank": int(r["rank"]), "elpd_loo": num(r["elpd_loo"]), "p_loo": num(r["p_loo"]),
                     "elpd_diff": num(r["elpd_diff"]), "se": num(r["se"]), "dse": num(r["dse"]), "weight": num(r["weight"]),
                     "warning": bool(r["warning"]), "wall_s": float(posts[str(nm)].info.get("wall_s", float("nan"))),
                     "refits": int(loos[str(nm)][1].size)})
    tied = [r["model"] for r in rows if r["rank"] == 0 or (r["elpd_diff"] or 0.0) <= TIE_SE * (r["dse"] or 0.0)]
    preferred = min(tied, key=MODELS.index)
    return {"compare": rows, "preferred": preferred, "tie": len(tied) > 1, "posteriors": posts}

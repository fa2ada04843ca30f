"""A fit's draws as an ArviZ InferenceData: posterior, observed data, pointwise log-likelihood.

:func:`_to_idata` is what every method's :class:`~stiffbayes.inference.posterior.Posterior`
holds: groups ``posterior`` (``log_k``, ``k``, and ``sigma``/``load_scale`` where
inferred), ``observed_data`` (the real readings), ``sample_stats`` (NUTS) and
``log_likelihood`` (pointwise, for LOO/WAIC, computed in chunks of draws with one
compilation). :func:`_fixed_sigmas` records the σ that were given rather than inferred.
"""

from __future__ import annotations

import functools
import warnings

import arviz as az
import jax
import jax.numpy as jnp
import numpy as np
import numpyro
from numpyro.infer.util import log_likelihood as _np_log_likelihood

from stiffbayes.inference.model import Design
from stiffbayes.inference.models import EXTRA_SITES
from stiffbayes.inference.potential import _bound_model


def _fixed_sigmas(design: Design) -> dict:
    rows = design.rows()
    known = np.asarray(design.sigma_known)[rows]
    sig = np.asarray(design.sigma)[rows]
    sens = np.asarray(design.sensor)[rows]
    out = {}
    for si, nm in enumerate(design.sensor_names):
        sel = (sens == si) & known
        if not np.any(sel) or nm in design.infer_names:
            continue
        vals = np.unique(sig[sel])
        out[nm] = float(vals[0]) if vals.size == 1 else "per-row"
    return out


# ------------------------------------------------------------------- InferenceData
def _to_idata(design, prior, cfg, samples, stats, *, log_likelihood=True):
    """samples: dict name -> (C, D, ...) constrained (log_k, sigma, load_scale)."""
    post = {"log_k": np.asarray(samples["log_k"]), "k": np.exp(np.asarray(samples["log_k"]))}
    if "sigma" in samples:
        post["sigma"] = np.asarray(samples["sigma"])
    if "load_scale" in samples:
        post["load_scale"] = np.asarray(samples["load_scale"])[..., : design.n_load_cases_real]
    post.update({k: np.asarray(samples[k]) for k in EXTRA_SITES if k in samples})  # the models' own sites
    rows = design.rows()
    coords = {
        "joint": np.arange(1, design.n_joints + 1),
        "sensor": list(design.infer_names),
        "reading": np.arange(rows.size),
        "load_case": np.arange(design.n_load_cases_real),
    }
    dims = {"log_k": ["joint"], "k": ["joint"], "sigma": ["sensor"], "load_scale": ["load_case"], "obs": ["reading"]}
    groups = {"posterior": post, "observed_data": {"obs": np.asarray(design.value)[rows]}}
    if stats:
        groups["sample_stats"] = {k: np.asarray(v) for k, v in stats.items()}
    if log_likelihood:
        groups["log_likelihood"] = {"obs": _log_likelihood(design, prior, cfg, samples)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return az.from_dict(**groups, coords=coords, dims=dims)


@functools.lru_cache(maxsize=None)
def _loglik_fn(key):
    model = _bound_model(key)

    @jax.jit
    def f(design, prior, flat):
        return _np_log_likelihood(model, flat, design, prior, observations=design.value)["obs"]

    return f


def _obs_moments(fn):
    """(loc, scale) of the reading site's distribution, unwrapping masks and expansions."""
    while not (hasattr(fn, "loc") and hasattr(fn, "scale")) and hasattr(fn, "base_dist"):
        fn = fn.base_dist
    if not (hasattr(fn, "loc") and hasattr(fn, "scale")) or jnp.ndim(fn.scale) > 1:
        raise TypeError(f"the reading site's distribution {type(fn).__name__} has no per-reading loc and scale")
    return fn.loc, fn.scale


@functools.lru_cache(maxsize=None)
def _moments_fn(key):
    model = _bound_model(key)

    @jax.jit
    def f(design, prior, flat):
        def one(draw):
            tr = numpyro.handlers.trace(numpyro.handlers.substitute(numpyro.handlers.seed(model, 0), data=draw)).get_trace(
                design, prior, observations=design.value)
            loc, scale = _obs_moments(tr["obs"]["fn"])
            m = design.value.shape[0]
            return jnp.broadcast_to(loc, (m,)), jnp.broadcast_to(scale, (m,))

        return jax.vmap(one)(flat)

    return f


def predictive_moments(design, prior, cfg, flat):
    r"""Mean and sd of every real reading under each draw, of the fit's own model.

    The reading site of the model (any of :mod:`stiffbayes.inference.models`, with its
    nuisance terms) is traced with the draw's latent values substituted, and its
    distribution's location μ_s and scale σ_s are read: the noise-free readings and
    their sd that the checks compare the data with. ``flat``: dict site -> (S, ...)
    draws (``log_k``, ``sigma``, ``load_scale`` and the models' sites).

    Returns (mu (S, m), sigma (S, m)) over ``design.rows()``; raises TypeError when the
    model's reading distribution is not per-reading (a block covariance).
    """
    rows = design.rows()
    fn = _moments_fn(cfg.key())
    data = {k: jnp.asarray(v) for k, v in flat.items() if k in _LATENT}
    mu, sig = fn(design, prior, data)
    return np.asarray(mu)[:, rows], np.asarray(sig)[:, rows]


_LL_CHUNK = 1024
#: the latent sites a log-likelihood evaluation is given (the models' own included)
_LATENT = ("log_k", "sigma", "load_scale") + EXTRA_SITES


def _log_likelihood(design, prior, cfg, samples):
    """Pointwise log-likelihood (C, D, m), in chunks of 1024 draws (one compilation)."""
    c, d = np.asarray(samples["log_k"]).shape[:2]
    flat = {k: np.asarray(v).reshape((c * d,) + np.asarray(v).shape[2:]) for k, v in samples.items() if k in _LATENT}
    fn = _loglik_fn(cfg.key())
    rows = design.rows()
    out = np.empty((c * d, rows.size))
    for start in range(0, c * d, _LL_CHUNK):
        stop = min(start + _LL_CHUNK, c * d)
        chunk = {}
        for k, v in flat.items():
            part = v[start:stop]
            if part.shape[0] < _LL_CHUNK:
                part = np.concatenate([part, np.repeat(part[:1], _LL_CHUNK - part.shape[0], axis=0)])
            chunk[k] = jnp.asarray(part)
        out[start:stop] = np.asarray(fn(design, prior, chunk))[: stop - start][:, rows]
    return out.reshape(c, d, -1)

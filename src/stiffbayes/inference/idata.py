"""A fit's draws in the groups of an ArviZ InferenceData: posterior, observed data, pointwise log-likelihood.

:func:`_to_idata` makes what every method's :class:`~stiffbayes.inference.posterior.Posterior`
holds: a :class:`Draws` with the groups ``posterior`` (``log_k``, ``k``, and
``sigma``/``load_scale`` where inferred), ``observed_data`` (the real readings),
``sample_stats`` (NUTS) and ``log_likelihood`` (pointwise, for LOO/WAIC, computed in
chunks of draws with one compilation). :func:`_fixed_sigmas` records the σ that were
given rather than inferred.

:class:`Draws` keeps the groups as numpy arrays and builds the ArviZ object only when
asked (:meth:`Draws.to_inference_data`, what ``Posterior.idata`` returns), and writes
the netCDF file ArviZ writes (one netCDF4 group per InferenceData group, every dimension
with its coordinate) with h5netcdf directly: ``import arviz`` and xarray cost ~1 s of
a ``stiffbayes fit`` that takes 3 (issue 11). ``arviz.from_netcdf`` reads the file back
to the same InferenceData (tests/test_posterior.py).
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from stiffbayes._traces import traced
from stiffbayes._validate import device_array
from stiffbayes.inference.model import Design
from stiffbayes.inference.models import EXTRA_SITES
from stiffbayes.inference.potential import _bound_model
from stiffbayes.kinematics._native import TARGET as _NATIVE_TARGET
from stiffbayes.kinematics._native import available as _native_available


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
    return Draws(groups, coords, dims)


_SAMPLE_GROUPS = ("posterior", "sample_stats", "log_likelihood")


class Draws:
    """InferenceData groups as numpy arrays: ``groups[group][var]``, ArviZ's ``coords`` and ``dims``.

    Sample groups (posterior, sample_stats, log_likelihood) have leading (chain, draw)
    axes; ``observed_data`` has none. A variable's other axes are named by ``dims[var]``,
    else ``{var}_dim_{i}`` (ArviZ's default); every dimension has a coordinate (``coords``,
    else 0..n−1). ``attrs`` are the posterior group's attributes.
    """

    def __init__(self, groups: dict, coords: dict, dims: dict, attrs: dict | None = None):
        self.groups = {g: dict(v) for g, v in groups.items()}
        self.coords = dict(coords)
        self.dims = dict(dims)
        self.attrs = dict(attrs or {})

    def var_dims(self, group: str, name: str) -> list:
        a = self.groups[group][name]
        lead = ["chain", "draw"] if group in _SAMPLE_GROUPS else []
        rest = a.ndim - len(lead)
        given = list(self.dims.get(name, []))[:rest]
        return lead + given + [f"{name}_dim_{i}" for i in range(len(given), rest)]

    def coord(self, dim: str, size: int) -> np.ndarray:
        if dim in self.coords and dim not in ("chain", "draw"):
            return np.asarray(self.coords[dim])
        return np.arange(size)

    def to_inference_data(self):
        """The ``arviz.InferenceData`` of these groups (imports ArviZ)."""
        import arviz as az

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            idata = az.from_dict(**self.groups, coords=self.coords, dims=self.dims)
        idata.posterior.attrs.update(self.attrs)
        return idata

    def write_netcdf(self, path) -> None:
        """Write the groups as ArviZ's ``InferenceData.to_netcdf`` does (h5netcdf, netCDF4 groups)."""
        import h5netcdf
        import h5py

        from stiffbayes import __version__

        with h5netcdf.File(path, "w") as f:
            for gname, variables in self.groups.items():
                g = f.create_group(gname)
                sizes = {}
                for name, a in variables.items():
                    for d, n in zip(self.var_dims(gname, name), np.shape(a)):
                        sizes.setdefault(d, n)
                for d, n in sizes.items():
                    g.dimensions[d] = n
                for d, n in sizes.items():
                    c = self.coord(d, n)
                    if c.dtype.kind in "UO":
                        g.create_variable(d, (d,), dtype=h5py.string_dtype(), data=np.asarray(c, dtype=object))
                    else:
                        g.create_variable(d, (d,), data=c)
                for name, a in variables.items():
                    a = np.asarray(a)
                    if a.dtype == bool:  # xarray's encoding of a boolean: int8 with dtype="bool"
                        v = g.create_variable(name, tuple(self.var_dims(gname, name)), data=a.astype(np.int8))
                        v.attrs["dtype"] = "bool"
                    else:
                        g.create_variable(name, tuple(self.var_dims(gname, name)), data=a)
                g.attrs["inference_library"] = "stiffbayes"
                g.attrs["inference_library_version"] = __version__
                if gname == "posterior":
                    for k, v in self.attrs.items():
                        g.attrs[k] = v


@functools.lru_cache(maxsize=None)
def _loglik_fn(key):
    model = _bound_model(key)

    def f(design, prior, flat):
        from numpyro.infer.util import log_likelihood  # numpyro only where the program is traced

        return log_likelihood(model, flat, design, prior, observations=design.value)["obs"]

    # traced once per machine and version (stiffbayes._traces): a warm fit does not trace the model again
    return traced("loglik", f, static=(key,), custom_calls=(_NATIVE_TARGET,), prepare=_native_available)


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

    def f(design, prior, flat):
        import numpyro  # numpyro only where the program is traced

        def one(draw):
            tr = numpyro.handlers.trace(numpyro.handlers.substitute(numpyro.handlers.seed(model, 0), data=draw)).get_trace(
                design, prior, observations=design.value)
            loc, scale = _obs_moments(tr["obs"]["fn"])
            m = design.value.shape[0]
            return jnp.broadcast_to(loc, (m,)), jnp.broadcast_to(scale, (m,))

        return jax.vmap(one)(flat)

    return traced("predictive_moments", f, static=(key,), custom_calls=(_NATIVE_TARGET,), prepare=_native_available)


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
            chunk[k] = device_array(part)
        out[start:stop] = np.asarray(fn(design, prior, chunk))[: stop - start][:, rows]
    return out.reshape(c, d, -1)

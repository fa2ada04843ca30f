r"""What every sampler of :func:`~stiffbayes.inference.fits.fit` shares: the model options,
the log density in the unconstrained space, and where the samplers start.

:class:`_Config` holds the static model options (likelihood, forward model, load-scale
prior, Student-t ν); it is hashable and, with the parameter layout, the cache key of
every compiled function (:func:`_tools_key`). :func:`_model_info` gives numpyro's
potential energy U(u) = −log p(u | y) + const of the model of
:mod:`stiffbayes.inference.model` in the unconstrained space u (from
``numpyro.infer.util.initialize_model(..., dynamic_args=True)``), its map back to the
constrained space and the raveling of u, cached per (options, layout) so that one
jitted function serves every data set of the same padded shapes. NUTS, emcee and
Laplace all run on this one potential. :func:`_initial_point` is the data-informed
start: regularised least squares in the compliances.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from stiffbayes._validate import device_array
from stiffbayes.inference.model import Design, stiffness_model
from stiffbayes.inference.models import EXTRA_SITES
from stiffbayes.inference.priors import Prior, compliance_moments


#: the sample sites a fit returns (the models' own included, :mod:`stiffbayes.inference.models`)
LATENT_SITES = ("log_k", "sigma", "load_scale") + EXTRA_SITES


# ----------------------------------------------------------------- model options
class _Config(eqx.Module):
    """Static model options (hashable): the cache key of compiled functions.

    ``model_name`` / ``nuisance``: the model of :mod:`stiffbayes.inference.models`
    ("vjm" and no nuisance: the key of before, so vjm's compiled functions are the same).
    """

    likelihood: str = eqx.field(static=True, default="normal")
    forward: str = eqx.field(static=True, default="linear")
    load_scale_sd: float | None = eqx.field(static=True, default=None)
    nu: float = eqx.field(static=True, default=4.0)
    model_name: str = eqx.field(static=True, default="vjm")
    nuisance: tuple = eqx.field(static=True, default=())

    def key(self):
        base = (self.likelihood, self.forward, self.load_scale_sd, self.nu)
        return base if self.model_name == "vjm" and not self.nuisance else base + (self.model_name, tuple(self.nuisance))

    def model(self):
        return _bound_model(self.key())


@functools.lru_cache(maxsize=None)
def _bound_model(key):
    likelihood, forward, load_scale_sd, nu = key[:4]
    if len(key) == 4:
        return functools.partial(stiffness_model, likelihood=likelihood, forward=forward, load_scale_sd=load_scale_sd, nu=nu)
    return functools.partial(stiffness_model, likelihood=likelihood, forward=forward, load_scale_sd=load_scale_sd, nu=nu,
                             model=key[4], nuisance=key[5])


def _tools_key(design, prior, cfg):
    return (
        cfg.key(),
        design.n_joints,
        len(design.infer_names),
        design.n_load_cases if cfg.load_scale_sd is not None else None,
        prior.space,
        prior.sigma_family,
        prior.sigma_overrides,
    ) + (() if design.extra is None else (tuple((k, tuple(v.shape)) for k, v in sorted(design.extra.items())),))


# --------------------------------------------------------------------- potential
def _model_info(design, prior, cfg):
    """numpyro's potential-energy and postprocess generators for this model layout.

    Cached per (options, parameter layout): ``initialize_model(..., dynamic_args=True)``
    returns generators that take the model arguments, so one jitted function serves
    every data set of the same padded shapes.
    """
    key = _tools_key(design, prior, cfg)
    tools = _TOOLS.get(key)
    if tools is not None:
        return tools
    import numpyro  # here: a warm process, whose programs come from disk, never imports numpyro
    from numpyro.infer.util import initialize_model

    model = cfg.model()
    info = initialize_model(
        jax.random.PRNGKey(0),
        model,
        model_args=(design, prior),
        model_kwargs={"observations": design.value},
        dynamic_args=True,
        init_strategy=numpyro.infer.init_to_median(num_samples=3) if prior.space == "log_k" else numpyro.infer.init_to_value(values={"log_k": jnp.asarray(prior.log_k_mean)}),
    )
    proto = info.param_info.z
    _, unravel = ravel_pytree(proto)
    pe_gen, post_gen = info.potential_fn, info.postprocess_fn

    def potential(design, prior, u_flat):
        return pe_gen(design, prior, observations=design.value)(unravel(u_flat))

    def constrain(design, prior, u_flat):
        return post_gen(design, prior, observations=design.value)(unravel(u_flat))

    def ravel(u):
        return ravel_pytree({k: jnp.asarray(u[k]) for k in proto})[0]

    tools = {
        "pe_gen": pe_gen,
        "ravel_batch": jax.vmap(lambda u: ravel_pytree({k: u[k] for k in proto})[0]),
        "potential": potential,
        "constrain": constrain,
        "ravel": ravel,
        "unravel": unravel,
        "dim": int(ravel_pytree(proto)[0].shape[0]),
        "logp_batch": jax.jit(jax.vmap(lambda u, d, p: -potential(d, p, u), in_axes=(0, None, None))),
        "constrain_batch": jax.jit(jax.vmap(constrain, in_axes=(None, None, 0))),
    }
    _TOOLS[key] = tools
    return tools


_TOOLS: dict = {}
_MAKERS: dict = {}


def _defer_tools(design, prior, cfg):
    """The tools key of this layout, with the way to build its tools registered, not run.

    A traced program (:mod:`stiffbayes._traces`) needs the tools only when it is traced,
    once per machine and version; a warm process loads the program from disk and never
    pays numpyro's ``initialize_model`` (~1 s). :func:`_tools` builds them on demand.
    """
    key = _tools_key(design, prior, cfg)
    if key not in _TOOLS:
        _MAKERS[key] = functools.partial(_model_info, design, prior, cfg)
    return key


def _tools(key):
    """The tools of a key from :func:`_defer_tools` (or :func:`_model_info`), built if need be."""
    tools = _TOOLS.get(key)
    return tools if tools is not None else _MAKERS.pop(key)()


def _constrain_flat(design, prior, cfg, u):
    """Raveled unconstrained points (S, d) mapped to the constrained sites, as a traced program."""
    from stiffbayes._traces import traced
    from stiffbayes.kinematics import _native

    key = _defer_tools(design, prior, cfg)
    program = traced("constrain-flat", lambda d, p, uu: _tools(key)["constrain_batch"](d, p, uu), static=(key,),
                     custom_calls=(_native.TARGET,), prepare=_native.available)
    return program(design, prior, u)


# ------------------------------------------------------------------ initial point
def _initial_point(design: Design, prior: Prior):
    """A data-informed starting point (numpy): regularised LS in the compliances.

    Returns a dict of unconstrained values (log_k, log sigma, log load_scale).
    """
    rows = design.rows()
    H = np.asarray(design.H)[rows]
    y = np.asarray(design.value)[rows]
    med, _ = prior.sigma_arrays(design.sensor_names)
    sens = np.asarray(design.sensor)[rows]
    sig = np.where(np.asarray(design.sigma_known)[rows], np.asarray(design.sigma)[rows], med[sens] if rows.size else 1.0)
    ident = np.asarray(design.identified)
    m, sd = compliance_moments(prior)
    x0 = np.exp(-np.asarray(prior.log_k_mean))
    x = x0.copy()
    if rows.size and np.any(ident):
        A = H[:, ident] / sig[:, None]
        P = A.T @ A + np.diag(1.0 / sd[ident] ** 2)
        b = A.T @ (y / sig) + m[ident] / sd[ident] ** 2
        try:
            xi = np.linalg.solve(P, b)
        except np.linalg.LinAlgError:
            xi = x0[ident]
        x[ident] = np.where(xi > 0, xi, x0[ident])
    u = {"log_k": -np.log(x)}
    if design.infer_names:
        resid = y - H @ x
        slot = np.asarray(design.sigma_slot)[rows]
        inferred = ~np.asarray(design.sigma_known)[rows]
        s0 = []
        for i in range(len(design.infer_names)):
            r = resid[inferred & (slot == i)]
            rms = float(np.sqrt(np.mean(r**2))) if r.size > 1 else 0.0
            s0.append(rms if rms > 0 else float(med[design.sensor_names.index(design.infer_names[i])]))
        u["sigma"] = np.log(np.asarray(s0))
    return u


def _add_load_scale(u, design, cfg):
    """``u`` plus the starting values of the load scales and of the sites of a model
    other than vjm (:func:`stiffbayes.inference.models.initial_values`)."""
    if cfg.load_scale_sd is not None:
        u = dict(u)
        u["load_scale"] = np.zeros(design.n_load_cases)
    if cfg.model_name != "vjm" or cfg.nuisance:
        from stiffbayes.inference.models import initial_values

        u = dict(u, **initial_values(design, cfg.model_name, cfg.nuisance))
    return u


def _jitter(u, num_chains, seed, scale=0.05):
    rng = np.random.default_rng(seed + 7919)
    return {k: device_array(np.asarray(v)[None] + scale * rng.standard_normal((num_chains,) + np.shape(v))) for k, v in u.items()}

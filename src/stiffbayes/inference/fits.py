r"""Fitting the stiffness model: NUTS, emcee, Laplace and the exact conjugate posterior.

:func:`fit` reads a measurement table (or takes a :class:`~stiffbayes.data.table.Dataset`),
builds the :class:`~stiffbayes.inference.model.Design` once, and returns a
:class:`~stiffbayes.inference.posterior.Posterior`. Methods:

``"nuts"``
    numpyro's NUTS (dense mass matrix, target acceptance 0.8) on the model of
    :mod:`stiffbayes.inference.model`, chains run ``chain_method="vectorized"`` by default (one
    process, no need to set the host device count before JAX starts; pass
    ``chain_method="parallel"`` after ``numpyro.set_host_device_count``). Compiled
    samplers are cached by (options, shapes): a second fit of a data set with the same
    padded size reuses the compilation (``jit_model_args=True``).
``"emcee"``
    emcee's affine-invariant ensemble (stretch move) on *the same* log density:
    numpyro's potential energy of the model in the unconstrained space (from
    ``numpyro.infer.util.initialize_model``), jitted and vmapped over walkers
    (``vectorize=True``). Walkers start from the Laplace approximation. Chains of
    the Posterior are the walkers.
``"laplace"``
    MAP in the unconstrained space by BFGS (optimistix) and the Hessian of the
    potential there (``jax.hessian``); draws from N(u*, H⁻¹) mapped to the
    constrained space. When a σ is inferred the draws are corrected by
    Pareto-smoothed importance resampling (k̂ and ESS in ``info``; a warning above
    k̂ = 0.7). One jitted function per (options, padded shapes): used after every
    reading of a campaign through :func:`laplace_update`.
``"exact-linear"``
    The conjugate Gaussian posterior of the compliances x = 1/k for the linear model
    with known σ (seed 000 eq. 97-103, with a prior): prior x_I ~ N(m, diag v) with
    (m, v) the mean and variance of x under the log-normal prior
    (:func:`~stiffbayes.inference.priors.compliance_moments`),

    .. math:: P = \mathrm{diag}(1/v) + H^T R^{-1} H, \qquad
              \bar x = P^{-1} (m / v + H^T R^{-1} y)

    over the identified joints I; the other joints are drawn from their prior (they
    are independent of the data). Draws of x with any component ≤ 0 are rejected
    (the posterior truncated to x > 0; the rejected fraction is reported and warned
    about above 1 %); k = 1/x. The test oracle of the samplers.

Every method returns the same :class:`Posterior` type.
"""

from __future__ import annotations

import functools
import os
import sys
import time
import warnings
from pathlib import Path

import arviz as az
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import optimistix as optx
from jax.flatten_util import ravel_pytree
from numpyro.infer import MCMC, NUTS
from numpyro.infer.util import initialize_model
from numpyro.infer.util import log_likelihood as _np_log_likelihood

from stiffbayes.errors import ConfigurationError
from stiffbayes.inference.model import Design, check_options, design_from_dataset, design_from_rows, stiffness_model
from stiffbayes.inference.posterior import Posterior
from stiffbayes.inference.priors import Prior, compliance_moments, prior_from_meta

__all__ = [
    "fit",
    "fit_design",
    "sample_design",
    "exact_linear_posterior",
    "laplace_fit",
    "laplace_update",
    "LaplaceState",
    "laplace_start",
    "load_dataset",
    "METHODS",
]

METHODS = ("nuts", "emcee", "laplace", "exact-linear")


# ----------------------------------------------------------------- configuration
class _Config(eqx.Module):
    """Static model options (hashable): the cache key of compiled functions."""

    likelihood: str = eqx.field(static=True, default="normal")
    forward: str = eqx.field(static=True, default="linear")
    load_scale_sd: float | None = eqx.field(static=True, default=None)
    nu: float = eqx.field(static=True, default=4.0)

    def key(self):
        return (self.likelihood, self.forward, self.load_scale_sd, self.nu)

    def model(self):
        return _bound_model(self.key())


@functools.lru_cache(maxsize=None)
def _bound_model(key):
    likelihood, forward, load_scale_sd, nu = key
    return functools.partial(stiffness_model, likelihood=likelihood, forward=forward, load_scale_sd=load_scale_sd, nu=nu)


def load_dataset(table_or_path, meta=None):
    """A :class:`~stiffbayes.data.table.Dataset` from a path (CSV/Parquet + sidecar) or as is."""
    from stiffbayes.data import table as data

    if isinstance(table_or_path, data.Dataset):
        return table_or_path
    if isinstance(table_or_path, (str, os.PathLike)):
        if meta is not None and isinstance(meta, (str, os.PathLike)):
            meta = data.read_meta(meta)
        return data.read_table(Path(table_or_path), meta=meta)
    raise ConfigurationError(f"argument 'table_or_path': expected a path or a Dataset, got {type(table_or_path).__name__}")


def _check_int(x, name, minimum):
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < minimum:
        raise ConfigurationError(f"argument {name!r}: must be an integer >= {minimum}, got {x!r}")
    return int(x)


# ------------------------------------------------------------------ entry point
def fit(
    table_or_path,
    *,
    method: str = "nuts",
    prior: Prior | None = None,
    num_chains: int = 4,
    num_samples: int = 1000,
    num_warmup: int = 1000,
    seed: int = 0,
    progress: bool = True,
    meta=None,
    likelihood: str = "normal",
    forward: str = "linear",
    load_scale_sd: float | None = None,
    sigma: dict | None = None,
    **options,
) -> Posterior:
    """Fit the stiffness model to a measurement table.

    Parameters
    ----------
    table_or_path : path of a CSV/Parquet table (sidecar beside it) or a Dataset
    method : "nuts" | "emcee" | "laplace" | "exact-linear" (module docstring)
    prior : Prior, optional
        Default :func:`~stiffbayes.inference.priors.prior_from_meta` (the sidecar's ``[prior]``,
        else centred on ``robot.nominal_stiffness`` with width log 10).
    num_chains, num_samples, num_warmup : MCMC sizes (emcee: ``num_samples`` steps
        after ``num_warmup`` burn-in steps of ``nwalkers`` walkers; iid methods draw
        ``num_chains × num_samples`` draws)
    seed : int; progress : show a progress bar (NUTS, emcee)
    meta : Meta or sidecar path, overriding the sidecar beside the table
    likelihood : "normal" | "student_t"; forward : "linear" | "exact"
    load_scale_sd : log-sd of an uncertain load-magnitude factor per load case
    sigma : dict sensor name -> σ [SI], overriding the sidecar's noise scales
    **options : method options — NUTS: ``chain_method`` ("vectorized"),
        ``dense_mass`` (True), ``target_accept_prob`` (0.8), ``max_tree_depth`` (10);
        emcee: ``nwalkers`` (max(32, 4 d)); Laplace: ``max_steps`` (256).

    Returns
    -------
    Posterior
    """
    if method not in METHODS:
        raise ConfigurationError(f"argument 'method': must be one of {', '.join(METHODS)}, got {method!r}")
    dataset = load_dataset(table_or_path, meta)
    robot = dataset.meta.robot
    if prior is None:
        prior = prior_from_meta(dataset.meta)
    elif not isinstance(prior, Prior):
        raise ConfigurationError(f"argument 'prior': expected a Prior, got {type(prior).__name__}")
    prior.check_joints(robot.n_joints)
    check_options(likelihood, forward, load_scale_sd)
    design = design_from_dataset(dataset, prior, sigma=sigma, forward=forward)
    return fit_design(
        design,
        prior,
        method=method,
        num_chains=num_chains,
        num_samples=num_samples,
        num_warmup=num_warmup,
        seed=seed,
        progress=progress,
        likelihood=likelihood,
        forward=forward,
        load_scale_sd=load_scale_sd,
        robot=robot,
        sensors=dataset.meta.sensors,
        robot_ref=_robot_ref(dataset.meta),
        **options,
    )


def _robot_ref(meta) -> str:
    ref = str(meta.robot_ref)
    src = getattr(meta, "source", None)
    if src is not None and (ref.endswith(".toml") or "/" in ref):
        p = Path(ref)
        if not p.is_absolute():
            p = (Path(src).parent / p).resolve()
        return str(p)
    return ref


def fit_design(
    design: Design,
    prior: Prior,
    *,
    method: str = "nuts",
    num_chains: int = 4,
    num_samples: int = 1000,
    num_warmup: int = 1000,
    seed: int = 0,
    progress: bool = False,
    likelihood: str = "normal",
    forward: str = "linear",
    load_scale_sd: float | None = None,
    robot=None,
    sensors=None,
    robot_ref=None,
    log_likelihood: bool = True,
    **options,
) -> Posterior:
    """:func:`fit` on a prebuilt :class:`Design` (what SBC and campaigns reuse)."""
    if method not in METHODS:
        raise ConfigurationError(f"argument 'method': must be one of {', '.join(METHODS)}, got {method!r}")
    check_options(likelihood, forward, load_scale_sd)
    num_chains = _check_int(num_chains, "num_chains", 1)
    num_samples = _check_int(num_samples, "num_samples", 1)
    num_warmup = _check_int(num_warmup, "num_warmup", 0)
    cfg = _Config(likelihood, forward, None if load_scale_sd is None else float(load_scale_sd), float(options.pop("nu", 4.0)))
    t0 = time.perf_counter()
    samples, stats, info = _sample(design, prior, cfg, method, num_chains, num_samples, num_warmup, seed, progress, **options)
    info["wall_s"] = time.perf_counter() - t0
    info.update(likelihood=cfg.likelihood, forward=cfg.forward, load_scale_sd=cfg.load_scale_sd)
    info["sigma_fixed"] = _fixed_sigmas(design)
    idata = _to_idata(design, prior, cfg, samples, stats, log_likelihood=log_likelihood)
    return Posterior(
        idata,
        method=method,
        robot=robot if robot is not None else design.robot,
        sensors=sensors,
        prior=prior,
        identified=np.asarray(design.identified),
        robot_ref=robot_ref,
        info=info,
    )


def _sample(design, prior, cfg, method, num_chains, num_samples, num_warmup, seed, progress, **options):
    if method == "exact-linear":
        return _exact_linear(design, prior, cfg, num_chains * num_samples, seed)
    if method == "laplace":
        st = laplace_fit(design, prior, num_draws=num_chains * num_samples, seed=seed, _cfg=cfg, **options)
        return st.samples(), {}, st.info()
    if method == "nuts":
        return _nuts(design, prior, cfg, num_chains, num_samples, num_warmup, seed, progress, **options)
    return _emcee(design, prior, cfg, num_chains, num_samples, num_warmup, seed, progress, **options)


def sample_design(
    design: Design,
    prior: Prior,
    *,
    method: str = "nuts",
    num_chains: int = 4,
    num_samples: int = 1000,
    num_warmup: int = 1000,
    seed: int = 0,
    likelihood: str = "normal",
    forward: str = "linear",
    load_scale_sd: float | None = None,
    **options,
) -> tuple[dict, dict, dict]:
    """The draws of a fit without building the InferenceData (SBC, benchmarks).

    Returns ``(samples, sample_stats, info)``: samples maps ``log_k``, ``sigma``,
    ``load_scale`` to arrays (chains, draws, ...) in the constrained space.
    """
    if method not in METHODS:
        raise ConfigurationError(f"argument 'method': must be one of {', '.join(METHODS)}, got {method!r}")
    check_options(likelihood, forward, load_scale_sd)
    cfg = _Config(likelihood, forward, None if load_scale_sd is None else float(load_scale_sd), float(options.pop("nu", 4.0)))
    return _sample(design, prior, cfg, method, num_chains, num_samples, num_warmup, seed, False, **options)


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


_LL_CHUNK = 1024


def _log_likelihood(design, prior, cfg, samples):
    """Pointwise log-likelihood (C, D, m), in chunks of 1024 draws (one compilation)."""
    c, d = np.asarray(samples["log_k"]).shape[:2]
    flat = {k: np.asarray(v).reshape((c * d,) + np.asarray(v).shape[2:]) for k, v in samples.items() if k in ("log_k", "sigma", "load_scale")}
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
    if cfg.load_scale_sd is not None:
        u = dict(u)
        u["load_scale"] = np.zeros(design.n_load_cases)
    return u


def _jitter(u, num_chains, seed, scale=0.05):
    rng = np.random.default_rng(seed + 7919)
    return {k: jnp.asarray(v[None] + scale * rng.standard_normal((num_chains,) + v.shape)) for k, v in u.items()}


# ------------------------------------------------------------------------ NUTS
@functools.lru_cache(maxsize=None)
def _nuts_runner(tools_key, num_samples, num_warmup, dense_mass, target_accept_prob, max_tree_depth):
    """A jitted NUTS driver, vmapped over chains (numpyro's ``hmc`` kernels).

    numpyro's ``MCMC.run`` builds a fresh jitted loop at every call; this driver is
    one jitted function per (options, layout, lengths), so every later fit with the
    same padded shapes runs without compiling. Warmup (step size by dual averaging,
    dense mass matrix by Welford windows) is the same as numpyro's ``MCMC``.
    """
    from numpyro.infer.hmc import hmc

    tools = _TOOLS[tools_key]
    init_kernel, sample_kernel = hmc(potential_fn_gen=tools["pe_gen"], algo="NUTS")

    def one(design, prior, u0, rng):
        args, kw = (design, prior), {"observations": design.value}
        state = init_kernel(
            u0,
            num_warmup,
            dense_mass=dense_mass,
            target_accept_prob=target_accept_prob,
            max_tree_depth=max_tree_depth,
            model_args=args,
            model_kwargs=kw,
            rng_key=rng,
        )

        def step(st, _):
            st = sample_kernel(st, model_args=args, model_kwargs=kw)
            return st, (st.z, st.diverging, st.num_steps)

        # one scan over warmup + draws: the NUTS kernel is traced and compiled once
        state, (z, div, steps) = jax.lax.scan(step, state, None, length=num_warmup + num_samples)
        z, div, steps = jax.tree_util.tree_map(lambda a: a[num_warmup:], (z, div, steps))
        return z, div, steps, state.adapt_state.step_size

    return jax.jit(jax.vmap(one, in_axes=(None, None, 0, 0)))


def _nuts(design, prior, cfg, num_chains, num_samples, num_warmup, seed, progress, *, chain_method="vectorized",
          dense_mass=True, target_accept_prob=0.8, max_tree_depth=10):
    if chain_method != "vectorized":
        return _nuts_mcmc(design, prior, cfg, num_chains, num_samples, num_warmup, seed, progress, chain_method=chain_method,
                          dense_mass=dense_mass, target_accept_prob=target_accept_prob, max_tree_depth=max_tree_depth)
    tools = _model_info(design, prior, cfg)
    runner = _nuts_runner(_tools_key(design, prior, cfg), int(num_samples), int(num_warmup), bool(dense_mass),
                          float(target_accept_prob), int(max_tree_depth))
    init = _jitter(_add_load_scale(_initial_point(design, prior), design, cfg), num_chains, seed)
    keys = jax.random.split(jax.random.PRNGKey(seed), num_chains)
    t0 = time.perf_counter()
    if progress:
        print(f"NUTS: {num_chains} chains x ({num_warmup} warmup + {num_samples} draws), vectorized ...", file=sys.stderr, flush=True)
    z, div, steps, eps = runner(design, prior, init, keys)
    flat = {k: v.reshape((num_chains * num_samples,) + v.shape[2:]) for k, v in z.items()}
    cons = tools["constrain_batch"](design, prior, tools["ravel_batch"](flat))
    samples = {k: np.asarray(v).reshape((num_chains, num_samples) + np.asarray(v).shape[1:]) for k, v in cons.items() if k in ("log_k", "sigma", "load_scale")}
    if progress:
        print(f"NUTS: done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    stats = {"diverging": np.asarray(div), "n_steps": np.asarray(steps)}
    info = {"num_warmup": num_warmup, "chain_method": "vectorized", "dense_mass": bool(dense_mass),
            "step_size": [float(v) for v in np.asarray(eps)]}
    return samples, stats, info


def _nuts_mcmc(design, prior, cfg, num_chains, num_samples, num_warmup, seed, progress, *, chain_method, dense_mass,
               target_accept_prob, max_tree_depth):
    """numpyro's ``MCMC`` driver (for ``chain_method="parallel"``/``"sequential"``)."""
    if chain_method not in ("parallel", "sequential"):
        raise ConfigurationError(f"option 'chain_method': must be vectorized, parallel or sequential, got {chain_method!r}")
    kernel = NUTS(cfg.model(), dense_mass=bool(dense_mass), target_accept_prob=float(target_accept_prob), max_tree_depth=int(max_tree_depth))
    mcmc = MCMC(kernel, num_warmup=num_warmup, num_samples=num_samples, num_chains=num_chains, chain_method=chain_method,
                progress_bar=bool(progress), jit_model_args=True)
    init = _jitter(_add_load_scale(_initial_point(design, prior), design, cfg), num_chains, seed)
    if num_chains == 1:
        init = {k: v[0] for k, v in init.items()}
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="There are not enough devices")
        mcmc.run(jax.random.PRNGKey(seed), design, prior, observations=design.value, init_params=init)
    s = mcmc.get_samples(group_by_chain=True)
    samples = {k: np.asarray(v) for k, v in s.items() if k in ("log_k", "sigma", "load_scale")}
    stats = {"diverging": np.asarray(mcmc.get_extra_fields(group_by_chain=True)["diverging"])}
    return samples, stats, {"num_warmup": num_warmup, "chain_method": chain_method, "dense_mass": bool(dense_mass)}


# -------------------------------------------------------------- potential (shared)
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


# ----------------------------------------------------------------------- Laplace
class LaplaceState(eqx.Module):
    """The Laplace approximation of one fit, reusable by :func:`laplace_update`.

    Attributes: ``design``, ``prior``, ``u_map`` (d,) MAP in the unconstrained space,
    ``cov`` (d, d) inverse Hessian there, ``draws`` dict of constrained draws (S, ...),
    ``converged``, ``num_steps``, ``potential`` at the MAP; static: the model options,
    ``seed``, ``num_draws``; and ``robot``/``sensors``/``robot_ref``/``raw`` (the
    accumulated readings, for updates).
    """

    design: Design
    prior: Prior
    u_map: jnp.ndarray
    cov: jnp.ndarray
    draws: dict
    converged: jnp.ndarray
    num_steps: jnp.ndarray
    potential: jnp.ndarray
    cfg: _Config = eqx.field(static=True)
    seed: int = eqx.field(static=True, default=0)
    num_draws: int = eqx.field(static=True, default=4000)
    sensors: dict = eqx.field(static=True, default=None)
    robot_ref: str | None = eqx.field(static=True, default=None)
    raw: tuple = eqx.field(static=True, default=None)
    psis_khat: float | None = eqx.field(static=True, default=None)
    psis_ess: float | None = eqx.field(static=True, default=None)

    def log_k_draws(self) -> np.ndarray:
        """Draws of log k, (S, n)."""
        return np.asarray(self.draws["log_k"])

    def samples(self) -> dict:
        """Constrained draws shaped (1, S, ...) (one 'chain')."""
        return {k: np.asarray(v)[None] for k, v in self.draws.items() if k in ("log_k", "sigma", "load_scale")}

    def info(self) -> dict:
        """Optimiser details for :attr:`Posterior.info`."""
        out = {"laplace_converged": bool(self.converged), "laplace_steps": int(self.num_steps),
               "map_log_k": [float(v) for v in np.asarray(self.draws_map()["log_k"])],
               "laplace_importance": self.psis_khat is not None}
        if self.psis_khat is not None:
            out.update(laplace_psis_khat=self.psis_khat, laplace_psis_ess=self.psis_ess)
        return out

    def draws_map(self) -> dict:
        """The MAP in the constrained space."""
        tools = _model_info(self.design, self.prior, self.cfg)
        return {k: v[0] for k, v in tools["constrain_batch"](self.design, self.prior, self.u_map[None]).items()}

    def posterior(self, *, log_likelihood: bool = False) -> Posterior:
        """The full :class:`Posterior` (InferenceData) of this approximation."""
        info = self.info()
        info.update(likelihood=self.cfg.likelihood, forward=self.cfg.forward, load_scale_sd=self.cfg.load_scale_sd, sigma_fixed=_fixed_sigmas(self.design))
        idata = _to_idata(self.design, self.prior, self.cfg, self.samples(), {}, log_likelihood=log_likelihood)
        return Posterior(idata, method="laplace", robot=self.design.robot, sensors=self.sensors, prior=self.prior,
                         identified=np.asarray(self.design.identified), robot_ref=self.robot_ref, info=info)


@functools.lru_cache(maxsize=None)
def _laplace_core(tools_key, num_draws, max_steps, importance):
    tools = _TOOLS[tools_key]
    potential, constrain = tools["potential"], tools["constrain"]

    spread = PSIS_SPREAD if importance else 1.0

    @jax.jit
    def core(design, prior, u0, rng):
        fn = lambda u, _: potential(design, prior, u)
        sol = optx.minimise(fn, optx.BFGS(rtol=1e-10, atol=1e-10), u0, max_steps=max_steps, throw=False)
        u = sol.value
        hess = jax.hessian(lambda v: potential(design, prior, v))(u)
        hess = 0.5 * (hess + hess.T)
        evals, evecs = jnp.linalg.eigh(hess)
        floor = 1e-12 * jnp.max(jnp.abs(evals))
        evals = jnp.where(evals > floor, evals, floor)
        cov = (evecs / evals) @ evecs.T
        z = jax.random.normal(rng, (num_draws, u.shape[0]))
        draws_u = u + spread * (z / jnp.sqrt(evals)) @ evecs.T
        draws = jax.vmap(lambda v: constrain(design, prior, v))(draws_u)
        ok = sol.result == optx.RESULTS.successful
        pe = potential(design, prior, u)
        log_w = None
        if importance:
            # log p(u|y) - log q(u) up to a constant, q = N(u*, spread^2 H^-1): log q = -|z|^2 / 2 + const
            log_w = -(jax.vmap(lambda v: potential(design, prior, v))(draws_u) - pe) + 0.5 * jnp.sum(z * z, axis=1)
        return u, cov, draws, ok, sol.stats["num_steps"], pe, log_w

    return core


def _tools_key(design, prior, cfg):
    return (
        cfg.key(),
        design.n_joints,
        len(design.infer_names),
        design.n_load_cases if cfg.load_scale_sd is not None else None,
        prior.space,
        prior.sigma_family,
        prior.sigma_overrides,
    )


def laplace_fit(design: Design, prior: Prior, *, num_draws: int = 4000, seed: int = 0, u0=None, max_steps: int = 256,
                likelihood="normal", forward="linear", load_scale_sd=None, importance: bool | None = None, _cfg=None, sensors=None,
                robot_ref=None, raw=None) -> LaplaceState:
    """Laplace approximation of the posterior (module docstring), as a reusable state.

    ``importance``: correct the Gaussian draws by Pareto-smoothed importance resampling
    (:func:`_psis_resample`); None (default) does it when some σ is inferred, where the
    joint mode underestimates σ (it ignores the degrees of freedom spent on log k: the
    SBC of σ fails without it), and not when every σ is known (the campaign's case,
    calibrated as it is and resampling would only add Monte-Carlo noise).
    """
    cfg = _cfg if _cfg is not None else _Config(likelihood, forward, load_scale_sd, 4.0)
    tools = _model_info(design, prior, cfg)
    if u0 is None:
        u0 = tools["ravel"](_add_load_scale(_initial_point(design, prior), design, cfg))
    use_is = bool(design.infer_names) if importance is None else bool(importance)
    core = _laplace_core(_tools_key(design, prior, cfg), int(num_draws), int(max_steps), use_is)
    u, cov, draws, ok, steps, pe, log_w = core(design, prior, jnp.asarray(u0), jax.random.PRNGKey(seed))
    khat = ess = None
    if use_is:
        draws, khat, ess = _psis_resample(draws, np.asarray(log_w), seed)
    return LaplaceState(design=design, prior=prior, u_map=u, cov=cov, draws=draws, converged=ok, num_steps=steps, potential=pe,
                        cfg=cfg, seed=int(seed), num_draws=int(num_draws), sensors=None if sensors is None else _FrozenDict(sensors),
                        robot_ref=robot_ref, raw=raw, psis_khat=khat, psis_ess=ess)


#: Pareto k above which importance sampling from the Laplace approximation is unreliable (Vehtari et al. 2024)
PSIS_KHAT_MAX = 0.7
#: the importance proposal is N(u*, PSIS_SPREAD² H⁻¹): wider than the Laplace Gaussian, so
#: that its tails cover the posterior's. On the SBC design (experiments/sbc.py, σ inferred,
#: 100 data sets) spread 1.0 gave Pareto k > 0.7 in 29 fits, 1.2 in 26, 1.4-2.0 in none.
PSIS_SPREAD = 1.5


def _psis_resample(draws: dict, log_w: np.ndarray, seed: int):
    r"""Pareto-smoothed importance resampling of Laplace draws (Vehtari et al. 2024).

    With draws u_s ~ q = N(u*, c² H⁻¹) (c = :data:`PSIS_SPREAD`) and
    w_s ∝ p(u_s | y) / q(u_s), the largest weights
    are replaced by the order statistics of a fitted generalised Pareto tail
    (``arviz.psislw``), and S draws are taken again by systematic resampling with
    probabilities w̃_s. Returns (draws, k̂, ESS = 1 / Σ w̃²). k̂ < 0.7: the corrected
    draws are reliable; above, the approximation is too far from the posterior.
    """
    lw = np.where(np.isfinite(log_w), log_w, -np.inf)
    lw = lw - np.max(lw)
    smoothed, khat = az.psislw(lw.copy())
    w = np.exp(smoothed - np.max(smoothed))
    w /= w.sum()
    n = w.shape[0]
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x9515]))
    edges = np.cumsum(w)
    edges[-1] = 1.0
    idx = np.searchsorted(edges, (rng.random() + np.arange(n)) / n, side="right")
    idx = np.minimum(idx, n - 1)
    return {k: jnp.asarray(v)[idx] for k, v in draws.items()}, float(khat), float(1.0 / np.sum(w * w))


class _FrozenDict(dict):
    """A hashable dict (static field of a pytree)."""

    def __hash__(self):
        return id(self)


def laplace_update(state: LaplaceState, new, *, seed: int | None = None) -> LaplaceState:
    """Add readings to a Laplace fit and re-optimise, warm-started at the previous MAP.

    Parameters
    ----------
    state : from :func:`laplace_start` (it holds the accumulated readings) or a
        previous :func:`laplace_update`.
    new : a :class:`~stiffbayes.data.table.Dataset` (same robot and sensors) or
        :class:`~stiffbayes.data.table.DesignArrays` with the new readings only.

    The rows are padded to the same bucketed size as before while they fit, so the
    jitted optimiser is reused (no recompilation); crossing a bucket recompiles once.
    """
    if state.raw is None:
        raise ConfigurationError("laplace_update: the state holds no readings; create it with laplace_start(dataset)")
    arrays = new.arrays() if hasattr(new, "arrays") else new
    robot = state.design.robot
    merged = _merge_arrays(state.raw, arrays)
    design, merged = _design_from_raw(robot, state.sensors, merged, state.prior, state.design.sensor_names)
    return laplace_fit(design, state.prior, num_draws=state.num_draws, seed=state.seed if seed is None else seed,
                       u0=state.u_map if _same_layout(design, state.design) else None, _cfg=state.cfg,
                       sensors=state.sensors, robot_ref=state.robot_ref, raw=merged)


def laplace_start(dataset, *, prior: Prior | None = None, num_draws: int = 1000, seed: int = 0, likelihood="normal",
                  load_scale_sd=None, sigma=None) -> LaplaceState:
    """A Laplace state for a campaign, from a (possibly small) data set, ready for updates."""
    dataset = load_dataset(dataset)
    meta = dataset.meta
    prior = prior_from_meta(meta) if prior is None else prior
    arrays = dataset.arrays()
    if sigma:
        arrays = _apply_sigma(arrays, meta.sensors, sigma)
    raw = _raw_from_arrays(arrays, meta.sensors)
    design, raw = _design_from_raw(meta.robot, meta.sensors, raw, prior, tuple(arrays.sensor_names))
    return laplace_fit(design, prior, num_draws=num_draws, seed=seed, _cfg=_Config(likelihood, "linear", load_scale_sd, 4.0),
                       sensors=meta.sensors, robot_ref=_robot_ref(meta), raw=raw)


def _apply_sigma(arrays, sensors, sigma):
    sig = np.asarray(arrays.sigma, dtype=np.float64).copy()
    for nm, v in sigma.items():
        if nm not in arrays.sensor_names:
            raise ConfigurationError(f"argument 'sigma': unknown sensor {nm!r}")
        sig[np.asarray(arrays.sensor) == arrays.sensor_names.index(nm)] = float(v)
    return arrays._replace(sigma=sig)


def _same_layout(a: Design, b: Design) -> bool:
    return tuple(a.infer_names) == tuple(b.infer_names) and a.n_load_cases == b.n_load_cases and a.n_joints == b.n_joints


def _design_rows(robot, sensor, q, wrench):
    from stiffbayes.inference.model import design_rows

    return design_rows(robot, sensor, q, wrench)


class _Raw(tuple):
    """Accumulated readings (hashable by identity, a static field)."""

    def __hash__(self):
        return id(self)

    def __eq__(self, other):
        return self is other


def _raw_from_arrays(arrays, sensors):
    sig = np.asarray(arrays.sigma, dtype=np.float64).copy()
    sens = np.asarray(arrays.sensor)
    for si, nm in enumerate(arrays.sensor_names):
        s = sensors[nm].sigma
        if s is not None:
            sel = (sens == si) & ~np.isfinite(sig)
            sig[sel] = float(s)
    return _Raw((np.asarray(arrays.q, float), np.asarray(arrays.wrench, float), np.asarray(arrays.experiment, int), sens.astype(int),
                 np.asarray(arrays.component, int), np.asarray(arrays.value, float), sig, None))


def _merge_arrays(raw, arrays):
    q, w, e, s, c, v, sig, H = raw
    sig_new = np.asarray(arrays.sigma, dtype=np.float64)
    return _Raw((np.concatenate([q, arrays.q]), np.concatenate([w, arrays.wrench]), np.concatenate([e, np.asarray(arrays.experiment) + q.shape[0]]),
                 np.concatenate([s, arrays.sensor]), np.concatenate([c, arrays.component]), np.concatenate([v, arrays.value]),
                 np.concatenate([sig, sig_new]), H))


def _design_from_raw(robot, sensors, raw, prior, names):
    from stiffbayes.inference.model import _load_cases

    q, w, e, s, c, v, sig, H_old = raw
    sig = sig.copy()
    n = robot.n_joints
    H = np.zeros((v.shape[0], n))
    start = 0 if H_old is None else H_old.shape[0]
    if H_old is not None:
        H[:start] = H_old
    for si, nm in enumerate(names):
        rows = start + np.flatnonzero(s[start:] == si)
        if rows.size == 0:
            continue
        sensor = sensors[nm]
        if sensor.sigma is not None:
            sig[rows[~np.isfinite(sig[rows])]] = float(sensor.sigma)
        used = np.unique(e[rows])
        h = _design_rows(robot, sensor, q[used], w[used])
        H[rows] = h[np.searchsorted(used, e[rows]), c[rows]]
    raw_h = _Raw(tuple(raw[:6]) + (sig, H))
    # linear model only: load cases by force magnitude (no exact geometry needed)
    cases = _load_cases(np.linalg.norm(w[:, :3], axis=1))
    d = design_from_rows(H, v, prior=prior, sensor=s, sigma=sig, sensor_names=names, load_case=cases[e], experiment=e, component=c,
                         robot=robot, pad=True)
    return d, raw_h


# ------------------------------------------------------------------------- emcee
def _emcee(design, prior, cfg, num_chains, num_samples, num_warmup, seed, progress, *, nwalkers=None, moves=None):
    import emcee

    tools = _model_info(design, prior, cfg)
    d = tools["dim"]
    nwalkers = int(nwalkers or max(32, 4 * d))
    if nwalkers < 2 * d or nwalkers % 2:
        raise ConfigurationError(f"option 'nwalkers': must be even and >= {2 * d} (twice the dimension), got {nwalkers}")
    lap = laplace_fit(design, prior, num_draws=nwalkers, seed=seed + 1, importance=False, _cfg=cfg)
    p0 = np.asarray(lap.u_map)[None] + (np.asarray(jax.random.normal(jax.random.PRNGKey(seed + 2), (nwalkers, d))) @ np.linalg.cholesky(np.asarray(lap.cov) + 1e-300 * np.eye(d)).T)
    logp = tools["logp_batch"]

    def log_prob(u):
        out = np.asarray(logp(jnp.asarray(u), design, prior))
        return np.where(np.isfinite(out), out, -np.inf)

    sampler = emcee.EnsembleSampler(nwalkers, d, log_prob, vectorize=True, moves=moves)
    sampler.random_state = np.random.RandomState(seed).get_state()
    sampler.run_mcmc(p0, num_warmup + num_samples, progress=bool(progress))
    chain = sampler.get_chain(discard=num_warmup)  # (steps, walkers, d)
    flat = jnp.asarray(np.swapaxes(chain, 0, 1).reshape(-1, d))
    cons = tools["constrain_batch"](design, prior, flat)
    samples = {k: np.asarray(v).reshape((nwalkers, num_samples) + np.asarray(v).shape[1:]) for k, v in cons.items() if k in ("log_k", "sigma", "load_scale")}
    info = {"nwalkers": nwalkers, "num_warmup": num_warmup, "acceptance_fraction": float(np.mean(sampler.acceptance_fraction))}
    try:
        info["autocorr_time_max"] = float(np.max(sampler.get_autocorr_time(discard=num_warmup, quiet=True)))
    except Exception:  # noqa: BLE001 - a short chain has no reliable estimate
        info["autocorr_time_max"] = None
    return samples, {}, info


# ------------------------------------------------------------------ exact linear
def exact_linear_posterior(design: Design, prior: Prior):
    r"""Conjugate posterior of the identified compliances (module docstring).

    Returns
    -------
    idx : (p,) indices of the identified joints
    mean : (p,) posterior mean of x_idx [rad/Nm]
    cov : (p, p) posterior covariance of x_idx
    """
    rows = design.rows()
    if not np.all(np.asarray(design.sigma_known)[rows]):
        raise ConfigurationError(
            f"method 'exact-linear' needs known noise: sigma of sensor(s) {', '.join(design.infer_names)} is 'infer' "
            "(give sigma in the sidecar or the table, or pass sigma={name: value})"
        )
    idx = np.flatnonzero(np.asarray(design.identified))
    H = np.asarray(design.H)[rows][:, idx]
    y = np.asarray(design.value)[rows]
    s = np.asarray(design.sigma)[rows]
    m, sd = compliance_moments(prior)
    A = H / s[:, None]
    P = A.T @ A + np.diag(1.0 / sd[idx] ** 2)
    b = A.T @ (y / s) + m[idx] / sd[idx] ** 2
    L = np.linalg.cholesky(P)
    mean = np.linalg.solve(L.T, np.linalg.solve(L, b))
    linv = np.linalg.solve(L, np.eye(idx.size))
    cov = linv.T @ linv
    return idx, mean, cov


def _exact_linear(design, prior, cfg, num_draws, seed):
    if cfg.forward != "linear" or cfg.likelihood != "normal" or cfg.load_scale_sd is not None:
        raise ConfigurationError("method 'exact-linear' needs forward='linear', likelihood='normal' and no load_scale_sd")
    idx, mean, cov = exact_linear_posterior(design, prior)
    rng = np.random.default_rng(seed)
    n = design.n_joints
    L = np.linalg.cholesky(cov) if idx.size else np.zeros((0, 0))
    out = np.empty((0, idx.size))
    tried = 0
    while out.shape[0] < num_draws and tried < 100 * num_draws:
        z = rng.standard_normal((num_draws, idx.size))
        x = mean + z @ L.T
        tried += num_draws
        out = np.concatenate([out, x[np.all(x > 0, axis=1)]])
    accepted = out.shape[0]
    if accepted < num_draws:
        raise ConfigurationError(
            "method 'exact-linear': the Gaussian compliance posterior is mostly negative (the data do not bound the stiffness); use nuts"
        )
    log_k = np.empty((num_draws, n))
    log_k[:, idx] = -np.log(out[:num_draws])
    free = np.setdiff1d(np.arange(n), idx)
    if free.size:
        if prior.space == "log_k":
            log_k[:, free] = np.asarray(prior.log_k_mean)[free] + np.asarray(prior.log_k_sd)[free] * rng.standard_normal((num_draws, free.size))
        else:
            m, sd = compliance_moments(prior)
            xs = np.empty((num_draws, free.size))
            for j, f in enumerate(free):
                v = np.empty(0)
                while v.size < num_draws:
                    c = m[f] + sd[f] * rng.standard_normal(4 * num_draws)
                    v = np.concatenate([v, c[c > 0]])
                xs[:, j] = v[:num_draws]
            log_k[:, free] = -np.log(xs)
    info = {"truncated_fraction": float(1.0 - accepted / tried), "identified_mean_x": [float(v) for v in mean]}
    return {"log_k": log_k[None]}, {}, info

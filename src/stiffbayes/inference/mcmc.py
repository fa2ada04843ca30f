"""The MCMC samplers of :func:`~stiffbayes.inference.fits.fit`: NUTS and emcee.

``"nuts"``: :func:`_nuts_runner` is a jitted NUTS driver on numpyro's ``hmc`` kernels,
vmapped over chains (``chain_method="vectorized"``), one compilation per (options,
layout, lengths); ``"parallel"``/``"sequential"`` go through numpyro's ``MCMC``
(:func:`_nuts_mcmc`). ``"emcee"``: emcee's affine-invariant ensemble on the same
potential (:mod:`stiffbayes.inference.potential`), jitted and vmapped over walkers,
started from the Laplace approximation. Both return ``(samples, sample_stats, info)``
with samples in the constrained space, shaped (chains, draws, ...).
"""

from __future__ import annotations

import functools
import sys
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from stiffbayes._traces import traced
from stiffbayes.errors import ConfigurationError
from stiffbayes.inference.potential import (
    LATENT_SITES,
    _add_load_scale,
    _defer_tools,
    _initial_point,
    _jitter,
    _model_info,
    _tools,
)
from stiffbayes.kinematics._native import TARGET as _NATIVE_TARGET
from stiffbayes.kinematics._native import available as _native_available


# ------------------------------------------------------------------------ NUTS
@functools.lru_cache(maxsize=None)
def _nuts_runner(tools_key, num_samples, num_warmup, dense_mass, target_accept_prob, max_tree_depth):
    """A jitted NUTS driver, vmapped over chains (numpyro's ``hmc`` kernels).

    numpyro's ``MCMC.run`` builds a fresh jitted loop at every call; this driver is
    one jitted function per (options, layout, lengths), so every later fit with the
    same padded shapes runs without compiling. Warmup (step size by dual averaging,
    dense mass matrix by Welford windows) is the same as numpyro's ``MCMC``.
    """
    def one(design, prior, u0, rng):
        from numpyro.infer.hmc import hmc  # numpyro too: a warm process loads the driver from disk

        # the tools only now, when the driver is traced
        init_kernel, sample_kernel = hmc(potential_fn_gen=_tools(tools_key)["pe_gen"], algo="NUTS")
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

    def chains(design, prior, u0, seed):
        # the chains' keys inside the program: eager PRNGKey/split would compile two more
        num_chains = jax.tree_util.tree_leaves(u0)[0].shape[0]
        keys = jax.random.split(jax.random.PRNGKey(seed), num_chains)
        return jax.vmap(one, in_axes=(None, None, 0, 0))(design, prior, u0, keys)

    # traced once per machine and version (stiffbayes._traces), compiled once (the XLA cache)
    return traced("nuts", chains,
                  static=(tools_key, num_samples, num_warmup, dense_mass, target_accept_prob, max_tree_depth),
                  custom_calls=(_NATIVE_TARGET,), prepare=_native_available)


def _constrain(design, prior, cfg, flat):
    """The draws mapped to the constrained space (numpyro's postprocess), as a traced program.

    numpyro's ``initialize_model`` (what :func:`_model_info` calls, ~1 s of Python) runs
    only when the program is traced, i.e. once per machine and version, not in every fit.
    """
    key = _defer_tools(design, prior, cfg)

    def fn(d, p, z):
        tools = _tools(key)
        return tools["constrain_batch"](d, p, tools["ravel_batch"](z))

    return traced("nuts_constrain", fn, static=(key,), custom_calls=(_NATIVE_TARGET,), prepare=_native_available)(
        design, prior, flat)


def _nuts(design, prior, cfg, num_chains, num_samples, num_warmup, seed, progress, *, chain_method="vectorized",
          dense_mass=True, target_accept_prob=0.8, max_tree_depth=10):
    if chain_method != "vectorized":
        return _nuts_mcmc(design, prior, cfg, num_chains, num_samples, num_warmup, seed, progress, chain_method=chain_method,
                          dense_mass=dense_mass, target_accept_prob=target_accept_prob, max_tree_depth=max_tree_depth)
    runner = _nuts_runner(_defer_tools(design, prior, cfg), int(num_samples), int(num_warmup), bool(dense_mass),
                          float(target_accept_prob), int(max_tree_depth))
    init = _jitter(_add_load_scale(_initial_point(design, prior), design, cfg), num_chains, seed)
    t0 = time.perf_counter()
    if progress:
        print(f"NUTS: {num_chains} chains x ({num_warmup} warmup + {num_samples} draws), vectorized ...", file=sys.stderr, flush=True)
    z, div, steps, eps = runner(design, prior, init, np.int64(seed))
    flat = {k: np.asarray(v).reshape((num_chains * num_samples,) + v.shape[2:]) for k, v in z.items()}
    cons = _constrain(design, prior, cfg, flat)
    samples = {k: np.asarray(v).reshape((num_chains, num_samples) + np.asarray(v).shape[1:]) for k, v in cons.items() if k in LATENT_SITES}
    if progress:
        print(f"NUTS: done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    stats = {"diverging": np.asarray(div), "n_steps": np.asarray(steps)}
    info = {"num_warmup": num_warmup, "chain_method": "vectorized", "dense_mass": bool(dense_mass),
            "step_size": [float(v) for v in np.asarray(eps)]}
    return samples, stats, info


def _nuts_mcmc(design, prior, cfg, num_chains, num_samples, num_warmup, seed, progress, *, chain_method, dense_mass,
               target_accept_prob, max_tree_depth):
    """numpyro's ``MCMC`` driver (for ``chain_method="parallel"``/``"sequential"``)."""
    from numpyro.infer import MCMC, NUTS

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
    samples = {k: np.asarray(v) for k, v in s.items() if k in LATENT_SITES}
    stats = {"diverging": np.asarray(mcmc.get_extra_fields(group_by_chain=True)["diverging"])}
    return samples, stats, {"num_warmup": num_warmup, "chain_method": chain_method, "dense_mass": bool(dense_mass)}


# ------------------------------------------------------------------------- emcee
def _emcee(design, prior, cfg, num_chains, num_samples, num_warmup, seed, progress, *, nwalkers=None, moves=None):
    import emcee

    from stiffbayes.inference.laplace import laplace_fit  # optimistix: imported only where a fit needs it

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
    samples = {k: np.asarray(v).reshape((nwalkers, num_samples) + np.asarray(v).shape[1:]) for k, v in cons.items() if k in LATENT_SITES}
    info = {"nwalkers": nwalkers, "num_warmup": num_warmup, "acceptance_fraction": float(np.mean(sampler.acceptance_fraction))}
    try:
        info["autocorr_time_max"] = float(np.max(sampler.get_autocorr_time(discard=num_warmup, quiet=True)))
    except Exception:  # noqa: BLE001 - a short chain has no reliable estimate
        info["autocorr_time_max"] = None
    return samples, {}, info

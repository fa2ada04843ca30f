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

Every method returns the same :class:`Posterior` type. This module is the entry point
and the dispatch; the methods are :mod:`~stiffbayes.inference.mcmc` (NUTS, emcee),
:mod:`~stiffbayes.inference.laplace` and :mod:`~stiffbayes.inference.exact_linear`, on
the shared potential of :mod:`~stiffbayes.inference.potential`, and
:mod:`~stiffbayes.inference.idata` assembles their draws.
"""

from __future__ import annotations

import time

import numpy as np

from stiffbayes.data.sidecar import _robot_ref
from stiffbayes.data.table import load_dataset
from stiffbayes.errors import ConfigurationError
from stiffbayes.inference.checks import experiment_covariates, model_checks
from stiffbayes.inference.exact_linear import _exact_linear
from stiffbayes.inference.idata import _fixed_sigmas, _to_idata
from stiffbayes.inference.mcmc import _emcee, _nuts
from stiffbayes.inference.model import Design, check_options, design_from_dataset
from stiffbayes.inference.models import attach_model, check_model, fixture_info
from stiffbayes.inference.posterior import Posterior
from stiffbayes.inference.potential import _Config
from stiffbayes.inference.priors import Prior, prior_from_meta

__all__ = [
    "fit",
    "fit_design",
    "sample_design",
    "dataset_check_context",
    "exact_loo_points",
    "METHODS",
]

METHODS = ("nuts", "emcee", "laplace", "exact-linear")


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
    model: str = "vjm",
    nuisance=(),
    links=None,
    fixture_tolerance: dict | None = None,
    hd_ratios=None,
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
    model : "vjm" (default) | "hd" | "links" (:mod:`stiffbayes.inference.models`)
    nuisance : terms any model can switch on: "loads", "drift", "fixture" (tuple or
        comma-separated string)
    links : joints whose links are compliant (model "links"; default 2, 3)
    fixture_tolerance : dict ``offset_sd`` / ``anchor_sd`` [m], ``axis_sd`` [rad] (each ≥ 0)
    hd_ratios : (K1/K2, K3/K2) prior medians of the hd curve (default 0.65, 1.3)
    **options : method options — NUTS: ``chain_method`` ("vectorized"),
        ``dense_mass`` (True), ``target_accept_prob`` (0.8), ``max_tree_depth`` (10);
        emcee: ``nwalkers`` (max(32, 4 d)); Laplace: ``max_steps`` (256).

    Returns
    -------
    Posterior
    """
    if method not in METHODS:
        raise ConfigurationError(f"argument 'method': must be one of {', '.join(METHODS)}, got {method!r}")
    dataset, prior, design, model, nuisance = _fit_inputs(table_or_path, meta, prior, method, likelihood, forward, load_scale_sd, sigma,
                                                          model, nuisance, links, fixture_tolerance, hd_ratios)
    robot = dataset.meta.robot
    checks_context = dataset_check_context(dataset)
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
        checks=checks_context,
        model=model,
        nuisance=nuisance,
        **options,
    )


def _fit_inputs(table_or_path, meta, prior, method, likelihood, forward, load_scale_sd, sigma, model, nuisance, links, fixture_tolerance,
                hd_ratios):
    """(dataset, prior, design, model, nuisance) of :func:`fit`'s arguments, each checked."""
    dataset = load_dataset(table_or_path, meta)
    robot = dataset.meta.robot
    if prior is None:
        prior = prior_from_meta(dataset.meta)
    elif not isinstance(prior, Prior):
        raise ConfigurationError(f"argument 'prior': expected a Prior, got {type(prior).__name__}")
    prior.check_joints(robot.n_joints)
    check_options(likelihood, forward, load_scale_sd)
    model, nuisance = _check_model(model, nuisance, forward, method, hd_ratios, fixture_tolerance, links)
    design = design_from_dataset(dataset, prior, sigma=sigma, forward=forward)
    design = attach_model(design, dataset.arrays(), dict(dataset.meta.sensors), model=model, nuisance=nuisance, links=links,
                          fixture_tolerance=fixture_tolerance, hd_ratios=hd_ratios)
    return dataset, prior, design, model, nuisance


def exact_loo_points(table_or_path, rows, *, method: str = "nuts", num_chains: int = 4, num_samples: int = 1000, num_warmup: int = 1000,
                     seed: int = 0, meta=None, prior: Prior | None = None, likelihood: str = "normal", forward: str = "linear",
                     load_scale_sd: float | None = None, sigma: dict | None = None, model: str = "vjm", nuisance=(), links=None,
                     fixture_tolerance: dict | None = None, hd_ratios=None, **options) -> np.ndarray:
    r"""Exact leave-one-out predictive densities of the readings ``rows``, by one refit each.

    .. math:: \mathrm{elpd}_i = \log \frac1S \sum_s p(y_i \mid \theta_s^{(-i)}),
              \qquad \theta^{(-i)}_s \sim p(\theta \mid y_{-i})

    Reading i (its index among the table's readings, the LOO's pointwise index) is left
    out of the likelihood (its row masked, as padding is) and the model refitted with
    :func:`fit`'s arguments (the same seed); its density is then evaluated at the refit's
    draws. What PSIS-LOO approximates, for the points where its Pareto k̂ says the
    approximation is unreliable (Vehtari, Gelman & Gabry 2017, §2.1: refit for k̂ > 0.7;
    :func:`stiffbayes.inference.compare.refined_loo`). A table with measured loads
    (correlated readings per experiment) is refused: their pointwise density is not this.
    """
    import dataclasses

    from scipy.special import logsumexp

    from stiffbayes._validate import device_array
    from stiffbayes.inference.idata import _log_likelihood

    if method not in METHODS or method == "exact-linear":
        raise ConfigurationError(f"argument 'method': exact LOO refits need nuts, emcee or laplace, got {method!r}")
    dataset, prior, design, model, nuisance = _fit_inputs(table_or_path, meta, prior, method, likelihood, forward, load_scale_sd, sigma,
                                                          model, nuisance, links, fixture_tolerance, hd_ratios)
    if design.load_noise is not None:
        raise ConfigurationError("argument 'rows': exact LOO of single readings is not defined for measured loads (correlated readings)")
    cfg = _Config(likelihood, forward, None if load_scale_sd is None else float(load_scale_sd), float(options.pop("nu", 4.0)), model, nuisance)
    real = design.rows()
    out = []
    for i in np.asarray(rows, dtype=np.int64).reshape(-1):
        if not 0 <= i < real.size:
            raise ConfigurationError(f"argument 'rows': reading {int(i)} is not in the table (0..{real.size - 1})")
        mask = np.asarray(design.mask).copy()
        mask[real[i]] = False
        samples, _, _ = _sample(dataclasses.replace(design, mask=device_array(mask)), prior, cfg, method, num_chains, num_samples, num_warmup,
                                seed, False, **dict(options))
        ll = np.asarray(_log_likelihood(design, prior, cfg, samples))[..., i].reshape(-1)
        out.append(float(logsumexp(ll) - np.log(ll.size)))
    return np.asarray(out)


def _check_model(model, nuisance, forward, method, hd_ratios=None, fixture_tolerance=None, links=None):
    model, nuisance = check_model(model, nuisance, hd_ratios, fixture_tolerance, links)
    if (model != "vjm" or nuisance) and forward != "linear":
        raise ConfigurationError(f"argument 'forward': model {model!r} (with nuisance {', '.join(nuisance) or 'none'}) is "
                                 "first order; use forward='linear'")
    if (model != "vjm" or nuisance) and method == "exact-linear":
        raise ConfigurationError(f"argument 'method': exact-linear is the conjugate vjm posterior; model {model!r} "
                                 f"(nuisance {', '.join(nuisance) or 'none'}) needs nuts, emcee or laplace")
    return model, nuisance


def dataset_check_context(dataset) -> dict:
    """What :func:`~stiffbayes.inference.checks.model_checks` needs of a data set beyond the
    design: the experiment ids and the per-experiment covariates of the diagnosis."""
    arrays = dataset.arrays()
    tau_g, tau_l, load = experiment_covariates(dataset.meta.robot, arrays.q, arrays.wrench)
    return {"experiment_ids": dataset.experiment_ids(), "covariates": {"tau_g": tau_g, "tau_load": tau_l, "load": load}}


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
    checks: bool | dict = True,
    model: str = "vjm",
    nuisance=(),
    **options,
) -> Posterior:
    """:func:`fit` on a prebuilt :class:`Design` (what SBC and campaigns reuse).

    ``checks``: compute the model checks (:mod:`stiffbayes.inference.checks`) and keep
    them in ``Posterior.checks``; True (experiment indices, no covariates), False (skip),
    or a dict with ``experiment_ids`` and ``covariates`` (:func:`dataset_check_context`).
    """
    if method not in METHODS:
        raise ConfigurationError(f"argument 'method': must be one of {', '.join(METHODS)}, got {method!r}")
    check_options(likelihood, forward, load_scale_sd)
    model, nuisance = _check_model(model, nuisance, forward, method)
    if (model != "vjm" or nuisance) and design.extra is None:
        raise ConfigurationError(f"argument 'design': model {model!r} needs a design from models.attach_model")
    num_chains = _check_int(num_chains, "num_chains", 1)
    num_samples = _check_int(num_samples, "num_samples", 1)
    num_warmup = _check_int(num_warmup, "num_warmup", 0)
    cfg = _Config(likelihood, forward, None if load_scale_sd is None else float(load_scale_sd), float(options.pop("nu", 4.0)),
                  model, nuisance)
    t0 = time.perf_counter()
    samples, stats, info = _sample(design, prior, cfg, method, num_chains, num_samples, num_warmup, seed, progress, **options)
    info["wall_s"] = time.perf_counter() - t0
    info.update(likelihood=cfg.likelihood, forward=cfg.forward, load_scale_sd=cfg.load_scale_sd, model=cfg.model_name,
                nuisance=list(cfg.nuisance))
    info["sigma_fixed"] = _fixed_sigmas(design)
    info.update(fixture_info(design, cfg.nuisance))
    idata = _to_idata(design, prior, cfg, samples, stats, log_likelihood=log_likelihood)
    checked = None
    if checks is not False:  # every model: the checks trace its own predictive means (inference.checks)
        t1 = time.perf_counter()
        ctx = checks if isinstance(checks, dict) else {}
        checked = model_checks(design, samples, cfg, prior=prior, seed=seed, **ctx)
        info["checks_wall_s"] = time.perf_counter() - t1
    return Posterior(
        idata,
        method=method,
        robot=robot if robot is not None else design.robot,
        sensors=sensors,
        prior=prior,
        identified=np.asarray(design.identified),
        robot_ref=robot_ref,
        info=info,
        checks=checked,
    )


def _sample(design, prior, cfg, method, num_chains, num_samples, num_warmup, seed, progress, **options):
    if method == "exact-linear":
        return _exact_linear(design, prior, cfg, num_chains * num_samples, seed)
    if method == "laplace":
        from stiffbayes.inference.laplace import laplace_fit  # optimistix: imported only where a fit needs it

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
    model: str = "vjm",
    nuisance=(),
    **options,
) -> tuple[dict, dict, dict]:
    """The draws of a fit without building the InferenceData (SBC, benchmarks).

    Returns ``(samples, sample_stats, info)``: samples maps ``log_k``, ``sigma``,
    ``load_scale`` to arrays (chains, draws, ...) in the constrained space.
    """
    if method not in METHODS:
        raise ConfigurationError(f"argument 'method': must be one of {', '.join(METHODS)}, got {method!r}")
    check_options(likelihood, forward, load_scale_sd)
    model, nuisance = _check_model(model, nuisance, forward, method)
    cfg = _Config(likelihood, forward, None if load_scale_sd is None else float(load_scale_sd), float(options.pop("nu", 4.0)),
                  model, nuisance)
    return _sample(design, prior, cfg, method, num_chains, num_samples, num_warmup, seed, False, **options)

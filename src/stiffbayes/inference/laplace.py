r"""The Laplace approximation of the posterior, and its update as a campaign adds readings.

:func:`laplace_fit`: the MAP u* in the unconstrained space by BFGS (optimistix) on the
shared potential (:mod:`stiffbayes.inference.potential`), the Hessian H there
(``jax.hessian``), draws from N(u*, H⁻¹) mapped to the constrained space. When a σ is
inferred the draws come from the wider N(u*, c² H⁻¹) (c = :data:`PSIS_SPREAD`) and are
corrected by Pareto-smoothed importance resampling (:func:`_psis_resample`; k̂ and ESS
in ``info``). One jitted function per (options, padded shapes), :func:`_laplace_core`.

:func:`laplace_start` builds a :class:`LaplaceState` from a (possibly small) data set
and keeps its readings; :func:`laplace_update` adds readings and re-optimises from the
previous MAP, padding the rows to the same bucketed size so that the compiled optimiser
is reused (what the campaign loop runs after every reading).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from stiffbayes._traces import traced
from stiffbayes.data.sidecar import _robot_ref
from stiffbayes.data.table import load_dataset
from stiffbayes.errors import ConfigurationError
from stiffbayes.inference.idata import _fixed_sigmas, _to_idata
from stiffbayes.inference.model import Design, design_from_rows
from stiffbayes.inference.models import check_model, fixture_info
from stiffbayes.inference.posterior import Posterior
from stiffbayes.inference.potential import (
    LATENT_SITES,
    _add_load_scale,
    _Config,
    _constrain_flat,
    _defer_tools,
    _initial_point,
    _tools,
)
from stiffbayes.inference.priors import Prior, prior_from_meta
from stiffbayes.inference.psis import psislw
from stiffbayes.kinematics._native import TARGET as _NATIVE_TARGET
from stiffbayes.kinematics._native import available as _native_available

__all__ = ["LaplaceState", "laplace_fit", "laplace_start", "laplace_update", "PSIS_KHAT_MAX", "PSIS_SPREAD"]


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
        return {k: np.asarray(v)[None] for k, v in self.draws.items() if k in LATENT_SITES}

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
        return {k: v[0] for k, v in _constrain_flat(self.design, self.prior, self.cfg, self.u_map[None]).items()}

    def posterior(self, *, log_likelihood: bool = False) -> Posterior:
        """The full :class:`Posterior` (InferenceData) of this approximation."""
        info = self.info()
        info.update(likelihood=self.cfg.likelihood, forward=self.cfg.forward, load_scale_sd=self.cfg.load_scale_sd, sigma_fixed=_fixed_sigmas(self.design),
                    model=self.cfg.model_name, nuisance=list(self.cfg.nuisance), **fixture_info(self.design, self.cfg.nuisance))
        idata = _to_idata(self.design, self.prior, self.cfg, self.samples(), {}, log_likelihood=log_likelihood)
        return Posterior(idata, method="laplace", robot=self.design.robot, sensors=self.sensors, prior=self.prior,
                         identified=np.asarray(self.design.identified), robot_ref=self.robot_ref, info=info)


@functools.lru_cache(maxsize=None)
def _laplace_core(tools_key, num_draws, max_steps, importance):
    spread = PSIS_SPREAD if importance else 1.0

    def core(design, prior, u0, seed):
        # the tools only now, when the program is traced (a warm process loads it from disk)
        tools = _tools(tools_key)
        potential, constrain = tools["potential"], tools["constrain"]
        if isinstance(u0, dict):  # the starting point as sites (numpyro's layout is known only here)
            u0 = tools["ravel"](u0)
        fn = lambda u, _: potential(design, prior, u)
        sol = optx.minimise(fn, optx.BFGS(rtol=1e-10, atol=1e-10), u0, max_steps=max_steps, throw=False)
        u = sol.value
        hess = jax.hessian(lambda v: potential(design, prior, v))(u)
        hess = 0.5 * (hess + hess.T)
        evals, evecs = jnp.linalg.eigh(hess)
        floor = 1e-12 * jnp.max(jnp.abs(evals))
        evals = jnp.where(evals > floor, evals, floor)
        cov = (evecs / evals) @ evecs.T
        z = jax.random.normal(jax.random.PRNGKey(seed), (num_draws, u.shape[0]))  # the key in the program: no eager PRNGKey
        draws_u = u + spread * (z / jnp.sqrt(evals)) @ evecs.T
        draws = jax.vmap(lambda v: constrain(design, prior, v))(draws_u)
        ok = sol.result == optx.RESULTS.successful
        pe = potential(design, prior, u)
        log_w = None
        if importance:
            # log p(u|y) - log q(u) up to a constant, q = N(u*, spread^2 H^-1): log q = -|z|^2 / 2 + const
            log_w = -(jax.vmap(lambda v: potential(design, prior, v))(draws_u) - pe) + 0.5 * jnp.sum(z * z, axis=1)
        return u, cov, draws, ok, sol.stats["num_steps"], pe, log_w

    # traced once per machine and version (stiffbayes._traces), compiled once (the XLA cache)
    return traced("laplace", core, static=(tools_key, num_draws, max_steps, importance, spread), custom_calls=(_NATIVE_TARGET,), prepare=_native_available)


#: BFGS steps of a model other than vjm (the hd curve's shape parameters converge in
#: ~300-1500 steps on a 32-experiment UR5 data set; vjm's 256 is not enough)
MODEL_MAX_STEPS = 4096


def laplace_fit(design: Design, prior: Prior, *, num_draws: int = 4000, seed: int = 0, u0=None, max_steps: int | None = None,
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
    key = _defer_tools(design, prior, cfg)
    if max_steps is None:
        max_steps = 256 if cfg.model_name == "vjm" and not cfg.nuisance else MODEL_MAX_STEPS
    if u0 is None:
        u0 = {k: jnp.asarray(v) for k, v in _add_load_scale(_initial_point(design, prior), design, cfg).items()}
    else:
        u0 = jnp.asarray(u0)
    use_is = bool(design.infer_names) if importance is None else bool(importance)
    core = _laplace_core(key, int(num_draws), int(max_steps), use_is)
    u, cov, draws, ok, steps, pe, log_w = core(design, prior, u0, np.int64(seed))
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
    (:func:`~stiffbayes.inference.psis.psislw`, ArviZ's algorithm), and S draws are taken
    again by systematic resampling with
    probabilities w̃_s. Returns (draws, k̂, ESS = 1 / Σ w̃²). k̂ < 0.7: the corrected
    draws are reliable; above, the approximation is too far from the posterior.
    """
    lw = np.where(np.isfinite(log_w), log_w, -np.inf)
    lw = lw - np.max(lw)
    smoothed, khat = psislw(lw)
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
    design = _attach(design, merged, state.sensors, state.cfg)
    return laplace_fit(design, state.prior, num_draws=state.num_draws, seed=state.seed if seed is None else seed,
                       u0=state.u_map if _same_layout(design, state.design) else None, _cfg=state.cfg,
                       sensors=state.sensors, robot_ref=state.robot_ref, raw=merged)


def laplace_start(dataset, *, prior: Prior | None = None, num_draws: int = 1000, seed: int = 0, likelihood="normal",
                  load_scale_sd=None, sigma=None, model="vjm", nuisance=()) -> LaplaceState:
    """A Laplace state for a campaign, from a (possibly small) data set, ready for updates.

    ``model`` / ``nuisance``: :mod:`stiffbayes.inference.models` (kept by the updates)."""
    dataset = load_dataset(dataset)
    meta = dataset.meta
    prior = prior_from_meta(meta) if prior is None else prior
    arrays = dataset.arrays()
    if sigma:
        arrays = _apply_sigma(arrays, meta.sensors, sigma)
    raw = _raw_from_arrays(arrays, meta.sensors)
    design, raw = _design_from_raw(meta.robot, meta.sensors, raw, prior, tuple(arrays.sensor_names))
    model, nuisance = check_model(model, nuisance)
    cfg = _Config(likelihood, "linear", load_scale_sd, 4.0, model, nuisance)
    design = _attach(design, raw, meta.sensors, cfg)
    return laplace_fit(design, prior, num_draws=num_draws, seed=seed, _cfg=cfg,
                       sensors=meta.sensors, robot_ref=_robot_ref(meta), raw=raw)


def _apply_sigma(arrays, sensors, sigma):
    sig = np.asarray(arrays.sigma, dtype=np.float64).copy()
    for nm, v in sigma.items():
        if nm not in arrays.sensor_names:
            raise ConfigurationError(f"argument 'sigma': unknown sensor {nm!r}")
        sig[np.asarray(arrays.sensor) == arrays.sensor_names.index(nm)] = float(v)
    return arrays._replace(sigma=sig)


def _same_layout(a: Design, b: Design) -> bool:
    shapes = [None if d.extra is None else {k: tuple(v.shape) for k, v in d.extra.items()} for d in (a, b)]
    return (tuple(a.infer_names) == tuple(b.infer_names) and a.n_load_cases == b.n_load_cases and a.n_joints == b.n_joints
            and shapes[0] == shapes[1])


def _attach(design, raw, sensors, cfg):
    """The design with the arrays of a model other than vjm (:func:`stiffbayes.inference.models.attach_model`)."""
    if cfg.model_name == "vjm" and not cfg.nuisance:
        return design
    from types import SimpleNamespace

    from stiffbayes.inference.models import attach_model

    q, w, e, s, c, v = raw[:6]
    arrays = SimpleNamespace(q=q, wrench=w, experiment=e, sensor=s, component=c, value=v, sensor_names=tuple(design.sensor_names))
    return attach_model(design, arrays, dict(sensors), model=cfg.model_name, nuisance=cfg.nuisance)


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
    wsd = getattr(arrays, "wrench_sd", None)
    return _Raw((np.asarray(arrays.q, float), np.asarray(arrays.wrench, float), np.asarray(arrays.experiment, int), sens.astype(int),
                 np.asarray(arrays.component, int), np.asarray(arrays.value, float), sig, None,
                 None if wsd is None else np.asarray(wsd, float)))


def _merge_arrays(raw, arrays):
    q, w, e, s, c, v, sig, H = raw[:8]
    sig_new = np.asarray(arrays.sigma, dtype=np.float64)
    # a measured wrench's sd (measured_loads): 0 where the other side's loads are nominal
    wsd_old, wsd_new = (raw[8] if len(raw) > 8 else None), getattr(arrays, "wrench_sd", None)
    wsd = None if wsd_old is None and wsd_new is None else np.concatenate(
        [np.zeros((q.shape[0], 6)) if wsd_old is None else wsd_old,
         np.zeros((np.asarray(arrays.q).shape[0], 6)) if wsd_new is None else np.asarray(wsd_new, float)])
    return _Raw((np.concatenate([q, arrays.q]), np.concatenate([w, arrays.wrench]), np.concatenate([e, np.asarray(arrays.experiment) + q.shape[0]]),
                 np.concatenate([s, arrays.sensor]), np.concatenate([c, arrays.component]), np.concatenate([v, arrays.value]),
                 np.concatenate([sig, sig_new]), H, wsd))


def _design_from_raw(robot, sensors, raw, prior, names):
    from stiffbayes.inference.model import _load_cases

    q, w, e, s, c, v, sig, H_old = raw[:8]
    wsd = raw[8] if len(raw) > 8 else None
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
    raw_h = _Raw(tuple(raw[:6]) + (sig, H, wsd))
    # linear model only: load cases by force magnitude (no exact geometry needed)
    cases = _load_cases(np.linalg.norm(w[:, :3], axis=1))
    from stiffbayes.inference.measured_loads import load_noise_rows

    noise = load_noise_rows(robot, sensors, names, q, wsd, e, s, c)
    d = design_from_rows(H, v, prior=prior, sensor=s, sigma=sig, sensor_names=names, load_case=cases[e], experiment=e, component=c,
                         robot=robot, pad=True, load_noise=noise)
    return d, raw_h

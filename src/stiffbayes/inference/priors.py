r"""Priors of the stiffness model: log-normal joint stiffness, per-sensor noise scale.

The parameter of inference is θ_j = log k_j (DESIGN §5, §8):

.. math:: \log k_j \sim \mathcal N(\mu_j, s_j^2), \qquad
          \mu_j = \log k_{0,j}, \quad s_j = \log 10 \ \text{(default)}

with k_0 the robot's ``nominal_stiffness`` (a catalogue order of magnitude, not a
measurement): by default the prior puts k within a factor 10 of k_0 at one standard
deviation, a factor 100 at two.

A sensor whose noise scale σ is not known (``sigma = "infer"`` in ``data.toml`` and
no ``sigma`` column for its rows) gets

.. math:: \sigma_s \sim \mathrm{LogNormal}(\log \sigma_{med}, t^2) \quad
          \text{(default, } \sigma_{med} = 10^{-5}\,\text{SI}, t = 2.5)

or, with ``sigma_family="halfnormal"``, σ_s ~ HalfNormal(σ_med / 0.6745) (the same
median). ``space="compliance"`` replaces the log-normal prior on k by the Gaussian
prior on the compliance x = 1/k that matches its mean and variance (see
:func:`compliance_moments`), truncated to x > 0: it is the prior of the exact
conjugate posterior (seed 000 eq. 97), used to check the samplers against it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from stiffbayes._validate import device_array
from stiffbayes.errors import ConfigurationError

__all__ = [
    "Prior",
    "default_prior",
    "prior_from_meta",
    "prior_to_dict",
    "prior_from_dict",
    "compliance_moments",
    "DEFAULT_LOG_K_SD",
    "DEFAULT_SIGMA_MEDIAN",
    "DEFAULT_SIGMA_LOG_SD",
]

#: default prior width of log k [-]: a factor 10 at one standard deviation
DEFAULT_LOG_K_SD = math.log(10.0)
#: default prior median of an inferred noise scale [SI: m or rad]
DEFAULT_SIGMA_MEDIAN = 1.0e-5
#: default log-space width of an inferred noise scale [-]
DEFAULT_SIGMA_LOG_SD = 2.5
#: median of the unit half-normal, to give a HalfNormal the same median
_HALFNORMAL_MEDIAN = 0.6744897501960817

_SPACES = ("log_k", "compliance")
_FAMILIES = ("lognormal", "halfnormal")


def _traced(*xs) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(xs))


def _positive_vector(x, name: str, n: int | None, *, allow_zero: bool = False) -> np.ndarray:
    try:
        arr = np.atleast_1d(np.asarray(x, dtype=np.float64))
    except (TypeError, ValueError):
        raise ConfigurationError(f"prior field {name!r}: not numeric ({x!r})") from None
    if arr.ndim != 1:
        raise ConfigurationError(f"prior field {name!r}: expected a scalar or a 1-D list, got shape {arr.shape}")
    if n is not None:
        if arr.size == 1:
            arr = np.full(n, float(arr[0]))
        elif arr.size != n:
            raise ConfigurationError(f"prior field {name!r}: expected {n} values (one per joint), got {arr.size}")
    bad = ~np.isfinite(arr) | ((arr < 0) if allow_zero else (arr <= 0))
    if np.any(bad):
        i = int(np.argmax(bad))
        kind = "non-negative" if allow_zero else "positive"
        raise ConfigurationError(f"prior field {name!r}: value {arr[i]!r} at index {i} must be finite and {kind}")
    return arr


class Prior(eqx.Module):
    r"""Prior of the stiffness model (immutable pytree).

    Parameters
    ----------
    log_k_mean : (n,) array
        μ_j, prior mean of log k_j [log(Nm/rad)].
    log_k_sd : (n,) array
        s_j > 0, prior standard deviation of log k_j.
    sigma_median : float
        Prior median of an inferred noise scale [SI], > 0.
    sigma_log_sd : float
        Log-space width t > 0 of the LogNormal prior of an inferred σ.
    sigma_family : {"lognormal", "halfnormal"}
        Family of the inferred-σ prior (static).
    space : {"log_k", "compliance"}
        ``"log_k"``: log k_j ~ N(μ_j, s_j²). ``"compliance"``: x_j = 1/k_j ~ N(m_j, v_j)
        truncated to x_j > 0, with (m_j, v_j) the mean and variance of x_j under the
        log-normal prior (:func:`compliance_moments`).
    sigma_overrides : tuple of (sensor name, median, log_sd), optional
        Per-sensor σ priors (static); others use ``sigma_median``/``sigma_log_sd``.

    Raises
    ------
    ConfigurationError
        A negative/zero/non-finite width or median, a wrong length; the message
        names the field.
    """

    log_k_mean: jnp.ndarray
    log_k_sd: jnp.ndarray
    sigma_median: jnp.ndarray
    sigma_log_sd: jnp.ndarray
    sigma_family: str = eqx.field(static=True, default="lognormal")
    space: str = eqx.field(static=True, default="log_k")
    sigma_overrides: tuple = eqx.field(static=True, default=())

    def __init__(
        self,
        log_k_mean,
        log_k_sd=DEFAULT_LOG_K_SD,
        *,
        sigma_median=DEFAULT_SIGMA_MEDIAN,
        sigma_log_sd=DEFAULT_SIGMA_LOG_SD,
        sigma_family: str = "lognormal",
        space: str = "log_k",
        sigma_overrides=(),
    ):
        if _traced(log_k_mean, log_k_sd, sigma_median, sigma_log_sd):
            self.log_k_mean = jnp.asarray(log_k_mean)
            self.log_k_sd = jnp.asarray(log_k_sd)
            self.sigma_median = jnp.asarray(sigma_median)
            self.sigma_log_sd = jnp.asarray(sigma_log_sd)
            self.sigma_family, self.space, self.sigma_overrides = sigma_family, space, tuple(sigma_overrides)
            return
        try:
            mean = np.atleast_1d(np.asarray(log_k_mean, dtype=np.float64))
        except (TypeError, ValueError):
            raise ConfigurationError(f"prior field 'log_k_mean': not numeric ({log_k_mean!r})") from None
        if mean.ndim != 1 or not np.all(np.isfinite(mean)):
            raise ConfigurationError("prior field 'log_k_mean': expected a finite 1-D array (one value per joint)")
        sd = _positive_vector(log_k_sd, "log_k_sd", mean.size)
        smed = _positive_vector(sigma_median, "sigma_median", None)
        ssd = _positive_vector(sigma_log_sd, "sigma_log_sd", None)
        if smed.size != 1 or ssd.size != 1:
            raise ConfigurationError("prior fields 'sigma_median'/'sigma_log_sd' must be scalars (use sigma_overrides per sensor)")
        if sigma_family not in _FAMILIES:
            raise ConfigurationError(f"prior field 'sigma_family': must be one of {_FAMILIES}, got {sigma_family!r}")
        if space not in _SPACES:
            raise ConfigurationError(f"prior field 'space': must be one of {_SPACES}, got {space!r}")
        overrides = []
        for item in sigma_overrides.items() if isinstance(sigma_overrides, Mapping) else sigma_overrides:
            if isinstance(sigma_overrides, Mapping):
                name, spec = item
                spec = spec if isinstance(spec, Mapping) else {"median": spec}
                med, lsd = spec.get("median", float(smed[0])), spec.get("log_sd", float(ssd[0]))
            else:
                name, med, lsd = item
            med = float(_positive_vector(med, f"sigma.{name}.median", 1)[0])
            lsd = float(_positive_vector(lsd, f"sigma.{name}.log_sd", 1)[0])
            overrides.append((str(name), med, lsd))
        self.log_k_mean = device_array(mean)
        self.log_k_sd = device_array(sd)
        self.sigma_median = device_array(float(smed[0]))
        self.sigma_log_sd = device_array(float(ssd[0]))
        self.sigma_family = sigma_family
        self.space = space
        self.sigma_overrides = tuple(overrides)

    @property
    def n_joints(self) -> int:
        """Number of joints n."""
        return int(np.shape(self.log_k_mean)[0])

    def sigma_arrays(self, sensor_names) -> tuple[np.ndarray, np.ndarray]:
        """Per-sensor (median, log_sd) of the σ prior, arrays of shape (S,)."""
        over = {name: (med, lsd) for name, med, lsd in self.sigma_overrides}
        med = np.array([over.get(s, (float(self.sigma_median), 0.0))[0] for s in sensor_names], dtype=np.float64)
        lsd = np.array([over.get(s, (0.0, float(self.sigma_log_sd)))[1] for s in sensor_names], dtype=np.float64)
        return med, lsd

    def check_joints(self, n: int, *, where: str = "prior") -> None:
        """Refuse a prior built for another number of joints."""
        if self.n_joints != n:
            raise ConfigurationError(f"{where}: the prior has {self.n_joints} joints, the robot has {n}")

    def replace(self, **changes) -> "Prior":
        """A validated copy with some settings replaced."""
        d = dict(
            log_k_mean=np.asarray(self.log_k_mean),
            log_k_sd=np.asarray(self.log_k_sd),
            sigma_median=float(self.sigma_median),
            sigma_log_sd=float(self.sigma_log_sd),
            sigma_family=self.sigma_family,
            space=self.space,
            sigma_overrides=self.sigma_overrides,
        )
        d.update(changes)
        return Prior(d.pop("log_k_mean"), d.pop("log_k_sd"), **d)


def compliance_moments(prior: Prior) -> tuple[np.ndarray, np.ndarray]:
    r"""Mean and standard deviation of x_j = 1/k_j under the log-normal prior.

    With log x = −log k ~ N(−μ, s²):

    .. math:: \mathrm E[x] = e^{-\mu + s^2/2}, \qquad
              \mathrm{sd}[x] = \mathrm E[x] \sqrt{e^{s^2} - 1}

    These define the Gaussian prior of the conjugate (exact-linear) posterior.
    """
    mu = np.asarray(prior.log_k_mean, dtype=np.float64)
    s = np.asarray(prior.log_k_sd, dtype=np.float64)
    mean = np.exp(-mu + 0.5 * s**2)
    return mean, mean * np.sqrt(np.expm1(s**2))


def default_prior(robot, *, log_k_sd=DEFAULT_LOG_K_SD, **kwargs) -> Prior:
    """The default prior: centred on ``robot.nominal_stiffness``, width log 10."""
    k0 = np.asarray(robot.nominal_stiffness, dtype=np.float64)
    return Prior(np.log(k0), log_k_sd, **kwargs)


_META_KEYS = {
    "k0", "nominal", "k_guess", "log_k_mean", "log_sd", "log_k_sd", "rel_sd",
    "sigma_median", "sigma_log_sd", "sigma_family", "space", "sigma",
}


def prior_from_meta(meta, *, where: str | None = None) -> Prior:
    """The prior a data set's sidecar asks for (``[prior]`` table), else the default.

    Recognised keys of the ``[prior]`` table of ``data.toml`` (all optional):
    ``k_guess`` (or ``k0``, ``nominal``) [Nm/rad] scalar or one per joint — the prior
    median of k (default ``robot.nominal_stiffness``); ``log_k_mean`` instead;
    ``log_k_sd`` (or ``log_sd``) > 0, or ``rel_sd`` > 0, the relative sd of k, giving
    s = sqrt(log(1 + rel_sd²)) (the log-normal's exact relation; default s = log 10);
    ``sigma_median`` [SI] > 0; ``sigma_log_sd``
    > 0; ``sigma_family`` ("lognormal" | "halfnormal"); ``space``;
    ``[prior.sigma.<sensor>]`` with ``median``/``log_sd`` per sensor.

    ``meta`` is a :class:`stiffbayes.data.sidecar.Meta` (attributes ``robot`` and ``prior``,
    a dict or None) or a plain mapping with those keys.
    """
    robot = meta["robot"] if isinstance(meta, Mapping) else meta.robot
    table = (meta.get("prior") if isinstance(meta, Mapping) else getattr(meta, "prior", None)) or {}
    src = where or (getattr(meta, "source", None) or "data.toml")
    if not isinstance(table, Mapping):
        raise ConfigurationError(f"{src}: [prior] must be a table")
    unknown = sorted(set(table) - _META_KEYS)
    if unknown:
        raise ConfigurationError(f"{src}: [prior] has an unknown key {unknown[0]!r} (known: {', '.join(sorted(_META_KEYS))})")
    n = robot.n_joints
    try:
        if "log_k_mean" in table:
            mean = np.asarray(table["log_k_mean"], dtype=np.float64)
        else:
            key = next((kk for kk in ("k_guess", "k0", "nominal") if kk in table), None)
            k0 = table[key] if key else np.asarray(robot.nominal_stiffness)
            mean = np.log(_positive_vector(k0, key or "nominal_stiffness", n))
        mean = np.broadcast_to(mean, (n,)).copy()
        if "rel_sd" in table:
            log_sd = np.sqrt(np.log1p(_positive_vector(table["rel_sd"], "rel_sd", n) ** 2))
        else:
            log_sd = table.get("log_k_sd", table.get("log_sd", DEFAULT_LOG_K_SD))
        return Prior(
            mean,
            log_sd,
            sigma_median=table.get("sigma_median", DEFAULT_SIGMA_MEDIAN),
            sigma_log_sd=table.get("sigma_log_sd", DEFAULT_SIGMA_LOG_SD),
            sigma_family=table.get("sigma_family", "lognormal"),
            space=table.get("space", "log_k"),
            sigma_overrides=table.get("sigma", {}),
        )
    except ConfigurationError as exc:
        raise ConfigurationError(f"{src}: [prior]: {exc}") from None
    except ValueError as exc:
        raise ConfigurationError(f"{src}: [prior]: {exc}") from None


def prior_to_dict(prior: Prior) -> dict:
    """A JSON-ready dict of the prior (inverse: :func:`prior_from_dict`)."""
    return {
        "log_k_mean": [float(v) for v in np.asarray(prior.log_k_mean)],
        "log_k_sd": [float(v) for v in np.asarray(prior.log_k_sd)],
        "sigma_median": float(prior.sigma_median),
        "sigma_log_sd": float(prior.sigma_log_sd),
        "sigma_family": prior.sigma_family,
        "space": prior.space,
        "sigma_overrides": [list(o) for o in prior.sigma_overrides],
    }


def prior_from_dict(d: Mapping) -> Prior:
    """Rebuild a :class:`Prior` from :func:`prior_to_dict`'s output."""
    return Prior(
        d["log_k_mean"],
        d["log_k_sd"],
        sigma_median=d["sigma_median"],
        sigma_log_sd=d["sigma_log_sd"],
        sigma_family=d["sigma_family"],
        space=d["space"],
        sigma_overrides=[tuple(o) for o in d.get("sigma_overrides", [])],
    )

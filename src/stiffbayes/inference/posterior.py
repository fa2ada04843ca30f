r"""The posterior of a stiffness fit: an ``arviz.InferenceData`` with what it refers to.

Groups: ``posterior`` (``log_k`` and ``k`` [Nm/rad], dim ``joint``; ``sigma`` [SI],
dim ``sensor`` — only the sensors whose σ was inferred; ``load_scale``, dim
``load_case``, with an uncertain load), ``sample_stats`` (``diverging`` for NUTS),
``observed_data`` (``obs``, dim ``reading``) and ``log_likelihood`` (``obs``).
The method, robot reference, sensors, prior and identified-joint mask travel in the
posterior group's attribute ``stiffbayes`` (a JSON string), so that
:meth:`Posterior.from_netcdf` gives back a working object.

:meth:`Posterior.summary` reports, per joint, the median, mean and sd of k, the
equal-tailed interval [q_{(1-p)/2}, q_{(1+p)/2}] and the highest-density interval
at probability p, the relative half-width (q_hi − q_lo) / (2 median) — the
campaign's stopping quantity —, r_hat and the bulk/tail effective sample sizes
(rank-normalised split R̂ and ESS, Vehtari et al. 2021,
:mod:`~stiffbayes.inference.convergence`), and the identified flag.

A fit hands over its draws as a :class:`~stiffbayes.inference.idata.Draws` (numpy
groups): the summary and the netCDF file come from them, and the ArviZ object
(:attr:`Posterior.idata`) is built on first use, so that a ``stiffbayes fit`` never
imports ArviZ (issue 11). A posterior read back from a file holds an InferenceData.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

from stiffbayes._io import atomic_write
from stiffbayes.errors import ConfigurationError, DataError

__all__ = ["Posterior", "ConvergenceWarning", "Prediction", "hdi", "R_HAT_MAX", "ESS_MIN"]

#: r_hat above this warns
R_HAT_MAX = 1.01
#: ESS below min(ESS_MIN, 100 per chain) warns
ESS_MIN = 400


class ConvergenceWarning(UserWarning):
    """A fit's diagnostics (r_hat, ESS, divergences) say its draws are not trustworthy."""


class Prediction(NamedTuple):
    """Posterior predictive of a deflection: arrays of shape (..., m) [SI]."""

    median: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    prob: float


def hdi(draws, prob: float) -> np.ndarray:
    r"""Highest-density interval of each column of ``draws`` (S, p) -> (p, 2).

    The shortest interval [x_(i), x_(i+⌊p S⌋)] of the sorted draws (unimodal
    posteriors; the convention of ``arviz.hdi``).
    """
    x = np.sort(np.asarray(draws, dtype=np.float64), axis=0)
    s = x.shape[0]
    span = min(int(np.floor(prob * s)), s - 1)
    widths = x[span:] - x[: s - span]
    i = np.argmin(widths, axis=0)
    cols = np.arange(x.shape[1])
    return np.stack([x[i, cols], x[i + span, cols]], axis=-1)


def _check_prob(prob) -> float:
    try:
        p = float(prob)
    except (TypeError, ValueError):
        raise ConfigurationError(f"argument 'prob': not a number ({prob!r})") from None
    if not 0.0 < p < 1.0:
        raise ConfigurationError(f"argument 'prob': must be in (0, 1), got {p}")
    return p


def _fnum(x):
    x = float(x)
    return x if np.isfinite(x) else None


class Posterior:
    """Result of a Bayesian fit (:func:`stiffbayes.inference.fits.fit`).

    Attributes
    ----------
    idata : arviz.InferenceData (built from the fit's draws on first access)
    method : str ("nuts", "emcee", "laplace", "exact-linear")
    robot : Robot or None (None when a reloaded file names a robot that cannot be found)
    sensors : dict name -> sensor
    prior : Prior
    identified : (n,) bool
    info : dict, method-specific details (JSON-ready), e.g. the exact-linear
        truncation fraction or the Laplace optimiser's steps
    checks : dict or None, the model checks of :mod:`stiffbayes.inference.checks`
        (``ppc_p``, ``pareto_k_max``, ``outliers``, ``misfit``, ``diagnosis``, ...)
    """

    def __init__(self, idata, *, method, robot=None, sensors=None, prior=None, identified=None, robot_ref=None, info=None,
                 checks=None):
        from stiffbayes.inference.idata import Draws

        self._draws = idata if isinstance(idata, Draws) else None
        self._idata = None if self._draws is not None else idata
        self.method = str(method)
        self.robot = robot
        self.sensors = dict(sensors or {})
        self.prior = prior
        n = self._post("log_k").shape[-1]
        self.identified = np.ones(n, bool) if identified is None else np.asarray(identified, bool).reshape(n)
        self.robot_ref = robot_ref if robot_ref is not None else (robot.name if robot is not None else None)
        self.info = dict(info or {})
        self.checks = None if checks is None else dict(checks)
        self._sync_attrs()

    # ----------------------------------------------------------------- draws
    @property
    def idata(self):
        """The ``arviz.InferenceData`` (built from the fit's draws on first access)."""
        if self._idata is None:
            self._idata = self._draws.to_inference_data()
            self._sync_attrs()
        return self._idata

    @idata.setter
    def idata(self, value) -> None:
        self._idata, self._draws = value, None

    def _post(self, name, group="posterior"):
        """A variable of a group as a numpy array (chain, draw, ...), None where absent."""
        if self._idata is None:
            return self._draws.groups.get(group, {}).get(name)
        if group not in self._idata.groups() or name not in getattr(self._idata, group):
            return None
        return np.asarray(getattr(self._idata, group)[name].values)

    def _sensor_names(self) -> list:
        if self._idata is None:
            return [str(s) for s in self._draws.coords.get("sensor", [])]
        return [str(s) for s in self._idata.posterior["sigma"].coords["sensor"].values]

    @property
    def n_joints(self) -> int:
        """Number of joints n."""
        return int(self._post("log_k").shape[-1])

    @property
    def num_chains(self) -> int:
        """Chains (walkers for emcee; 1 for iid methods)."""
        return int(self._post("log_k").shape[0])

    @property
    def num_draws(self) -> int:
        """Draws per chain."""
        return int(self._post("log_k").shape[1])

    @property
    def iid(self) -> bool:
        """Whether the draws are independent (exact-linear, Laplace): no r_hat."""
        return self.method in ("exact-linear", "laplace")

    def log_k_draws(self) -> np.ndarray:
        """All draws of log k, shape (S, n), S = chains × draws."""
        a = np.asarray(self._post("log_k"), dtype=np.float64)
        return a.reshape(-1, a.shape[-1])

    def k_draws(self) -> np.ndarray:
        """All draws of k [Nm/rad], shape (S, n)."""
        return np.exp(self.log_k_draws())

    def fixture_draws(self) -> np.ndarray | None:
        """Draws of the fixture geometry δg (S, p) [m, rad], rows aligned with :meth:`log_k_draws`.

        Only for a fit with the ``fixture`` nuisance term (else None): δg = sd · z with z
        the fit's standardised site and sd its tolerances (``info["fixture_sd"]``), in the
        order of the sensors (offset, then anchor or axis: :func:`stiffbayes.mechanics.sensor_geometry.geometry_size`).
        The design marginalises them (:func:`stiffbayes.design.criteria.joint_covariance`).
        """
        z, sd = self._post("fixture"), self.info.get("fixture_sd")
        if z is None or not sd:
            return None
        return z.reshape(-1, z.shape[-1]) * np.asarray(sd, dtype=np.float64)[None, :]

    def hd_draws(self) -> np.ndarray | None:
        """Draws (S, 4, n) of the hd model's curve parameters (log K1/K2, log K3/K2, log T1, log T2), else None.

        Rows aligned with :meth:`log_k_draws`; sites :data:`stiffbayes.inference.models.HD_SITES`.
        """
        from stiffbayes.inference.models import HD_SITES

        parts = [self._post(site) for site in HD_SITES]
        if any(p is None for p in parts):
            return None
        return np.stack([p.reshape(-1, p.shape[-1]) for p in parts], axis=1)

    def sigma_draws(self) -> dict:
        """Draws of each inferred σ: name -> (S,) [SI]."""
        a = self._post("sigma")
        if a is None:
            return {}
        a = a.reshape(-1, a.shape[-1])
        names = self._sensor_names()
        return {nm: a[:, i] for i, nm in enumerate(names)}

    # --------------------------------------------------------------- summary
    def _mcmc_stats(self, var):
        """(r_hat, ess_bulk, ess_tail) per component of ``var``, NaN r_hat when iid."""
        from stiffbayes.inference.convergence import ess_bulk, ess_tail, rhat

        a = self._post(var)
        size = int(np.prod(a.shape[2:]))
        if self.iid:
            s = float(self.num_chains * self.num_draws)
            return np.full(size, np.nan), np.full(size, s), np.full(size, s)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = rhat(a).reshape(-1) if self.num_chains > 1 else np.full(size, np.nan)
            return r, ess_bulk(a).reshape(-1), ess_tail(a).reshape(-1)

    def _interval_table(self, draws, prob):
        lo, hi = (1 - prob) / 2, (1 + prob) / 2
        q = np.quantile(draws, [lo, 0.5, hi], axis=0)
        h = hdi(draws, prob)
        return {
            "median": q[1],
            "mean": draws.mean(axis=0),
            "sd": draws.std(axis=0, ddof=1) if draws.shape[0] > 1 else np.zeros(draws.shape[1]),
            "ci_low": q[0],
            "ci_high": q[2],
            "hdi_low": h[:, 0],
            "hdi_high": h[:, 1],
        }

    def summary(self, prob: float = 0.95, *, warn: bool = True) -> pd.DataFrame:
        """Per-joint summary of k [Nm/rad] at probability ``prob``.

        Columns: joint (1-based), median, mean, sd, ci_low, ci_high (equal-tailed),
        hdi_low, hdi_high, rel_halfwidth = (ci_high − ci_low) / (2 median), r_hat
        (NaN for iid draws), ess_bulk, ess_tail, identified. ``df.attrs`` holds
        ``prob``, ``method``, ``divergences`` and ``warnings`` (a list of str); the
        warnings are also issued as :class:`ConvergenceWarning` when ``warn``.
        """
        prob = _check_prob(prob)
        k = self.k_draws()
        t = self._interval_table(k, prob)
        rhat, eb, et = self._mcmc_stats("log_k")
        df = pd.DataFrame(
            {
                "joint": np.arange(1, self.n_joints + 1),
                **t,
                "rel_halfwidth": (t["ci_high"] - t["ci_low"]) / (2 * t["median"]),
                "r_hat": rhat,
                "ess_bulk": eb,
                "ess_tail": et,
                "identified": self.identified,
            }
        )
        diag = self.diagnostics(_stats=(rhat, eb, et))
        df.attrs.update(prob=prob, method=self.method, divergences=diag["divergences"], warnings=list(diag["warnings"]))
        if warn:
            for w in diag["warnings"]:
                if not w.startswith("joint") or "not identified" not in w:
                    warnings.warn(w, ConvergenceWarning, stacklevel=2)
        return df

    def sigma_summary(self, prob: float = 0.95) -> dict:
        """Noise scales: name -> dict (inferred: median, mean, sd, ci_low, ci_high, r_hat,
        ess_bulk; fixed: value or "per-row")."""
        prob = _check_prob(prob)
        out = {}
        drawn = self.sigma_draws()
        if drawn:
            arr = np.stack(list(drawn.values()), axis=-1)
            t = self._interval_table(arr, prob)
            rhat, eb, _ = self._mcmc_stats("sigma")
            for i, nm in enumerate(drawn):
                out[nm] = {"inferred": True, **{key: _fnum(v[i]) for key, v in t.items() if not key.startswith("hdi")},
                           "r_hat": _fnum(rhat[i]), "ess_bulk": _fnum(eb[i])}
        for nm, s in self.sensors.items():
            if nm in out:
                continue
            sig = getattr(s, "sigma", None)
            fixed = self.info.get("sigma_fixed", {}).get(nm)
            out[nm] = {"inferred": False, "value": fixed if fixed is not None else (None if sig is None else float(sig))}
        return out

    def diagnostics(self, *, _stats=None) -> dict:
        """Convergence diagnostics and warnings (JSON-ready).

        Keys: method, num_chains, num_draws, divergences (None where not applicable),
        max_r_hat, min_ess_bulk, min_ess_tail, warnings (list of str), converged
        (no warning other than unidentified joints), plus ``info``.
        """
        rhat, eb, et = _stats if _stats is not None else self._mcmc_stats("log_k")
        div = None
        d = self._post("diverging", "sample_stats")
        if d is not None:
            div = int(np.asarray(d).sum())
        msgs = []
        ess_min = min(ESS_MIN, 100 * self.num_chains)
        if not self.iid:
            extra = {}
            if self._post("sigma") is not None:
                extra["sigma"] = self._mcmc_stats("sigma")
            all_r = np.concatenate([rhat] + [v[0] for v in extra.values()])
            all_eb = np.concatenate([eb] + [v[1] for v in extra.values()])
            all_et = np.concatenate([et] + [v[2] for v in extra.values()])
            if np.any(np.isfinite(all_r) & (all_r > R_HAT_MAX)):
                msgs.append(f"r_hat up to {np.nanmax(all_r):.3f} > {R_HAT_MAX}: chains disagree, run longer")
            if np.any(np.minimum(all_eb, all_et) < ess_min):
                msgs.append(f"effective sample size down to {np.min(np.minimum(all_eb, all_et)):.0f} < {ess_min}: draw more")
            if div:
                msgs.append(f"{div} divergent transitions: the posterior geometry is hard, results may be biased")
        if self.info.get("truncated_fraction", 0.0) > 0.01:
            msgs.append(f"{100 * self.info['truncated_fraction']:.1f}% of the Gaussian compliance draws were <= 0 and were rejected")
        if self.info.get("laplace_converged") is False:
            msgs.append("the Laplace optimiser did not converge: the approximation is centred on a non-optimum")
        khat = self.info.get("laplace_psis_khat")
        if khat is not None and khat > 0.7:
            msgs.append(f"Pareto k = {khat:.2f} > 0.7: the Laplace approximation is too far from the posterior "
                        "for importance correction; use method='nuts'")
        for j in np.flatnonzero(~self.identified):
            msgs.append(f"joint {j + 1} not identified by the data: its interval is the prior's")
        conv = not any("not identified" not in m for m in msgs)
        return {
            "method": self.method,
            "num_chains": self.num_chains,
            "num_draws": self.num_draws,
            "divergences": div,
            "max_r_hat": _fnum(np.nanmax(rhat)) if np.any(np.isfinite(rhat)) else None,
            "min_ess_bulk": _fnum(np.min(eb)),
            "min_ess_tail": _fnum(np.min(et)),
            "warnings": msgs,
            "converged": conv,
            **{k: v for k, v in self.info.items() if k != "sigma_fixed"},
        }

    def to_dict(self, prob: float = 0.95) -> dict:
        """The CLI's JSON: method, joints (list of dicts), sigma, diagnostics."""
        df = self.summary(prob, warn=False)
        joints = []
        for r in df.itertuples(index=False):
            joints.append(
                {
                    "joint": int(r.joint),
                    "median": _fnum(r.median),
                    "mean": _fnum(r.mean),
                    "sd": _fnum(r.sd),
                    "ci_low": _fnum(r.ci_low),
                    "ci_high": _fnum(r.ci_high),
                    "rel_halfwidth": _fnum(r.rel_halfwidth),
                    "r_hat": _fnum(r.r_hat),
                    "ess_bulk": _fnum(r.ess_bulk),
                    "identified": bool(r.identified),
                }
            )
        diag = self.diagnostics()
        diag["prob"] = df.attrs["prob"]
        return {"method": self.method, "joints": joints, "sigma": self.sigma_summary(prob), "diagnostics": diag, "checks": self.checks}

    # ------------------------------------------------------------ prediction
    def predict_deflection(self, q, load, sensor=None, prob: float = 0.95, *, num_draws: int = 400, seed: int = 0) -> Prediction:
        r"""Posterior predictive of the noise-free differential reading at poses ``q``.

        For draws k^(s) of the posterior (at most ``num_draws``, a random subset),
        y^(s) = H(q, w) x^(s) with x = 1/k, H = :func:`stiffbayes.mechanics.sensors.design_matrix`
        and w = :func:`stiffbayes.mechanics.loads.wrench_base` (linear model, seed 000 eq. 97).
        ``sensor``: a sensor model, a name of ``self.sensors``, or None for the 6-D TCP
        deflection screw δd = J K⁻¹ Jᵀ w (eq. 69a). Returns the median, mean and
        equal-tailed band at ``prob``, each of shape q.shape[:-1] + (m,).
        """
        from stiffbayes.mechanics.loads import wrench_base
        from stiffbayes.mechanics.sensors import PoseTracker, Sensor, design_matrix

        prob = _check_prob(prob)
        if self.robot is None:
            raise ConfigurationError(f"predict_deflection: robot {self.robot_ref!r} of this posterior could not be loaded")
        if sensor is None:
            sensor = PoseTracker((0.0, 0.0, 0.0))
        elif isinstance(sensor, str):
            if sensor not in self.sensors:
                raise ConfigurationError(f"argument 'sensor': unknown sensor {sensor!r} (known: {', '.join(self.sensors)})")
            sensor = self.sensors[sensor]
        elif not isinstance(sensor, Sensor):
            raise ConfigurationError(f"argument 'sensor': expected a sensor, a sensor name or None, got {type(sensor).__name__}")
        q = np.asarray(q, dtype=np.float64)
        w = wrench_base(self.robot, load, q)
        H = np.asarray(design_matrix(self.robot, sensor, q, w))  # (..., m, n)
        x = np.exp(-self.log_k_draws())
        if x.shape[0] > num_draws:
            x = x[np.random.default_rng(seed).choice(x.shape[0], num_draws, replace=False)]
        y = np.einsum("...mn,sn->s...m", H, x)
        lo, mid, hi = np.quantile(y, [(1 - prob) / 2, 0.5, (1 + prob) / 2], axis=0)
        return Prediction(median=mid, mean=y.mean(axis=0), low=lo, high=hi, prob=prob)

    # -------------------------------------------------------------------- I/O
    def _meta_json(self) -> str:
        from stiffbayes.inference.priors import prior_to_dict
        from stiffbayes.mechanics.sensors import sensor_to_dict

        return json.dumps(
            {
                "method": self.method,
                "robot_ref": self.robot_ref,
                "sensors": {k: sensor_to_dict(s) for k, s in self.sensors.items()},
                "prior": None if self.prior is None else prior_to_dict(self.prior),
                "identified": [bool(b) for b in self.identified],
                "info": self.info,
                "checks": self.checks,
            }
        )

    def _sync_attrs(self) -> None:
        if self._idata is None:
            self._draws.attrs["stiffbayes"] = self._meta_json()
        else:
            self._idata.posterior.attrs["stiffbayes"] = self._meta_json()

    def to_netcdf(self, path) -> Path:
        """Write the posterior to a netCDF file atomically (temporary file + os.replace)."""
        path = Path(path)
        if not path.parent.exists():
            raise ConfigurationError(f"{path}: folder {path.parent} does not exist")
        self._sync_attrs()
        atomic_write(path, self._idata.to_netcdf if self._idata is not None else self._draws.write_netcdf)
        return path

    @classmethod
    def from_netcdf(cls, path) -> "Posterior":
        """Read a posterior written by :meth:`to_netcdf` (robot reloaded by its reference)."""
        from stiffbayes.inference.priors import prior_from_dict
        from stiffbayes.kinematics.robots import load_robot
        from stiffbayes.mechanics.sensors import sensor_from_dict

        path = Path(path)
        if not path.exists():
            raise DataError(f"{path}: file not found")
        import arviz as az

        try:
            idata = az.from_netcdf(path)
            idata.load() if hasattr(idata, "load") else None
        except Exception as exc:  # h5netcdf/xarray raise several types for a bad file
            raise DataError(f"{path}: not a posterior netCDF file ({type(exc).__name__})") from None
        if "posterior" not in idata.groups() or "stiffbayes" not in idata.posterior.attrs:
            raise DataError(f"{path}: not a stiffbayes posterior (no 'stiffbayes' attribute in the posterior group)")
        meta = json.loads(idata.posterior.attrs["stiffbayes"])
        robot = None
        if meta.get("robot_ref"):
            try:
                robot = load_robot(meta["robot_ref"])
            except Exception:  # noqa: BLE001 - a missing robot file only disables prediction
                robot = None
        n = robot.n_joints if robot is not None else None
        sensors = {k: sensor_from_dict(d, n_joints=n, where=f"{path} sensor {k!r}") for k, d in meta.get("sensors", {}).items()}
        prior = prior_from_dict(meta["prior"]) if meta.get("prior") else None
        return cls(
            idata,
            method=meta["method"],
            robot=robot,
            sensors=sensors,
            prior=prior,
            identified=meta.get("identified"),
            robot_ref=meta.get("robot_ref"),
            info=meta.get("info"),
            checks=meta.get("checks"),
        )

    def __repr__(self) -> str:
        return f"Posterior(method={self.method!r}, joints={self.n_joints}, chains={self.num_chains}, draws={self.num_draws})"

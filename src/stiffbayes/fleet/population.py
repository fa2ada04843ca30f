r"""The population model of a fleet: log k_{r,j} ~ N(μ_j, τ_j²) over the robots r of one model.

Model (non-centred, fitted by NUTS, numpyro):

.. math:: \mu_j \sim \mathcal N(\log k_{0,j}, s_0^2), \qquad \tau_j \sim \mathrm{HalfNormal}(t_0), \qquad
          z_{r,j} \sim \mathcal N(0, 1), \qquad \theta_{r,j} = \log k_{r,j} = \mu_j + \tau_j z_{r,j}

with k_0 the model's ``nominal_stiffness``, s_0 = log 10 (the campaign's default prior
width) and t_0 = 0.5 (a spread of a factor e^0.5 at one prior sd; robots of one model
differ by percent to tens of percent). The τ prior is weak on purpose and harmless at
12 robots: its 95 % mass lies below τ = 0.98 (a factor 2.7 between robots), and over the
range 12 robots measured to 2–5 % leave for τ ≈ 0.15 (relative sd ≈ 1/√(2(R−1)) ≈ 21 %:
0.12–0.19) its density changes by less than 5 %, so τ is the data's. Each robot enters
through the **likelihood its campaign measured**, in Gaussian (information) form:

.. math:: \log p(\text{data}_r \mid \theta_r) \approx \theta_r^\top h_r - \tfrac12 \theta_r^\top L_r \theta_r,
          \qquad L_r = \Sigma_r^{-1} - \Lambda_{0,r}, \quad h_r = \Sigma_r^{-1} m_r - \Lambda_{0,r} m_{0,r}

where (m_r, Σ_r) are the mean and covariance of the robot's stored log-k posterior
draws and (m_{0,r}, Λ_{0,r}) the mean and precision of the prior its campaign used: the
campaign's prior is divided out, so a robot measured with a fleet prior does not count
that prior twice. Negative eigenvalues of L_r (a joint the rig never excites: its
posterior is its prior, up to Monte-Carlo noise) are clipped to zero.

Why stored posteriors (Gaussian summaries) and not all readings at once: a finished
campaign has narrowed every excited joint to a few percent (the stopping rule: ±10 % at
95 %), where the log-k likelihood is Gaussian to the accuracy of the campaign's own
Laplace updates; the summary is n + n(n+1)/2 numbers per campaign whatever the number
of readings, it needs neither the robot's forward model nor the rig at fit time (a PG
fleet store of thousands of campaigns fits in seconds), and NUTS then samples
R·n + 2n parameters of a Gaussian-conditioned hierarchy, which mixes well
non-centred. The readings model would differ only where a robot's likelihood is far
from Gaussian (a campaign stopped after one or two experiments).

Sampling: every chain starts near the robots' mean (μ = mean of the m_r, τ = 0.15,
z ≈ 0); numpyro's default start, uniform(−2, 2) in the unconstrained space, left a chain
stuck ~10 log-units away (r_hat 1.5 on two of the benchmark's first 11 seeds, a τ
interval reaching 0.0005 on one, 7.2 on the other). With the robots measured to a few
percent and τ ≈ 0.15, each z_r is pinned to (θ_r − μ)/τ: the z's move with τ together,
and the ESS of τ and μ is about a quarter of the draws (≈ 400–600 of 4 × 500 draws, r_hat
1.005–1.015 on the benchmark's seeds). The default 4 chains × (1000 warm-up + 2000) draws
give ESS ≈ 2000 and r_hat < 1.005 (0 divergences) on them, in ~15 s; a dense mass matrix
did not help (the correlation is not linear: divergences and no better r_hat).

The predictive prior of a new robot of the model integrates over the posterior,
log k_new,j = μ_j + τ_j ε; :meth:`PopulationPosterior.predictive` matches its first two
moments, E = E[μ_j], Var = Var[μ_j] + E[τ_j²] (exact moments of the mixture; its tails are
slightly heavier than the normal's), the log-normal ``[prior]`` a campaign reads
(:meth:`PopulationPosterior.prior_toml`).

Records come from any store through an adapter returning :class:`RobotRecord` s:
:func:`records_from_sqlite` (campaign stores; a ``fleet.json`` manifest beside them names
robots and times) and :func:`load_records` (paths, folders, or a ``postgresql://`` URL
through :mod:`stiffbayes.fleet.store_pg` when it is installed).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from stiffbayes.errors import ConfigurationError, DataError

__all__ = [
    "RobotRecord",
    "PopulationPosterior",
    "record_from_draws",
    "records_from_sqlite",
    "load_records",
    "select_records",
    "fit_population",
    "MU_PRIOR_SD",
    "TAU_PRIOR_SCALE",
    "YEAR_S",
]

#: prior sd of μ_j around log k_nominal (the campaign's default prior width)
MU_PRIOR_SD = math.log(10.0)
#: scale of the HalfNormal prior of τ_j [-]
TAU_PRIOR_SCALE = 0.5
#: one (Julian) year [s]: record times are in years (POSIX seconds / YEAR_S + 1970 for stores)
YEAR_S = 365.25 * 86400.0
MANIFEST = "fleet.json"


# ===================================================================== records
@dataclasses.dataclass(frozen=True, eq=False)
class RobotRecord:
    """One campaign of one robot, as the population model sees it.

    Attributes
    ----------
    robot_id : the robot's identity (serial number or fleet name)
    model : the robot model (a built-in name such as ``"ur5"`` or a robot reference)
    time : when the campaign ran [years] (calendar years for stores; simulated years in studies)
    log_k_mean : (n,) posterior mean of log k [log(Nm/rad)]
    log_k_cov : (n, n) posterior covariance of log k
    prior_mean, prior_sd : (n,) the Gaussian log-k prior the campaign used (divided out)
    source : where the record comes from (a store path, a URL)
    n_experiments : measured experiments of the campaign (None if unknown)
    truth : dict of what a simulation drew (``k_true``), studies only; never used by a fit
    """

    robot_id: str
    model: str
    time: float
    log_k_mean: np.ndarray
    log_k_cov: np.ndarray
    prior_mean: np.ndarray
    prior_sd: np.ndarray
    source: str = ""
    n_experiments: int | None = None
    truth: dict | None = None

    @property
    def n_joints(self) -> int:
        return int(self.log_k_mean.shape[0])

    @property
    def log_k_sd(self) -> np.ndarray:
        return np.sqrt(np.diag(self.log_k_cov))

    def information(self) -> tuple[np.ndarray, np.ndarray]:
        r"""(h, L): the campaign's likelihood of log k in information form (module docstring)."""
        prec_post = np.linalg.inv(self.log_k_cov)
        prec0 = np.diag(1.0 / self.prior_sd**2)
        L = prec_post - prec0
        L = 0.5 * (L + L.T)
        w, v = np.linalg.eigh(L)
        keep = w > 0
        L = (v * np.where(keep, w, 0.0)) @ v.T
        h = prec_post @ self.log_k_mean - prec0 @ self.prior_mean
        vk = v[:, keep]
        return vk @ (vk.T @ h), L  # h projected on the directions the data inform

    def identified(self, ratio: float = 0.5) -> np.ndarray:
        """(n,) bool: joints whose posterior sd is below ``ratio`` × the prior sd (the data informed them)."""
        return self.log_k_sd < ratio * self.prior_sd


def record_from_draws(robot_id, model, time, draws, *, prior=None, source: str = "", n_experiments=None, truth=None) -> RobotRecord:
    """A :class:`RobotRecord` from log-k posterior draws (S, n) and the prior of the campaign.

    ``prior``: a :class:`stiffbayes.inference.priors.Prior` (or a (mean, sd) pair); None:
    the model's default prior (log k ~ N(log k_nominal, log² 10)).
    """
    d = np.asarray(draws, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] < d.shape[1] + 2 or not np.all(np.isfinite(d)):
        raise DataError(f"robot {robot_id!r}: log-k draws must be a finite (S, n) array with S > n + 1, got shape {d.shape}")
    mean = d.mean(axis=0)
    cov = np.atleast_2d(np.cov(d, rowvar=False))
    pm, ps = _prior_moments(prior, model, d.shape[1])
    return RobotRecord(str(robot_id), str(model), float(time), mean, cov, pm, ps, source=str(source),
                       n_experiments=None if n_experiments is None else int(n_experiments), truth=truth)


def _prior_moments(prior, model, n):
    if prior is None:
        from stiffbayes.kinematics.robots import load_robot

        robot = load_robot(model)
        return np.log(np.asarray(robot.nominal_stiffness, dtype=np.float64)), np.full(n, MU_PRIOR_SD)
    if isinstance(prior, tuple):
        m, s = prior
    else:
        m, s = prior.log_k_mean, prior.log_k_sd
    return np.broadcast_to(np.asarray(m, np.float64), (n,)).copy(), np.broadcast_to(np.asarray(s, np.float64), (n,)).copy()


def _read_manifest(folder: Path) -> dict:
    p = folder / MANIFEST
    if not p.is_file():
        return {}
    try:
        doc = json.loads(p.read_text())
        return {str(r["store"]): r for r in doc.get("campaigns", [])}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise DataError(f"{p}: not a fleet manifest ({exc})") from None


def _iso_years(s: str) -> float:
    from datetime import datetime, timezone

    try:
        t = datetime.fromisoformat(str(s).replace("Z", "+00:00"))
    except ValueError:
        return float("nan")
    if t.tzinfo is None:
        t = t.replace(tzinfo=timezone.utc)
    return 1970.0 + t.timestamp() / YEAR_S


def records_from_sqlite(paths) -> list[RobotRecord]:
    """Records of SQLite campaign stores: files, or folders of ``*.db`` (sorted).

    Each store's final fit with a posterior (the campaign's last NUTS/Laplace/emcee fit)
    gives the log-k draws; the store's configuration gives the prior the campaign used.
    A ``fleet.json`` manifest in a store's folder (written by
    :func:`stiffbayes.fleet.simulate.simulate_fleet`) gives the robot id, model, time
    [years] and the simulated truth; without one, the robot id is the file's stem, the
    model the campaign's robot reference, the time the campaign's creation date.
    A store without a final fit is skipped (an unfinished campaign).
    """
    from stiffbayes.campaign.store import CampaignStore

    files: list[Path] = []
    for p in [paths] if isinstance(paths, (str, Path)) else list(paths):
        p = Path(p)
        if p.is_dir():
            files.extend(sorted(p.glob("*.db")))
        elif p.is_file():
            files.append(p)
        else:
            raise DataError(f"{p}: no such store or folder")
    out, manifests = [], {}
    for f in files:
        man = manifests.setdefault(f.parent, _read_manifest(f.parent)).get(f.name, {})
        with CampaignStore(f, create=False) as store:
            rec = _record_from_store(store, man.get("robot_id", f.stem), man.get("model"), man.get("time"), str(f), man.get("truth"))
        if rec is not None:
            out.append(rec)
    return out


def _record_from_store(store, robot_id, model, time, source, truth=None) -> RobotRecord | None:
    """The record of one campaign store (SQLite or a fleet store's campaign): its last fit with a posterior."""
    import tempfile

    from stiffbayes.inference.posterior import Posterior
    from stiffbayes.inference.priors import prior_from_dict

    camp = store.campaign()
    fits = [x for x in store.fits() if x["posterior"] is not None or x["posterior_path"]]
    if not fits:
        return None  # an unfinished campaign
    last = fits[-1]
    if last["posterior"] is not None:
        with tempfile.TemporaryDirectory() as d:
            tmp = Path(d) / "posterior.nc"
            tmp.write_bytes(last["posterior"])
            draws = Posterior.from_netcdf(tmp).log_k_draws()
    else:
        draws = Posterior.from_netcdf(last["posterior_path"]).log_k_draws()
    cfg_prior = (camp["config"] or {}).get("prior")
    prior = None if cfg_prior is None else prior_from_dict(cfg_prior)
    model = str(model if model is not None else _model_key(camp["robot"]))
    time = _iso_years(camp["created"]) if time is None else float(time)
    return record_from_draws(robot_id, model, time, draws, prior=prior, source=source, n_experiments=last["n_experiments"], truth=truth)


def load_records(store, *, model: str | None = None) -> list[RobotRecord]:
    """Records from a store: a path, a folder, a list of them, or a ``postgresql://`` URL.

    A PostgreSQL URL reads the fleet store (:mod:`stiffbayes.fleet.store_pg`): one record
    per campaign with a final fit, the robot's serial number as its id.
    ``model`` keeps the records of one robot model.
    """
    items = [store] if isinstance(store, (str, Path)) else list(store)
    out: list[RobotRecord] = []
    for it in items:
        s = str(it)
        if s.startswith(("postgresql://", "postgres://")):
            out.extend(_records_from_pg(s, model))
        else:
            out.extend(records_from_sqlite(it))
    if model is not None:
        out = [r for r in out if _model_key(r.model) == _model_key(model)]
    return out


def _records_from_pg(url: str, model):
    """Records of a fleet store on PostgreSQL (:mod:`stiffbayes.fleet.store_pg`): one per
    campaign with a final fit; robot id = the robot's serial number, time = the campaign's
    start [calendar years]."""
    try:
        from stiffbayes.fleet.store_pg import FleetStore
    except ImportError as exc:
        raise ConfigurationError(f"{_redact(url)}: the PostgreSQL fleet store is not available ({exc})") from None
    out = []
    with FleetStore.connect(url) as fleet:
        rows = fleet.campaigns(model=None if model is None else _model_key(model))
        for r in rows.itertuples(index=False):
            started = r.started
            t = 1970.0 + started.timestamp() / YEAR_S if hasattr(started, "timestamp") else None
            with fleet.open_campaign(r.name) as st:
                rec = _record_from_store(st, r.serial, r.model, t, f"{_redact(url)} campaign {r.name}")
            if rec is not None:
                out.append(rec)
    return out


def _redact(url: str) -> str:
    """A URL without its password (never print a credential)."""
    import re

    return re.sub(r"(://[^:/@]+):[^@]*@", r"\1:***@", url)


def _model_key(m: str) -> str:
    return Path(str(m)).stem.lower()


def select_records(records, which: str = "first") -> list[RobotRecord]:
    """One record per robot: ``"first"`` (its earliest campaign: the robot as delivered,
    what a new robot resembles — the default), ``"latest"``, or ``"all"`` (every record,
    each counted as a robot: only for robots measured once)."""
    if which == "all":
        return list(records)
    if which not in ("first", "latest"):
        raise ConfigurationError(f"argument 'which': must be first, latest or all, got {which!r}")
    by: dict[str, RobotRecord] = {}
    for r in sorted(records, key=lambda r: r.time):
        if which == "latest" or r.robot_id not in by:
            by[r.robot_id] = r
    return [by[k] for k in sorted(by)]


# ======================================================================= model
def _numpyro_model(h, L, mu_loc, mu_scale, tau_scale):
    import jax.numpy as jnp
    import numpyro
    import numpyro.distributions as dist

    R, n = h.shape
    mu = numpyro.sample("mu", dist.Normal(mu_loc, mu_scale * jnp.ones(n)).to_event(1))
    tau = numpyro.sample("tau", dist.HalfNormal(tau_scale * jnp.ones(n)).to_event(1))
    z = numpyro.sample("z", dist.Normal(jnp.zeros((R, n)), 1.0).to_event(2))
    theta = numpyro.deterministic("theta", mu + tau * z)
    numpyro.factor("robots", jnp.sum(theta * h) - 0.5 * jnp.einsum("ri,rij,rj->", theta, L, theta))


def _mcmc(num_warmup: int, num_samples: int, num_chains: int):
    from numpyro.infer import MCMC, NUTS

    # a fresh sampler per fit: numpyro's MCMC object keeps the last run's state, which a fit of
    # another fleet size must not inherit
    kernel = NUTS(_numpyro_model, target_accept_prob=0.9)
    return MCMC(kernel, num_warmup=num_warmup, num_samples=num_samples, num_chains=num_chains, chain_method="vectorized",
                progress_bar=False)


@dataclasses.dataclass(frozen=True, eq=False)
class PopulationPosterior:
    """Posterior of the population of one robot model (draws, immutable).

    Attributes
    ----------
    model : the robot model
    robot_ids : (R,) the robots, in the order of ``theta``'s axis 1
    mu, tau : (chains, draws, n) posterior draws of μ_j and τ_j
    theta : (chains, draws, R, n) each robot's log k under the population
    records : the :class:`RobotRecord` s fitted (their summaries)
    info : diagnostics (r_hat, ess, divergences, settings)
    """

    model: str
    robot_ids: tuple
    mu: np.ndarray
    tau: np.ndarray
    theta: np.ndarray
    records: tuple = ()
    info: dict = dataclasses.field(default_factory=dict)

    @property
    def n_joints(self) -> int:
        return int(self.mu.shape[-1])

    def flat(self, name: str) -> np.ndarray:
        a = getattr(self, name)
        return a.reshape(-1, *a.shape[2:])

    def predictive(self) -> tuple[np.ndarray, np.ndarray]:
        r"""(mean, sd) of log k of a new robot: E[μ_j], sqrt(Var[μ_j] + E[τ_j²])."""
        mu, tau = self.flat("mu"), self.flat("tau")
        return mu.mean(axis=0), np.sqrt(mu.var(axis=0) + np.mean(tau**2, axis=0))

    def prior(self, *, inflate: float = 1.0):
        """The predictive prior as a :class:`stiffbayes.inference.priors.Prior` (sd × ``inflate``)."""
        from stiffbayes.inference.priors import Prior

        m, s = self.predictive()
        return Prior(m, s * float(inflate))

    def interval(self, name: str, prob: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
        a = self.flat(name)
        return tuple(np.quantile(a, [(1 - prob) / 2, (1 + prob) / 2], axis=0))

    def summary(self, prob: float = 0.95):
        """Per joint: μ (mean, interval), τ (mean, interval), the predictive median and relative spread of k."""
        import pandas as pd

        mu_lo, mu_hi = self.interval("mu", prob)
        t_lo, t_hi = self.interval("tau", prob)
        pm, ps = self.predictive()
        return pd.DataFrame({
            "joint": np.arange(1, self.n_joints + 1), "mu": self.flat("mu").mean(0), "mu_low": mu_lo, "mu_high": mu_hi,
            "k_median": np.exp(self.flat("mu").mean(0)), "tau": self.flat("tau").mean(0), "tau_low": t_lo, "tau_high": t_hi,
            "pred_mean": pm, "pred_sd": ps, "r_hat_max": self.info.get("r_hat_joint", [np.nan] * self.n_joints),
        })

    def prior_toml(self, *, inflate: float = 1.0) -> str:
        """The ``[prior]`` table of a campaign TOML (or a data sidecar) for a new robot of the model."""
        from stiffbayes.inference.priors import prior_to_dict

        d = prior_to_dict(self.prior(inflate=inflate))
        pm, ps = self.predictive()
        lines = [
            f"# stiffbayes fleet prior for a new {_toml_comment(self.model)}: log k ~ N(mean, sd^2) per joint,",
            f"# the predictive of the population posterior of {len(self.robot_ids)} robots (sd inflated x{float(inflate):g}).",
            "# k median [Nm/rad]: " + ", ".join(f"{v:.6g}" for v in np.exp(pm)),
            "# relative sd of k:  " + ", ".join(f"{100 * math.sqrt(math.expm1(s**2)):.1f}%" for s in ps * inflate),
            "[prior]",
            "log_k_mean = [" + ", ".join(repr(float(v)) for v in d["log_k_mean"]) + "]",
            "log_k_sd = [" + ", ".join(repr(float(v)) for v in d["log_k_sd"]) + "]",
            f"sigma_median = {d['sigma_median']!r}",
            f"sigma_log_sd = {d['sigma_log_sd']!r}",
            f'sigma_family = "{d["sigma_family"]}"',
            f'space = "{d["space"]}"',
        ]
        return "\n".join(lines) + "\n"

    # ------------------------------------------------------------------ files
    def to_netcdf(self, path) -> Path:
        """Write the draws (an ArviZ InferenceData, groups posterior and constant_data) atomically."""
        import arviz as az

        from stiffbayes._io import atomic_write

        n = self.n_joints
        joints = [f"joint{j + 1}" for j in range(n)]
        idata = az.from_dict(
            posterior={"mu": self.mu, "tau": self.tau, "theta": self.theta},
            dims={"mu": ["joint"], "tau": ["joint"], "theta": ["robot", "joint"]},
            coords={"joint": joints, "robot": list(self.robot_ids)},
        )
        meta = {"model": self.model, "robot_ids": list(self.robot_ids), "info": _jsonable(self.info),
                "records": [_record_dict(r) for r in self.records]}
        idata.posterior.attrs["stiffbayes_population"] = json.dumps(meta)

        def write(tmp):
            idata.to_netcdf(tmp, engine="h5netcdf")

        return atomic_write(Path(path), write)

    @classmethod
    def from_netcdf(cls, path) -> "PopulationPosterior":
        import arviz as az

        p = Path(path)
        if not p.is_file():
            raise DataError(f"{p}: population posterior not found")
        try:
            idata = az.from_netcdf(p, engine="h5netcdf")
            meta = json.loads(idata.posterior.attrs["stiffbayes_population"])
            post = idata.posterior
            mu, tau = np.asarray(post["mu"].values), np.asarray(post["tau"].values)
            theta = np.asarray(post["theta"].values)
        except (OSError, KeyError, ValueError) as exc:
            raise DataError(f"{p}: not a stiffbayes population posterior ({exc})") from None
        recs = tuple(_record_from_dict(d) for d in meta.get("records", []))
        return cls(meta["model"], tuple(meta["robot_ids"]), mu, tau, theta, recs, meta.get("info", {}))


def _toml_comment(s: str) -> str:
    return " ".join(str(s).split()).replace("\x00", "")


def _jsonable(x):
    return json.loads(json.dumps(x, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def _record_dict(r: RobotRecord) -> dict:
    return {"robot_id": r.robot_id, "model": r.model, "time": r.time, "log_k_mean": r.log_k_mean.tolist(), "log_k_cov": r.log_k_cov.tolist(),
            "prior_mean": r.prior_mean.tolist(), "prior_sd": r.prior_sd.tolist(), "source": r.source, "n_experiments": r.n_experiments,
            "truth": r.truth}


def _record_from_dict(d: dict) -> RobotRecord:
    return RobotRecord(d["robot_id"], d["model"], float(d["time"]), np.asarray(d["log_k_mean"], float), np.asarray(d["log_k_cov"], float),
                       np.asarray(d["prior_mean"], float), np.asarray(d["prior_sd"], float), d.get("source", ""), d.get("n_experiments"),
                       d.get("truth"))


def fit_population(records, *, model: str | None = None, which: str = "first", num_warmup: int = 1000, num_samples: int = 2000,
                   num_chains: int = 4, seed: int = 0, mu_loc=None, mu_sd: float = MU_PRIOR_SD,
                   tau_scale: float = TAU_PRIOR_SCALE) -> PopulationPosterior:
    """Fit the population model (module docstring) by NUTS to one record per robot.

    Parameters
    ----------
    records : list of :class:`RobotRecord` (one model; :func:`select_records` picks one per robot)
    model : keep only this model's records (default: the records' model, which must be unique)
    which : :func:`select_records` ("first" by default: the robots as delivered)
    mu_loc : (n,) centre of μ's prior (default: log of the model's ``nominal_stiffness``)
    mu_sd, tau_scale : widths of the priors of μ and τ
    num_warmup, num_samples, num_chains, seed : NUTS (chains vectorised); the defaults give
        r_hat < 1.01 on a 12-robot fleet (module docstring, "Sampling")

    Raises
    ------
    DataError
        Fewer than two robots, robots of several models, or of different joint counts.
    """
    import jax

    recs = list(records)
    if model is not None:
        recs = [r for r in recs if _model_key(r.model) == _model_key(model)]
    models = sorted({_model_key(r.model) for r in recs})
    if len(models) > 1:
        raise DataError(f"population fit: records of several models ({', '.join(models)}); choose one with --model")
    recs = select_records(recs, which)
    if len(recs) < 2:
        raise DataError(f"population fit: {len(recs)} robot(s){' of model ' + repr(model) if model else ''}; at least 2 are needed")
    ns = {r.n_joints for r in recs}
    if len(ns) != 1:
        raise DataError(f"population fit: robots with different joint counts {sorted(ns)}")
    n = ns.pop()
    hs, Ls = zip(*(r.information() for r in recs))
    h, L = np.stack(hs), np.stack(Ls)
    mname = recs[0].model
    if mu_loc is None:
        from stiffbayes.kinematics.robots import load_robot

        try:
            mu_loc = np.log(np.asarray(load_robot(mname).nominal_stiffness, dtype=np.float64))
        except Exception:  # noqa: BLE001 - an unknown model: centre on the records' prior means
            mu_loc = np.mean([r.prior_mean for r in recs], axis=0)
    mu_loc = np.broadcast_to(np.asarray(mu_loc, np.float64), (n,))
    mc = _mcmc(int(num_warmup), int(num_samples), int(num_chains))
    # start every chain near the robots' mean (numpyro's default, uniform(-2, 2) in the unconstrained
    # space, puts μ ~ 10 log-units from the data, where a chain of the benchmark got stuck)
    rng = np.random.default_rng(int(seed))
    m_r = np.mean([r.log_k_mean for r in recs], axis=0)
    init = {"mu": m_r + 0.02 * rng.standard_normal((int(num_chains), n)),
            "tau": np.log(0.15) + 0.1 * rng.standard_normal((int(num_chains), n)),  # unconstrained: log τ
            "z": 0.1 * rng.standard_normal((int(num_chains), len(recs), n))}
    mc.run(jax.random.PRNGKey(int(seed)), h, L, mu_loc, float(mu_sd), float(tau_scale), init_params=init)
    s = mc.get_samples(group_by_chain=True)
    mu, tau, theta = (np.asarray(s[k], dtype=np.float64) for k in ("mu", "tau", "theta"))
    extra = mc.get_extra_fields(group_by_chain=True)
    info = {"method": "nuts", "num_chains": int(num_chains), "num_warmup": int(num_warmup), "num_samples": int(num_samples), "seed": int(seed),
            "which": which, "mu_prior_sd": float(mu_sd), "tau_prior_scale": float(tau_scale), "likelihood": "gaussian_summaries",
            "divergences": int(np.asarray(extra["diverging"]).sum())}
    info.update(_diagnostics(mu, tau))
    return PopulationPosterior(mname, tuple(r.robot_id for r in recs), mu, tau, theta, tuple(recs), info)


def _diagnostics(mu, tau) -> dict:
    import arviz as az

    if mu.shape[0] < 2:
        return {}
    ds = az.convert_to_dataset({"mu": mu, "tau": tau})
    rh, ess = az.rhat(ds), az.ess(ds)
    rj = np.maximum(np.asarray(rh["mu"]), np.asarray(rh["tau"]))
    return {"r_hat_max": float(np.nanmax(rj)), "r_hat_joint": rj.tolist(),
            "ess_min": float(min(np.nanmin(np.asarray(ess["mu"])), np.nanmin(np.asarray(ess["tau"]))))}

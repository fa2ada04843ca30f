r"""A simulated fleet: robots drawn from a hidden population, some of them ageing, their campaigns in stores.

The hidden population of a model (:func:`hidden_population`):

.. math:: \mu_j = \log k_{0,j} + \delta_j, \quad \delta_j \sim \mathcal N(0, 0.3^2), \qquad
          \tau_j = \sqrt{\log(1 + s^2)}

with s the relative spread of k between robots (default 0.15: the lognormal's exact
relation, as ``rel_sd`` in :mod:`stiffbayes.inference.priors`). Robot r:
log k_r = μ + τ z_r, z_r ~ N(0, I) (or a given z, e.g. ±3 for a robot unlike its fleet).

Ageing: an aged robot's ``aged_joint`` loses the fraction ``loss`` of its stiffness
linearly over ``years``, k(t) = k(0) (1 − loss · t / years) (a worn harmonic drive); the
other joints and the unaged robots keep theirs. Each robot is measured at ``visits``
times evenly spread over [0, years] (one visit: t = 0 only), each visit a full simulated
campaign (:func:`stiffbayes.campaign.loop.run_campaign`, the real loop with its safety
layer and store) on the rig of ``stiffbayes demo`` unless another is given.

Stores: one SQLite file per campaign, ``<robot_id>_v<visit>.db`` in the output folder,
and ``fleet.json`` (robot id, model, simulated time [years], store, the truth) that
:func:`stiffbayes.fleet.population.records_from_sqlite` reads. The truth is a study's
answer key; no fit reads it.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from stiffbayes.errors import ConfigurationError

__all__ = ["hidden_population", "draw_robots", "simulate_fleet", "campaign_config", "SPREAD"]

#: default relative spread of k between robots of one model
SPREAD = 0.15


def hidden_population(robot, *, spread: float = SPREAD, seed: int = 0, mean_log_sd: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """(μ, τ) of the hidden population (module docstring), seeded."""
    if not (isinstance(spread, (int, float)) and math.isfinite(spread) and spread > 0):
        raise ConfigurationError(f"argument 'spread': must be a positive fraction, got {spread!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xF1EE7]))
    k0 = np.asarray(robot.nominal_stiffness, dtype=np.float64)
    mu = np.log(k0) + rng.normal(0.0, float(mean_log_sd), k0.size)
    return mu, np.full(k0.size, math.sqrt(math.log1p(float(spread) ** 2)))


def draw_robots(mu, tau, n_robots: int, *, seed: int = 0, z=None) -> np.ndarray:
    """(R, n) log k of ``n_robots`` robots: μ + τ z, z ~ N(0, I) seeded, or the given z (R, n)."""
    if z is None:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xB0B]))
        z = rng.standard_normal((int(n_robots), np.size(mu)))
    return np.asarray(mu) + np.asarray(tau) * np.asarray(z, dtype=np.float64)


def campaign_config(rig, k_true, *, noise_seed: int, seed: int, prior=None, target: float = 0.10, max_experiments: int = 60,
                    strategy: str = "adaptive", criterion: str = "A", final_method: str = "laplace", n_candidates: int = 1024,
                    laplace_draws: int = 1000):
    """The :class:`~stiffbayes.campaign.config.CampaignConfig` of one simulated campaign.

    ``final_method="laplace"`` (default): the loop's own Gaussian fit at the end, the
    fast path for studies of many campaigns (with every σ known it is the Laplace
    approximation of the posterior, exact for the linear model); ``"nuts"`` for NUTS.
    """
    from stiffbayes.campaign.config import CampaignConfig, CampaignSettings

    settings = CampaignSettings(strategy=strategy, criterion=criterion, target=float(target), max_experiments=int(max_experiments), seed=int(seed),
                                n_candidates=int(n_candidates), laplace_draws=int(laplace_draws), refine=False, final_method=final_method)
    sim = {"k_true": [float(v) for v in np.asarray(k_true)], "seed": int(noise_seed)}
    return CampaignConfig(rig=rig, settings=settings, prior=prior, simulation=sim, source="fleet simulation")


@dataclasses.dataclass(frozen=True)
class _Visit:
    robot_id: str
    visit: int
    time: float
    k_true: np.ndarray


def simulate_fleet(out_dir, *, n_robots: int = 12, seed: int = 0, spread: float = SPREAD, rig=None, n_aged: int = 0,
                   loss: float = 0.15, years: float = 3.0, visits: int | None = None, aged_joint: int | None = None, prior=None,
                   target: float = 0.10, max_experiments: int = 60, final_method: str = "laplace", robot_prefix: str | None = None,
                   z=None, population=None, store_url: str | None = None, progress=None) -> dict:
    """Draw ``n_robots`` robots from a hidden population and run their campaigns into ``out_dir``.

    Parameters
    ----------
    out_dir : folder of the stores and of ``fleet.json`` (created; an existing manifest is extended)
    n_robots, seed, spread : the fleet and its hidden population (:func:`hidden_population`)
    rig : a :class:`~stiffbayes.campaign.rig.Rig` (default: the demo rig, a simulated UR5)
    n_aged, loss, years, aged_joint : the first ``n_aged`` robots lose ``loss`` of joint
        ``aged_joint`` (1-based; default: a seeded random joint per robot) over ``years``
    visits : campaigns per robot over [0, years] (default 2 when any robot ages, else 1)
    prior : the campaigns' prior (default: the robot's default prior)
    target, max_experiments, final_method : each campaign's settings
    z : (n_robots, n) standard scores of the robots (default: drawn)
    population : (μ, τ) to draw from instead of :func:`hidden_population` (``seed``)
    store_url : a fleet store ``postgresql://...`` (:mod:`stiffbayes.fleet.store_pg`): the campaigns go
        there (robot = its serial number, started = 2000-01-01 + the simulated time), the
        manifest still to ``out_dir``. A rerun (same seed and robots) keeps the campaigns
        already finished there and resumes the unfinished ones (a killed run): nothing is
        added twice, in the store or in the manifest
    progress : callable(str) told about each campaign, or None

    Returns
    -------
    dict — the manifest written to ``fleet.json``: ``population`` (μ, τ, spread),
    ``robots`` (id, log k at t = 0, aged joint), ``campaigns`` (robot_id, model, time,
    store, visit, experiments, truth).
    """
    from stiffbayes.campaign.config import DEMO_RIG
    from stiffbayes.campaign.rig import rig_from_dict

    if isinstance(n_robots, bool) or not isinstance(n_robots, (int, np.integer)) or n_robots < 1:
        raise ConfigurationError(f"argument 'robots': must be a positive integer, got {n_robots!r}")
    if not 0 <= int(n_aged) <= n_robots:
        raise ConfigurationError(f"argument 'age': must be between 0 and the number of robots ({n_robots}), got {n_aged!r}")
    if not (0 < float(loss) < 1):
        raise ConfigurationError(f"argument 'loss': must be a fraction in (0, 1), got {loss!r}")
    if not (math.isfinite(float(years)) and float(years) > 0):
        raise ConfigurationError(f"argument 'years': must be positive, got {years!r}")
    rig = rig if rig is not None else rig_from_dict(DEMO_RIG, where="demo rig")
    robot = rig.robot
    n = robot.n_joints
    if aged_joint is not None and not 1 <= int(aged_joint) <= n:
        raise ConfigurationError(f"argument 'joint': must be a joint number 1..{n}, got {aged_joint!r}")
    visits = int(visits if visits is not None else (2 if n_aged else 1))
    if visits < 1:
        raise ConfigurationError(f"argument 'visits': must be >= 1, got {visits!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    man_path = out / "fleet.json"
    manifest = json.loads(man_path.read_text()) if man_path.is_file() else {"campaigns": [], "robots": []}
    mu, tau = hidden_population(robot, spread=spread, seed=seed) if population is None else (np.asarray(p, np.float64) for p in population)
    log_k = draw_robots(mu, tau, n_robots, seed=seed, z=z)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xA6E]))
    prefix = robot_prefix or f"{Path(rig.robot_ref).stem}-s{int(seed)}"
    model = str(rig.robot_ref)
    times = np.linspace(0.0, float(years), visits) if visits > 1 else np.zeros(1)
    manifest["population"] = {"model": model, "mu": mu.tolist(), "tau": tau.tolist(), "spread": float(spread), "seed": int(seed)}
    for r in range(n_robots):
        rid = f"{prefix}-{r:02d}"
        aged = r < int(n_aged)
        joint = (int(aged_joint) if aged_joint is not None else int(rng.integers(1, n + 1))) if aged else None
        _put(manifest["robots"], {"robot_id": rid, "model": model, "log_k": log_k[r].tolist(), "aged_joint": joint,
                                  "loss": float(loss) if aged else 0.0, "years": float(years)}, ("robot_id",))
        for v, t in enumerate(times):
            k = np.exp(log_k[r])
            if aged:
                k[joint - 1] *= 1.0 - float(loss) * t / float(years)
            store = _store_for(out, store_url, rid, model, v, t)
            cfg = campaign_config(rig, k, noise_seed=int(seed) * 100003 + r * 101 + v, seed=int(seed) * 1009 + r * 7 + v, prior=prior,
                                  target=target, max_experiments=max_experiments, final_method=final_method)
            n_exp, reached, how = _run_or_resume(cfg, store)
            rec = {"robot_id": rid, "model": model, "time": float(t), "store": getattr(store, "name", str(store)), "visit": v, "experiments": n_exp,
                   "reached_target": reached, "truth": {"k_true": k.tolist(), "aged_joint": joint}}
            _put(manifest["campaigns"], rec, ("robot_id", "visit"))
            _write_manifest(man_path, manifest)
            if progress is not None:
                progress(f"{rid} visit {v} (t = {t:.2f} y): {n_exp} experiments{'' if how == 'run' else f' ({how})'} -> {store}")
    return manifest


def _put(rows: list, row: dict, key: tuple) -> None:
    """Replace the row with the same ``key`` values in ``rows`` (a rerun of the same fleet), else append."""
    for i, old in enumerate(rows):
        if all(old.get(k) == row[k] for k in key):
            rows[i] = row
            return
    rows.append(row)


def _run_or_resume(cfg, store) -> tuple[int, bool, str]:
    """Run one simulated campaign; in a fleet store, a campaign of that name already there is
    kept when finished and resumed otherwise (a killed or repeated ``fleet simulate --store``
    adds no campaign and no reading twice). Returns (measured experiments, target reached,
    "run" | "resumed" | "kept")."""
    from stiffbayes.campaign.loop import resume_campaign, run_campaign
    from stiffbayes.campaign.results import target_reached

    if hasattr(store, "open") and hasattr(store, "session"):  # a fleet store location (a Path has open() too)
        with store.open(create=True) as st:
            status = st.campaign()["status"] if st.has_campaign() else None
            if status == "finished":
                last = [f for f in st.fits() if f["posterior"] is not None or f["posterior_path"]][-1]
                summ = last["summary"]
                # the final fit's identified joints stand for the loop's identifiable ones
                reached = target_reached(np.asarray(summ["rel_halfwidth"], float), np.flatnonzero(np.asarray(summ["identified"], bool)),
                                         cfg.settings.target)
                return int(last["n_experiments"]), bool(reached), "kept"
        if status is not None:
            res = resume_campaign(store, progress=False)
            return int(res.n_experiments), bool(res.reached_target), "resumed"
    res = run_campaign(cfg, store, progress=False)
    return int(res.n_experiments), bool(res.reached_target), "run"


def _store_for(out: Path, url, rid: str, model: str, visit: int, t: float):
    """Where one simulated campaign goes: a SQLite file in ``out``, or a campaign of the fleet store ``url``."""
    if url is None:
        store = out / f"{rid}_v{visit}.db"
        if store.exists():
            raise ConfigurationError(f"{store}: the store exists already (choose another folder or seed)")
        return store
    import datetime as dt

    from stiffbayes.fleet.store_pg import RobotIdentity, locate

    started = dt.datetime(2000, 1, 1, tzinfo=dt.timezone.utc) + dt.timedelta(days=365.25 * float(t))
    return locate(url, campaign=f"{rid}_v{visit}", robot=RobotIdentity(rid, Path(model).stem), started=started)


def _write_manifest(path: Path, manifest: dict) -> None:
    from stiffbayes._io import atomic_write_text

    atomic_write_text(path, json.dumps(manifest, indent=1) + "\n")

r"""The adaptive stiffness campaign: propose, check, move, measure, store, update, stop.

The loop of DESIGN §10, one experiment at a time::

    propose (strategy) -> safety check of the route -> move -> settle -> read unloaded
      -> apply the load (automatic in simulation, an operator prompt on a real rig)
      -> settle -> read loaded -> remove the load
      -> store every reading (one committed transaction each, before anything else)
      -> mark the experiment measured -> Laplace update of the posterior -> stop?

and, when the stopping rule holds (or the budget is spent), a final NUTS fit.

Stopping rule
-------------
With the equal-tailed credible interval [k_lo, k_hi] at probability p (0.95) and the
median k_med of each joint's stiffness, the relative half-width is

.. math:: h_j = \frac{k_{hi,j} - k_{lo,j}}{2\,k_{med,j}}

(:meth:`stiffbayes.posterior.Posterior.summary`); the campaign stops when
h_j ≤ ``target`` (default 0.10, i.e. "within ±10 % of its median") for every joint the
rig can excite (:func:`stiffbayes.design.unexcitable_joints` names the others: they
keep their prior, are reported, and never block the rule), or after
``max_experiments`` measured experiments. The rule is checked on the Laplace
approximation after every experiment and confirmed on the final fit; if the final
fit misses it and the budget allows, the loop goes on.

Strategies
----------
``adaptive``  :func:`stiffbayes.design.next_experiment` with any criterion of the
              design module (A, D, worst, eig, task) on the current posterior draws;
``random``    a uniformly random candidate pose and a random load case;
``offline``   the classical batch D-optimal design at the prior mean
              (:func:`stiffbayes.design.offline_design`), in its order;
``thesis``    the thesis's protocol (seed 000 §5.2-5.3, :func:`stiffbayes.protocols.
              thesis_design`): its poses, the rig's load closest to the thesis's
              1.904 kg on 0.5 m;
``oracle``    (simulation only, a benchmark reference) the greedy design of
              ``adaptive`` linearised at the *true* stiffness: the posterior draws
              shifted so that their mean is the truth (same covariance).

Candidate poses and routes
--------------------------
Every strategy but ``offline``/``thesis`` draws from one *candidate pool*: poses that
pass :func:`stiffbayes.safety.pose_ok` and whose straight moveJ path from the home
pose stays above the table and inside the workspace box (:func:`reachable_from`),
so that every candidate can be reached directly or through home. Each motion is
planned by :func:`plan_route` (direct, else via home, with
:func:`stiffbayes.safety.check_motion`) and then commanded through
:class:`stiffbayes.safety.SafeRobot`; a route the safety layer refuses is logged in
the store and the experiment is marked ``refused``.

Resume
------
Everything a campaign needs is in its store (settings, rig, prior, the simulated
truth): :func:`resume_campaign` refits the posterior from the measured experiments
and goes on. An experiment whose readings are incomplete (status still ``planned``)
is marked ``failed`` and redone as a new experiment with the same pose and load;
its partial readings are never used.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
import tomllib
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .errors import ConfigurationError, HardwareError, SafetyError, StiffbayesError

__all__ = [
    "STRATEGIES",
    "CampaignSettings",
    "CampaignConfig",
    "CampaignResult",
    "PlannedExperiment",
    "AutomaticLoadHandler",
    "OperatorLoadHandler",
    "Backends",
    "register_hardware",
    "as_campaign_config",
    "make_backends",
    "load_campaign_config",
    "campaign_config_from_dict",
    "draw_true_stiffness",
    "simulation_from_dict",
    "home_pose",
    "reachable_from",
    "candidate_pool",
    "plan_route",
    "nearest_equivalent",
    "relative_halfwidths",
    "target_reached",
    "run_campaign",
    "resume_campaign",
    "config_from_store",
    "dry_run",
    "demo_config",
    "DEMO_RIG",
    "DEMO_DESCRIPTION",
]

STRATEGIES = ("adaptive", "random", "offline", "thesis", "oracle")
_FINAL_METHODS = ("nuts", "laplace", "emcee")
#: the UR "home" pose: upper arm up, forearm forward, wrist down [rad]
UR_HOME = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)
#: log-sd of the simulated truth around the robot's nominal stiffness (default)
TRUTH_LOG_SD = 0.5
#: refusals that stop the campaign at once (they would refuse every experiment)
_FATAL_CHECKS = ("not_armed", "payload", "speed", "acceleration")
#: consecutive refused experiments after which the campaign stops
_MAX_REFUSALS_IN_A_ROW = 20


# ============================================================== configuration
@dataclasses.dataclass(frozen=True)
class CampaignSettings:
    """How a campaign runs (the ``[campaign]`` table of a campaign TOML).

    Attributes
    ----------
    strategy : one of :data:`STRATEGIES`
    criterion : design criterion of ``adaptive``/``oracle`` ("A", "D", "worst", "eig", "task")
    target : relative half-width to reach on every excitable joint (0.10 = ±10 %)
    prob : probability of the credible interval (0.95)
    max_experiments : budget of measured experiments
    seed : seed of candidates, proposals and posterior draws
    n_candidates : size of the candidate pool
    n_draws : posterior draws the design criteria average over
    laplace_draws : draws of each Laplace update
    refine : gradient refinement of the best candidates (adaptive)
    final_method : "nuts" | "emcee" | "laplace" — the fit at the end
    final_chains, final_samples, final_warmup : its sizes
    settle_timeout_s : seconds to wait for ``is_steady`` before failing
    dwell_s : seconds to wait once steady, after every motion and load change, before
        reading (vibrations of the arm and of a hanging mass decay; 0 in simulation)
    home : (n,) home pose [rad] or None (the UR home for UR robots, else a safe pose
        near the middle of the joint ranges)
    """

    strategy: str = "adaptive"
    criterion: str = "A"
    target: float = 0.10
    prob: float = 0.95
    max_experiments: int = 40
    seed: int = 0
    n_candidates: int = 1024
    n_draws: int = 64
    laplace_draws: int = 1000
    refine: bool = True
    final_method: str = "nuts"
    final_chains: int = 4
    final_samples: int = 500
    final_warmup: int = 500
    settle_timeout_s: float = 30.0
    dwell_s: float = 0.0
    home: tuple | None = None

    def __post_init__(self):
        where = "campaign settings"
        if self.strategy not in STRATEGIES:
            raise ConfigurationError(f"{where}: 'strategy' must be one of {', '.join(STRATEGIES)}, got {self.strategy!r}")
        from .design import CRITERIA

        if self.criterion not in CRITERIA:
            raise ConfigurationError(f"{where}: 'criterion' must be one of {', '.join(CRITERIA)}, got {self.criterion!r}")
        if self.final_method not in _FINAL_METHODS:
            raise ConfigurationError(f"{where}: 'final_method' must be one of {', '.join(_FINAL_METHODS)}, got {self.final_method!r}")
        for name in ("target", "prob", "settle_timeout_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ConfigurationError(f"{where}: {name!r} must be a positive number, got {v!r}")
        if isinstance(self.dwell_s, bool) or not isinstance(self.dwell_s, (int, float)) or not math.isfinite(self.dwell_s) or self.dwell_s < 0:
            raise ConfigurationError(f"{where}: 'dwell_s' must be a number >= 0 [s], got {self.dwell_s!r}")
        if not self.prob < 1:
            raise ConfigurationError(f"{where}: 'prob' must be in (0, 1), got {self.prob!r}")
        for name, lo in (("max_experiments", 1), ("seed", 0), ("n_candidates", 2), ("n_draws", 2), ("laplace_draws", 10),
                         ("final_chains", 1), ("final_samples", 10), ("final_warmup", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ConfigurationError(f"{where}: {name!r} must be an integer >= {lo}, got {v!r}")
        if self.home is not None:
            h = np.asarray(self.home, dtype=np.float64)
            if h.ndim != 1 or not np.all(np.isfinite(h)):
                raise ConfigurationError(f"{where}: 'home' must be a list of finite joint values [rad]")
            object.__setattr__(self, "home", tuple(float(x) for x in h))

    def replace(self, **changes) -> "CampaignSettings":
        """A validated copy with some settings replaced (None values are ignored)."""
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})

    def to_dict(self) -> dict:
        """JSON-ready dict (what the store keeps)."""
        d = dataclasses.asdict(self)
        d["home"] = None if self.home is None else list(self.home)
        return d

    @classmethod
    def from_dict(cls, d: dict, *, where: str = "[campaign]") -> "CampaignSettings":
        """Build from a table; unknown keys are refused with their name."""
        if not isinstance(d, dict):
            raise ConfigurationError(f"{where}: expected a table, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigurationError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")
        try:
            return cls(**d)
        except ConfigurationError as exc:
            raise ConfigurationError(f"{where}: {str(exc).split(': ', 1)[-1]}") from None
        except TypeError as exc:
            raise ConfigurationError(f"{where}: {exc}") from None


@dataclasses.dataclass(frozen=True, eq=False)
class CampaignConfig:
    """A whole campaign: rig, settings, prior, simulated truth, store path.

    Attributes
    ----------
    rig : stiffbayes.rig.Rig
    settings : CampaignSettings
    prior : stiffbayes.priors.Prior or None (None: the robot's default prior)
    simulation : dict — for a simulated rig: ``k_true`` (n,) [Nm/rad] (hidden from the
        estimator), ``seed`` (noise), ``gravity`` (bool), ``q_noise`` [rad]
    store : Path or None — the store named by the config file
    source : the config file (or "")
    """

    rig: object
    settings: CampaignSettings = dataclasses.field(default_factory=CampaignSettings)
    prior: object = None
    simulation: dict = dataclasses.field(default_factory=dict)
    store: Path | None = None
    source: str = ""


_CONFIG_KEYS = {"rig", "store", "campaign", "prior", "simulation"}
_SIM_KEYS = {"k_true", "truth_seed", "truth_log_sd", "seed", "gravity", "q_noise"}


def draw_true_stiffness(robot, seed: int, log_sd: float = TRUTH_LOG_SD) -> np.ndarray:
    r"""A plausible hidden truth: log k_j ~ N(log k_nominal,j, log_sd²), seeded.

    With the UR5's nominal [1e5, 1e5, 5e4, 1e4, 1e4, 1e4] Nm/rad (harmonic-drive
    catalogue orders of magnitude) and the default ``log_sd = 0.5``, each joint's
    truth lies within a factor e^0.5 ≈ 1.65 of nominal at one standard deviation.
    """
    k0 = np.asarray(robot.nominal_stiffness, dtype=np.float64)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7275]))
    return np.exp(rng.normal(np.log(k0), float(log_sd)))


def simulation_from_dict(d: dict, robot, where: str = "[simulation]") -> dict:
    """The validated ``[simulation]`` table: ``k_true`` (given, or drawn by
    :func:`draw_true_stiffness` from ``truth_seed``/``truth_log_sd``), ``seed``, ``gravity``, ``q_noise``."""
    if not isinstance(d, dict):
        raise ConfigurationError(f"{where}: expected a table, got {type(d).__name__}")
    unknown = sorted(set(d) - _SIM_KEYS)
    if unknown:
        raise ConfigurationError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(_SIM_KEYS))})")
    n = robot.n_joints
    if "k_true" in d:
        k = np.asarray(d["k_true"], dtype=np.float64) if isinstance(d["k_true"], list) else None
        if k is None or k.shape != (n,) or not np.all(np.isfinite(k)) or np.any(k <= 0):
            raise ConfigurationError(f"{where}: key 'k_true' must be a list of {n} positive stiffnesses [Nm/rad]")
    else:
        log_sd = d.get("truth_log_sd", TRUTH_LOG_SD)
        if isinstance(log_sd, bool) or not isinstance(log_sd, (int, float)) or not log_sd >= 0:
            raise ConfigurationError(f"{where}: key 'truth_log_sd' must be a number >= 0")
        k = draw_true_stiffness(robot, int(d.get("truth_seed", 0)), float(log_sd))
    out = {"k_true": [float(v) for v in k], "seed": int(d.get("seed", 0)), "gravity": bool(d.get("gravity", True)),
           "q_noise": float(d.get("q_noise", 0.0))}
    if out["q_noise"] < 0 or not math.isfinite(out["q_noise"]):
        raise ConfigurationError(f"{where}: key 'q_noise' must be >= 0 [rad]")
    return out


def campaign_config_from_dict(doc: dict, *, where: str = "campaign", base_dir=None) -> CampaignConfig:
    """Build a :class:`CampaignConfig` from a parsed campaign document.

    Keys: ``rig`` (a rig TOML path relative to ``base_dir``, or an inline rig table,
    :func:`stiffbayes.rig.rig_from_dict`), ``store`` (path), ``[campaign]``
    (:class:`CampaignSettings`), ``[prior]`` (``k0`` / ``log_k_sd`` as
    :func:`stiffbayes.priors.prior_from_dict` or ``k0``+``log_sd``), ``[simulation]``
    (``k_true`` or ``truth_seed``/``truth_log_sd``, ``seed``, ``gravity``, ``q_noise``).
    """
    from .rig import load_rig, rig_from_dict

    if not isinstance(doc, dict):
        raise ConfigurationError(f"{where}: expected a table")
    unknown = sorted(set(doc) - _CONFIG_KEYS)
    if unknown:
        raise ConfigurationError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(_CONFIG_KEYS))})")
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    settings = CampaignSettings.from_dict(doc.get("campaign", {}), where=f"{where} [campaign]")
    if "rig" not in doc:
        raise ConfigurationError(f"{where}: missing key 'rig' (a rig TOML path or a [rig] table)")
    r = doc["rig"]
    if isinstance(r, str):
        p = Path(r)
        rig = load_rig(p if p.is_absolute() else base / p)
    elif isinstance(r, dict):
        rig = rig_from_dict(r, where=f"{where} [rig]", base_dir=base)
    else:
        raise ConfigurationError(f"{where}: key 'rig' must be a path or a table")
    if settings.home is not None and len(settings.home) != rig.robot.n_joints:
        raise ConfigurationError(f"{where} [campaign]: 'home' has {len(settings.home)} values, the robot has {rig.robot.n_joints} joints")
    prior = _prior_from_table(doc["prior"], rig.robot, f"{where} [prior]") if "prior" in doc else None
    hw = rig.hardware.get("robot", "sim")
    sim = {}
    if hw == "sim" or "simulation" in doc:
        sim = simulation_from_dict(doc.get("simulation", {}), rig.robot, f"{where} [simulation]")
    store = None
    if "store" in doc:
        if not isinstance(doc["store"], str):
            raise ConfigurationError(f"{where}: key 'store' must be a path")
        p = Path(doc["store"])
        store = p if p.is_absolute() else base / p
    return CampaignConfig(rig=rig, settings=settings, prior=prior, simulation=sim, store=store, source=where)


def _prior_from_table(t, robot, where: str):
    from .priors import DEFAULT_LOG_K_SD, Prior, prior_from_dict

    if not isinstance(t, dict):
        raise ConfigurationError(f"{where}: expected a table")
    if "log_k_mean" in t:
        try:
            return prior_from_dict(t)
        except (KeyError, TypeError) as exc:
            raise ConfigurationError(f"{where}: {exc}") from None
    unknown = sorted(set(t) - {"k0", "log_sd"})
    if unknown:
        raise ConfigurationError(f"{where}: unknown key {unknown[0]!r} (give k0 [Nm/rad] and log_sd, or log_k_mean and log_k_sd)")
    k0 = np.broadcast_to(np.asarray(t.get("k0", np.asarray(robot.nominal_stiffness)), dtype=np.float64), (robot.n_joints,))
    if not np.all(np.isfinite(k0)) or np.any(k0 <= 0):
        raise ConfigurationError(f"{where}: key 'k0' must be positive stiffnesses [Nm/rad]")
    return Prior(np.log(k0), t.get("log_sd", DEFAULT_LOG_K_SD))


def load_campaign_config(path) -> CampaignConfig:
    """Read a campaign TOML (see :func:`campaign_config_from_dict`); errors name the file."""
    p = Path(path)
    if not p.is_file():
        raise ConfigurationError(f"{p}: campaign config not found")
    try:
        doc = tomllib.loads(p.read_text())
    except OSError as exc:
        raise ConfigurationError(f"{p}: cannot read ({exc.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigurationError(f"{p}: malformed TOML ({' '.join(str(exc).split())})") from None
    return campaign_config_from_dict(doc, where=str(p), base_dir=p.parent)


# ======================================================================= demo
#: the embedded default rig of ``stiffbayes demo`` (a rig TOML as a dict, SI units)
DEMO_RIG = {
    "name": "demo-sim-ur5",
    "description": "Simulated UR5 on a table: laser-tracker reflector 0.2 m off the wrist axis (20 um), hanging masses and horizontal cable pulls",
    "robot": "ur5",
    "sensors": {"tracker": {"type": "point_tracker", "offset": [0.20, 0.0, 0.10], "sigma": 2e-5}},
    "loads": {
        "mass_2500g_x45": {"type": "hanging_mass", "mass": 2.5, "offset": [0.45, 0.0, 0.0], "label": "2.5 kg on a 0.45 m cantilever along tool x"},
        "mass_2500g_y45": {"type": "hanging_mass", "mass": 2.5, "offset": [0.0, 0.45, 0.0], "label": "2.5 kg on a 0.45 m cantilever along tool y"},
        "mass_4500g_flange": {"type": "hanging_mass", "mass": 4.5, "offset": [0.0, 0.0, 0.05], "label": "4.5 kg hung at the flange"},
        "pull_x_80N": {"type": "force_pull", "force": 80.0, "direction": [1.0, 0.0, 0.0], "offset": [0.0, 0.0, 0.05], "payload": 0.3,
                       "label": "80 N cable pull along base x"},
        "pull_y_80N": {"type": "force_pull", "force": 80.0, "direction": [0.0, 1.0, 0.0], "offset": [0.0, 0.0, 0.05], "payload": 0.3,
                       "label": "80 N cable pull along base y"},
    },
    "safety": {"table_z": 0.0, "clearance": 0.05, "box_lo": [-1.0, -1.0, 0.0], "box_hi": [1.0, 1.0, 1.1], "joint_margin": 0.05, "sigma_min": 0.05},
    "hardware": {"robot": "sim"},
}

DEMO_DESCRIPTION = (
    "stiffbayes demo: a simulated UR5 (exact elastostatic model with gravity) carrying a laser-tracker reflector 0.2 m off the "
    "wrist axis (sigma = 20 um per component); loads: 2.5 kg on 0.45 m cantilevers (tool x, tool y), 4.5 kg at the flange, "
    "80 N horizontal cable pulls along base x and y (a hanging mass cannot load joint 1). The true stiffness is hidden from "
    "the estimator: log k ~ N(log k_nominal, 0.5^2) around the UR5's nominal [1e5, 1e5, 5e4, 1e4, 1e4, 1e4] Nm/rad "
    "(harmonic-drive orders of magnitude), drawn with the seed. Prior: log-normal around nominal, a factor 10 at one sd. "
    "Adaptive design (criterion A) until every joint's 95% interval is within +-10% of its median, or 40 experiments; "
    "Laplace updates after each experiment, NUTS at the end."
)


def demo_config(seed: int = 0, *, max_experiments: int = 40, target: float = 0.10, criterion: str = "A") -> CampaignConfig:
    """The embedded demo campaign (:data:`DEMO_RIG`, :data:`DEMO_DESCRIPTION`).

    The hidden truth is :func:`draw_true_stiffness` (robot, seed) — within a factor
    e^0.5 of the UR5's nominal stiffness at one sd —, the noise seed is ``seed``.
    """
    from .rig import rig_from_dict

    rig = rig_from_dict(DEMO_RIG, where="demo rig")
    settings = CampaignSettings(strategy="adaptive", criterion=criterion, target=target, max_experiments=max_experiments, seed=int(seed),
                                refine=False, laplace_draws=4000, final_method="nuts", final_chains=4, final_samples=500, final_warmup=500)
    sim = simulation_from_dict({"truth_seed": int(seed), "seed": int(seed)}, rig.robot, "demo simulation")
    return CampaignConfig(rig=rig, settings=settings, simulation=sim, source="demo")


# ================================================================ load handling
class AutomaticLoadHandler:
    """Applies and removes loads through the robot backend (simulation, automatic rigs)."""

    def apply(self, robot, load, name: str) -> None:
        robot.apply_load(load)

    def remove(self, robot, load, name: str) -> None:
        robot.remove_load()


class OperatorLoadHandler:
    """Asks the operator to hang / remove each load (a real rig).

    Parameters
    ----------
    prompt : callable(message) -> str, waits for the operator (default ``input``)
    out : callable(str), shows instructions (default print to stderr)

    The backend's ``apply_load``/``remove_load`` are still called (after the
    operator confirms) so that it can set the payload; the safety layer checks the
    payload rating first. An answer starting with "a" or "q" aborts the campaign.
    """

    def __init__(self, prompt: Callable[[str], str] | None = None, out: Callable[[str], None] | None = None):
        self.prompt = prompt or input
        self.out = out or (lambda s: print(s, file=sys.stderr))

    def _ask(self, msg: str) -> None:
        try:
            ans = self.prompt(msg)
        except EOFError:
            raise HardwareError("operator prompt: no answer (end of input); campaign stopped") from None
        if str(ans).strip().lower()[:1] in ("a", "q"):
            raise HardwareError("operator aborted the campaign at a load prompt")

    def apply(self, robot, load, name: str) -> None:
        self._ask(f"Hang load {name!r} ({getattr(load, 'label', '') or ''}), step away, then press Enter (a = abort): ")
        robot.apply_load(load)

    def remove(self, robot, load, name: str) -> None:
        self._ask(f"Remove load {name!r}, step away, then press Enter (a = abort): ")
        robot.remove_load()


# =================================================================== backends
@dataclasses.dataclass
class Backends:
    """The hardware (or simulated) side of a campaign.

    Attributes
    ----------
    robot : robot backend (docs/internals.md: move_joints, actual_q, is_steady, ...)
    sensors : callable(experiment index) -> dict name -> sensor backend with ``read()``
    load_handler : AutomaticLoadHandler, OperatorLoadHandler or anything with
        ``apply(robot, load, name)`` / ``remove(robot, load, name)``
    is_real : True for hardware (then nothing moves unless the campaign is armed)
    truth : (n,) true stiffness for a simulation (the ``oracle`` strategy), else None
    close : callable releasing everything
    """

    robot: object
    sensors: Callable[[int], dict]
    load_handler: object
    is_real: bool
    truth: np.ndarray | None = None
    close: Callable[[], None] = lambda: None


#: hardware kinds (``[hardware] robot = ...``) -> factory(config, home) -> Backends
_HARDWARE: dict[str, Callable] = {}


def register_hardware(kind: str, factory: Callable) -> None:
    """Register the backend factory of a ``[hardware] robot = kind`` rig.

    ``factory(config: CampaignConfig, home: np.ndarray) -> Backends``; the real-rig
    integration (``"ur"``: URRobot + a serial sensor + OperatorLoadHandler) plugs in here.
    """
    _HARDWARE[str(kind)] = factory


def _simulated_backends(config: CampaignConfig, home: np.ndarray) -> Backends:
    from .backends.sim import SimulatedRobot, SimulatedSensor

    rig, sim = config.rig, config.simulation
    if not sim or "k_true" not in sim:
        raise ConfigurationError(f"{config.source}: a simulated rig needs a [simulation] table (k_true or truth_seed)")
    k = np.asarray(sim["k_true"], dtype=np.float64)
    seed = int(sim.get("seed", 0))
    robot = SimulatedRobot(rig.robot, k, seed=seed, gravity=bool(sim.get("gravity", True)), q_noise=float(sim.get("q_noise", 0.0)), q_start=home)

    def sensors(experiment: int) -> dict:
        # one seeded noise stream per (experiment, sensor): a resumed campaign draws the same noise
        return {nm: SimulatedSensor(robot, s, seed=np.random.SeedSequence([seed, int(experiment), i, 0x5E45]))
                for i, (nm, s) in enumerate(rig.sensors.items())}

    return Backends(robot=robot, sensors=sensors, load_handler=AutomaticLoadHandler(), is_real=False, truth=k, close=robot.close)


register_hardware("sim", _simulated_backends)


def make_backends(config: CampaignConfig, home) -> Backends:
    """The backends named by the rig's ``[hardware] robot`` (see :func:`register_hardware`)."""
    from . import hardware  # noqa: F401  (registers the real-rig backends: "ur")

    kind = config.rig.hardware.get("robot", "sim")
    if kind not in _HARDWARE:
        raise ConfigurationError(
            f"{config.rig.source}: [hardware] robot = {kind!r}: no campaign backend is registered for it yet "
            f"(known: {', '.join(sorted(_HARDWARE))}; stiffbayes.campaign.register_hardware)"
        )
    return _HARDWARE[kind](config, np.asarray(home, dtype=np.float64))


# ============================================================ poses and routes
def home_pose(robot, envelope, home=None) -> np.ndarray:
    """The home pose: ``home`` if given, the UR home for a UR robot, else the safe pose
    nearest to the middle of the joint ranges (out of 4096 seeded candidates)."""
    from .design import candidate_poses
    from .safety import describe_reasons, pose_ok

    n = robot.n_joints
    if home is None and robot.name.lower().startswith("ur") and n == 6:
        home = UR_HOME
    if home is not None:
        h = np.asarray(home, dtype=np.float64).reshape(-1)
        if h.shape != (n,):
            raise ConfigurationError(f"home pose: expected {n} joint values, got {h.size}")
        ok, code = pose_ok(robot, envelope, np.repeat(h[None], _POSE_BATCH, axis=0))  # the pool's batch shape: one compilation
        if not bool(np.asarray(ok)[0]):
            raise SafetyError(f"home pose {np.round(h, 4).tolist()} rad fails the safety envelope ({', '.join(describe_reasons(int(np.asarray(code)[0])))})")
        return h
    q = candidate_poses(robot, envelope, 4096, seed=0)
    mid = 0.5 * (np.asarray(robot.lower) + np.asarray(robot.upper))
    return q[int(np.argmin(np.sum((q - mid) ** 2, axis=1)))]


def _reach_bounds(robot) -> np.ndarray:
    """R_j: a bound on the distance of any checked point from joint axis j [m]
    (the sum of the downstream placement translations and the tool offset)."""
    t = np.linalg.norm(np.asarray(robot.placements)[:, :3, 3], axis=1)
    down = np.concatenate([np.cumsum(t[::-1])[::-1][1:], [0.0]])
    return down + float(np.linalg.norm(np.asarray(robot.tool)[:3, 3]))


_PATH_SAMPLES = 192
#: batch of pose_ok calls (the batch stiffbayes.design.candidate_poses uses: shared compilation)
_POSE_BATCH = 1024


@jax.jit
def _path_ok_kernel(robot, z_min, box_lo, box_hi, reach, q_from, q_to):
    from .kinematics import joint_frames

    s = jnp.linspace(0.0, 1.0, _PATH_SAMPLES)

    def one(qt):
        dq = qt - q_from
        qs = q_from[None, :] + s[:, None] * dq[None, :]
        frames = joint_frames(robot, qs)
        tcp = (frames[:, -1] @ robot.tool)[:, :3, 3]
        pts = jnp.concatenate([frames[:, :, :3, 3], tcp[:, None, :]], axis=1)
        tight = 0.5 * jnp.sum(jnp.abs(dq) / (_PATH_SAMPLES - 1) * reach)  # excursion bound D/2
        above = jnp.all(pts[..., 2] >= z_min + tight)
        inside = jnp.all((tcp >= box_lo + tight) & (tcp <= box_hi - tight))
        return above & inside

    return jax.lax.map(one, q_to, batch_size=32)


def reachable_from(robot, envelope, q_from, q_to) -> np.ndarray:
    r"""Whether the straight moveJ path q(s) = q_from + s (q_to − q_from) stays safe, (C,) bool.

    Every joint-frame origin and the TCP stay at z ≥ table_z + clearance and the TCP
    inside the workspace box at 192 path samples, with the limits tightened by the
    excursion bound D/2 = ½ Σ_j |Δq_j| R_j / 191 (the farthest a point gets from the
    nearest sample; the argument of :mod:`stiffbayes.safety`), so an accepted path
    is safe everywhere. Batched (``lax.map``); the authoritative check of each
    commanded motion remains :func:`stiffbayes.safety.check_motion`.
    """
    q_to = np.atleast_2d(np.asarray(q_to, dtype=np.float64))
    env = envelope
    out = _path_ok_kernel(robot, float(env.table_z + env.clearance), jnp.asarray(env.box_lo), jnp.asarray(env.box_hi),
                          jnp.asarray(_reach_bounds(robot)), jnp.asarray(q_from, dtype=jnp.float64), jnp.asarray(q_to))
    return np.asarray(out)


def candidate_pool(robot, envelope, home, n: int, *, seed: int = 0, span: float = math.pi) -> np.ndarray:
    """``n`` candidate poses that pass the envelope and are reachable straight from ``home``.

    Drawn uniformly in the joint limits (less ``joint_margin``) intersected with
    [home − span, home + span], filtered by :func:`stiffbayes.safety.pose_ok` and
    :func:`reachable_from`; fixed batch shapes (one compilation).
    """
    from .safety import pose_ok

    home = np.asarray(home, dtype=np.float64)
    lo = np.maximum(np.asarray(robot.lower) + envelope.joint_margin, home - span)
    hi = np.minimum(np.asarray(robot.upper) - envelope.joint_margin, home + span)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xCA4D]))
    kept, total, tried, batch = [], 0, 0, _POSE_BATCH
    while total < n:
        if tried > 200 * max(n, 1000):
            raise SafetyError(f"candidate_pool: only {total} of {tried} random poses are safe and reachable from home; widen the envelope")
        q = rng.uniform(lo, hi, size=(batch, robot.n_joints))
        ok = np.asarray(pose_ok(robot, envelope, q)[0])
        q = q[ok]
        if q.shape[0]:
            pad = np.concatenate([q, np.repeat(q[-1:], batch - q.shape[0], axis=0)])
            q = q[reachable_from(robot, envelope, home, pad)[: q.shape[0]]]
        kept.append(q)
        total += q.shape[0]
        tried += batch
    return np.concatenate(kept)[:n]


def nearest_equivalent(robot, q, ref, margin: float = 0.0) -> np.ndarray:
    """``q`` with each joint shifted by a multiple of 2π to lie closest to ``ref`` while
    inside the joint limits (less ``margin``): the same pose of a revolute arm (fk and
    Jacobian are 2π-periodic in every joint), usually a shorter, safer motion."""
    q, ref = np.asarray(q, dtype=np.float64), np.asarray(ref, dtype=np.float64)
    lo, hi = np.asarray(robot.lower) + margin, np.asarray(robot.upper) - margin
    shifted = q + 2 * np.pi * np.round((ref - q) / (2 * np.pi))
    for turn in (0.0, 2 * np.pi, -2 * np.pi):  # the closest shift that stays inside the limits
        cand = shifted + turn
        shifted = np.where((shifted < lo) | (shifted > hi), np.where((cand >= lo) & (cand <= hi), cand, shifted), shifted)
    return np.where((shifted >= lo) & (shifted <= hi), shifted, q)


def _route_candidates(q_now, target, home) -> list:
    """Waypoint sequences tried in order: direct, via home, via home and a base rotation
    at the home posture, via the target with its upper arm raised to the home posture."""
    n = target.size
    m1 = home.copy()
    m1[0] = target[0]  # the base turned to the target at the home posture
    m2 = target.copy()
    m2[1 : max(2, n // 2)] = home[1 : max(2, n // 2)]  # the target with shoulder/elbow at home
    return [[target], [home, target], [home, m1, target], [home, m2, target], [home, m1, m2, target]]


def plan_route(robot, envelope, q_now, q_target, home, *, speed: float, acc: float, payload_kg: float) -> list:
    """Waypoints to reach ``q_target`` whose every moveJ passes
    :func:`stiffbayes.safety.check_motion` (the first of :func:`_route_candidates` that
    does: direct, else through home and simple intermediate poses); SafetyError with
    the direct route's reason if none passes."""
    from .safety import check_motion

    q_now = np.asarray(q_now, dtype=np.float64)
    target = np.asarray(q_target, dtype=np.float64)
    home = np.asarray(home, dtype=np.float64)
    first_error = None
    for route in _route_candidates(q_now, target, home):
        try:
            start = q_now
            for q in route:
                if not np.allclose(start, q, rtol=0, atol=1e-12):
                    check_motion(robot, envelope, start, q, speed, acc, payload_kg)
                start = q
        except SafetyError as err:
            first_error = first_error or err
            if getattr(err, "check", None) in _FATAL_CHECKS:
                raise
            continue
        return [np.asarray(q) for q in route if not np.allclose(q, q_now, rtol=0, atol=1e-12)] or [target]
    raise first_error


# ============================================================ stopping quantity
def relative_halfwidths(log_k_draws, prob: float = 0.95) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    r"""(h, median, lo, hi) per joint from log-k draws: h = (k_hi − k_lo) / (2 k_med).

    The equal-tailed interval at ``prob`` of k = exp(θ), as
    :meth:`stiffbayes.posterior.Posterior.summary` computes it.
    """
    k = np.exp(np.asarray(log_k_draws, dtype=np.float64))
    lo, med, hi = np.quantile(k, [(1 - prob) / 2, 0.5, (1 + prob) / 2], axis=0)
    return (hi - lo) / (2 * med), med, lo, hi


def target_reached(halfwidths, identifiable, target: float) -> bool:
    """Every identifiable joint's relative half-width ≤ target."""
    h = np.asarray(halfwidths)
    idx = np.asarray(identifiable, dtype=int)
    return bool(idx.size == 0 or np.all(h[idx] <= target))


# ==================================================================== results
@dataclasses.dataclass(frozen=True, eq=False)
class CampaignResult:
    """What a campaign returns (immutable).

    Attributes
    ----------
    posterior : stiffbayes.posterior.Posterior, the final fit
    n_experiments : number of measured experiments
    history_n : (T,) measured experiments at each update
    history : (T, n) relative half-widths of every joint at each update
    stopped_reason : "target" (rule met), "max_experiments" (budget spent)
    reached_target : whether the final posterior meets the rule
    identifiable : joints (0-based) the rule applies to
    unexcitable : joints the rig cannot excite (reported, prior only)
    store_path : the campaign store
    strategy, criterion, target : as run
    n_refused : experiments the safety layer refused
    wall_s : wall time of this call [s]
    """

    posterior: object
    n_experiments: int
    history_n: np.ndarray
    history: np.ndarray
    stopped_reason: str
    reached_target: bool
    identifiable: tuple
    unexcitable: tuple
    store_path: Path
    strategy: str
    criterion: str
    target: float
    n_refused: int = 0
    wall_s: float = 0.0

    def __post_init__(self):
        for name in ("history_n", "history"):
            a = np.array(getattr(self, name))
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    def summary(self, prob: float = 0.95):
        """The final posterior's per-joint summary (a DataFrame)."""
        return self.posterior.summary(prob, warn=False)

    def experiments_to_target(self) -> int | None:
        """The first experiment count at which the rule held (None if never)."""
        idx = np.asarray(self.identifiable, dtype=int)
        for n_e, h in zip(self.history_n, self.history):
            if idx.size == 0 or np.all(h[idx] <= self.target):
                return int(n_e)
        return None


@dataclasses.dataclass(frozen=True)
class PlannedExperiment:
    """A proposed experiment: pose, load, and how it was chosen."""

    q: np.ndarray
    load_index: int
    criterion: str
    score: float | None
    why: str
    slot: int | None = None  # position in a fixed plan (offline / thesis)
    pool_index: int | None = None  # candidate of the pool it came from (adaptive, random)


# =================================================================== proposers
class _Proposer:
    """Chooses the next experiment for a strategy (holds the fixed plan or pool)."""

    def __init__(self, config: CampaignConfig, home, truth, prior):
        from .design import offline_design
        from .protocols import thesis_design

        self.config, self.rig, self.s = config, config.rig, config.settings
        self.truth = None if truth is None else np.log(np.asarray(truth, dtype=np.float64))
        if self.s.strategy == "oracle" and self.truth is None:
            raise ConfigurationError("strategy 'oracle' needs the true stiffness: only a simulated rig has one")
        rig, s = self.rig, self.s
        self.pool = None
        self.plan = None
        if s.strategy in ("adaptive", "random", "oracle"):
            self.pool = candidate_pool(rig.robot, rig.envelope, home, s.n_candidates, seed=s.seed)
        elif s.strategy == "offline":
            d = offline_design(rig.robot, rig, s.max_experiments, prior, n_candidates=s.n_candidates, seed=s.seed)
            m = rig.envelope.joint_margin
            self.plan = [(nearest_equivalent(rig.robot, d.q[i], home, m), int(d.load_indices[i]), f"D-optimal at the prior mean, point {i + 1} of {len(d.q)}")
                         for i in range(len(d.q))]
        else:  # thesis
            t = thesis_design(rig.robot, s.max_experiments, seed=s.seed)
            li = _closest_load(rig, t.load)
            m = rig.envelope.joint_margin
            self.plan = [(nearest_equivalent(rig.robot, t.q[i], home, m), li,
                          f"thesis protocol (seed 000 §5.2), zone {t.zone_name[i] or 'outside'}, load {rig.load_names[li]!r}")
                         for i in range(len(t.q))]

    def propose(self, step: int, draws: np.ndarray, slot: int, excluded: set) -> PlannedExperiment | None:
        from .design import next_experiment

        s, rig = self.s, self.rig
        if self.plan is not None:
            if slot >= len(self.plan):
                return None
            q, li, why = self.plan[slot]
            return PlannedExperiment(np.asarray(q), li, s.strategy, None, why, slot)
        rng = np.random.default_rng(np.random.SeedSequence([s.seed, step, 0xD1CE]))
        if s.strategy == "random":
            keep = np.array([i for i in range(len(self.pool)) if i not in excluded])
            if keep.size == 0:
                return None
            i = int(keep[rng.integers(keep.size)])
            return PlannedExperiment(self.pool[i], int(rng.integers(rig.n_loads)), "random", None,
                                     "uniformly random candidate pose and load case", pool_index=i)
        if s.strategy == "oracle":
            draws = draws - draws.mean(axis=0) + self.truth
        pool = self.pool
        if excluded:  # keep the shape (one compilation): replace refused candidates
            keep = np.array([i for i in range(len(pool)) if i not in excluded])
            if keep.size == 0:
                return None
            pool = pool[np.resize(keep, len(pool))]
        prop = next_experiment(draws, rig, criterion=s.criterion, n_draws=s.n_draws, seed=s.seed * 100003 + step,
                               refine=s.refine and not excluded, candidates=pool)
        tag = s.criterion if s.strategy == "adaptive" else f"oracle-{s.criterion}"
        near = int(np.argmin(np.sum((self.pool - prop.q) ** 2, axis=1)))  # the candidate it came from (or was refined from)
        return PlannedExperiment(np.asarray(prop.q), int(prop.load_index), tag, float(prop.score), prop.why, pool_index=near)


def _closest_load(rig, load) -> int:
    """Index of the rig load closest to ``load`` (same kind; mass and offset)."""
    from .loads import HangingMass

    best, best_d = 0, math.inf
    for i, l in enumerate(rig.loads):
        if type(l) is not type(load):
            continue
        d = abs(float(l.mass) - float(load.mass)) if isinstance(l, HangingMass) else 0.0
        d += float(np.linalg.norm(np.asarray(l.offset_tool) - np.asarray(load.offset_tool)))
        if d < best_d:
            best, best_d = i, d
    return best


# ====================================================================== loop
class _Fitter:
    """Laplace updates of the posterior from the store's measured experiments."""

    def __init__(self, rig, prior, settings):
        from .data import Meta

        self.rig, self.prior, self.s = rig, prior, settings
        self.meta = Meta(robot=rig.robot, robot_ref=rig.robot_ref, sensors=dict(rig.sensors), loads={}, source=None)
        self.state = None

    def _dataset(self, frame):
        from .data import Dataset

        return Dataset(frame=frame.reset_index(drop=True), meta=self.meta)

    def update(self, frame_new, step: int):
        """Add the rows of new experiments; returns (log-k draws, identified mask)."""
        from .inference import laplace_start, laplace_update

        if len(frame_new) == 0 and self.state is None:
            return self.prior_draws(step), np.zeros(self.rig.robot.n_joints, bool)
        ds = self._dataset(frame_new)
        seed = self.s.seed * 7919 + step
        if self.state is None:
            self.state = laplace_start(ds, prior=self.prior, num_draws=self.s.laplace_draws, seed=seed)
        else:
            self.state = laplace_update(self.state, ds, seed=seed)
        return self.state.log_k_draws(), np.asarray(self.state.design.identified)

    def prior_draws(self, step: int) -> np.ndarray:
        rng = np.random.default_rng(np.random.SeedSequence([self.s.seed, step, 0x9A1]))
        mu, sd = np.asarray(self.prior.log_k_mean), np.asarray(self.prior.log_k_sd)
        return rng.normal(mu, sd, (self.s.laplace_draws, mu.size))

    def final(self, frame, method: str):
        from .inference import fit

        s = self.s
        if method == "laplace" and self.state is not None:
            return self.state.posterior()
        return fit(self._dataset(frame), method=method, prior=self.prior, num_chains=s.final_chains, num_samples=s.final_samples,
                   num_warmup=s.final_warmup, seed=s.seed, progress=False)


def _fmt_widths(h) -> str:
    return " ".join(f"{100 * v:.0f}%" if v < 10 else ">999%" for v in h)


def _settle(robot, settings) -> None:
    """Wait until the robot reports steady (``settle_timeout_s`` at most), then ``dwell_s``."""
    t0 = time.monotonic()
    while not robot.is_steady():
        if time.monotonic() - t0 > settings.settle_timeout_s:
            raise HardwareError(f"robot not steady after {settings.settle_timeout_s:g} s; campaign stopped")
        time.sleep(0.05)
    if settings.dwell_s > 0:
        time.sleep(settings.dwell_s)


def _summary_dict(h, med, lo, hi, identified) -> dict:
    return {"joint": list(range(1, len(h) + 1)), "median": med, "ci_low": lo, "ci_high": hi, "rel_halfwidth": h, "identified": identified}


def _measure(store, safe, backends: Backends, rig, settings, home, idx: int, plan: PlannedExperiment) -> tuple[np.ndarray, np.ndarray]:
    """Move, read unloaded, load, read loaded, unload; every reading committed at once."""
    from .loads import wrench_base

    load, name = rig.loads[plan.load_index], rig.load_names[plan.load_index]
    for q in plan_route(rig.robot, rig.envelope, safe.actual_q(), plan.q, home, speed=safe.speed, acc=safe.acc,
                        payload_kg=safe.payload_kg):
        safe.move_joints(q)
        _settle(safe, settings)
    q_act = np.asarray(safe.actual_q(), dtype=np.float64)
    sensors = backends.sensors(idx)
    unloaded = {nm: np.asarray(b.read(), dtype=np.float64) for nm, b in sensors.items()}
    backends.load_handler.apply(safe, load, name)
    try:
        _settle(safe, settings)
        loaded = {nm: np.asarray(b.read(), dtype=np.float64) for nm, b in sensors.items()}
    finally:
        backends.load_handler.remove(safe, load, name)
    from .sensors import differential

    for nm in sensors:
        sensor = rig.sensors[nm]
        d = np.asarray(differential(sensor, unloaded[nm], loaded[nm]), dtype=np.float64)
        # stored as (unloaded = 0, loaded = differential) only where the absolute readings
        # do not difference linearly (pose tracker rotations); else as read
        if np.allclose(loaded[nm] - unloaded[nm], d, rtol=0, atol=1e-15):
            store.record_reading(idx, nm, unloaded[nm], loaded[nm], sigma=sensor.sigma)
        else:
            store.record_reading(idx, nm, np.zeros_like(d), d, sigma=sensor.sigma)
    return q_act, np.asarray(wrench_base(rig.robot, load, q_act), dtype=np.float64)


class _Session:
    """One run (or resumed run) of a campaign over its store."""

    def __init__(self, config: CampaignConfig, store, *, backends=None, armed=False, progress=True, out=None):
        from .design import unexcitable_joints
        from .priors import default_prior
        from .safety import SafeRobot

        self.config, self.store = config, store
        self.rig, self.s = config.rig, config.settings
        self.prior = config.prior if config.prior is not None else default_prior(self.rig.robot)
        self.home = home_pose(self.rig.robot, self.rig.envelope, self.s.home)
        self.backends = backends if backends is not None else make_backends(config, self.home)
        self.unexcitable = tuple(int(j) for j in unexcitable_joints(self.rig))
        self.identifiable = tuple(j for j in range(self.rig.robot.n_joints) if j not in self.unexcitable)
        self.safe = SafeRobot(self.backends.robot, self.rig.robot, self.rig.envelope, armed=armed, is_real=self.backends.is_real,
                              on_refusal=lambda reason: None)
        self.progress, self.out = progress, out

    def run(self) -> CampaignResult:
        t0 = time.perf_counter()
        store, s, rig = self.store, self.s, self.rig
        fitter = _Fitter(rig, self.prior, s)
        proposer = _Proposer(self.config, self.home, self.backends.truth, self.prior)
        frame, _ = store.readings_table()
        exps = store.experiments()
        measured = [int(i) for i in exps.loc[exps.status == "measured", "experiment"]]
        slots = [int(c.split("#")[1]) for c in exps.loc[exps.status.isin(["measured", "refused"]), "criterion"].dropna() if "#" in str(c)]
        next_slot = max(slots) + 1 if slots else 0
        hist_n, hist = self._history()
        draws, identified = fitter.update(frame, len(measured))
        n_done = len(measured)
        if n_done:
            h, *_ = relative_halfwidths(draws, s.prob)
            if not hist_n or hist_n[-1] != n_done:
                hist_n.append(n_done), hist.append(h)
        redo = [self._redo_row(r) for r in exps.loc[exps.status == "planned"].itertuples()]
        excluded: set = set()
        n_refused = int((exps.status == "refused").sum())
        from tqdm import tqdm

        bar = tqdm(total=s.max_experiments, initial=n_done, desc=f"campaign ({s.strategy})", unit="exp", file=sys.stderr,
                   disable=not self.progress, dynamic_ncols=True)
        reason, final, margin, refused_in_a_row = None, None, 1.0, 0
        try:
            while True:
                h, *_ = relative_halfwidths(draws, s.prob)
                bar.set_postfix_str("±" + _fmt_widths(h))
                if n_done and target_reached(h * margin, self.identifiable, s.target):
                    reason = "target"
                elif n_done >= s.max_experiments:
                    reason = "max_experiments"
                if reason is not None:
                    final = fitter.final(store.readings_table()[0], s.final_method)
                    hf = final.summary(s.prob, warn=False)["rel_halfwidth"].to_numpy()
                    if reason == "target" and not target_reached(hf, self.identifiable, s.target) and n_done < s.max_experiments:
                        # the final fit is wider than the Laplace updates: measure on until the
                        # Laplace widths, scaled by the observed ratio, meet the target
                        idx = np.asarray(self.identifiable, dtype=int)
                        margin = max(margin * 1.01, float(np.max(hf[idx] / np.maximum(h[idx], 1e-300))))
                        self._say(f"final {final.method} fit misses the target (±{100 * float(np.max(hf[idx])):.1f}%); measuring on")
                        reason, final = None, None
                    else:
                        break
                if redo:
                    plan = redo.pop(0)
                else:
                    plan = proposer.propose(n_done, draws, next_slot, excluded)
                    if plan is None:
                        reason = "plan_exhausted"
                        final = fitter.final(store.readings_table()[0], s.final_method)
                        break
                idx = self._plan_in_store(plan)
                try:
                    q_act, wrench = _measure(store, self.safe, self.backends, rig, s, self.home, idx, plan)
                except SafetyError as err:
                    store.log_refusal(plan.q, str(err), experiment=idx, load=rig.loads[plan.load_index])
                    n_refused += 1
                    refused_in_a_row += 1
                    if getattr(err, "check", None) in _FATAL_CHECKS or refused_in_a_row >= _MAX_REFUSALS_IN_A_ROW:
                        raise SafetyError(f"campaign stopped after {refused_in_a_row} refused experiment(s) in a row; last: {err}") from None
                    if plan.slot is not None:
                        next_slot = plan.slot + 1
                    elif plan.pool_index is not None:
                        excluded.add(plan.pool_index)
                    self._say(f"experiment {idx} refused by the safety layer: {err}")
                    continue
                store.mark_experiment(idx, "measured", reason=plan.why, q=q_act, wrench=wrench)
                refused_in_a_row = 0
                if plan.slot is not None:
                    next_slot = plan.slot + 1
                n_done += 1
                new = store.readings_table()[0]
                draws, identified = fitter.update(new[new.experiment == idx], n_done)
                h, med, lo, hi = relative_halfwidths(draws, s.prob)
                store.record_fit(n_done, "laplace", _summary_dict(h, med, lo, hi, identified), n_experiments=n_done)
                hist_n.append(n_done), hist.append(h)
                bar.update(1)
        except BaseException:
            bar.close()
            raise
        bar.close()
        hf = final.summary(s.prob, warn=False)["rel_halfwidth"].to_numpy()
        reached = target_reached(hf, self.identifiable, s.target)
        blob = _netcdf_bytes(final)
        fs = final.summary(s.prob, warn=False)
        store.record_fit(n_done, final.method, {c: fs[c].tolist() for c in fs.columns}, posterior=blob, n_experiments=n_done)
        store.set_status("finished")
        return CampaignResult(
            posterior=final, n_experiments=n_done, history_n=np.asarray(hist_n, dtype=int),
            history=np.asarray(hist, dtype=np.float64).reshape(len(hist), rig.robot.n_joints), stopped_reason=reason,
            reached_target=reached, identifiable=self.identifiable, unexcitable=self.unexcitable, store_path=store.path,
            strategy=s.strategy, criterion=s.criterion, target=s.target, n_refused=n_refused, wall_s=time.perf_counter() - t0,
        )

    def _say(self, msg: str) -> None:
        if self.out is not None:
            self.out(msg)

    def _history(self) -> tuple[list, list]:
        hn, hh = [], []
        for f in self.store.fits():
            if f["method"] != "laplace" or "rel_halfwidth" not in f["summary"]:
                continue
            hn.append(int(f["n_experiments"])), hh.append(np.asarray(f["summary"]["rel_halfwidth"], dtype=np.float64))
        return hn, hh

    def _redo_row(self, r) -> PlannedExperiment:
        """An interrupted experiment: mark it failed, plan it again (same pose and load)."""
        crit = str(r.criterion) if r.criterion is not None else ""
        slot = int(crit.split("#")[1]) if "#" in crit else None
        li = int(r.load_index) if r.load_index is not None and not (isinstance(r.load_index, float) and math.isnan(r.load_index)) else 0
        why = str(r.reason) if isinstance(r.reason, str) and r.reason else "as planned"
        self.store.mark_experiment(int(r.experiment), "failed", reason="interrupted before all its readings were stored; redone")
        return PlannedExperiment(np.asarray(r.q, dtype=np.float64), li, crit.split("#")[0] or self.s.strategy,
                                 None if r.score is None or (isinstance(r.score, float) and math.isnan(r.score)) else float(r.score),
                                 f"{why} (redo of interrupted experiment {int(r.experiment)})", slot)

    def _plan_in_store(self, plan: PlannedExperiment) -> int:
        crit = plan.criterion if plan.slot is None else f"{plan.criterion}#{plan.slot}"
        idx = self.store.add_experiment(plan.q, self.rig.loads[plan.load_index], load_index=plan.load_index, criterion=crit, score=plan.score)
        self.store.mark_experiment(idx, "planned", reason=plan.why)  # why it was chosen, kept for a redo
        return idx


def _netcdf_bytes(posterior) -> bytes:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "posterior.nc"
        posterior.to_netcdf(p)
        return p.read_bytes()


def as_campaign_config(config_or_rig) -> CampaignConfig:
    """A CampaignConfig from a config, a Rig, a dict, or a campaign / rig TOML path.

    A TOML file with a ``rig`` key is a campaign file; otherwise it is read as a rig
    file with default campaign settings.
    """
    from .rig import Rig, load_rig

    if isinstance(config_or_rig, CampaignConfig):
        return config_or_rig
    if isinstance(config_or_rig, Rig):
        return CampaignConfig(rig=config_or_rig, simulation=simulation_from_dict({}, config_or_rig.robot, "simulation"), source=config_or_rig.source)
    if isinstance(config_or_rig, dict):
        return campaign_config_from_dict(config_or_rig)
    if isinstance(config_or_rig, (str, Path)):
        p = Path(config_or_rig)
        if not p.is_file():
            raise ConfigurationError(f"{p}: file not found")
        try:
            is_campaign = "rig" in tomllib.loads(p.read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            is_campaign = True  # let the campaign loader name the problem
        if is_campaign:
            return load_campaign_config(p)
        rig = load_rig(p)
        return CampaignConfig(rig=rig, simulation=simulation_from_dict({}, rig.robot, "simulation"), source=str(p))
    raise ConfigurationError(f"argument 'config_or_rig': expected a CampaignConfig, Rig, dict or TOML path, got {type(config_or_rig).__name__}")


def _store_config(config: CampaignConfig) -> dict:
    from .priors import prior_to_dict

    return {
        "campaign": config.settings.to_dict(),
        "prior": None if config.prior is None else prior_to_dict(config.prior),
        "simulation": dict(config.simulation),
        "source": str(config.source),
    }


def run_campaign(
    config_or_rig,
    store_path=None,
    *,
    strategy: str | None = None,
    criterion: str | None = None,
    target: float | None = None,
    max_experiments: int | None = None,
    seed: int | None = None,
    simulation: dict | None = None,
    prior=None,
    backends: Backends | None = None,
    armed: bool = False,
    progress: bool = True,
    out: Callable[[str], None] | None = None,
    **settings,
) -> CampaignResult:
    """Run a new campaign into a store (module docstring).

    Parameters
    ----------
    config_or_rig : CampaignConfig, Rig, campaign-config dict, or a campaign / rig TOML path
    store_path : the store file (default: the config's ``store``); it must not
        already hold a campaign (use :func:`resume_campaign`)
    strategy, criterion, target, max_experiments, seed, **settings : override the
        config's :class:`CampaignSettings`
    simulation : dict overriding the config's ``[simulation]`` table (``k_true``, ``seed`` ...)
    prior : stiffbayes.priors.Prior overriding the config's
    backends : Backends to use instead of the ones the rig's ``[hardware]`` names
    armed : a real robot moves only when True
    progress : show the tqdm progress bar (current interval half-widths)

    Returns
    -------
    CampaignResult
    """
    from .store import CampaignStore, StoreError

    config = as_campaign_config(config_or_rig)
    cs = config.settings.replace(strategy=strategy, criterion=criterion, target=target, max_experiments=max_experiments, seed=seed, **settings)
    sim = config.simulation if simulation is None else simulation_from_dict(simulation, config.rig.robot, "argument 'simulation'")
    config = dataclasses.replace(config, settings=cs, simulation=sim, prior=prior if prior is not None else config.prior)
    path = store_path if store_path is not None else config.store
    if path is None:
        raise ConfigurationError("run_campaign: no store path (argument 'store_path' or the config's 'store')")
    with CampaignStore(path) as store, store.session():
        if store.has_campaign():
            raise StoreError(f"{path}: the store already holds a campaign; resume it (stiffbayes campaign resume {path}) or choose another store")
        store.create_campaign(config.rig.robot_ref, dict(config.rig.sensors), config=_store_config(config), rig=config.rig.to_dict(),
                              n_joints=config.rig.robot.n_joints)
        return _run_session(config, store, backends=backends, armed=armed, progress=progress, out=out)


def _run_session(config, store, **kw) -> CampaignResult:
    session = _Session(config, store, **kw)
    try:
        return session.run()
    except StiffbayesError:
        store.set_status("stopped")
        raise
    finally:
        try:
            session.backends.close()
        except Exception:  # noqa: BLE001 - closing must not hide the original error
            pass


def config_from_store(store) -> CampaignConfig:
    """The :class:`CampaignConfig` a store was created with."""
    from .priors import prior_from_dict
    from .rig import rig_from_dict

    camp = store.campaign()
    cfg = camp["config"]
    rig = rig_from_dict(camp["rig"], where=f"{store.path}: campaign rig")
    return CampaignConfig(rig=rig, settings=CampaignSettings.from_dict(cfg["campaign"], where=f"{store.path}: campaign settings"),
                          prior=None if cfg.get("prior") is None else prior_from_dict(cfg["prior"]), simulation=cfg.get("simulation") or {},
                          store=Path(store.path), source=str(store.path))


def resume_campaign(store_path, *, backends: Backends | None = None, armed: bool = False, progress: bool = True,
                    out: Callable[[str], None] | None = None, max_experiments: int | None = None) -> CampaignResult:
    """Resume (or finish) the campaign of a store: refit from every measured experiment,
    redo the interrupted ones, go on until the stopping rule (module docstring).

    ``max_experiments`` may raise the stored budget.
    """
    from .store import CampaignStore, StoreError

    p = Path(store_path)
    if not p.is_file():
        raise StoreError(f"{p}: store file not found")
    with CampaignStore(p, create=False) as store, store.session():
        config = config_from_store(store)
        if max_experiments is not None:
            config = dataclasses.replace(config, settings=config.settings.replace(max_experiments=max_experiments))
        store.set_status("running")
        return _run_session(config, store, backends=backends, armed=armed, progress=progress, out=out)


def dry_run(config_or_rig, *, n: int | None = None, strategy: str | None = None, out: Callable[[str], None] = print) -> list[PlannedExperiment]:
    """Print the planned motions without moving anything (no backend, no store).

    The fixed plans (``offline``, ``thesis``) are printed in full (or their first
    ``n``); ``random`` its first ``n`` (default 5) draws; ``adaptive`` only the first
    proposal (the later ones depend on the measurements). Each line gives the
    route from the home pose (direct or via home), the load and the safety verdict.
    """
    from .priors import default_prior

    config = as_campaign_config(config_or_rig)
    if strategy is not None:
        config = dataclasses.replace(config, settings=config.settings.replace(strategy=strategy))
    rig, s = config.rig, config.settings
    prior = config.prior if config.prior is not None else default_prior(rig.robot)
    home = home_pose(rig.robot, rig.envelope, s.home)
    truth = np.asarray(config.simulation["k_true"]) if s.strategy == "oracle" and config.simulation else None
    proposer = _Proposer(config, home, truth, prior)
    fitter = _Fitter(rig, prior, s)
    count = {"adaptive": 1, "oracle": 1, "random": n or 5}.get(s.strategy, n or s.max_experiments)
    plans, q_now = [], home
    speed, acc = float(rig.envelope.speed_cap), float(rig.envelope.acc_cap)
    out(f"dry run: {s.strategy} campaign on rig {rig.name!r} ({rig.robot.name}); home q = {np.round(home, 4).tolist()} rad; nothing moves")
    for i in range(count):
        plan = proposer.propose(i, fitter.prior_draws(i), i, set())
        if plan is None:
            break
        plans.append(plan)
        try:
            route = plan_route(rig.robot, rig.envelope, q_now, plan.q, home, speed=speed, acc=acc, payload_kg=0.0)
            verdict = "direct" if len(route) == 1 else "via home"
            q_now = plan.q
        except SafetyError as err:
            verdict = f"REFUSED: {err}"
        out(f"  experiment {i}: moveJ to q = {np.round(plan.q, 4).tolist()} rad ({verdict}); load {rig.load_names[plan.load_index]!r}; {plan.why}")
    if s.strategy in ("adaptive", "oracle"):
        out("  (later adaptive experiments depend on the measurements and are chosen while the campaign runs)")
    return plans

"""Campaign configuration: the settings, the campaign TOML, the simulated truth, the demo.

A campaign is a :class:`CampaignConfig`: a rig (:mod:`stiffbayes.campaign.rig`), the
:class:`CampaignSettings` of its ``[campaign]`` table, an optional ``[prior]``, the
``[simulation]`` table of a simulated rig (its hidden truth) and the store path.
:func:`as_campaign_config` accepts any of the forms a user has at hand (a config, a
Rig, a dict, a campaign or rig TOML); :func:`config_from_store` rebuilds the config a
store was created with. :mod:`stiffbayes.campaign.loop` runs it and re-exports these names.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np

from stiffbayes._io import read_toml
from stiffbayes.errors import ConfigurationError

__all__ = [
    "STRATEGIES",
    "TRUTH_LOG_SD",
    "CampaignSettings",
    "CampaignConfig",
    "campaign_config_from_dict",
    "load_campaign_config",
    "as_campaign_config",
    "config_from_store",
    "draw_true_stiffness",
    "simulation_from_dict",
    "demo_config",
    "DEMO_RIG",
    "DEMO_DESCRIPTION",
]

STRATEGIES = ("adaptive", "random", "offline", "thesis", "oracle", "plan", "batched")
_FINAL_METHODS = ("nuts", "laplace", "emcee")
#: log-sd of the simulated truth around the robot's nominal stiffness (default)
TRUTH_LOG_SD = 0.5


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
    model : the model the updates and the final fit use, "vjm" | "hd" | "links"
        (:mod:`stiffbayes.inference.models`); nuisance : its nuisance terms
        ("loads", "drift", "fixture")
    batch_size : poses per load batch of the ``batched`` strategy (the load hung once;
        :mod:`stiffbayes.campaign.batch_plan`; 1 = time-aware per experiment)
    batch_rule : how ``batched`` fills a batch: "plan" (the optimal approximate design's
        experiments per second) or "greedy" (the criterion per second, conditioned on the
        batch's earlier poses); :func:`stiffbayes.design.batches.propose_batch`
    bracket : read unloaded–loaded–unloaded; the value is loaded − the mean of the two
        unloaded readings, so a baseline drifting linearly in time cancels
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
    model: str = "vjm"
    nuisance: tuple = ()
    bracket: bool = False
    batch_size: int = 8
    batch_rule: str = "plan"

    def __post_init__(self):
        where = "campaign settings"
        from stiffbayes.inference.models import check_model

        try:
            model, nuisance = check_model(self.model, self.nuisance)
        except ConfigurationError as exc:
            raise ConfigurationError(f"{where}: {str(exc).replace('argument ', '', 1)}") from None
        object.__setattr__(self, "nuisance", nuisance)
        if not isinstance(self.bracket, bool):
            raise ConfigurationError(f"{where}: 'bracket' must be true or false, got {self.bracket!r}")
        if self.batch_rule not in ("plan", "greedy"):
            raise ConfigurationError(f"{where}: 'batch_rule' must be 'plan' or 'greedy', got {self.batch_rule!r}")
        if self.strategy not in STRATEGIES:
            raise ConfigurationError(f"{where}: 'strategy' must be one of {', '.join(STRATEGIES)}, got {self.strategy!r}")
        from stiffbayes.design.proposals import CRITERIA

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
                         ("final_chains", 1), ("final_samples", 10), ("final_warmup", 0), ("batch_size", 1)):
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
    rig : stiffbayes.campaign.rig.Rig
    settings : CampaignSettings
    prior : stiffbayes.inference.priors.Prior or None (None: the robot's default prior)
    simulation : dict — for a simulated rig: ``k_true`` (n,) [Nm/rad] (hidden from the
        estimator), ``seed`` (noise), ``gravity`` (bool), ``q_noise`` [rad], and
        ``effects`` (the non-ideal effects, :func:`simulation_from_dict`) when any
    store : Path, a database URL (str, a fleet store) or None — the store named by the config file
    source : the config file (or "")
    allowed_drivers : raw ``module:callable`` drivers the command line allowed for this
        session (``--allow-driver``); recorded in a new store, never read back from one
    """

    rig: object
    settings: CampaignSettings = dataclasses.field(default_factory=CampaignSettings)
    prior: object = None
    simulation: dict = dataclasses.field(default_factory=dict)
    store: Path | str | None = None
    source: str = ""
    allowed_drivers: tuple = ()


_CONFIG_KEYS = {"rig", "store", "campaign", "prior", "simulation"}
_SIM_KEYS = {"k_true", "truth_seed", "truth_log_sd", "seed", "gravity", "q_noise", "realistic", "effects", "force_meter"}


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
    :func:`draw_true_stiffness` from ``truth_seed``/``truth_log_sd``), ``seed``, ``gravity``, ``q_noise``,
    and the simulator's non-ideal effects.

    Effects (each off unless named; :mod:`stiffbayes.hardware.sim_effects` for their
    meaning, units and the realistic magnitudes): ``realistic = true`` switches on the
    documented realistic set, and the effect keys set or override single effects::

        [simulation]
        truth_seed = 3
        realistic = true                  # optional: every effect at its realistic size
        load_error_sd = 0.01              # true force = nominal x (1 + eps) per application
        pull_bias = -0.03                 # mean eps of force pulls (pulley friction)
        drift_per_s = 1e-3                # baseline drift rate sd [sensor sigma / s]
        outlier_rate = 0.01               # probability of a gross error per reading
        outlier_sd = 20.0                 # its sd [sensor sigma]
        [simulation.harmonic_drive]       # or harmonic_drive = true (around k_true)
        k1 = [...]; k2 = [...]; k3 = [...]   # Nm/rad, k1 <= k2 <= k3
        t1 = [...]; t2 = [...]               # Nm, 0 < t1 < t2
        [simulation.hysteresis]           # or hysteresis = true
        band = [...]                      # rad, full lost-motion band per joint
        torque = [...]                    # Nm swing over which it is crossed
        [[simulation.links]]              # or links = true (assumed UR5 tubes)
        joint = 2                         # the link joint 2 carries
        outer_d = 0.09; inner_d = 0.082; length = 0.425; e = 70e9; nu = 0.33
        [simulation.fixture]              # tolerances of the hand-measured geometry
        offset_sd = 0.002                 # m, every sensor's tool offset
        anchor_sd = 0.003                 # m, wire anchors
        load_offset_sd = 0.002            # m, where each load hangs (cantilever)
        [simulation.fixture.tracker]      # one sensor (by its rig name) on its own
        offset_sd = 0.0005

    The result keeps the effects, normalised (shorthands resolved), under ``effects``
    (absent when there are none: the ideal simulator, unchanged).
    """
    from stiffbayes.hardware.sim_effects import EFFECT_KEYS, effects_from_dict, merge_effects, realistic_effects

    if not isinstance(d, dict):
        raise ConfigurationError(f"{where}: expected a table, got {type(d).__name__}")
    known = _SIM_KEYS | set(EFFECT_KEYS)
    unknown = sorted(set(d) - known)
    if unknown:
        raise ConfigurationError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")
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
    realistic = d.get("realistic", False)
    if not isinstance(realistic, bool):
        raise ConfigurationError(f"{where}: key 'realistic' must be true or false, got {realistic!r}")
    effects = dict(realistic_effects(robot, k)) if realistic else {}
    if "effects" in d:  # a stored, already normalised table
        effects = merge_effects(effects, effects_from_dict(d["effects"], robot, k, f"{where} effects"))
    effects = merge_effects(effects, effects_from_dict({key: v for key, v in d.items() if key in EFFECT_KEYS}, robot, k, where))
    if effects:
        out["effects"] = effects
    if "force_meter" in d:  # the simulated rig's F/T meter (stiffbayes.campaign.measured_load)
        from stiffbayes.campaign.measured_load import sim_force_meter_table

        out["force_meter"] = sim_force_meter_table(d["force_meter"], where)
    return out


def campaign_config_from_dict(doc: dict, *, where: str = "campaign", base_dir=None) -> CampaignConfig:
    """Build a :class:`CampaignConfig` from a parsed campaign document.

    Keys: ``rig`` (a rig TOML path relative to ``base_dir``, or an inline rig table,
    :func:`stiffbayes.campaign.rig.rig_from_dict`), ``store`` (path), ``[campaign]``
    (:class:`CampaignSettings`), ``[prior]`` (``k0`` / ``log_k_sd`` as
    :func:`stiffbayes.inference.priors.prior_from_dict` or ``k0``+``log_sd``), ``[simulation]``
    (``k_true`` or ``truth_seed``/``truth_log_sd``, ``seed``, ``gravity``, ``q_noise``).
    """
    from stiffbayes.campaign.rig import load_rig, rig_from_dict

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
        for name, tol in sim.get("effects", {}).get("fixture", {}).items():
            if isinstance(tol, dict) and name not in rig.sensors:
                raise ConfigurationError(f"{where} [simulation]: key 'fixture.{name}': the rig has no sensor {name!r} "
                                         f"(sensors: {', '.join(rig.sensors)})")
    store = None
    if "store" in doc:
        if not isinstance(doc["store"], str):
            raise ConfigurationError(f"{where}: key 'store' must be a path")
        if "://" in doc["store"]:
            store = doc["store"]  # a database URL (a fleet store: the CLI opens it, stiffbayes.fleet.store_pg)
        else:
            p = Path(doc["store"])
            store = p if p.is_absolute() else base / p
    return CampaignConfig(rig=rig, settings=settings, prior=prior, simulation=sim, store=store, source=where)


def _prior_from_table(t, robot, where: str):
    from stiffbayes.inference.priors import DEFAULT_LOG_K_SD, Prior, prior_from_dict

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
    p, doc = read_toml(path, "campaign config")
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


def demo_config(seed: int = 0, *, max_experiments: int = 40, target: float = 0.10, criterion: str = "A",
                realistic: bool = False) -> CampaignConfig:
    """The embedded demo campaign (:data:`DEMO_RIG`, :data:`DEMO_DESCRIPTION`).

    The hidden truth is :func:`draw_true_stiffness` (robot, seed) — within a factor
    e^0.5 of the UR5's nominal stiffness at one sd —, the noise seed is ``seed``.
    ``realistic``: the simulator runs the realistic effects
    (:func:`stiffbayes.hardware.sim_effects.realistic_effects`: harmonic-drive curves
    around the truth, lost motion, compliant links, fixture and load errors, drift,
    outliers) while the estimator still assumes ideal springs.
    """
    from stiffbayes.campaign.rig import rig_from_dict

    rig = rig_from_dict(DEMO_RIG, where="demo rig")
    settings = CampaignSettings(strategy="adaptive", criterion=criterion, target=target, max_experiments=max_experiments, seed=int(seed),
                                refine=False, laplace_draws=4000, final_method="nuts", final_chains=4, final_samples=500, final_warmup=500)
    sim = simulation_from_dict({"truth_seed": int(seed), "seed": int(seed), "realistic": bool(realistic)}, rig.robot, "demo simulation")
    return CampaignConfig(rig=rig, settings=settings, simulation=sim, source="demo")


def as_campaign_config(config_or_rig) -> CampaignConfig:
    """A CampaignConfig from a config, a Rig, a dict, or a campaign / rig TOML path.

    A TOML file with a ``rig`` key is a campaign file; otherwise it is read as a rig
    file with default campaign settings.
    """
    from stiffbayes.campaign.rig import Rig, load_rig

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
    from stiffbayes.inference.priors import prior_to_dict

    return {
        "campaign": config.settings.to_dict(),
        "prior": None if config.prior is None else prior_to_dict(config.prior),
        "simulation": dict(config.simulation),
        "source": str(config.source),
        "allowed_drivers": list(config.allowed_drivers),  # a record only: config_from_store never allows from it
    }


def config_from_store(store) -> CampaignConfig:
    """The :class:`CampaignConfig` a store was created with."""
    from stiffbayes.campaign.rig import rig_from_dict
    from stiffbayes.inference.priors import prior_from_dict

    camp = store.campaign()
    cfg = camp["config"]
    rig = rig_from_dict(camp["rig"], where=f"{store.path}: campaign rig")
    return CampaignConfig(rig=rig, settings=CampaignSettings.from_dict(cfg["campaign"], where=f"{store.path}: campaign settings"),
                          prior=None if cfg.get("prior") is None else prior_from_dict(cfg["prior"]), simulation=cfg.get("simulation") or {},
                          store=store.path if hasattr(store.path, "open") else Path(store.path), source=str(store.path))

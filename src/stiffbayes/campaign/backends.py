"""The backends a rig's ``[hardware]`` table names, built for a campaign (DESIGN §10).

``robot = "sim"``: the simulated rig (the hidden truth of ``[simulation]``);
``robot = "ur"``: a UR arm through ur_rtde behind the :class:`~stiffbayes.hardware.guard.GuardedRobot`,
its serial sensors and its load handler (:func:`build_backends`). Other kinds plug in
with :func:`register_hardware`.
"""

from __future__ import annotations

import sys
from typing import Callable

import numpy as np

from stiffbayes.campaign.config import CampaignConfig, as_campaign_config
from stiffbayes.campaign.routes import home_pose
from stiffbayes.errors import ConfigurationError
from stiffbayes.hardware.bundle import AutomaticLoadHandler, Backends
from stiffbayes.hardware.config import HardwareConfig
from stiffbayes.hardware.drivers import check_driver, check_stored_drivers, resolve_driver
from stiffbayes.hardware.guard import ExperimentSensor, GuardedRobot
from stiffbayes.hardware.prompts import ForceRigLoadHandler, PromptLoadHandler

__all__ = ["build_backends", "check_rig_drivers", "check_store_drivers", "make_backends", "open_instrument", "register_hardware"]

#: hardware kinds (``[hardware] robot = ...``) -> factory(config, home) -> Backends
_HARDWARE: dict[str, Callable] = {}


def register_hardware(kind: str, factory: Callable) -> None:
    """Register the backend factory of a ``[hardware] robot = kind`` rig.

    ``factory(config: CampaignConfig, home: np.ndarray) -> Backends``; the real-rig
    integration (``"ur"``: URRobot + a serial sensor + OperatorLoadHandler) plugs in here.
    """
    _HARDWARE[str(kind)] = factory


def _simulated_backends(config: CampaignConfig, home: np.ndarray) -> Backends:
    from stiffbayes.hardware.sim import SimulatedRobot, SimulatedSensor

    rig, sim = config.rig, config.simulation
    if not sim or "k_true" not in sim:
        raise ConfigurationError(f"{config.source}: a simulated rig needs a [simulation] table (k_true or truth_seed)")
    k = np.asarray(sim["k_true"], dtype=np.float64)
    seed = int(sim.get("seed", 0))
    robot = SimulatedRobot(rig.robot, k, seed=seed, gravity=bool(sim.get("gravity", True)), q_noise=float(sim.get("q_noise", 0.0)), q_start=home,
                           effects=sim.get("effects"))

    def sensors(experiment: int) -> dict:
        # one seeded noise stream per (experiment, sensor): a resumed campaign draws the same noise;
        # the name keys the sensor's fixture errors and drift (the same physical sensor every experiment)
        return {nm: SimulatedSensor(robot, s, seed=np.random.SeedSequence([seed, int(experiment), i, 0x5E45]), name=nm)
                for i, (nm, s) in enumerate(rig.sensors.items())}

    from stiffbayes.campaign.measured_load import simulation_force_meter

    meter = simulation_force_meter(robot, sim.get("force_meter"), seed)  # [simulation] force_meter, or None
    return Backends(robot=robot, sensors=sensors, load_handler=AutomaticLoadHandler(), is_real=False, truth=k, close=robot.close,
                    force_meter=meter)


register_hardware("sim", _simulated_backends)


def make_backends(config: CampaignConfig, home) -> Backends:
    """The backends named by the rig's ``[hardware] robot`` (see :func:`register_hardware`)."""

    kind = config.rig.hardware.get("robot", "sim")
    if kind not in _HARDWARE:
        raise ConfigurationError(
            f"{config.rig.source}: [hardware] robot = {kind!r}: no campaign backend is registered for it yet "
            f"(known: {', '.join(sorted(_HARDWARE))}; stiffbayes.campaign.backends.register_hardware)"
        )
    return _HARDWARE[kind](config, np.asarray(home, dtype=np.float64))



def check_rig_drivers(config, hw: HardwareConfig | None = None) -> None:
    """Refuse, before anything is imported or connected, a driver the rig may not name.

    The force rig's ``driver`` must be an installed entry point, or a raw
    ``module:callable`` in ``config.allowed_drivers`` (the command line's
    ``--allow-driver``; never read from a store). Raises ConfigurationError (one line
    naming the rig's source — the store on resume — and the driver).
    """
    cfg = as_campaign_config(config)
    hw = hw or HardwareConfig.from_rig(cfg.rig)
    if hw.force_rig is not None:
        check_driver(hw.force_rig["driver"], f"{hw.where} [hardware.force_rig]", allow=cfg.allowed_drivers)
    if hw.force_meter is not None:
        check_driver(hw.force_meter["driver"], f"{hw.where} [hardware.force_meter]", allow=cfg.allowed_drivers)
    for name, table in hw.sensors.items():
        check_driver(table.get("driver", "serial"), f"{hw.where} [hardware.sensors.{name}]", allow=cfg.allowed_drivers)


def check_store_drivers(store_path) -> None:
    """Refuse a store whose rig names a driver that is not installed, or a raw
    ``module:callable`` its campaign was not run with (report, export: they resolve nothing).

    Reads the store's campaign record only; imports nothing it names
    (:func:`stiffbayes.hardware.drivers.check_stored_drivers`). A store without a
    campaign passes (its readers say what is missing).
    """
    from stiffbayes.campaign.store import open_campaign_store

    with open_campaign_store(store_path, create=False) as st:  # a file, or a fleet store location
        if not st.has_campaign():
            return
        camp = st.campaign()
    rig, cfg = camp.get("rig"), camp.get("config")
    recorded = cfg.get("allowed_drivers") if isinstance(cfg, dict) else None
    check_stored_drivers(rig.get("hardware") if isinstance(rig, dict) else None, f"{store_path}: campaign rig",
                         recorded=tuple(r for r in recorded if isinstance(r, str)) if isinstance(recorded, list) else ())


def open_instrument(name: str, table: dict, model, where: str, *, allow=()):
    """Open the instrument of rig sensor ``name`` from its ``[hardware.sensors.<name>]`` table.

    ``driver`` (default ``"serial"``) is looked up by :func:`resolve_driver`; the driver
    is a class (or factory) with ``from_config(table, *, where, open)`` -> an object
    with ``read() -> (m,)`` (SI, the rig sensor's m components, samples taken after the
    call began), ``close()`` and ``n_components``. The instrument's ``n_components`` must
    be the rig sensor model's (``model``). Raises ConfigurationError / HardwareError
    (one line naming the table); nothing is left open when it fails.
    """
    t = dict(table)
    driver = t.pop("driver", "serial")
    w = f"{where} [hardware.sensors.{name}]"
    factory = resolve_driver(driver, w, allow=allow)
    build = getattr(factory, "from_config", None)
    if build is None:
        raise ConfigurationError(f"{w}: driver {driver!r} has no from_config(table, where=, open=) (a sensor driver)")
    inst = build(t, where=f"{where} sensor {name!r}", open=True)
    m = int(getattr(inst, "n_components", 1))
    if m != int(model.n_components):
        try:
            inst.close()
        finally:
            raise ConfigurationError(f"{w}: driver {driver!r} reads {m} component(s) but rig sensor {name!r} "
                                     f"({model.kind}) has {model.n_components}")
    return inst


def build_backends(config, home=None, *, armed: bool = True, confirmed: bool = False, confirm=None, prompt=None, out=None):
    """The :class:`stiffbayes.campaign.loop.Backends` of a campaign config's rig.

    ``robot = "sim"``: the simulator (:func:`stiffbayes.campaign.loop.make_backends`).
    ``robot = "ur"``: the serial sensors are opened, then a
    :class:`~stiffbayes.hardware.ur.URRobot` connects (its payload is set to the
    tool's) behind a :class:`GuardedRobot` (``armed``, ``confirmed``, ``confirm``);
    loads go through a :class:`PromptLoadHandler` (``prompt``) or the declared force
    rig. Every sensor read is checked against faults (:class:`MeasurementInterrupted`).
    Nothing is left open when building fails.

    Drivers are looked up by name (:func:`stiffbayes.hardware.drivers.resolve_driver`):
    the serial sensors through the ``serial`` entry point, the force rig through the
    name its ``driver`` key gives (a raw ``module:callable`` only when in
    ``config.allowed_drivers``, :func:`check_rig_drivers`).
    """
    from stiffbayes.hardware.ur import URRobot

    cfg = as_campaign_config(config)
    rig = cfg.rig
    hw = HardwareConfig.from_rig(rig)
    if not hw.is_real:  # needs the config's [simulation] (the hidden truth)
        h = home if home is not None else home_pose(rig.robot, rig.envelope, cfg.settings.home)
        return make_backends(cfg, h)
    check_rig_drivers(cfg, hw)  # before anything opens
    from stiffbayes.campaign.measured_load import check_force_meter, open_force_meter

    check_force_meter(hw, cfg.allowed_drivers)  # its keys, before anything opens
    say = out or (lambda s: print(s, file=sys.stderr))
    opened = []
    meter = None
    try:
        serials = {}
        for name, table in hw.sensors.items():
            serials[name] = open_instrument(name, table, rig.sensors[name], hw.where, allow=cfg.allowed_drivers)
            opened.append(serials[name])
        driver = None
        if hw.load_handler == "automatic":
            kw = {k: v for k, v in hw.force_rig.items() if k != "driver"}
            factory = resolve_driver(hw.force_rig["driver"], f"{hw.where} [hardware.force_rig]", allow=cfg.allowed_drivers)
            try:
                driver = factory(**kw)
            except TypeError as exc:
                raise ConfigurationError(f"{hw.where} [hardware.force_rig]: {exc}") from None
            opened.append(driver)
            handler = ForceRigLoadHandler(driver)
        else:
            handler = PromptLoadHandler(prompt, hw.prompt_timeout_s, say)
        ur = URRobot(hw.host, frequency=hw.frequency, speed_cap=hw.speed_cap, acc_cap=hw.acc_cap,
                     command_timeout=hw.command_timeout_s, connect_timeout=hw.connect_timeout_s,
                     reconnect_attempts=hw.reconnect_attempts, backoff=hw.backoff_s, stale_after=hw.stale_after_s,
                     stop_deceleration=hw.stop_deceleration, q_tolerance=hw.q_tolerance, tool_mass=hw.tool_mass,
                     tool_cog=hw.tool_cog, operator=lambda message: None)
        opened.append(ur)
        guard = GuardedRobot(ur, armed=armed, confirmed=confirmed, confirm=confirm, host=hw.host,
                             prompt_timeout_s=hw.prompt_timeout_s)
        guard._call("setPayload", lambda: ur.set_payload(hw.tool_mass, hw.tool_cog))  # the tool only, no load
        meter = open_force_meter(hw, guard, cfg.allowed_drivers)  # [hardware.force_meter] (on the robot's link), or None
        if meter is not None:
            opened.append(meter)
    except BaseException:
        for o in reversed(opened):
            try:
                o.close()
            except Exception:  # noqa: BLE001
                pass
        raise

    def sensors(experiment: int) -> dict:
        return {nm: ExperimentSensor(s, guard, nm, experiment) for nm, s in serials.items()}

    closed = []

    def close():
        if closed:
            return
        closed.append(True)
        for o in [guard, *serials.values(), *([driver] if driver is not None else []), *([meter] if meter is not None else [])]:
            try:
                if callable(getattr(o, "close", None)):
                    o.close()
            except Exception:  # noqa: BLE001 - closing must not hide the campaign's error
                pass

    return Backends(robot=guard, sensors=sensors, load_handler=handler, is_real=True, truth=None, close=close, force_meter=meter)


def _registered_factory(config, home):
    # the campaign's own path (stiffbayes.campaign.loop.make_backends): armed is enforced by
    # SafeRobot; the operator confirms interactively on the first motion
    return build_backends(config, home, armed=True, confirmed=False)


register_hardware("ur", _registered_factory)



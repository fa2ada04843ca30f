r"""Campaigns on hardware: the backends a rig's ``[hardware]`` table names (DESIGN §10).

A rig TOML (:func:`stiffbayes.campaign.rig.load_rig`) says which robot and sensors a campaign
drives; this module turns that table into the :class:`stiffbayes.campaign.loop.Backends`
of the campaign loop, asks for the confirmation before a real robot moves, pauses
and resumes a campaign across faults, and prints a dry run (the operator's prompts
and load handlers are in :mod:`stiffbayes.hardware.prompts`)::

    [hardware]
    robot = "ur"                  # "sim" (the simulator) | "ur" (ur_rtde)
    host = "192.168.1.10"         # the UR controller
    frequency = 125.0             # RTDE rate [Hz]
    speed_cap = 0.5               # rad/s, the backend's own cap (default: [safety] speed_cap)
    acc_cap = 1.0                 # rad/s^2 (default: [safety] acc_cap)
    command_timeout_s = 5.0       # bound of every ur_rtde command
    connect_timeout_s = 5.0
    reconnect_attempts = 3
    backoff_s = 0.5               # before the first reconnection try, doubled after
    tool_mass = 0.35              # kg, the mounted tool (cantilever), set as payload
    tool_cog = [0.25, 0.0, 0.02]  # m, flange frame
    load_handler = "operator"     # "operator" (prompts) | "automatic" (declared force rig)
    prompt_timeout_s = 600.0      # an operator prompt not answered in time stops the campaign
    recover_timeout_s = 60.0      # how long a paused campaign waits for the controller
    max_recoveries = 5            # pauses per run before the campaign stops

    [hardware.sensor]             # the serial device of the rig's (only) sensor
    port = "/dev/ttyUSB0"         # or [hardware.sensors.<name>] tables, one per rig sensor
    baud = 115200                 # (or baudrate)
    protocol = "volts"            # "volts" | "distance" | a table (SerialSensor)
    length_m = 1.524              # wire potentiometer: x = (L / V_s) V_o - zero (seed 000 eq. 112)
    supply_volts = 10.0
    zero = 0.0                    # m
    n_average = 20
    timeout_s = 1.0

    [hardware.force_rig]          # only with load_handler = "automatic" on a real robot
    driver = "my-force-rig"       # an installed driver (entry point, group "stiffbayes.drivers")
    # other keys are passed to it; it builds an object with apply(load), remove(), optional close()

Drivers
-------
``driver`` names an installed entry point (:mod:`stiffbayes.hardware.drivers`). A raw
``"package.module:Factory"`` (a driver under development) is imported only when the
command line allows it: ``campaign run --allow-driver package.module:Factory`` (the
store records that it was allowed) and, on resume, ``--allow-driver`` again or
``--rig RIG.toml``, the rig file that declares the same force rig. A store never
allows one itself; the driver is checked before the arming prompt, before anything
connects.

Arming
------
A real robot moves only when the campaign is armed (``armed=True`` / ``--armed``,
enforced by :class:`stiffbayes.hardware.safe_robot.SafeRobot`) *and* the operator has confirmed
it: :func:`run_campaign` asks before it connects (``confirm`` callable for tests,
else a typed "yes" on a terminal), and the :class:`GuardedRobot` under the safety
layer refuses every motion until that confirmation was given.

Faults
------
:class:`GuardedRobot` turns the UR backend's failures into :class:`LinkLost`
(connection drop, stale stream, command time-out) and :class:`SafetyStopped`
(protective / emergency stop); every sensor read of an experiment checks that the
link stayed up and no stop happened since the experiment's pose was reached,
else it raises :class:`MeasurementInterrupted` — so a reading taken across a fault
never reaches the store. :func:`run_campaign` / :func:`resume_campaign` then pause
with a one-line message, wait for the controller (link faults) or for the operator
to clear the stop (safety stops), reconnect, and resume the campaign from its store
(:func:`stiffbayes.campaign.loop.resume_campaign`: the interrupted experiment is marked
failed and redone). Sensor faults (time-out, garbage, unplugged) stop the campaign
with their one-line message; ``stiffbayes campaign resume`` continues it.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from stiffbayes.campaign import loop as _campaign
from stiffbayes.campaign.backends import build_backends, check_rig_drivers
from stiffbayes.errors import ConfigurationError, HardwareError, SafetyError
from stiffbayes.hardware.config import HardwareConfig, SafetyStopped, _recoverable
from stiffbayes.hardware.guard import _SAFETY_WORDS
from stiffbayes.hardware.prompts import (
    _aborts,
    confirm_armed,
    load_prompt,
    timed_prompt,
)

__all__ = ["PlannedMotion", "build_backends", "describe_hardware", "dry_run", "run_campaign", "resume_campaign"]

# ================================================================== dry run
@dataclasses.dataclass(frozen=True)
class PlannedMotion:
    """One moveJ of a dry run and its safety verdict.

    Attributes
    ----------
    experiment : index of the planned experiment
    q_from, q_to : (n,) [rad]
    duration_s : UR moveJ profile time at the caps [s]
    ok : the safety layer accepts it
    reason : the refusal (or "")
    load : name of the experiment's load
    """

    experiment: int
    q_from: np.ndarray
    q_to: np.ndarray
    duration_s: float
    ok: bool
    reason: str
    load: str


def describe_hardware(rig, hw: HardwareConfig | None = None) -> list[str]:
    """Lines describing what a campaign on this rig would drive (opens nothing)."""
    hw = hw or HardwareConfig.from_rig(rig)
    env = rig.envelope
    if not hw.is_real:
        return [f"robot: simulated {rig.robot.name} (the embedded simulator); sensors and loads simulated"]
    lines = [f"robot: UR at {hw.host} over ur_rtde (NOT contacted in a dry run); moveJ at <= {env.speed_cap:g} rad/s, "
             f"{env.acc_cap:g} rad/s^2 (backend caps {hw.speed_cap:g}, {hw.acc_cap:g}); commands bounded by "
             f"{hw.command_timeout_s:g} s; tool {hw.tool_mass:g} kg"]
    for name, t in hw.sensors.items():
        if t.get("driver", "serial") != "serial":  # another instrument's driver: its keys as given
            how = "a raw module:callable, imported only with --allow-driver" if ":" in t["driver"] else "installed driver"
            keys = ", ".join(f"{k} = {v!r}" for k, v in t.items() if k != "driver")
            lines.append(f"sensor {name!r} ({rig.sensors[name].kind}): driver {t['driver']!r} ({how}; NOT opened): {keys}")
            continue
        cal = (f"x = ({t['length_m']:g} m / {t['supply_volts']:g} V) V_o - {t.get('zero', 0.0):g} m (seed 000 eq. 112)"
               if "length_m" in t and "supply_volts" in t else f"zero {t.get('zero', 0.0):g} m")
        lines.append(f"sensor {name!r} ({rig.sensors[name].kind}): serial {t['port']} (NOT opened), "
                     f"{t.get('baudrate', 115200)} baud, protocol {t.get('protocol', 'volts')!r}, {cal}, "
                     f"mean of {t.get('n_average', 10)} samples, time-out {t.get('timeout_s', 1.0):g} s")
    if hw.load_handler == "operator":
        lines.append(f"loads: hung by the operator at prompts (time-out {hw.prompt_timeout_s:g} s)")
    else:
        drv = hw.force_rig["driver"]
        how = "a raw module:callable, imported only with --allow-driver" if ":" in drv else "installed driver"
        lines.append(f"loads: automatic, force rig {drv!r} ({how}; NOT started)")
    if hw.force_meter is not None:
        keys = ", ".join(f"{k} = {v!r}" for k, v in hw.force_meter.items() if k != "driver")
        lines.append(f"loads measured by force meter {hw.force_meter['driver']!r} (NOT opened): {keys}")
    lines.append("the robot moves only with --armed and the operator's confirmation")
    return lines


def dry_run(config, *, n: int | None = None, strategy: str | None = None, q_now=None,
            out: Callable[[str], None] = print) -> list[PlannedMotion]:
    """Print the planned motions and their safety verdicts; connects to nothing, opens nothing.

    The plans are those of :func:`stiffbayes.campaign.loop.dry_run` (all of a fixed plan,
    the first ``n`` random draws, the first adaptive proposal); each is routed from
    ``q_now`` (default: the home pose — a dry run does not read the robot) by
    :func:`stiffbayes.campaign.loop.plan_route` at the envelope's caps, with the UR moveJ
    duration of every leg. Returns the motions (refused ones with their reason).
    """
    from stiffbayes.hardware.ur_pose import movej_duration

    cfg = _campaign.as_campaign_config(config)
    rig, s = cfg.rig, cfg.settings
    hw = HardwareConfig.from_rig(rig)
    env = rig.envelope
    home = _campaign.home_pose(rig.robot, env, s.home)
    q_cur = home if q_now is None else np.asarray(q_now, dtype=np.float64).reshape(rig.robot.n_joints)
    out(f"dry run of rig {rig.name!r}: nothing is connected, nothing moves")
    for line in describe_hardware(rig, hw):
        out("  " + line)
    plans = _campaign.dry_run(cfg, n=n, strategy=strategy, out=lambda _s: None)
    motions = []
    v, a = float(env.speed_cap), float(env.acc_cap)
    for i, plan in enumerate(plans):
        name = rig.load_names[plan.load_index]
        try:
            route = _campaign.plan_route(rig.robot, env, q_cur, plan.q, home, speed=v, acc=a, payload_kg=hw.tool_mass)
        except SafetyError as err:
            motions.append(PlannedMotion(i, q_cur.copy(), np.asarray(plan.q), movej_duration(q_cur, plan.q, v, a), False, str(err), name))
            out(f"  experiment {i}: moveJ to q = {np.round(plan.q, 4).tolist()} rad REFUSED: {err}")
            continue
        for leg, q in enumerate(route):
            t = movej_duration(q_cur, q, v, a)
            motions.append(PlannedMotion(i, q_cur.copy(), np.asarray(q), t, True, "", name))
            via = f" (leg {leg + 1} of {len(route)}, via a safe waypoint)" if len(route) > 1 else ""
            out(f"  experiment {i}: moveJ{via} to q = {np.round(q, 4).tolist()} rad, max |dq| = "
                f"{float(np.max(np.abs(q - q_cur))):.3f} rad, {t:.1f} s at {v:g} rad/s: safe")
            q_cur = np.asarray(q, dtype=np.float64)
        load = rig.loads[plan.load_index]
        how = ("operator: " + load_prompt(load, name, "hang").split(";")[0]) if hw.is_real and hw.load_handler == "operator" \
            else "applied automatically"
        out(f"    read unloaded, load {name!r} ({how}), read loaded, remove it; chosen: {plan.why}")
    if s.strategy in ("adaptive", "oracle"):
        out("  (later adaptive experiments depend on the measurements and are chosen while the campaign runs)")
    return motions


# ========================================================== run with recovery
def _say_default(s: str) -> None:
    print(s, file=sys.stderr)


def _connect_after_fault(cfg, hw, err, *, prompt, say, armed):
    """Pause for ``err`` (tell the operator; wait for the stop to be cleared or the link
    to come back) and return fresh backends."""
    t0 = time.monotonic()
    while True:
        if isinstance(err, SafetyStopped):
            say(f"campaign paused: {err}")
            ans = timed_prompt("Safety stop: remove its cause, take any hung load off, clear the stop on the teach pendant, "
                               "then press Enter to resume the campaign (a = abort): ", hw.prompt_timeout_s, prompt)
            if _aborts(ans):
                raise HardwareError(f"campaign stopped by the operator after: {err}") from None
            t0 = time.monotonic()
        else:
            say(f"campaign paused: {err}")
            say(f"reconnecting to the UR controller at {hw.host} (for up to {hw.recover_timeout_s:g} s) ...")
        while True:
            try:
                b = build_backends(cfg, armed=armed, confirmed=armed, prompt=prompt, out=say)
                say(f"reconnected to {hw.host} after {time.monotonic() - t0:.1f} s; resuming the campaign from its store "
                    "(an interrupted experiment is redone, its partial readings are never used)")
                return b
            except HardwareError as exc:
                if any(w in str(exc) for w in _SAFETY_WORDS):
                    err = SafetyStopped(str(exc))
                    break
                if time.monotonic() - t0 > hw.recover_timeout_s:
                    raise HardwareError(f"campaign stopped: the UR controller at {hw.host} did not come back within "
                                        f"{hw.recover_timeout_s:g} s ({exc})") from None
                time.sleep(max(hw.backoff_s, 0.1))


def _drive(first, path, cfg, hw, *, armed, prompt, out, progress, max_recoveries, backends):
    
    say = out or _say_default
    limit = hw.max_recoveries if max_recoveries is None else int(max_recoveries)
    n_rec = 0
    session = first
    while True:
        try:
            try:
                return session(backends)
            finally:
                backends.close()
        except HardwareError as err:
            if not _recoverable(err):
                raise
            n_rec += 1
            if n_rec > limit:
                raise HardwareError(f"campaign stopped after {limit} recoveries; last fault: {err}; resume it with "
                                    f"`stiffbayes campaign resume {path} --armed`") from None
            backends = _connect_after_fault(cfg, hw, err, prompt=prompt, say=say, armed=armed)
            session = lambda b: _campaign.resume_campaign(path, backends=b, armed=armed, progress=progress, out=say)  # noqa: E731


def _allowing(cfg, allow, where: str):
    """``cfg`` with the raw drivers ``allow`` permits (each must be one the rig names)."""
    allow = tuple(str(a) for a in allow)
    if not allow:
        return cfg
    from stiffbayes.hardware.drivers import driver_names

    named = [d for _, d in driver_names(cfg.rig.hardware)]  # the force rig's and every sensor's
    for a in allow:
        if ":" not in a:
            raise ConfigurationError(f"--allow-driver {a}: expected a raw 'module:callable' (installed drivers need no "
                                     "permission)")
        if a not in named:
            raise ConfigurationError(f"--allow-driver {a}: {where} names no such driver "
                                     f"(it names {', '.join(map(repr, named)) or 'none'})")
    return dataclasses.replace(cfg, allowed_drivers=tuple(dict.fromkeys((*cfg.allowed_drivers, *allow))))


def run_campaign(config, store_path=None, *, armed: bool = False, confirm=None, prompt=None, out=None, progress: bool = True,
                 max_recoveries: int | None = None, allow_drivers=(), **overrides):
    """:func:`stiffbayes.campaign.loop.run_campaign` on the rig's hardware, with pause and resume on faults.

    Parameters
    ----------
    config : CampaignConfig, Rig, or a campaign / rig TOML path
    store_path : the store (default the config's)
    armed : a real robot moves only when True; then ``confirm(message) -> bool`` is
        asked before anything connects (default: a typed "yes" on a terminal)
    prompt : callable(message) -> str, the operator (load prompts, pauses); default stdin
    out : callable(str) for messages (default stderr)
    max_recoveries : pauses allowed (default ``[hardware] max_recoveries``)
    allow_drivers : raw ``module:callable`` drivers the rig may name (``--allow-driver``);
        each must be one the rig names; the new store records them
    **overrides : strategy, target, max_experiments, seed, ... (CampaignSettings)

    A simulated rig runs as :func:`stiffbayes.campaign.loop.run_campaign`. On a real rig,
    a recoverable fault (:class:`LinkLost`, :class:`SafetyStopped`,
    :class:`MeasurementInterrupted`) pauses the campaign with a message, waits for the
    controller (or the operator), reconnects and resumes it from the store.
    """
    from stiffbayes.campaign.store_lock import store_session

    cfg = _campaign.as_campaign_config(config)
    cfg = _allowing(cfg, allow_drivers, cfg.rig.source or cfg.rig.name)
    hw = HardwareConfig.from_rig(cfg.rig)
    if not hw.is_real:  # the simulator: the campaign module builds it (and its hidden truth)
        return _campaign.run_campaign(cfg, store_path, armed=armed, progress=progress, out=out, **overrides)
    check_rig_drivers(cfg, hw)  # before the arming prompt and before anything connects
    path = store_path if store_path is not None else cfg.store
    if path is None:
        raise ConfigurationError("run_campaign: no store path (argument 'store_path' or the config's 'store')")
    with store_session(path):  # before anything connects: one session per store (per robot in a fleet store)
        if armed:
            confirm_armed(cfg.rig, hw, confirm)
        backends = build_backends(cfg, armed=armed, confirmed=armed, prompt=prompt, out=out or _say_default)
        first = lambda b: _campaign.run_campaign(cfg, path, backends=b, armed=armed, progress=progress, out=out,  # noqa: E731
                                                 **overrides)
        return _drive(first, path, cfg, hw, armed=armed, prompt=prompt, out=out, progress=progress,
                      max_recoveries=max_recoveries, backends=backends)


def _rig_allowance(rig_path, hw: HardwareConfig, store) -> tuple:
    """The raw drivers the rig file ``rig_path`` declares, if the store's force rig (and sensor) is the same table."""
    their_hw = HardwareConfig.from_rig(_campaign.as_campaign_config(rig_path).rig)
    theirs = their_hw.force_rig
    sensors = tuple(t["driver"] for nm, t in their_hw.sensors.items() if ":" in t.get("driver", "") and hw.sensors.get(nm) == t)
    if theirs != hw.force_rig:
        raise ConfigurationError(f"{store}: its [hardware.force_rig] {hw.force_rig!r} is not the one {rig_path} declares "
                                 f"({theirs!r}); --rig allows nothing")
    meter = their_hw.force_meter  # a raw force-meter driver: allowed when the store's table is the same
    meters = (meter["driver"],) if meter is not None and meter == hw.force_meter and ":" in meter["driver"] else ()
    return ((theirs["driver"],) if theirs is not None and ":" in theirs["driver"] else ()) + sensors + meters


def resume_campaign(store_path, *, armed: bool = False, confirm=None, prompt=None, out=None, progress: bool = True,
                    max_experiments: int | None = None, max_recoveries: int | None = None, allow_drivers=(), rig=None):
    """:func:`stiffbayes.campaign.loop.resume_campaign` on the hardware the store's rig names,
    with the same confirmation and fault recovery as :func:`run_campaign`.

    The store's drivers are resolved by name; a raw ``module:callable`` it names is
    imported only when ``allow_drivers`` lists it or ``rig`` (a rig or campaign TOML,
    the one the campaign was run with) declares the same ``[hardware.force_rig]`` —
    what the store recorded at its run allows nothing.
    """
    from stiffbayes.campaign.store import open_campaign_store
    from stiffbayes.campaign.store_lock import store_session

    p = store_path if hasattr(store_path, "open") else Path(store_path)  # a file, or a fleet store location
    with open_campaign_store(p, create=False) as st:
        cfg = _campaign.config_from_store(st)
    hw = HardwareConfig.from_rig(cfg.rig)
    allow = tuple(allow_drivers) + (_rig_allowance(rig, hw, p) if rig is not None else ())
    cfg = _allowing(cfg, allow, str(p))
    if not hw.is_real:
        return _campaign.resume_campaign(p, armed=armed, progress=progress, out=out, max_experiments=max_experiments)
    check_rig_drivers(cfg, hw)  # before the arming prompt and before anything connects
    with store_session(p):  # before anything connects: one session per store (per robot in a fleet store)
        if armed:
            confirm_armed(cfg.rig, hw, confirm)
        backends = build_backends(cfg, armed=armed, confirmed=armed, prompt=prompt, out=out or _say_default)
        first = lambda b: _campaign.resume_campaign(p, backends=b, armed=armed, progress=progress, out=out,  # noqa: E731
                                                    max_experiments=max_experiments)
        return _drive(first, p, cfg, hw, armed=armed, prompt=prompt, out=out, progress=progress,
                      max_recoveries=max_recoveries, backends=backends)

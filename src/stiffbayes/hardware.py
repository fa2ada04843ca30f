r"""Campaigns on hardware: the backends a rig's ``[hardware]`` table names (DESIGN §10).

A rig TOML (:func:`stiffbayes.rig.load_rig`) says which robot and sensors a campaign
drives; this module turns that table into the :class:`stiffbayes.campaign.Backends`
of the campaign loop, asks for the confirmation before a real robot moves, pauses
and resumes a campaign across faults, and prints a dry run (the operator's prompts
and load handlers are in :mod:`stiffbayes.prompts`)::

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
    driver = "package.module:Factory"   # -> object with apply(load), remove(), optional close()
    # other keys are passed to the factory

Arming
------
A real robot moves only when the campaign is armed (``armed=True`` / ``--armed``,
enforced by :class:`stiffbayes.safety.SafeRobot`) *and* the operator has confirmed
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
(:func:`stiffbayes.campaign.resume_campaign`: the interrupted experiment is marked
failed and redone). Sensor faults (time-out, garbage, unplugged) stop the campaign
with their one-line message; ``stiffbayes campaign resume`` continues it.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import ConfigurationError, HardwareError, SafetyError
from .prompts import (
    ForceRigLoadHandler,
    PromptLoadHandler,
    _aborts,
    _interactive_confirm,
    _not_armed,
    confirm_armed,
    load_prompt,
    timed_prompt,
)

__all__ = [
    "HardwareConfig",
    "LOAD_HANDLERS",
    "LinkLost",
    "SafetyStopped",
    "MeasurementInterrupted",
    "GuardedRobot",
    "PromptLoadHandler",
    "ForceRigLoadHandler",
    "PlannedMotion",
    "build_backends",
    "confirm_armed",
    "timed_prompt",
    "load_prompt",
    "describe_hardware",
    "dry_run",
    "run_campaign",
    "resume_campaign",
]

LOAD_HANDLERS = ("operator", "automatic")
_KEYS = {
    "robot", "host", "frequency", "speed_cap", "acc_cap", "command_timeout_s", "connect_timeout_s", "reconnect_attempts",
    "backoff_s", "stale_after_s", "stop_deceleration", "q_tolerance", "tool_mass", "tool_cog", "load_handler",
    "prompt_timeout_s", "recover_timeout_s", "max_recoveries", "sensor", "sensors", "force_rig",
}  # fmt: skip
#: safety_status_bits that mean the arm was stopped by its safety system (RTDE guide)
_STOP_MASK = sum(1 << b for b in (2, 4, 5, 6, 7, 8, 9, 10))
_SAFETY_WORDS = ("protective stop", "emergency stop", "safety stop", "robot mode")


# ===================================================================== errors
class LinkLost(HardwareError):
    """The link to the robot controller failed (drop, stale stream, command time-out)."""


class SafetyStopped(HardwareError):
    """The robot's safety system stopped the arm (protective / emergency / safeguard stop)."""


class MeasurementInterrupted(HardwareError):
    """A fault happened while an experiment was being read: its readings are discarded."""


def _recoverable(err: BaseException) -> bool:
    return isinstance(err, (LinkLost, SafetyStopped, MeasurementInterrupted))


# ============================================================== configuration
def _num(d, key, where, default, *, lo=None, positive=True, integer=False, upper=None):
    if key not in d:
        return default
    v = d[key]
    ok = isinstance(v, int) if integer else isinstance(v, (int, float))
    if isinstance(v, bool) or not ok or (not integer and not math.isfinite(v)):
        raise ConfigurationError(f"{where}: key {key!r} must be {'an integer' if integer else 'a finite number'}, got {v!r}")
    if positive and not v > 0:
        raise ConfigurationError(f"{where}: key {key!r} must be > 0, got {v!r}")
    if lo is not None and v < lo:
        raise ConfigurationError(f"{where}: key {key!r} must be >= {lo}, got {v!r}")
    if upper is not None and v > upper:
        raise ConfigurationError(f"{where}: key {key!r} must be <= {upper:g}, got {v!r}")
    return int(v) if integer else float(v)


def _serial_table(table, where: str) -> dict:
    from .backends.serial_sensor import SerialSensor

    if not isinstance(table, dict):
        raise ConfigurationError(f"{where}: expected a table, got {type(table).__name__}")
    t = dict(table)
    if "baud" in t:
        if "baudrate" in t:
            raise ConfigurationError(f"{where}: give 'baud' or 'baudrate', not both")
        t["baudrate"] = t.pop("baud")
    SerialSensor.from_config(t, where=where, open=False)  # validates every key, opens nothing
    return t


@dataclasses.dataclass(frozen=True)
class HardwareConfig:
    """The ``[hardware]`` table of a rig, validated (module docstring for the keys).

    Attributes
    ----------
    robot : "sim" | "ur"
    host : the UR controller's address (robot = "ur")
    frequency, speed_cap, acc_cap, command_timeout_s, connect_timeout_s,
    reconnect_attempts, backoff_s, stale_after_s, stop_deceleration, q_tolerance :
        :class:`stiffbayes.backends.ur.URRobot` settings (SI)
    tool_mass, tool_cog : mounted tool [kg], its centre of gravity in the flange frame [m]
    load_handler : "operator" | "automatic"
    prompt_timeout_s, recover_timeout_s, max_recoveries : operator and fault handling
    sensors : dict rig-sensor name -> serial table (``SerialSensor.from_config`` keys)
    force_rig : the ``[hardware.force_rig]`` table, or None
    where : where the table came from (for messages)
    """

    robot: str = "sim"
    host: str | None = None
    frequency: float = 125.0
    speed_cap: float = 0.5
    acc_cap: float = 1.0
    command_timeout_s: float = 5.0
    connect_timeout_s: float = 5.0
    reconnect_attempts: int = 3
    backoff_s: float = 0.5
    stale_after_s: float | None = None
    stop_deceleration: float = 2.0
    q_tolerance: float = 1e-3
    tool_mass: float = 0.0
    tool_cog: tuple = (0.0, 0.0, 0.0)
    load_handler: str = "automatic"
    prompt_timeout_s: float = 600.0
    recover_timeout_s: float = 60.0
    max_recoveries: int = 5
    sensors: dict = dataclasses.field(default_factory=dict)
    force_rig: dict | None = None
    where: str = "[hardware]"

    @property
    def is_real(self) -> bool:
        """True for a real robot (it then moves only when armed and confirmed)."""
        return self.robot != "sim"

    @classmethod
    def from_rig(cls, rig) -> "HardwareConfig":
        """Validate the rig's ``[hardware]`` table against the rig (sensors, envelope caps).

        Raises ConfigurationError naming the rig file, the table and the key. Opens
        and connects nothing.
        """
        hw = dict(rig.hardware or {"robot": "sim"})
        where = f"{rig.source or rig.name} [hardware]"
        unknown = sorted(set(hw) - _KEYS)
        if unknown:
            raise ConfigurationError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(_KEYS))})")
        kind = hw.get("robot", "sim")
        if kind not in ("sim", "ur"):
            raise ConfigurationError(f"{where}: key 'robot' must be 'sim' or 'ur', got {kind!r}")
        env = rig.envelope
        handler = hw.get("load_handler", "automatic" if kind == "sim" else "operator")
        if handler not in LOAD_HANDLERS:
            raise ConfigurationError(f"{where}: key 'load_handler' must be one of {', '.join(LOAD_HANDLERS)}, got {handler!r}")
        common = dict(
            prompt_timeout_s=_num(hw, "prompt_timeout_s", where, 600.0),
            recover_timeout_s=_num(hw, "recover_timeout_s", where, 60.0),
            max_recoveries=_num(hw, "max_recoveries", where, 5, integer=True, positive=False, lo=0),
        )
        if kind == "sim":
            extra = sorted(set(hw) & {"host", "sensor", "sensors", "force_rig"})
            if extra:
                raise ConfigurationError(f"{where}: key {extra[0]!r} is for robot = 'ur'; robot = 'sim' simulates its sensors and loads")
            if handler != "automatic":
                raise ConfigurationError(f"{where}: robot = 'sim' applies its loads itself: load_handler must be 'automatic'")
            return cls(robot="sim", load_handler="automatic", where=where, **common)

        host = hw.get("host")
        if not isinstance(host, str) or not host.strip():
            raise ConfigurationError(f"{where}: robot = 'ur' needs key 'host' (the controller's address), got {host!r}")
        speed = _num(hw, "speed_cap", where, float(env.speed_cap), upper=3.14)
        acc = _num(hw, "acc_cap", where, float(env.acc_cap), upper=40.0)
        if speed < env.speed_cap:
            raise ConfigurationError(f"{where}: key 'speed_cap' {speed:g} rad/s is below the [safety] speed_cap {env.speed_cap:g} "
                                     "rad/s the campaign moves at; lower [safety] speed_cap instead")
        if acc < env.acc_cap:
            raise ConfigurationError(f"{where}: key 'acc_cap' {acc:g} rad/s^2 is below the [safety] acc_cap {env.acc_cap:g} "
                                     "rad/s^2 the campaign moves at; lower [safety] acc_cap instead")
        cog = hw.get("tool_cog", [0.0, 0.0, 0.0])
        if not (isinstance(cog, list) and len(cog) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                                 and math.isfinite(x) for x in cog)):
            raise ConfigurationError(f"{where}: key 'tool_cog' must be a list of 3 numbers [m, flange frame], got {cog!r}")
        tool_mass = _num(hw, "tool_mass", where, 0.0, positive=False, lo=0.0)
        if tool_mass > rig.robot.payload_max:
            raise ConfigurationError(f"{where}: key 'tool_mass' {tool_mass:g} kg is over the robot's rating {rig.robot.payload_max:g} kg")

        sensors = {}
        if "sensor" in hw and "sensors" in hw:
            raise ConfigurationError(f"{where}: give [hardware.sensor] or [hardware.sensors.<name>] tables, not both")
        if "sensor" in hw:
            t = hw["sensor"]
            name = t.get("name") if isinstance(t, dict) else None
            if name is None:
                if len(rig.sensors) != 1:
                    raise ConfigurationError(f"{where}: [hardware.sensor] needs key 'name' (the rig has sensors "
                                             f"{', '.join(rig.sensors)})")
                name = next(iter(rig.sensors))
            sensors[str(name)] = _serial_table(t, f"{where} [hardware.sensor]")
        elif "sensors" in hw:
            if not isinstance(hw["sensors"], dict):
                raise ConfigurationError(f"{where}: key 'sensors' must be a table of [hardware.sensors.<name>] tables")
            for name, t in hw["sensors"].items():
                sensors[str(name)] = _serial_table(t, f"{where} [hardware.sensors.{name}]")
        for name in sensors:
            if name not in rig.sensors:
                raise ConfigurationError(f"{where}: serial sensor {name!r} is not a sensor of the rig ({', '.join(rig.sensors)})")
        for name, model in rig.sensors.items():
            if name not in sensors:
                raise ConfigurationError(f"{where}: rig sensor {name!r} has no serial device: add a [hardware.sensor] "
                                         f"(or [hardware.sensors.{name}]) table with its port")
            if int(model.n_components) != 1:
                raise ConfigurationError(f"{where}: rig sensor {name!r} ({model.kind}) has {model.n_components} components; "
                                         "a serial displacement sensor reads one (wire_potentiometer, dial_gauge)")
        force_rig = None
        if "force_rig" in hw:
            force_rig = hw["force_rig"]
            wf = f"{where} [hardware.force_rig]"
            if not isinstance(force_rig, dict):
                raise ConfigurationError(f"{wf}: expected a table")
            drv = force_rig.get("driver")
            if not isinstance(drv, str) or ":" not in drv:
                raise ConfigurationError(f"{wf}: key 'driver' must be 'module:callable', got {drv!r}")
            force_rig = dict(force_rig)
        if handler == "automatic" and force_rig is None:
            raise ConfigurationError(f"{where}: load_handler = 'automatic' on a real robot needs a declared force rig "
                                     "([hardware.force_rig] driver = 'module:callable'); masses hung by hand need "
                                     "load_handler = 'operator'")
        if handler == "operator" and force_rig is not None:
            raise ConfigurationError(f"{where}: [hardware.force_rig] is declared but load_handler = 'operator'; "
                                     "set load_handler = 'automatic' to use it")
        stale = hw.get("stale_after_s")
        return cls(
            robot="ur", host=host.strip(), frequency=_num(hw, "frequency", where, 125.0, upper=500.0), speed_cap=speed,
            acc_cap=acc, command_timeout_s=_num(hw, "command_timeout_s", where, 5.0),
            connect_timeout_s=_num(hw, "connect_timeout_s", where, 5.0),
            reconnect_attempts=_num(hw, "reconnect_attempts", where, 3, integer=True, positive=False, lo=1),
            backoff_s=_num(hw, "backoff_s", where, 0.5, positive=False, lo=0.0),
            stale_after_s=None if stale is None else _num(hw, "stale_after_s", where, None),
            stop_deceleration=_num(hw, "stop_deceleration", where, 2.0, upper=40.0),
            q_tolerance=_num(hw, "q_tolerance", where, 1e-3), tool_mass=tool_mass, tool_cog=tuple(float(x) for x in cog),
            load_handler=handler, sensors=sensors, force_rig=force_rig, where=where, **common,
        )


# ================================================================ the robot
class GuardedRobot:
    """The UR backend seen by the campaign: arming gate, fault classification, fault epoch.

    Sits *under* :class:`stiffbayes.safety.SafeRobot` (which checks every motion).

    Parameters
    ----------
    backend : :class:`stiffbayes.backends.ur.URRobot` (or any backend with
        ``connect_count`` and ``status()``)
    armed : bool, False refuses every motion
    confirmed : bool, whether the operator already confirmed the armed run
    confirm : callable(message) -> bool asked on the first motion when not confirmed
        (default: a typed "yes" on a terminal)
    host : for messages

    Failures of the backend are re-raised as :class:`LinkLost` or
    :class:`SafetyStopped` (by the controller's streamed state: safety_status_bits,
    link up), others as they are. :meth:`epoch` changes with every fault and every
    (silent) reconnection of the backend.
    """

    def __init__(self, backend, *, armed: bool, confirmed: bool = False, confirm=None, host: str = "",
                 prompt_timeout_s: float = 600.0):
        self.backend = backend
        self.armed, self.confirmed = bool(armed), bool(confirmed)
        self._confirm = confirm
        self.host = host or getattr(backend, "host", "")
        self.prompt_timeout_s = float(prompt_timeout_s)
        self.n_joints = int(getattr(backend, "n_joints", 6))
        self.n_faults = 0
        self.faults: list[tuple[float, str, str]] = []  # (time, kind, message)
        self._closed = False

    # ------------------------------------------------------------ faults
    def epoch(self) -> tuple:
        """(faults seen, connections made): any change means the link was interrupted."""
        return self.n_faults, int(getattr(self.backend, "connect_count", 0))

    def _status(self) -> dict:
        try:
            return dict(self.backend.status())
        except Exception:  # noqa: BLE001 - a dead link: nothing streamed
            return {"connected": False}

    def _translate(self, err: HardwareError, what: str) -> HardwareError:
        if _recoverable(err):
            return err
        msg = str(err)
        st = self._status()
        bits = int(st.get("safety_status_bits", 0) or 0)
        if bits & _STOP_MASK or any(w in msg for w in _SAFETY_WORDS):
            new = SafetyStopped(msg)
        elif (not st.get("connected", False) or "connection lost" in msg or "stale" in msg or "not streaming" in msg
              or "did not complete within" in msg or "(re)connect" in msg):
            new = LinkLost(msg)
        else:
            return err
        self.n_faults += 1
        self.faults.append((time.time(), type(new).__name__, msg))
        return new

    def _call(self, what: str, fn):
        try:
            return fn()
        except HardwareError as err:
            raise self._translate(err, what) from None

    def check_live(self, what: str) -> None:
        """A fresh stream on a live link and no safety stop, now (LinkLost / SafetyStopped)."""
        self._call(what, self.backend.actual_q)
        bits = int(self._status().get("safety_status_bits", 0) or 0)
        if bits & _STOP_MASK:
            from .backends.ur import describe_safety_bits

            err = SafetyStopped(f"UR controller {self.host}: {describe_safety_bits(bits)} during {what} "
                                f"(safety_status_bits 0x{bits:x}); clear it on the teach pendant")
            self.n_faults += 1
            self.faults.append((time.time(), "SafetyStopped", str(err)))
            raise err

    # ------------------------------------------------------------ interface
    def move_joints(self, q, speed: float | None = None, acceleration: float | None = None) -> None:
        """moveJ to ``q`` through the backend, only when armed and confirmed."""
        if not self.armed:
            raise _not_armed(f"robot at {self.host} not armed: pass --armed (and confirm) to move a real robot")
        if not self.confirmed:
            msg = (f"ARMED: the UR robot at {self.host} is about to move to q = "
                   f"{np.array2string(np.asarray(q, dtype=float), precision=4)} rad. Keep clear of the workspace.")
            ok = self._confirm(msg) if self._confirm is not None else _interactive_confirm(msg, self.prompt_timeout_s)
            if not ok:
                raise _not_armed(f"the operator did not confirm the armed run of the robot at {self.host}; nothing moved")
            self.confirmed = True
        return self._call("moveJ", lambda: self.backend.move_joints(q, speed=speed, acceleration=acceleration))

    def actual_q(self) -> np.ndarray:
        return self._call("actual_q", self.backend.actual_q)

    def tcp_pose(self) -> np.ndarray:
        return self._call("tcp_pose", self.backend.tcp_pose)

    def tcp_wrench(self) -> np.ndarray:
        return self._call("tcp_wrench", self.backend.tcp_wrench)

    def is_steady(self) -> bool:
        return self._call("isSteady", self.backend.is_steady)

    def apply_load(self, load) -> None:
        return self._call("setPayload", lambda: self.backend.apply_load(load))

    def remove_load(self) -> None:
        return self._call("setPayload", self.backend.remove_load)

    def stop(self) -> None:
        return self._call("stopJ", self.backend.stop)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.backend.close()

    def __getattr__(self, name):
        if name == "backend":
            raise AttributeError(name)
        return getattr(self.backend, name)


class _ExperimentSensor:
    """One experiment's view of a serial sensor: every read checks that no fault happened
    since the experiment's pose was reached (else MeasurementInterrupted)."""

    def __init__(self, serial, guard: GuardedRobot, name: str, experiment: int):
        self.serial, self.guard, self.name, self.experiment = serial, guard, name, int(experiment)
        self.epoch = guard.epoch()
        self.n_components = 1
        self.n_reads = 0

    def _interrupted(self, what: str, cause: BaseException | None = None) -> MeasurementInterrupted:
        why = f" ({cause})" if cause is not None else ""
        return MeasurementInterrupted(
            f"experiment {self.experiment}: the robot link was interrupted {what} of sensor {self.name!r}{why}; "
            "the readings of this experiment are discarded and it is redone")

    def read(self) -> np.ndarray:
        which = "before the unloaded reading" if self.n_reads == 0 else "between the readings"
        try:
            self.guard.check_live(f"sensor read of experiment {self.experiment}")
        except LinkLost as err:
            raise self._interrupted(which, err) from None
        if self.guard.epoch() != self.epoch:
            raise self._interrupted(which)
        x = np.asarray(self.serial.read(), dtype=np.float64)
        try:
            self.guard.check_live(f"sensor read of experiment {self.experiment}")
        except LinkLost as err:
            raise self._interrupted("during a reading", err) from None
        if self.guard.epoch() != self.epoch:
            raise self._interrupted("during a reading")
        self.n_reads += 1
        return x


# ================================================================= backends
def _resolve(spec: str, where: str):
    mod, _, attr = spec.partition(":")
    try:
        obj = importlib.import_module(mod)
        for part in attr.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as exc:
        raise ConfigurationError(f"{where}: cannot import driver {spec!r} ({exc})") from None
    return obj


def build_backends(config, home=None, *, armed: bool = True, confirmed: bool = False, confirm=None, prompt=None, out=None):
    """The :class:`stiffbayes.campaign.Backends` of a campaign config's rig.

    ``robot = "sim"``: the simulator (:func:`stiffbayes.campaign.make_backends`).
    ``robot = "ur"``: the serial sensors are opened, then a
    :class:`~stiffbayes.backends.ur.URRobot` connects (its payload is set to the
    tool's) behind a :class:`GuardedRobot` (``armed``, ``confirmed``, ``confirm``);
    loads go through a :class:`PromptLoadHandler` (``prompt``) or the declared force
    rig. Every sensor read is checked against faults (:class:`MeasurementInterrupted`).
    Nothing is left open when building fails.
    """
    from . import campaign as _campaign
    from .backends.serial_sensor import SerialSensor
    from .backends.ur import URRobot

    cfg = _campaign.as_campaign_config(config)
    rig = cfg.rig
    hw = HardwareConfig.from_rig(rig)
    if not hw.is_real:  # needs the config's [simulation] (the hidden truth)
        h = home if home is not None else _campaign.home_pose(rig.robot, rig.envelope, cfg.settings.home)
        return _campaign.make_backends(cfg, h)
    say = out or (lambda s: print(s, file=sys.stderr))
    opened = []
    try:
        serials = {}
        for name, table in hw.sensors.items():
            serials[name] = SerialSensor.from_config(table, where=f"{hw.where} sensor {name!r}", open=True)
            opened.append(serials[name])
        driver = None
        if hw.load_handler == "automatic":
            kw = {k: v for k, v in hw.force_rig.items() if k != "driver"}
            factory = _resolve(hw.force_rig["driver"], f"{hw.where} [hardware.force_rig]")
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
    except BaseException:
        for o in reversed(opened):
            try:
                o.close()
            except Exception:  # noqa: BLE001
                pass
        raise

    def sensors(experiment: int) -> dict:
        return {nm: _ExperimentSensor(s, guard, nm, experiment) for nm, s in serials.items()}

    closed = []

    def close():
        if closed:
            return
        closed.append(True)
        for o in [guard, *serials.values(), *([driver] if driver is not None else [])]:
            try:
                if callable(getattr(o, "close", None)):
                    o.close()
            except Exception:  # noqa: BLE001 - closing must not hide the campaign's error
                pass

    return _campaign.Backends(robot=guard, sensors=sensors, load_handler=handler, is_real=True, truth=None, close=close)


def _registered_factory(config, home):
    # the campaign's own path (stiffbayes.campaign.make_backends): armed is enforced by
    # SafeRobot; the operator confirms interactively on the first motion
    return build_backends(config, home, armed=True, confirmed=False)


def _register() -> None:
    from .campaign import register_hardware

    register_hardware("ur", _registered_factory)


_register()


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
        cal = (f"x = ({t['length_m']:g} m / {t['supply_volts']:g} V) V_o - {t.get('zero', 0.0):g} m (seed 000 eq. 112)"
               if "length_m" in t and "supply_volts" in t else f"zero {t.get('zero', 0.0):g} m")
        lines.append(f"sensor {name!r} ({rig.sensors[name].kind}): serial {t['port']} (NOT opened), "
                     f"{t.get('baudrate', 115200)} baud, protocol {t.get('protocol', 'volts')!r}, {cal}, "
                     f"mean of {t.get('n_average', 10)} samples, time-out {t.get('timeout_s', 1.0):g} s")
    if hw.load_handler == "operator":
        lines.append(f"loads: hung by the operator at prompts (time-out {hw.prompt_timeout_s:g} s)")
    else:
        lines.append(f"loads: automatic, force rig {hw.force_rig['driver']}")
    lines.append("the robot moves only with --armed and the operator's confirmation")
    return lines


def dry_run(config, *, n: int | None = None, strategy: str | None = None, q_now=None,
            out: Callable[[str], None] = print) -> list[PlannedMotion]:
    """Print the planned motions and their safety verdicts; connects to nothing, opens nothing.

    The plans are those of :func:`stiffbayes.campaign.dry_run` (all of a fixed plan,
    the first ``n`` random draws, the first adaptive proposal); each is routed from
    ``q_now`` (default: the home pose — a dry run does not read the robot) by
    :func:`stiffbayes.campaign.plan_route` at the envelope's caps, with the UR moveJ
    duration of every leg. Returns the motions (refused ones with their reason).
    """
    from . import campaign as _campaign
    from .backends.ur import movej_duration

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
    from . import campaign as _campaign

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


def run_campaign(config, store_path=None, *, armed: bool = False, confirm=None, prompt=None, out=None, progress: bool = True,
                 max_recoveries: int | None = None, **overrides):
    """:func:`stiffbayes.campaign.run_campaign` on the rig's hardware, with pause and resume on faults.

    Parameters
    ----------
    config : CampaignConfig, Rig, or a campaign / rig TOML path
    store_path : the store (default the config's)
    armed : a real robot moves only when True; then ``confirm(message) -> bool`` is
        asked before anything connects (default: a typed "yes" on a terminal)
    prompt : callable(message) -> str, the operator (load prompts, pauses); default stdin
    out : callable(str) for messages (default stderr)
    max_recoveries : pauses allowed (default ``[hardware] max_recoveries``)
    **overrides : strategy, target, max_experiments, seed, ... (CampaignSettings)

    A simulated rig runs as :func:`stiffbayes.campaign.run_campaign`. On a real rig,
    a recoverable fault (:class:`LinkLost`, :class:`SafetyStopped`,
    :class:`MeasurementInterrupted`) pauses the campaign with a message, waits for the
    controller (or the operator), reconnects and resumes it from the store.
    """
    from . import campaign as _campaign
    from .store import session_lock

    cfg = _campaign.as_campaign_config(config)
    hw = HardwareConfig.from_rig(cfg.rig)
    if not hw.is_real:  # the simulator: the campaign module builds it (and its hidden truth)
        return _campaign.run_campaign(config, store_path, armed=armed, progress=progress, out=out, **overrides)
    path = store_path if store_path is not None else cfg.store
    if path is None:
        raise ConfigurationError("run_campaign: no store path (argument 'store_path' or the config's 'store')")
    with session_lock(path):  # before anything connects: one session per store
        if armed:
            confirm_armed(cfg.rig, hw, confirm)
        backends = build_backends(cfg, armed=armed, confirmed=armed, prompt=prompt, out=out or _say_default)
        first = lambda b: _campaign.run_campaign(cfg, path, backends=b, armed=armed, progress=progress, out=out,  # noqa: E731
                                                 **overrides)
        return _drive(first, path, cfg, hw, armed=armed, prompt=prompt, out=out, progress=progress,
                      max_recoveries=max_recoveries, backends=backends)


def resume_campaign(store_path, *, armed: bool = False, confirm=None, prompt=None, out=None, progress: bool = True,
                    max_experiments: int | None = None, max_recoveries: int | None = None):
    """:func:`stiffbayes.campaign.resume_campaign` on the hardware the store's rig names,
    with the same confirmation and fault recovery as :func:`run_campaign`."""
    from . import campaign as _campaign
    from .store import CampaignStore, StoreError, session_lock

    p = Path(store_path)
    if not p.is_file():
        raise StoreError(f"{p}: store file not found")
    with CampaignStore(p, create=False) as st:
        cfg = _campaign.config_from_store(st)
    hw = HardwareConfig.from_rig(cfg.rig)
    if not hw.is_real:
        return _campaign.resume_campaign(p, armed=armed, progress=progress, out=out, max_experiments=max_experiments)
    with session_lock(p):  # before anything connects: one session per store
        if armed:
            confirm_armed(cfg.rig, hw, confirm)
        backends = build_backends(cfg, armed=armed, confirmed=armed, prompt=prompt, out=out or _say_default)
        first = lambda b: _campaign.resume_campaign(p, backends=b, armed=armed, progress=progress, out=out,  # noqa: E731
                                                    max_experiments=max_experiments)
        return _drive(first, p, cfg, hw, armed=armed, prompt=prompt, out=out, progress=progress,
                      max_recoveries=max_recoveries, backends=backends)

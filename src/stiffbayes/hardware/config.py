"""The ``[hardware]`` table of a rig: which robot and instruments, how to reach them.

:class:`HardwareConfig` validates the table (its keys are documented in
:mod:`stiffbayes.campaign.hardware_session`) and the hardware errors a campaign
recovers from are defined here: :class:`LinkLost`, :class:`SafetyStopped`,
:class:`MeasurementInterrupted`.
"""

from __future__ import annotations

import dataclasses
import math

from stiffbayes.errors import ConfigurationError, HardwareError
from stiffbayes.hardware.drivers import check_driver_syntax

__all__ = ["HardwareConfig", "LOAD_HANDLERS", "LinkLost", "SafetyStopped", "MeasurementInterrupted"]

LOAD_HANDLERS = ("operator", "automatic")
_KEYS = {
    "robot", "host", "frequency", "speed_cap", "acc_cap", "command_timeout_s", "connect_timeout_s", "reconnect_attempts",
    "backoff_s", "stale_after_s", "stop_deceleration", "q_tolerance", "tool_mass", "tool_cog", "load_handler",
    "prompt_timeout_s", "recover_timeout_s", "max_recoveries", "sensor", "sensors", "force_rig", "force_meter",
}  # fmt: skip
#: safety_status_bits that mean the arm was stopped by its safety system (RTDE guide)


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
    """A sensor's ``[hardware.sensors.<name>]`` table, validated as far as possible without importing.

    ``driver`` (default ``"serial"``) names the instrument's driver (an installed entry
    point of :data:`stiffbayes.hardware.drivers.GROUP`, or a raw ``module:callable``
    allowed on the command line). The serial driver's keys are checked here; another
    driver's keys are checked by its ``from_config(..., open=False)`` when the backends
    are built (:func:`stiffbayes.campaign.backends.build_backends`), before anything connects.
    """
    from stiffbayes.hardware.serial_sensor import SerialSensor

    if not isinstance(table, dict):
        raise ConfigurationError(f"{where}: expected a table, got {type(table).__name__}")
    t = dict(table)
    driver = t.get("driver", "serial")
    check_driver_syntax(driver, where)
    if driver != "serial":
        return t
    t.pop("driver", None)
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
        :class:`stiffbayes.hardware.ur.URRobot` settings (SI)
    tool_mass, tool_cog : mounted tool [kg], its centre of gravity in the flange frame [m]
    load_handler : "operator" | "automatic"
    prompt_timeout_s, recover_timeout_s, max_recoveries : operator and fault handling
    sensors : dict rig-sensor name -> its instrument table: a serial table (``SerialSensor.from_config``
        keys, no ``driver`` key) or a table with ``driver`` (another instrument's driver and its keys)
    force_rig : the ``[hardware.force_rig]`` table, or None; its ``driver`` is an entry-point name
        (or a raw ``module:callable`` used only with ``--allow-driver``, :mod:`stiffbayes.hardware.drivers`)
    force_meter : the ``[hardware.force_meter]`` table (``driver`` and its keys), or None (loads are
        taken at their nominal wrench); the meter measures each applied load
        (:mod:`stiffbayes.hardware.force_meters`: ``ur-wrist-ft``, ``ati-netft``, ``modbus-loadcell``)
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
    force_meter: dict | None = None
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
            extra = sorted(set(hw) & {"host", "sensor", "sensors", "force_rig", "force_meter"})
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
            if "driver" not in sensors[name] and int(model.n_components) != 1:
                raise ConfigurationError(f"{where}: rig sensor {name!r} ({model.kind}) has {model.n_components} components; "
                                         "a serial displacement sensor reads one (wire_potentiometer, dial_gauge); "
                                         "a tracker needs its driver (key 'driver')")
        force_rig = None
        if "force_rig" in hw:
            force_rig = hw["force_rig"]
            wf = f"{where} [hardware.force_rig]"
            if not isinstance(force_rig, dict):
                raise ConfigurationError(f"{wf}: expected a table")
            if "driver" not in force_rig:
                raise ConfigurationError(f"{wf}: missing key 'driver' (the name of an installed force-rig driver)")
            check_driver_syntax(force_rig["driver"], wf)  # imports nothing: resolve_driver does, when the rig is built
            force_rig = dict(force_rig)
        if handler == "automatic" and force_rig is None:
            raise ConfigurationError(f"{where}: load_handler = 'automatic' on a real robot needs a declared force rig "
                                     "([hardware.force_rig] driver = '<installed driver>'); masses hung by hand need "
                                     "load_handler = 'operator'")
        if handler == "operator" and force_rig is not None:
            raise ConfigurationError(f"{where}: [hardware.force_rig] is declared but load_handler = 'operator'; "
                                     "set load_handler = 'automatic' to use it")
        force_meter = None
        if "force_meter" in hw:
            wm = f"{where} [hardware.force_meter]"
            force_meter = hw["force_meter"]
            if not isinstance(force_meter, dict):
                raise ConfigurationError(f"{wm}: expected a table")
            if "driver" not in force_meter:
                raise ConfigurationError(f"{wm}: missing key 'driver' (ur-wrist-ft, ati-netft, modbus-loadcell or another "
                                         "installed force-meter driver)")
            check_driver_syntax(force_meter["driver"], wm)  # its keys: the driver's from_config(open=False)
            force_meter = dict(force_meter)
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
            load_handler=handler, sensors=sensors, force_rig=force_rig, force_meter=force_meter, where=where, **common,
        )



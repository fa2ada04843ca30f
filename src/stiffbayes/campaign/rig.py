"""The rig: what a stiffness campaign has to work with (robot, sensors, loads, envelope).

A :class:`Rig` is an immutable description, read from a TOML file by
:func:`load_rig`::

    name = "sim-ur5"                       # optional
    description = "..."                    # optional
    robot = "ur5"                          # built-in name, or a robot TOML path (relative to this file)
    tool_length = 0.0                      # optional extra tool length along TCP z [m]

    [sensors.tracker]                      # one table per sensor (stiffbayes.mechanics.sensors.sensor_from_dict)
    type = "point_tracker"
    offset = [0.10, 0.0, 0.05]             # m, tool frame
    sigma = 2e-5                           # SI; the design needs a number here
    # a wire_potentiometer may declare range = [lo, hi] (m, anchor-to-hook distance):
    # the envelope then keeps every pose and moveJ path inside it (envelope.Envelope.wires)

    [loads.mass_x30]                       # the load cases the rig can apply, in this order
    type = "hanging_mass"                  # (stiffbayes.mechanics.loads.load_from_dict)
    mass = 3.0                             # kg, everything hung (hook, cantilever) included
    offset = [0.30, 0.0, 0.0]              # m, tool frame
    [loads.pull_x]
    type = "force_pull"
    force = 40.0                           # N
    direction = [1.0, 0.0, 0.0]            # base frame
    offset = [0.0, 0.0, 0.05]              # m, tool frame
    payload = 0.3                          # kg the rig hangs on the flange

    [safety]                               # stiffbayes.hardware.envelope.Envelope.from_config keys;
    table_z = 0.0                          # missing ones: default_envelope(robot)

    [task]                                 # optional: the user's task, for the "task" criterion
    q = [0.0, -1.2, 1.5, -1.9, -1.5708, 0.0]    # rad (or q_deg = [...] in degrees)
    wrench = [0.0, 0.0, -50.0, 0.0, 0.0, 0.0]   # [f; m] at the TCP, base frame (or load = "<name>")

    [hardware]                             # optional, kept as a dict for the backends
    robot = "sim"                          # "sim" | "ur"; host, sensor port ... as they need

    [cost]                                 # optional: the rig's times (stiffbayes.design.cost)
    load_change_s = 60.0                   # settle_s, dwell_s, unloaded_s, overhead_s; [cost.load_change]

Every error names the file and the table/key (:class:`~stiffbayes.errors.ConfigurationError`).
A load heavier than the robot's payload rating is refused here already.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from stiffbayes._io import read_toml
from stiffbayes.errors import ConfigurationError, StiffbayesError
from stiffbayes.hardware.envelope import Envelope, default_envelope
from stiffbayes.kinematics.robot import Robot
from stiffbayes.kinematics.robots import list_robots, load_robot
from stiffbayes.mechanics.loads import load_from_dict, load_to_dict
from stiffbayes.mechanics.sensors import sensor_from_dict, sensor_to_dict

__all__ = ["Rig", "Task", "load_rig", "rig_from_dict", "HARDWARE_ROBOTS"]

#: values of ``[hardware] robot``
HARDWARE_ROBOTS = ("sim", "ur")
_TOP_KEYS = {"name", "description", "robot", "tool_length", "sensors", "loads", "safety", "task", "hardware", "cost"}
_TASK_KEYS = {"q", "q_deg", "wrench", "load", "label"}


@dataclasses.dataclass(frozen=True)
class Task:
    """The user's task: a pose and the wrench the process exerts there.

    Attributes
    ----------
    q : (n,) joint configuration [rad]
    wrench : (6,) [f; m] at the TCP, base frame [N, Nm]
    label : a name for reports

    The "task" design criterion reduces the predicted variance of the TCP deflection
    δp = J_v K⁻¹ Jᵀ w at this pose (after Klimchik and Pashkevich).
    """

    q: np.ndarray
    wrench: np.ndarray
    label: str = "task"


@dataclasses.dataclass(frozen=True, eq=False)
class Rig:
    """An experimental rig (immutable).

    Attributes
    ----------
    robot : Robot
    robot_ref : str — the robot as written (built-in name or resolved TOML path)
    sensors : dict name -> sensor model (``stiffbayes.mechanics.sensors``), file order
    loads : tuple of load cases (``stiffbayes.mechanics.loads``) the rig can apply
    load_names : tuple of str, the names of ``loads`` (same order)
    envelope : the safety envelope (``stiffbayes.hardware.envelope.Envelope``)
    task : Task or None
    hardware : dict, the ``[hardware]`` table as written (default ``{"robot": "sim"}``)
    name, description, source : descriptive strings (source: the file)
    cost : the cost model (``stiffbayes.design.cost.CostModel``, the ``[cost]`` table;
        default: its defaults at the envelope's speed and acceleration caps)
    """

    robot: Robot
    robot_ref: str
    sensors: dict
    loads: tuple
    load_names: tuple
    envelope: Envelope
    task: Task | None = None
    hardware: dict = dataclasses.field(default_factory=lambda: {"robot": "sim"})
    name: str = "rig"
    description: str = ""
    source: str = ""
    cost: object = None

    def __post_init__(self):
        if self.cost is None:
            from stiffbayes.design.cost import cost_from_dict

            object.__setattr__(self, "cost", cost_from_dict({}, load_names=self.load_names, speed=self.envelope.speed_cap, acc=self.envelope.acc_cap))
        if len(self.loads) != len(self.load_names):
            raise ConfigurationError("Rig: 'loads' and 'load_names' differ in length")
        if not self.loads:
            raise ConfigurationError("Rig: a rig needs at least one load case")
        if not self.sensors:
            raise ConfigurationError("Rig: a rig needs at least one sensor")

    @property
    def n_loads(self) -> int:
        """Number of load cases L."""
        return len(self.loads)

    def load_index(self, name: str) -> int:
        """Index of the load called ``name``."""
        try:
            return self.load_names.index(name)
        except ValueError:
            raise ConfigurationError(f"rig {self.name!r}: no load {name!r} (loads: {', '.join(self.load_names)})") from None

    def to_dict(self) -> dict:
        """A JSON/TOML-ready dict of the rig (what the campaign store keeps)."""
        out = {
            "name": self.name,
            "description": self.description,
            "robot": self.robot_ref,
            "sensors": {k: sensor_to_dict(s) for k, s in self.sensors.items()},
            "loads": {k: load_to_dict(l) for k, l in zip(self.load_names, self.loads)},
            "safety": {f: (list(getattr(self.envelope, f)) if f.startswith("box") else getattr(self.envelope, f)) for f in _ENVELOPE_FIELDS},
            "hardware": dict(self.hardware),
            "cost": self.cost.to_dict(),
        }
        if self.task is not None:
            out["task"] = {"q": [float(v) for v in self.task.q], "wrench": [float(v) for v in self.task.wrench], "label": self.task.label}
        return out


_ENVELOPE_FIELDS = ("table_z", "clearance", "box_lo", "box_hi", "joint_margin", "sigma_min", "L", "speed_cap", "acc_cap", "path_step")


def _numbers(value, key: str, where: str, n: int) -> np.ndarray:
    ok = isinstance(value, list) and len(value) == n and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    if not ok:
        raise ConfigurationError(f"{where}: key {key!r} must be a list of {n} numbers, got {value!r}")
    arr = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ConfigurationError(f"{where}: key {key!r} has a non-finite value")
    return arr


def _robot(doc: dict, where: str, base_dir: Path | None) -> tuple[Robot, str]:
    if "robot" not in doc:
        raise ConfigurationError(f"{where}: missing key 'robot' (a built-in name: {', '.join(list_robots())}, or a robot TOML path)")
    ref = doc["robot"]
    if not isinstance(ref, str) or not ref.strip():
        raise ConfigurationError(f"{where}: key 'robot' must be a robot name or path, got {ref!r}")
    tool_length = doc.get("tool_length", 0.0)
    if isinstance(tool_length, bool) or not isinstance(tool_length, (int, float)) or not math.isfinite(tool_length):
        raise ConfigurationError(f"{where}: key 'tool_length' must be a finite number [m], got {tool_length!r}")
    if ref not in list_robots():
        p = Path(ref)
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p
        if not p.exists():
            raise ConfigurationError(f"{where}: key 'robot': {ref!r} is neither a built-in robot ({', '.join(list_robots())}) nor an existing file (looked for {p})")
        ref = str(p.resolve())
    try:
        return load_robot(ref, tool_length=float(tool_length)), ref
    except StiffbayesError as exc:
        raise ConfigurationError(f"{where}: key 'robot': {' '.join(str(exc).split())}") from None


def _table(doc: dict, key: str, where: str, *, required: bool) -> dict:
    if key not in doc:
        if required:
            raise ConfigurationError(f"{where}: missing table [{key}]")
        return {}
    value = doc[key]
    if not isinstance(value, dict):
        raise ConfigurationError(f"{where}: [{key}] must be a table, got {type(value).__name__}")
    return value


def rig_from_dict(doc: dict, *, where: str = "rig", base_dir=None) -> Rig:
    """Build a :class:`Rig` from a parsed rig document (the TOML of :func:`load_rig`).

    ``where`` prefixes every error message (the file name); ``base_dir`` resolves a
    relative robot path.
    """
    if not isinstance(doc, dict):
        raise ConfigurationError(f"{where}: expected a table, got {type(doc).__name__}")
    unknown = sorted(set(doc) - _TOP_KEYS)
    if unknown:
        raise ConfigurationError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(_TOP_KEYS))})")
    base_dir = None if base_dir is None else Path(base_dir)
    robot, ref = _robot(doc, where, base_dir)
    n = robot.n_joints
    for key in ("name", "description"):
        if key in doc and not isinstance(doc[key], str):
            raise ConfigurationError(f"{where}: key {key!r} must be a string")

    sensors = {}
    for sname, table in _table(doc, "sensors", where, required=True).items():
        try:
            sensors[str(sname)] = sensor_from_dict(table, n_joints=n, where=f"{where} [sensors.{sname}]")
        except StiffbayesError as exc:
            raise ConfigurationError(" ".join(str(exc).split())) from None
    if not sensors:
        raise ConfigurationError(f"{where}: [sensors] is empty; a rig needs at least one sensor")

    loads, names = [], []
    for lname, table in _table(doc, "loads", where, required=True).items():
        w = f"{where} [loads.{lname}]"
        try:
            load = load_from_dict(table, where=w)
        except StiffbayesError as exc:
            raise ConfigurationError(" ".join(str(exc).split())) from None
        kg = float(load.payload_kg)
        if kg > robot.payload_max:
            raise ConfigurationError(f"{w}: payload {kg:g} kg is over the rating of {robot.name!r} ({robot.payload_max:g} kg)")
        loads.append(load)
        names.append(str(lname))
    if not loads:
        raise ConfigurationError(f"{where}: [loads] is empty; a rig needs at least one load case")

    safety = _table(doc, "safety", where, required=False)
    envelope = Envelope.from_config(safety, robot=robot, where=f"{where} [safety]") if safety else default_envelope(robot)
    envelope = envelope.with_wire_ranges(sensors)  # a wire potentiometer's measuring range bounds every pose and motion

    task = None
    if "task" in doc:
        t = _table(doc, "task", where, required=True)
        wt = f"{where} [task]"
        unknown = sorted(set(t) - _TASK_KEYS)
        if unknown:
            raise ConfigurationError(f"{wt}: unknown key {unknown[0]!r} (known: {', '.join(sorted(_TASK_KEYS))})")
        if ("q" in t) == ("q_deg" in t):
            raise ConfigurationError(f"{wt}: give exactly one of 'q' [rad] or 'q_deg' [deg]")
        q = _numbers(t["q"], "q", wt, n) if "q" in t else np.deg2rad(_numbers(t["q_deg"], "q_deg", wt, n))
        if ("wrench" in t) == ("load" in t):
            raise ConfigurationError(f"{wt}: give exactly one of 'wrench' ([f; m], base frame) or 'load' (a load name)")
        if "wrench" in t:
            wrench = _numbers(t["wrench"], "wrench", wt, 6)
        else:
            lname = t["load"]
            if lname not in names:
                raise ConfigurationError(f"{wt}: key 'load': no load {lname!r} (loads: {', '.join(names)})")
            from stiffbayes.mechanics.loads import wrench_base

            wrench = np.asarray(wrench_base(robot, loads[names.index(lname)], q))
        label = t.get("label", "task")
        if not isinstance(label, str):
            raise ConfigurationError(f"{wt}: key 'label' must be a string")
        task = Task(q=q, wrench=wrench, label=label)

    hardware = dict(_table(doc, "hardware", where, required=False)) or {"robot": "sim"}
    hw_robot = hardware.get("robot", "sim")
    if hw_robot not in HARDWARE_ROBOTS:
        raise ConfigurationError(f"{where} [hardware]: key 'robot' must be one of {HARDWARE_ROBOTS}, got {hw_robot!r}")
    from stiffbayes.design.cost import cost_from_dict

    cost = cost_from_dict(_table(doc, "cost", where, required=False), load_names=names, speed=envelope.speed_cap, acc=envelope.acc_cap,
                          where=f"{where} [cost]")
    return Rig(
        cost=cost,
        robot=robot,
        robot_ref=ref,
        sensors=sensors,
        loads=tuple(loads),
        load_names=tuple(names),
        envelope=envelope,
        task=task,
        hardware=hardware,
        name=str(doc.get("name", "rig")),
        description=str(doc.get("description", "")),
        source=where,
    )


def load_rig(path) -> Rig:
    """Read a rig TOML file (module docstring); errors name the file and the key.

    Raises
    ------
    ConfigurationError
        Missing/unreadable file, malformed TOML, unknown or bad keys, a load over the
        payload rating; one line, starting with the path.
    """
    p, doc = read_toml(path, "rig file")
    return rig_from_dict(doc, where=str(p), base_dir=p.parent)

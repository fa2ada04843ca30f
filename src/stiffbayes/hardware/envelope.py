"""The safety envelope: the limits of a rig's cell that every pose and motion must respect.

:class:`Envelope` holds them (immutable, SI, base frame); :mod:`stiffbayes.hardware.safety`
checks poses and motions against it and :class:`stiffbayes.hardware.safe_robot.SafeRobot`
enforces it on a robot backend. A rig's ``[safety]`` table builds one
(:meth:`Envelope.from_config`); its wire potentiometers add their measuring ranges
(:meth:`Envelope.with_wire_ranges`).

Default envelope: a UR5 on a table
----------------------------------
:class:`Envelope` defaults describe a UR5 (no tool) whose base flange stands on the
table at base-frame z = 0: ``table_z = 0``, ``clearance = 0.05`` m (the wrist links are
~0.045 m in radius around their axes), workspace box ``[-1.1, -1.1, 0] .. [1.1, 1.1,
1.2]`` m (the reach sphere's bounding box: set it to your cell!), ``joint_margin = 0.05``
rad, ``sigma_min = 0.02`` with ``L = 0.8488`` m (the thesis's normalising length for the
UR5, text after seed 000 eq. 119; ~18 % of uniformly random UR5 poses in [-π, π]^6 fall
below), ``speed_cap = 0.5`` rad/s and ``acc_cap = 1.0`` rad/s^2 (below ur_rtde's moveJ
defaults 1.05 and 1.4; a stiffness campaign needs no speed), ``path_step = 0.005`` rad.
:func:`default_envelope` derives L and the box from any robot (including its tool).
"""

from __future__ import annotations

import math

import equinox as eqx
import numpy as np

from stiffbayes.errors import ConfigurationError
from stiffbayes.kinematics.chain import joint_frames
from stiffbayes.kinematics.robot import Robot

__all__ = ["Envelope", "SafetyPolicy", "default_envelope"]


class Envelope(eqx.Module):
    """The safety envelope (immutable; an equinox Module, i.e. a frozen dataclass).

    Attributes (SI units, base frame)
    ---------------------------------
    table_z : z of the table surface [m]
    clearance : the smallest allowed height above the table of any checked point [m]
    box_lo, box_hi : (3,) corners of the TCP workspace box [m]
    joint_margin : distance kept from each joint limit [rad]
    sigma_min : smallest allowed σ_min of J_N = [J_v / L; J_ω] (dimensionless)
    L : normalising (characteristic) length [m] (seed 000 eq. 119)
    speed_cap : joint speed cap [rad/s]
    acc_cap : joint acceleration cap [rad/s^2]
    path_step : largest joint change between path samples [rad]
    wires : ((a_x, a_y, a_z, o_x, o_y, o_z, lo, hi), ...) — wire potentiometers with a
        measuring range: anchor a (base frame), attachment offset o (tool frame), the
        allowed distances lo <= |s − a| <= hi [m]; :meth:`with_wire_ranges` fills it
        from a rig's sensors (not a ``[safety]`` key)
    wire_names : their sensor names (for messages)

    The defaults are a UR5 on a table (module docstring).
    """

    table_z: float = 0.0
    clearance: float = 0.05
    box_lo: tuple = (-1.1, -1.1, 0.0)
    box_hi: tuple = (1.1, 1.1, 1.2)
    joint_margin: float = 0.05
    sigma_min: float = 0.02
    L: float = 0.8488
    speed_cap: float = 0.5
    acc_cap: float = 1.0
    path_step: float = 0.005
    wires: tuple = ()
    wire_names: tuple = eqx.field(static=True, default=())

    def __check_init__(self):
        where = "safety envelope"
        for name in ("table_z", "clearance", "joint_margin", "sigma_min", "L", "speed_cap", "acc_cap", "path_step"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ConfigurationError(f"{where}: {name!r} must be a finite number, got {v!r}")
        for name in ("clearance", "joint_margin", "sigma_min"):
            if getattr(self, name) < 0:
                raise ConfigurationError(f"{where}: {name!r} must be >= 0, got {getattr(self, name)!r}")
        for name in ("L", "speed_cap", "acc_cap", "path_step"):
            if getattr(self, name) <= 0:
                raise ConfigurationError(f"{where}: {name!r} must be > 0, got {getattr(self, name)!r}")
        for name in ("box_lo", "box_hi"):
            v = getattr(self, name)
            if not isinstance(v, tuple) or len(v) != 3 or not all(
                isinstance(x, float) and math.isfinite(x) for x in v
            ):
                raise ConfigurationError(f"{where}: {name!r} must be 3 finite numbers [m], got {v!r}")
        if not all(lo < hi for lo, hi in zip(self.box_lo, self.box_hi)):
            raise ConfigurationError(f"{where}: 'box_lo' must be below 'box_hi' on every axis")
        if isinstance(self.wires, tuple):  # (a traced envelope inside jit holds arrays: checked when built)
            if len(self.wire_names) != len(self.wires):
                raise ConfigurationError(f"{where}: 'wire_names' must name each of the {len(self.wires)} wires")
            for nm, w in zip(self.wire_names, self.wires):
                if isinstance(w, tuple) and all(isinstance(x, float) for x in w):
                    if len(w) != 8 or not all(math.isfinite(x) for x in w) or not 0.0 <= w[6] < w[7]:
                        raise ConfigurationError(f"{where}: wire {nm!r} must be 8 finite numbers with 0 <= lo < hi")

    def __init__(self, **kw):
        # explicit __init__ so that lists/arrays/ints given for the fields become floats
        defaults = {f: getattr(type(self), f) for f in _FIELDS}
        wires = kw.pop("wires", ())
        self.wire_names = tuple(str(x) for x in kw.pop("wire_names", tuple(f"wire {i + 1}" for i in range(len(wires)))))
        try:
            self.wires = tuple(tuple(float(x) for x in np.asarray(w, dtype=np.float64).reshape(-1)) for w in wires)
        except (TypeError, ValueError):
            raise ConfigurationError("safety envelope: 'wires' must be rows of 8 numbers") from None
        for key in kw:
            if key not in defaults:
                raise ConfigurationError(f"safety envelope: unknown field {key!r} (known: {', '.join(_FIELDS)})")
        for f in _FIELDS:
            v = kw.get(f, defaults[f])
            if f in ("box_lo", "box_hi"):
                try:
                    v = tuple(float(x) for x in np.asarray(v, dtype=np.float64).reshape(-1))
                except (TypeError, ValueError):
                    raise ConfigurationError(f"safety envelope: {f!r} must be 3 numbers [m], got {v!r}") from None
            elif isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool):
                v = float(v)
            setattr(self, f, v)

    @property
    def z_min(self) -> float:
        """Lowest allowed z of any checked point: ``table_z + clearance`` [m]."""
        return self.table_z + self.clearance

    def replace(self, **changes) -> "Envelope":
        """A copy with some fields replaced."""
        kw = {f: getattr(self, f) for f in _FIELDS + ("wires", "wire_names")}
        kw.update(changes)
        return Envelope(**kw)

    def with_wire_ranges(self, sensors: dict) -> "Envelope":
        """This envelope with the measuring range of every wire potentiometer in
        ``sensors`` (name -> sensor) that declares one (``range_m``) as a constraint."""
        from stiffbayes.mechanics.sensors import WirePotentiometer

        rows, names = [], []
        for nm, sensor in sensors.items():
            if isinstance(sensor, WirePotentiometer) and sensor.range_m is not None:
                rows.append(tuple(np.asarray(sensor.anchor_base, dtype=np.float64)) + tuple(np.asarray(sensor.offset_tool, dtype=np.float64))
                            + tuple(sensor.range_m))
                names.append(str(nm))
        return self.replace(wires=tuple(rows), wire_names=tuple(names))

    @classmethod
    def from_config(cls, config: dict, *, robot: Robot | None = None, where: str = "[safety]") -> "Envelope":
        """Build from a config table (e.g. ``[safety]`` of a rig TOML).

        Keys are the field names (``table_z, clearance, box_lo, box_hi, joint_margin,
        sigma_min, L, speed_cap, acc_cap, path_step``); missing ones take
        :func:`default_envelope(robot) <default_envelope>` (or the UR5 defaults when
        ``robot`` is None). An unknown key or a bad value raises ConfigurationError
        naming the key.
        """
        if not isinstance(config, dict):
            raise ConfigurationError(f"{where}: expected a table of safety settings, got {type(config).__name__}")
        base = default_envelope(robot) if robot is not None else cls()
        kw = {f: getattr(base, f) for f in _FIELDS}
        for key, value in config.items():
            if key not in kw:
                raise ConfigurationError(f"{where}: unknown key {key!r} (known: {', '.join(_FIELDS)})")
            if key in ("box_lo", "box_hi"):
                try:
                    arr = np.asarray(value, dtype=np.float64)
                except (TypeError, ValueError):
                    arr = None
                if arr is None or arr.shape != (3,) or not np.all(np.isfinite(arr)):
                    raise ConfigurationError(f"{where}: key {key!r} must be a list of 3 finite numbers [m], got {value!r}")
                kw[key] = tuple(float(x) for x in arr)
            else:
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                    raise ConfigurationError(f"{where}: key {key!r} must be a finite number, got {value!r}")
                kw[key] = float(value)
        try:
            return cls(**kw)
        except ConfigurationError as exc:
            raise ConfigurationError(f"{where}: {exc}") from None


_FIELDS = ("table_z", "clearance", "box_lo", "box_hi", "joint_margin", "sigma_min", "L", "speed_cap", "acc_cap", "path_step")

#: the brief's name for the same thing
SafetyPolicy = Envelope


def _sample_reach(robot: Robot, n_samples: int = 4096):
    """Sampled max TCP distance from the base origin and from joint 1's axis (seed 0).

    Computed once per robot and version (:func:`stiffbayes._traces.memo`): every rig
    load needs it, and 4096 poses of kinematics are a noticeable part of a warm command.
    """
    from stiffbayes._traces import memo

    return tuple(memo("sample-reach", lambda rb, ns: list(_sample_reach_now(rb, int(ns))), robot, np.int64(n_samples)))


def _sample_reach_now(robot: Robot, n_samples: int):
    rng = np.random.default_rng(0)
    lo = np.maximum(np.asarray(robot.lower), -np.pi)
    hi = np.minimum(np.asarray(robot.upper), np.pi)
    q = rng.uniform(lo, hi, size=(n_samples, robot.n_joints))
    frames = np.asarray(joint_frames(robot, q))
    tcp = (frames[:, -1] @ np.asarray(robot.tool))[:, :3, 3]
    p1, z1 = frames[:, 0, :3, 3], frames[:, 0, :3, :3] @ np.asarray(robot.axes[0])
    rel = tcp - p1
    radial = rel - np.sum(rel * z1, axis=1, keepdims=True) * z1
    base_o = np.asarray(robot.base)[:3, 3]
    return float(np.max(np.linalg.norm(tcp - base_o, axis=1))), float(np.max(np.linalg.norm(radial, axis=1)))


def default_envelope(robot: Robot, *, table_z: float = 0.0, **overrides) -> Envelope:
    """The default envelope for ``robot`` standing on a table at ``table_z``.

    L is the sampled maximum distance of the TCP from joint 1's axis (the thesis's
    reach R̄, text after seed 000 eq. 119; 4096 poses, seed 0), and the box is the
    bounding box of the sampled reach sphere around the base origin (x, y in ±1.05 R,
    z from the table to 1.05 R above the base). Other fields keep the UR5 defaults of
    :class:`Envelope`. ``overrides`` replace any field.
    """
    reach, radial = _sample_reach(robot)
    r = 1.05 * reach
    bz = float(np.asarray(robot.base)[2, 3])
    kw = dict(table_z=float(table_z), L=radial, box_lo=(-r, -r, float(table_z)), box_hi=(r, r, bz + r))
    kw.update(overrides)
    return Envelope(**kw)


r"""Load cases: what the rig applies to the robot, mapped to a wrench at the TCP.

A load case is an immutable pytree (``equinox.Module``). Both kinds are a force that
is *fixed in the world* applied at a point fixed in the *tool* frame:

- :class:`HangingMass` — a mass m [kg] hanging at ``offset_tool`` r [m] (e.g. on the
  end of a cantilever); its weight is f = m g, with g = ``robot.gravity`` (base frame,
  default (0, 0, -9.80665) m/s², DESIGN §6). It stays vertical when the robot deflects.
- :class:`ForcePull` — a force rig (cable over a pulley, spring balance) pulling with
  ``force`` F [N] along the unit world direction d at ``offset_tool``: f = F d.

The wrench at the TCP in the base frame (DESIGN §3, rows [f; m]) is

.. math:: w(q) = \begin{bmatrix} f \\ (R(q)\, r) \times f \end{bmatrix}

with R(q) the TCP orientation (seed 000 §5.3.1 and appendix 7.3, where the thesis
composes the same wrench from its 1.904 kg mass on a 0.5 m cantilever; eq. 120).

The pose dependence of w (through R) is what makes the exact equilibrium of
:func:`stiffbayes.mechanics.elastostatics.deflection_exact` differ from the linear model.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from stiffbayes._validate import device_array, is_traced, vector3
from stiffbayes.errors import ConfigurationError, DataError
from stiffbayes.kinematics.chain import fk

__all__ = [
    "HangingMass",
    "ForcePull",
    "wrench_base",
    "force_and_offset",
    "wrench_from_pose",
    "load_from_dict",
    "load_to_dict",
    "THESIS_MASS_KG",
    "THESIS_CANTILEVER_M",
    "THESIS_LOAD",
]

#: the thesis's mass [kg] (seed 000 §5.3.1)
THESIS_MASS_KG = 1.904
#: length of the thesis's cantilever [m] (seed 000 appendix 7.3: moment g·m·0.5)
THESIS_CANTILEVER_M = 0.5


def _scalar(x, name: str, *, where: str) -> float:
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigurationError(f"{where}: argument {name!r} is not numeric") from None
    if arr.shape != ():
        raise ConfigurationError(f"{where}: argument {name!r} must be a scalar, got shape {arr.shape}")
    if not np.isfinite(arr):
        raise ConfigurationError(f"{where}: argument {name!r} is not finite ({float(arr)})")
    return float(arr)


def _unit(v: np.ndarray, name: str, *, where: str) -> np.ndarray:
    norm = float(np.linalg.norm(v))
    if norm < 1e-12:
        raise ConfigurationError(f"{where}: argument {name!r} is a zero vector, expected a direction")
    # normalise only when needed, so that a unit vector round-trips bit for bit
    return v if abs(norm - 1.0) <= 1e-12 else v / norm


def _fmt(v) -> str:
    return "[" + ", ".join(f"{float(x):.6g}" for x in np.asarray(v)) + "]"


class HangingMass(eqx.Module):
    """A mass hanging at a point fixed in the tool frame; its weight stays vertical.

    Parameters
    ----------
    mass : float
        Mass m [kg], >= 0 (the hook, cantilever tip weight etc. included).
    offset_tool : (3,) array
        Where it hangs, in the TCP frame [m] (e.g. the tip of a cantilever).
    label : str, optional
        A name for reports and tables (default: made from the values).

    Notes
    -----
    Force f = m g (g = ``robot.gravity``, base frame). ``payload_kg`` = m: it adds to
    the payload the safety layer checks against ``robot.payload_max``.
    """

    mass: jnp.ndarray
    offset_tool: jnp.ndarray
    label: str = eqx.field(static=True, default="")

    def __init__(self, mass, offset_tool=(0.0, 0.0, 0.0), *, label: str | None = None):
        where = "HangingMass"
        if is_traced((mass, offset_tool)):
            self.mass = jnp.asarray(mass, dtype=jnp.float64)
            self.offset_tool = jnp.asarray(offset_tool, dtype=jnp.float64)
            self.label = label or "hanging mass"
            return
        m = _scalar(mass, "mass", where=where)
        if m < 0:
            raise ConfigurationError(f"{where}: argument 'mass' must be >= 0 kg, got {m}")
        r = vector3(offset_tool, "offset_tool", where)
        self.mass = device_array(m, dtype=np.float64)
        self.offset_tool = device_array(r)
        self.label = label if label else f"{m:.6g} kg at {_fmt(r)} m (tool)"

    @property
    def payload_kg(self):
        """Mass this load adds to the robot's payload [kg]."""
        return self.mass


class ForcePull(eqx.Module):
    """A force of fixed magnitude along a fixed world direction (cable over a pulley).

    Parameters
    ----------
    force : float
        Magnitude F [N], >= 0.
    direction_base : (3,) array
        Direction of the pull in the base frame (normalised; must not be zero).
    offset_tool : (3,) array
        Where the cable is attached, in the TCP frame [m].
    payload : float, optional
        Mass the rig hangs on the robot [kg] (hook, load cell); 0 by default. Only
        the safety layer uses it (``payload_kg``); the force is ``force`` alone.
    label : str, optional
        A name for reports and tables (default: made from the values).
    """

    force: jnp.ndarray
    direction_base: jnp.ndarray
    offset_tool: jnp.ndarray
    payload: jnp.ndarray
    label: str = eqx.field(static=True, default="")

    def __init__(self, force, direction_base, offset_tool=(0.0, 0.0, 0.0), *, payload=0.0, label: str | None = None):
        where = "ForcePull"
        if is_traced((force, direction_base, offset_tool, payload)):
            d = jnp.asarray(direction_base, dtype=jnp.float64)
            self.force = jnp.asarray(force, dtype=jnp.float64)
            self.direction_base = d / jnp.linalg.norm(d)
            self.offset_tool = jnp.asarray(offset_tool, dtype=jnp.float64)
            self.payload = jnp.asarray(payload, dtype=jnp.float64)
            self.label = label or "force pull"
            return
        f = _scalar(force, "force", where=where)
        if f < 0:
            raise ConfigurationError(f"{where}: argument 'force' must be >= 0 N, got {f} (reverse 'direction_base' instead)")
        d = _unit(vector3(direction_base, "direction_base", where), "direction_base", where=where)
        r = vector3(offset_tool, "offset_tool", where)
        p = _scalar(payload, "payload", where=where)
        if p < 0:
            raise ConfigurationError(f"{where}: argument 'payload' must be >= 0 kg, got {p}")
        self.force = device_array(f, dtype=np.float64)
        self.direction_base = device_array(d)
        self.offset_tool = device_array(r)
        self.payload = device_array(p, dtype=np.float64)
        self.label = label if label else f"pull {f:.6g} N along {_fmt(d)} (base) at {_fmt(r)} m (tool)"

    @property
    def payload_kg(self):
        """Mass this load adds to the robot's payload [kg] (``payload``, 0 by default)."""
        return self.payload


#: the thesis's load (seed 000 §5.3.1, eq. 120): 1.904 kg at the end of a 0.5 m
#: cantilever along the tool x axis (appendix 7.3 puts the force along tool x and the
#: 0.5 m lever in the moment; here the lever is the offset and gravity is vertical).
THESIS_LOAD = HangingMass(THESIS_MASS_KG, (THESIS_CANTILEVER_M, 0.0, 0.0), label="thesis: 1.904 kg on a 0.5 m cantilever")


def force_and_offset(robot, load):
    """The world-fixed force f [N] (base frame) and its tool-frame point r [m].

    Every load case reduces to this pair (``None`` gives zeros); the elastostatic
    kernels work on it so that a load's label never triggers a recompilation.
    """
    if load is None:
        z = jnp.zeros(3)
        return z, z
    if isinstance(load, HangingMass):
        size, direction = load.mass, robot.gravity
    elif isinstance(load, ForcePull):
        size, direction = load.force, load.direction_base
    else:
        raise ConfigurationError(f"argument 'load': expected HangingMass, ForcePull or None, got {type(load).__name__}")
    xp = jnp if is_traced(size, direction) else np  # NumPy when concrete: an eager jnp product compiles a program
    return xp.asarray(size) * xp.asarray(direction), load.offset_tool


def wrench_from_pose(tcp_pose, force_base, offset_tool):
    r"""Wrench [f; (R r) × f] at the TCP (base frame) for a world-fixed force at a tool point.

    ``tcp_pose`` (..., 4, 4); returns (..., 6), NumPy for concrete inputs (eager jnp
    operations would each compile a program), JAX inside a trace.
    """
    xp = jnp if is_traced(tcp_pose, force_base, offset_tool) else np
    rot = xp.asarray(tcp_pose)[..., :3, :3]
    r_base = xp.einsum("...ij,j->...i", rot, xp.asarray(offset_tool))
    f = xp.broadcast_to(xp.asarray(force_base), r_base.shape)
    return xp.concatenate([f, xp.cross(r_base, f)], axis=-1)


def wrench_base(robot, load, q):
    r"""Wrench that ``load`` exerts at the TCP, base frame, rows [f; m], shape (..., 6).

    .. math:: w = \begin{bmatrix} f \\ (R(q)\, r) \times f \end{bmatrix}, \quad
              f = m g \;\text{(hanging mass)}, \quad f = F d \;\text{(pull)}

    (seed 000 §5.3.1, appendix 7.3, eq. 120). Batched over the leading dims of ``q``;
    ``load=None`` gives zeros.
    """
    if is_traced(q):
        q = jnp.asarray(q, dtype=jnp.float64)
    else:
        q = np.asarray(q, dtype=np.float64)
        _check_q(robot, q)
    f, r = force_and_offset(robot, load)
    return wrench_from_pose(fk(robot, q), f, r)


def _check_q(robot, q) -> None:
    arr = np.asarray(q)
    n = robot.n_joints
    if arr.ndim == 0 or arr.shape[-1] != n:
        raise ConfigurationError(f"argument 'q': last dimension must be {n} (joints of {robot.name!r}), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ConfigurationError("argument 'q': non-finite joint value")


# ---------------------------------------------------------------- (de)serialisation
_LOAD_KEYS = {
    "hanging_mass": {"type", "mass", "offset", "label"},
    "force_pull": {"type", "force", "direction", "offset", "payload", "label"},
}


def load_from_dict(d: dict, *, where: str = "load"):
    """Build a load from a sidecar-TOML table.

    Keys: ``type = "hanging_mass"`` with ``mass`` [kg], ``offset`` [m, tool frame];
    or ``type = "force_pull"`` with ``force`` [N], ``direction`` (base frame),
    ``offset`` [m, tool], optional ``payload`` [kg]; optional ``label``.
    Errors (:class:`DataError`) name ``where`` and the key.
    """
    if not isinstance(d, dict):
        raise DataError(f"{where}: expected a table, got {type(d).__name__}")
    kind = d.get("type")
    if kind not in _LOAD_KEYS:
        raise DataError(f"{where}: key 'type' must be one of {sorted(_LOAD_KEYS)}, got {kind!r}")
    extra = sorted(set(d) - _LOAD_KEYS[kind])
    if extra:
        raise DataError(f"{where}: unknown key {extra[0]!r} for a {kind}")

    def need(key):
        if key not in d:
            raise DataError(f"{where}: missing key {key!r}")
        return d[key]

    label = d.get("label")
    try:
        if kind == "hanging_mass":
            return HangingMass(need("mass"), d.get("offset", (0.0, 0.0, 0.0)), label=label)
        return ForcePull(need("force"), need("direction"), d.get("offset", (0.0, 0.0, 0.0)), payload=d.get("payload", 0.0), label=label)
    except ConfigurationError as exc:
        msg = str(exc).split(": ", 1)[-1]
        for arg, key in (("offset_tool", "offset"), ("direction_base", "direction")):
            msg = msg.replace(f"argument {arg!r}", f"key {key!r}")
        msg = msg.replace("argument '", "key '")
        raise DataError(f"{where}: {msg}") from None


def load_to_dict(load) -> dict:
    """The sidecar-TOML table of a load (inverse of :func:`load_from_dict`)."""
    if isinstance(load, HangingMass):
        return {"type": "hanging_mass", "mass": float(load.mass), "offset": [float(x) for x in load.offset_tool], "label": load.label}
    if isinstance(load, ForcePull):
        return {
            "type": "force_pull",
            "force": float(load.force),
            "direction": [float(x) for x in load.direction_base],
            "offset": [float(x) for x in load.offset_tool],
            "payload": float(load.payload),
            "label": load.label,
        }
    raise ConfigurationError(f"argument 'load': expected HangingMass or ForcePull, got {type(load).__name__}")

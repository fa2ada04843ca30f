"""Built-in robot descriptions (TOML) and the loader.

A robot TOML file states its units, base frame, zero pose and the source of its
numbers. Keys (lengths in ``length_unit``, angles in ``angle_unit``; everything is
converted to SI on load)::

    name, description, source, base_frame, zero_pose   # strings (all required)
    convention = "standard" | "modified"               # DH convention
    length_unit = "m" | "mm";  angle_unit = "rad" | "deg"
    payload_max_kg = 5.0
    [dh]      d, a, alpha, offset                      # one entry per joint
    [limits]  lower, upper, velocity_max               # angle_unit, angle_unit/s
    [links]   mass (kg), com (n x 3), com_frame = "dh" | "joint"   (optional)
    [tool]    xyz, rpy                                  (optional)
    [stiffness] nominal (Nm/rad)                        (optional)
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np

from stiffbayes.errors import RobotDefinitionError
from stiffbayes.kinematics.robot import Robot
from stiffbayes.kinematics.transforms import homogeneous, rpy_to_matrix

__all__ = ["load_robot", "list_robots", "robot_from_toml"]

_LENGTH = {"m": 1.0, "mm": 1e-3}
_ANGLE = {"rad": 1.0, "deg": math.pi / 180.0}
_REQUIRED = ("name", "description", "source", "base_frame", "zero_pose", "convention")


def list_robots() -> list[str]:
    """Names of the built-in robots."""
    files = resources.files(__package__).iterdir()
    return sorted(Path(str(f)).stem for f in files if str(f).endswith(".toml"))


def _get(table: dict, key: str, where: str, *, n: int | None = None, optional=False, default=None):
    if key not in table:
        if optional:
            return default
        raise RobotDefinitionError(f"{where}: missing key {key!r}")
    value = table[key]
    if n is not None:
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise RobotDefinitionError(f"{where}: {key!r} must be a list of numbers") from None
        if arr.shape[:1] != (n,):
            raise RobotDefinitionError(f"{where}: {key!r} has {arr.shape[0] if arr.ndim else 0} entries, expected {n}")
        if not np.all(np.isfinite(arr)):
            raise RobotDefinitionError(f"{where}: {key!r} contains a non-finite value")
        return arr
    return value


def _table(doc: dict, key: str, where: str) -> dict:
    value = doc.get(key, {})
    if not isinstance(value, dict):
        raise RobotDefinitionError(f"{where}: [{key}] must be a table")
    return value


def robot_from_toml(path, *, tool_length: float = 0.0) -> Robot:
    """Read a robot TOML file (see the module docstring for the keys)."""
    path = Path(path)
    where = str(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise RobotDefinitionError(f"{where}: cannot read robot file ({exc.strerror})") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RobotDefinitionError(f"{where}: malformed TOML ({exc})") from None
    for key in _REQUIRED:
        _get(doc, key, where)
    lu = _get(doc, "length_unit", where, optional=True, default="m")
    au = _get(doc, "angle_unit", where, optional=True, default="rad")
    if lu not in _LENGTH:
        raise RobotDefinitionError(f"{where}: length_unit must be one of {sorted(_LENGTH)}, got {lu!r}")
    if au not in _ANGLE:
        raise RobotDefinitionError(f"{where}: angle_unit must be one of {sorted(_ANGLE)}, got {au!r}")
    ls, as_ = _LENGTH[lu], _ANGLE[au]
    dh = _get(doc, "dh", where)
    if not isinstance(dh, dict):
        raise RobotDefinitionError(f"{where}: [dh] must be a table")
    wdh = f"{where} [dh]"
    d = _get(dh, "d", wdh)
    if not isinstance(d, list) or not d:
        raise RobotDefinitionError(f"{wdh}: 'd' must be a non-empty list")
    n = len(d)
    d = _get(dh, "d", wdh, n=n) * ls
    a = _get(dh, "a", wdh, n=n) * ls
    alpha = _get(dh, "alpha", wdh, n=n) * as_
    offset = _get(dh, "offset", wdh, n=n, optional=True, default=np.zeros(n)) * as_
    lim = _table(doc, "limits", where)
    wl = f"{where} [limits]"
    lower = _get(lim, "lower", wl, n=n, optional=True, default=np.full(n, -2 * np.pi / as_)) * as_
    upper = _get(lim, "upper", wl, n=n, optional=True, default=np.full(n, 2 * np.pi / as_)) * as_
    vmax = _get(lim, "velocity_max", wl, n=n, optional=True, default=np.full(n, np.pi / as_)) * as_
    links = _table(doc, "links", where)
    wk = f"{where} [links]"
    masses = _get(links, "mass", wk, n=n, optional=True, default=np.zeros(n))
    coms = _get(links, "com", wk, n=n, optional=True, default=np.zeros((n, 3)))
    if np.shape(coms) != (n, 3):
        raise RobotDefinitionError(f"{wk}: 'com' must be {n} rows of 3 numbers")
    coms = coms * ls
    com_frame = links.get("com_frame", "dh")
    tool_t = _table(doc, "tool", where)
    wt = f"{where} [tool]"
    xyz = _get(tool_t, "xyz", wt, n=3, optional=True, default=np.zeros(3)) * ls
    rpy = _get(tool_t, "rpy", wt, n=3, optional=True, default=np.zeros(3)) * as_
    tool = np.asarray(homogeneous(rpy_to_matrix(rpy), xyz))
    if tool_length:
        if not math.isfinite(tool_length):
            raise RobotDefinitionError(f"{where}: tool_length must be finite")
        extra = np.eye(4)
        extra[2, 3] = tool_length
        tool = tool @ extra
    stiff = _table(doc, "stiffness", where)
    nominal = _get(stiff, "nominal", f"{where} [stiffness]", n=n, optional=True, default=None)
    payload = _get(doc, "payload_max_kg", where, optional=True, default=0.0)
    if not isinstance(payload, (int, float)) or payload < 0:
        raise RobotDefinitionError(f"{where}: payload_max_kg must be a non-negative number")
    try:
        return Robot.from_dh(
            d,
            a,
            alpha,
            offset=offset,
            convention=doc["convention"],
            lower=lower,
            upper=upper,
            velocity_max=vmax,
            tool=tool,
            name=str(doc["name"]),
            masses=masses,
            coms=coms,
            com_frame=com_frame,
            payload_max=float(payload),
            nominal_stiffness=nominal,
            source=str(doc["source"]),
        )
    except RobotDefinitionError as exc:
        raise RobotDefinitionError(f"{where}: {exc}") from None


def load_robot(name_or_path, *, tool_length: float = 0.0) -> Robot:
    """Load a built-in robot by name (``list_robots()``) or a robot TOML file by path.

    Parameters
    ----------
    name_or_path : str or Path
        ``"ur5"``, ``"ur5e"``, ``"ur10"``, ``"irb1400"``, ``"panda"``, or a path to a
        ``.toml`` file.
    tool_length : float
        Extra tool length [m] along the TCP z axis (the IRB1400's ``d`` of seed 001
        Table 2.1: d6 = 85 mm + d).
    """
    s = str(name_or_path)
    p = Path(s)
    if s.endswith(".toml") or p.is_file():
        if not p.exists():
            raise RobotDefinitionError(f"{s}: robot file not found")
        return robot_from_toml(p, tool_length=tool_length)
    if s not in list_robots():
        raise RobotDefinitionError(f"unknown robot {s!r}; built-in robots: {', '.join(list_robots())}")
    with resources.as_file(resources.files(__package__) / f"{s}.toml") as f:
        return robot_from_toml(f, tool_length=tool_length)

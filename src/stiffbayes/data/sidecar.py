r"""The sidecar TOML of a measurement table: :class:`Meta`, what the rows refer to.

The sidecar ``<stem>.toml`` beside ``<stem>.csv`` (``data.toml`` beside ``data.csv``,
:func:`sidecar_path`) holds what the rows refer to::

    robot = "ur5"                      # built-in name, or a robot TOML path relative to this file
    [sensors.tracker]                  # one table per sensor (stiffbayes.mechanics.sensors.sensor_from_dict)
    type = "point_tracker"
    offset = [0.1, 0.0, 0.05]
    sigma = 2e-5                       # or "infer"
    [loads.thesis]                     # optional: the load cases used (stiffbayes.mechanics.loads.load_from_dict)
    type = "hanging_mass"
    mass = 1.904
    offset = [0.5, 0.0, 0.0]
    [prior]                            # optional: log_k_mean + log_k_sd, or k_guess + rel_sd
    k_guess = [1e5, 1e5, 5e4, 1e4, 1e4, 1e4]   # a number or one per joint
    rel_sd = 1.0

:func:`read_meta` reads and validates it (a :class:`~stiffbayes.errors.DataError`
naming the file and the key); :func:`_toml_dumps` of :func:`_meta_doc` is the text
that :func:`~stiffbayes.data.table.write_table` writes beside a table, with a robot
TOML path made relative to the new sidecar's folder.
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from stiffbayes.errors import (
    ConfigurationError,
    DataError,
    RobotDefinitionError,
    StiffbayesError,
)
from stiffbayes.kinematics.robot import Robot
from stiffbayes.kinematics.robots import list_robots, load_robot

__all__ = ["Meta", "sidecar_path", "read_meta"]

_PRIOR_MEANS = ("log_k_mean", "k_guess", "k0", "nominal")
_PRIOR_VECTOR = ("log_k_mean", "k_guess", "k0", "nominal", "log_k_sd", "log_sd", "rel_sd")
_PRIOR_SCALAR = ("sigma_median", "sigma_log_sd")


def sidecar_path(table_path) -> Path:
    """The sidecar TOML of a table: ``<stem>.toml`` beside it (``data.csv`` -> ``data.toml``)."""
    p = Path(table_path)
    return p.with_suffix(".toml")


@dataclass(frozen=True)
class Meta:
    """What the rows refer to (the sidecar TOML).

    Attributes
    ----------
    robot : Robot
    robot_ref : str
        The robot as written in the sidecar: a built-in name, or a robot TOML path
        (relative paths are relative to the sidecar's folder, ``source``'s parent).
    sensors : dict name -> sensor (``stiffbayes.mechanics.sensors``), in sidecar order
    loads : dict name -> load (``stiffbayes.mechanics.loads``), possibly empty
    source : Path or None, the sidecar file it was read from
    prior : dict, the validated ``[prior]`` table (empty if absent); values are floats
        or lists of n floats, keys as written (``log_k_mean``/``log_k_sd`` or
        ``k_guess``/``rel_sd``, plus any other keys passed through unchanged)

    Treat the dicts as read-only.
    """

    robot: Robot
    robot_ref: str
    sensors: dict
    loads: dict = field(default_factory=dict)
    source: Path | None = None
    prior: dict = field(default_factory=dict)


# ---------------------------------------------------------------- sidecar
def _resolve_robot(ref: str, base_dir: Path | None, where: str) -> Robot:
    if not isinstance(ref, str) or not ref.strip():
        raise DataError(f"{where}: key 'robot' must be a built-in robot name or a path to a robot TOML")
    if ref in list_robots():
        return load_robot(ref)
    p = Path(ref)
    if not p.is_absolute() and base_dir is not None:
        p = base_dir / p
    if not p.exists():
        raise DataError(
            f"{where}: key 'robot': {ref!r} is neither a built-in robot ({', '.join(list_robots())}) "
            f"nor an existing file (looked for {p})"
        )
    try:
        return load_robot(p)
    except RobotDefinitionError as exc:
        raise DataError(f"{where}: key 'robot': {exc}") from None


def _sensor_from_table(name: str, table, n: int, where: str):
    from stiffbayes.mechanics import sensors as _sensors

    try:
        return _sensors.sensor_from_dict(table, n_joints=n, where=f"{where} [sensors.{name}]")
    except StiffbayesError as exc:
        if isinstance(exc, DataError):
            raise
        raise DataError(str(exc)) from None


def _sensor_to_table(sensor) -> dict:
    from stiffbayes.mechanics import sensors as _sensors

    return _sensors.sensor_to_dict(sensor)


def _check_prior(prior, n: int, where: str) -> dict:
    """Validate the numbers of a ``[prior]`` table (meaning: :mod:`stiffbayes.inference.priors`).

    Per-joint keys (a number or n numbers): ``log_k_mean`` (finite), ``k_guess``,
    ``k0``, ``nominal`` (> 0), ``log_k_sd``, ``log_sd``, ``rel_sd`` (> 0). Scalar keys
    ``sigma_median``, ``sigma_log_sd`` (> 0). A mean given twice (``log_k_mean`` with
    ``k_guess``/``k0``/``nominal``) is refused; other keys pass through unchanged.
    """
    where = f"{where} [prior]"
    if not isinstance(prior, Mapping):
        raise DataError(f"{where}: must be a table")
    out = dict(prior)
    means = [k for k in _PRIOR_MEANS if k in prior]
    if len(means) > 1:
        raise DataError(f"{where}: keys {means[0]!r} and {means[1]!r} both give the prior centre; keep one")
    for key in _PRIOR_VECTOR + _PRIOR_SCALAR:
        if key not in prior:
            continue
        v = prior[key]
        scalar_only = key in _PRIOR_SCALAR
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            arr = np.array([float(v)])
            out[key] = float(v)
        elif isinstance(v, list) and not scalar_only:
            if len(v) != n:
                raise DataError(f"{where}: key {key!r} has {len(v)} entries, the robot has {n} joints")
            if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
                raise DataError(f"{where}: key {key!r} must be a list of numbers")
            arr = np.array(v, dtype=np.float64)
            out[key] = [float(x) for x in v]
        else:
            want = "a number" if scalar_only else f"a number or a list of {n} numbers"
            raise DataError(f"{where}: key {key!r} must be {want}, got {v!r}")
        if not np.all(np.isfinite(arr)):
            raise DataError(f"{where}: key {key!r} has a non-finite value")
        if key != "log_k_mean" and np.any(arr <= 0):
            raise DataError(f"{where}: key {key!r} must be > 0")
    return out


def read_meta(path) -> Meta:
    """Read and validate a sidecar TOML (robot, sensors, loads, prior)."""
    from stiffbayes.mechanics.loads import load_from_dict

    path = Path(path)
    where = str(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DataError(f"{where}: sidecar file not found (the table's robot and sensors are described there)") from None
    except OSError as exc:
        raise DataError(f"{where}: cannot read ({exc.strerror})") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DataError(f"{where}: malformed TOML ({exc})") from None
    allowed = {"robot", "sensors", "loads", "prior"}
    for key in doc:
        if key not in allowed:
            raise DataError(f"{where}: unknown key {key!r} (allowed: {', '.join(sorted(allowed))})")
    if "robot" not in doc:
        raise DataError(f"{where}: missing key 'robot'")
    robot = _resolve_robot(doc["robot"], path.parent, where)
    n = robot.n_joints
    sens_t = doc.get("sensors")
    if not isinstance(sens_t, dict) or not sens_t:
        raise DataError(f"{where}: needs at least one [sensors.NAME] table")
    sensors = {}
    for name, table in sens_t.items():
        if not isinstance(table, dict):
            raise DataError(f"{where}: [sensors.{name}] must be a table")
        sensors[name] = _sensor_from_table(name, table, n, where)
    loads_t = doc.get("loads", {})
    if not isinstance(loads_t, dict):
        raise DataError(f"{where}: 'loads' must be a table of [loads.NAME] tables")
    loads = {name: load_from_dict(t, where=f"{where} [loads.{name}]") for name, t in loads_t.items()}
    prior = _check_prior(doc.get("prior", {}), n, where)
    return Meta(robot=robot, robot_ref=doc["robot"], sensors=sensors, loads=loads, source=path, prior=prior)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        x = float(v)
        if math.isnan(x):
            return "nan"
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        r = repr(x)
        return r if any(ch in r for ch in ".en") else r + ".0"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t") + '"'
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in list(v)) + "]"
    raise ConfigurationError(f"cannot write {type(v).__name__} to TOML")


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else _toml_value(str(k))


def _toml_dumps(doc: Mapping, prefix: str = "") -> str:
    """A minimal TOML writer for the sidecar: scalars and arrays, then nested tables."""
    lines = []
    for k, v in doc.items():
        if not isinstance(v, Mapping) and v is not None:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    text = "\n".join(lines) + ("\n" if lines else "")
    for k, v in doc.items():
        if isinstance(v, Mapping):
            name = f"{prefix}{_toml_key(k)}"
            body = _toml_dumps(v, prefix=name + ".")
            has_flat = any(not isinstance(x, Mapping) for x in v.values()) or not v
            head = f"\n[{name}]\n" if has_flat else ""
            text += head + body
    return text


def _robot_ref_for(meta: Meta, sidecar: Path) -> str:
    ref = meta.robot_ref
    if ref in list_robots():
        return ref
    p = Path(ref)
    if not p.is_absolute():
        base = meta.source.parent if meta.source is not None else Path.cwd()
        p = base / p
    return os.path.relpath(p.resolve(), sidecar.parent.resolve())


def _meta_doc(meta: Meta, sidecar: Path) -> dict:
    from stiffbayes.mechanics.loads import load_to_dict

    doc: dict[str, Any] = {"robot": _robot_ref_for(meta, sidecar)}
    doc["sensors"] = {name: _sensor_to_table(s) for name, s in meta.sensors.items()}
    if meta.loads:
        doc["loads"] = {name: load_to_dict(l) for name, l in meta.loads.items()}
    if meta.prior:
        doc["prior"] = dict(meta.prior)
    return doc


def _robot_ref(meta: Meta) -> str:
    """The robot reference a fit records: a robot TOML path made absolute (relative to the
    sidecar's folder, ``meta.source``'s parent), a built-in name as written."""
    ref = str(meta.robot_ref)
    src = getattr(meta, "source", None)
    if src is not None and (ref.endswith(".toml") or "/" in ref):
        p = Path(ref)
        if not p.is_absolute():
            p = (Path(src).parent / p).resolve()
        return str(p)
    return ref

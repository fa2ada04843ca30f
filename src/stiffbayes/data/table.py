r"""The measurement table: schema, validation, CSV/Parquet I/O (DESIGN §7).

One row per scalar reading (long format)::

    experiment, q1_rad .. qn_rad, fx_N, fy_N, fz_N, mx_Nm, my_Nm, mz_Nm,
    sensor, component, value[, sigma]

- ``experiment`` (int): one test = one pose and one load; every row of an experiment
  carries the same joint values and wrench.
- ``q1_rad..qn_rad``: the (unloaded) joint configuration [rad]; n = the robot's joints.
- ``fx_N .. mz_Nm``: the wrench [f; m] applied at the TCP in the base frame [N, Nm]
  (seed 000 eq. 64, the γ_e of eq. 94).
- ``sensor`` (name of a ``[sensors.NAME]`` table of the sidecar), ``component`` (int,
  0 .. m-1 of that sensor: pose tracker 0-5 = δx δy δz δrx δry δrz, point tracker 0-2,
  wire potentiometer and dial gauge 0, joint encoders 0 .. n-1).
- ``value``: the differential reading, loaded − unloaded, in SI (m or rad).
- ``sigma`` (optional): the reading's standard deviation, SI, > 0; an empty cell means
  "not given" (NaN in :meth:`Dataset.arrays`).

The sidecar ``<stem>.toml`` beside ``<stem>.csv`` (``data.toml`` beside ``data.csv``)
holds what the rows refer to::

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

Validation refuses every problem with a :class:`~stiffbayes.errors.DataError` naming
the file, the row and the column. **Row convention**: rows are numbered as a
spreadsheet shows them, the header is row 1 and the first data row is row 2 (for a
Parquet file too, so that an exported CSV of it has the same numbers).

CSV floats are written with Python's shortest round-trip ``repr``, so a write/read
round trip is exact bit for bit; Parquet stores float64 natively. Both files (table
and sidecar) are written to temporary files first and moved into place with
``os.replace``: an error leaves nothing half-written.
"""

from __future__ import annotations

import csv
import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import numpy as np
import pandas as pd

from stiffbayes._io import atomic_write_many
from stiffbayes.errors import ConfigurationError, DataError, RobotDefinitionError, StiffbayesError
from stiffbayes.kinematics.robot import Robot
from stiffbayes.kinematics.robots import list_robots, load_robot

__all__ = [
    "Meta",
    "Dataset",
    "DesignArrays",
    "WRENCH_COLUMNS",
    "joint_columns",
    "columns_for",
    "read_table",
    "write_table",
    "make_dataset",
    "sidecar_path",
    "read_meta",
]

#: the wrench columns, in order (base frame, [f; m] at the TCP)
WRENCH_COLUMNS = ("fx_N", "fy_N", "fz_N", "mx_Nm", "my_Nm", "mz_Nm")
_OPTIONAL = ("sigma",)
_WRENCH_RE = re.compile(r"^(f[xyz]|m[xyz])(_.*)?$", re.IGNORECASE)
_JOINT_RE = re.compile(r"^q(\d+)(_.*)?$", re.IGNORECASE)
_PRIOR_MEANS = ("log_k_mean", "k_guess", "k0", "nominal")
_PRIOR_VECTOR = ("log_k_mean", "k_guess", "k0", "nominal", "log_k_sd", "log_sd", "rel_sd")
_PRIOR_SCALAR = ("sigma_median", "sigma_log_sd")


def joint_columns(n: int) -> tuple[str, ...]:
    """``('q1_rad', ..., 'qn_rad')``."""
    return tuple(f"q{i + 1}_rad" for i in range(n))


def columns_for(n: int, *, sigma: bool = False) -> tuple[str, ...]:
    """The table's columns, in the order written, for an n-joint robot."""
    cols = ("experiment",) + joint_columns(n) + WRENCH_COLUMNS + ("sensor", "component", "value")
    return cols + (("sigma",) if sigma else ())


def sidecar_path(table_path) -> Path:
    """The sidecar TOML of a table: ``<stem>.toml`` beside it (``data.csv`` -> ``data.toml``)."""
    p = Path(table_path)
    return p.with_suffix(".toml")


# --------------------------------------------------------------------------- types
class DesignArrays(NamedTuple):
    """The table as arrays (E experiments, M readings).

    Attributes
    ----------
    q : (E, n) joint configuration of each experiment [rad]
    wrench : (E, 6) TCP wrench of each experiment, base frame [N, Nm]
    experiment : (M,) int, index of the reading's experiment into ``q``/``wrench``
        (experiments sorted by their id)
    sensor : (M,) int, index into ``sensor_names``
    component : (M,) int, component of that sensor
    value : (M,) differential reading (loaded − unloaded), SI
    sigma : (M,) per-reading σ from the table, NaN where absent
    sensor_names : tuple of str, the sidecar's sensor names (sidecar order)
    """

    q: np.ndarray
    wrench: np.ndarray
    experiment: np.ndarray
    sensor: np.ndarray
    component: np.ndarray
    value: np.ndarray
    sigma: np.ndarray
    sensor_names: tuple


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


@dataclass(frozen=True, eq=False)
class Dataset:
    """A validated measurement table and its metadata.

    Attributes
    ----------
    frame : pandas.DataFrame in the long format (columns :func:`columns_for`, dtypes
        int64 for ``experiment``/``component``, str for ``sensor``, float64 otherwise)
    meta : Meta
    """

    frame: pd.DataFrame
    meta: Meta

    @property
    def n_joints(self) -> int:
        """Joints of the robot."""
        return self.meta.robot.n_joints

    @property
    def has_sigma(self) -> bool:
        """Whether the table has a ``sigma`` column."""
        return "sigma" in self.frame.columns

    def arrays(self) -> DesignArrays:
        """The table as :class:`DesignArrays` (experiments sorted by id)."""
        f = self.frame
        n = self.n_joints
        names = tuple(self.meta.sensors)
        exp_ids = f["experiment"].to_numpy(dtype=np.int64)
        uniq, first, inverse = np.unique(exp_ids, return_index=True, return_inverse=True)
        q = f[list(joint_columns(n))].to_numpy(dtype=np.float64)[first]
        w = f[list(WRENCH_COLUMNS)].to_numpy(dtype=np.float64)[first]
        lookup = {s: i for i, s in enumerate(names)}
        sensor = np.array([lookup[s] for s in f["sensor"].astype(str)], dtype=np.int64)
        sigma = f["sigma"].to_numpy(dtype=np.float64) if self.has_sigma else np.full(len(f), np.nan)
        return DesignArrays(
            q=q,
            wrench=w,
            experiment=inverse.astype(np.int64).reshape(-1),
            sensor=sensor,
            component=f["component"].to_numpy(dtype=np.int64),
            value=f["value"].to_numpy(dtype=np.float64),
            sigma=sigma,
            sensor_names=names,
        )

    def experiment_ids(self) -> np.ndarray:
        """The experiment ids, sorted: row e of ``arrays().q`` is experiment ``ids[e]``."""
        return np.unique(self.frame["experiment"].to_numpy(dtype=np.int64))


# ---------------------------------------------------------------- cell conversion
def _row(i: int) -> int:
    """Spreadsheet row of data index i (header = row 1)."""
    return i + 2


def _where(path, i=None, col=None) -> str:
    """``file, row N (header is row 1), column 'c'``; a column problem is in the header, row 1."""
    parts = [str(path)]
    if i is not None:
        parts.append(f"row {_row(i)} (header is row 1)")
    elif col is not None:
        parts.append("row 1 (header)")
    if col is not None:
        parts.append(f"column {col!r}")
    return ", ".join(parts)


def _float_column(series: pd.Series, col: str, path, *, allow_empty: bool = False) -> np.ndarray:
    """Parse a column to float64 exactly (Python's float for text), refusing NaN/inf."""
    if pd.api.types.is_bool_dtype(series.dtype):
        raise DataError(f"{_where(path, 0, col)}: expected a number, got a boolean")
    if pd.api.types.is_numeric_dtype(series.dtype):
        out = series.to_numpy(dtype=np.float64, na_value=np.nan)
        empty = np.isnan(out) if allow_empty else np.zeros(len(out), bool)
    else:
        values = series.to_numpy(dtype=object)
        out = np.empty(len(values), dtype=np.float64)
        empty = np.zeros(len(values), dtype=bool)
        for i, v in enumerate(values):
            if v is None or (isinstance(v, float) and math.isnan(v)) or (isinstance(v, str) and not v.strip()):
                if allow_empty:
                    empty[i] = True
                    out[i] = np.nan
                    continue
                raise DataError(f"{_where(path, i, col)}: empty cell, expected a number")
            try:
                out[i] = float(v)
            except (TypeError, ValueError):
                raise DataError(f"{_where(path, i, col)}: cannot parse {v!r} as a number") from None
    bad = ~np.isfinite(out) & ~empty
    if bad.any():
        i = int(np.argmax(bad))
        raise DataError(f"{_where(path, i, col)}: value {float(out[i])!r} is not a finite number")
    return out


def _int_column(series: pd.Series, col: str, path) -> np.ndarray:
    """Parse a column of integers; integral floats (2.0) are accepted, 1.5 is not."""
    if pd.api.types.is_integer_dtype(series.dtype) and not series.isna().any():
        return series.to_numpy(dtype=np.int64)
    values = series.to_numpy(dtype=object)
    out = np.empty(len(values), dtype=np.int64)
    for i, v in enumerate(values):
        text = v.strip() if isinstance(v, str) else v
        try:
            if isinstance(text, str):
                out[i] = int(text) if re.fullmatch(r"[+-]?\d+", text) else _integral(float(text))
            else:
                out[i] = _integral(float(text))
        except (TypeError, ValueError, OverflowError):
            shown = "an empty cell" if (v is None or (isinstance(v, str) and not v.strip())) else repr(v)
            raise DataError(f"{_where(path, i, col)}: expected an integer, got {shown}") from None
    return out


def _integral(x: float) -> int:
    if not math.isfinite(x) or not float(x).is_integer():
        raise ValueError("not an integer")
    return int(x)


# ---------------------------------------------------------------- validation
def _check_columns(columns, n: int, path) -> bool:
    """Refuse wrong-unit, duplicate, missing and unknown columns; returns has_sigma."""
    cols = [str(c) for c in columns]
    seen = set()
    for c in cols:
        if c in seen:
            raise DataError(f"{_where(path, col=c)}: duplicate column")
        seen.add(c)
    expected_w = set(WRENCH_COLUMNS)
    for c in cols:
        if c in expected_w:
            continue
        m = _WRENCH_RE.match(c)
        if m:
            raise DataError(
                f"{_where(path, col=c)}: wrench columns must be in N and Nm "
                f"({' '.join(WRENCH_COLUMNS)}), base frame"
            )
    qcols = []
    for c in cols:
        m = _JOINT_RE.match(c)
        if m:
            if (m.group(2) or "").lower() != "_rad" or c != c.lower():
                raise DataError(f"{_where(path, col=c)}: joint columns must be in rad (q1_rad .. q{n}_rad)")
            qcols.append(int(m.group(1)))
    if sorted(qcols) != list(range(1, len(qcols) + 1)) and qcols:
        missing = sorted(set(range(1, max(qcols) + 1)) - set(qcols))
        if missing:
            raise DataError(f"{_where(path, col=f'q{missing[0]}_rad')}: missing joint column (have {len(qcols)} joint columns)")
    if qcols and len(qcols) != n:
        raise DataError(
            f"{_where(path, col=f'q{max(qcols)}_rad')}: the table has {len(qcols)} joint columns "
            f"(q1_rad..q{max(qcols)}_rad) but the robot has {n} joints"
        )
    required = columns_for(n)
    for c in required:
        if c not in seen:
            raise DataError(f"{_where(path, col=c)}: missing column (required: {', '.join(required)} [, sigma])")
    allowed = set(required) | set(_OPTIONAL)
    for c in cols:
        if c not in allowed:
            raise DataError(f"{_where(path, col=c)}: unknown column (allowed: {', '.join(required)}, sigma)")
    return "sigma" in seen


def _validate_frame(raw: pd.DataFrame, meta: Meta, path) -> pd.DataFrame:
    """Type, check and normalise a raw table against its metadata (see module doc)."""
    n = meta.robot.n_joints
    has_sigma = _check_columns(raw.columns, n, path)
    if len(raw) == 0:
        raise DataError(f"{path}: the table has no data rows")
    raw = raw.reset_index(drop=True)
    out: dict[str, Any] = {}
    out["experiment"] = _int_column(raw["experiment"], "experiment", path)
    for c in joint_columns(n) + WRENCH_COLUMNS:
        out[c] = _float_column(raw[c], c, path)
    sensors = meta.sensors
    names = raw["sensor"].to_numpy(dtype=object)
    sensor_col = np.empty(len(names), dtype=object)
    for i, s in enumerate(names):
        s_str = "" if s is None or (isinstance(s, float) and math.isnan(s)) else str(s).strip()
        if s_str not in sensors:
            known = ", ".join(sensors) or "none"
            shown = "an empty cell" if not s_str else repr(s_str)
            raise DataError(f"{_where(path, i, 'sensor')}: unknown sensor {shown} (the sidecar defines: {known})")
        sensor_col[i] = s_str
    out["sensor"] = sensor_col
    comp = _int_column(raw["component"], "component", path)
    m_of = {name: int(_n_components(s, n)) for name, s in sensors.items()}
    for i, (s, c) in enumerate(zip(sensor_col, comp)):
        if not 0 <= c < m_of[s]:
            kind = getattr(sensors[s], "kind", type(sensors[s]).__name__)
            raise DataError(
                f"{_where(path, i, 'component')}: component {c} out of range for sensor {s!r} "
                f"({kind} has components 0-{m_of[s] - 1})"
            )
    out["component"] = comp
    out["value"] = _float_column(raw["value"], "value", path)
    if has_sigma:
        sig = _float_column(raw["sigma"], "sigma", path, allow_empty=True)
        bad = sig <= 0
        if bad.any():
            i = int(np.argmax(bad))
            raise DataError(f"{_where(path, i, 'sigma')}: sigma must be > 0, got {float(sig[i])!r}")
        out["sigma"] = sig
    frame = pd.DataFrame(out)
    frame["sensor"] = frame["sensor"].astype(object)
    # one pose and one wrench per experiment
    pose_cols = list(joint_columns(n) + WRENCH_COLUMNS)
    vals = frame[pose_cols].to_numpy(dtype=np.float64)
    exp = frame["experiment"].to_numpy()
    _, first, inverse = np.unique(exp, return_index=True, return_inverse=True)
    ref = vals[first][inverse.reshape(-1)]
    diff = vals != ref
    if diff.any():
        i, j = map(int, np.argwhere(diff)[0])
        i0 = int(first[inverse.reshape(-1)[i]])
        col = pose_cols[j]
        raise DataError(
            f"{_where(path, i, col)}: experiment {int(exp[i])} has {col} = {float(vals[i, j])!r} here but "
            f"{float(vals[i0, j])!r} in row {_row(i0)}; every row of an experiment must carry the same pose and wrench"
        )
    return frame[list(columns_for(n, sigma=has_sigma))]


def _n_components(sensor, n: int) -> int:
    m = getattr(sensor, "n_components", None)
    if m is None:
        raise ConfigurationError(f"sensor {sensor!r} has no n_components")
    return int(m)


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


# ---------------------------------------------------------------- reading
def _read_raw(path: Path) -> pd.DataFrame:
    suffix = path.suffix.lower()
    if suffix == ".csv":
        try:
            with open(path, newline="") as fh:
                header = next(csv.reader(fh), None)
        except FileNotFoundError:
            raise DataError(f"{path}: file not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise DataError(f"{path}: cannot read ({exc})") from None
        if not header:
            raise DataError(f"{path}: empty file (expected a header row)")
        stripped = [h.strip() for h in header]
        seen = set()
        for h in stripped:
            if h in seen:
                raise DataError(f"{_where(path, col=h)}: duplicate column")
            seen.add(h)
        try:
            raw = pd.read_csv(path, dtype=str, keep_default_na=False, skip_blank_lines=False)
        except pd.errors.ParserError as exc:
            msg = str(exc).split("Error tokenizing data. C error: ")[-1].strip()
            raise DataError(f"{path}: malformed CSV ({msg})") from None
        raw.columns = stripped
        return raw
    if suffix in (".parquet", ".pq"):
        try:
            return pd.read_parquet(path)
        except FileNotFoundError:
            raise DataError(f"{path}: file not found") from None
        except Exception as exc:  # pyarrow raises several types for a bad file
            raise DataError(f"{path}: cannot read Parquet ({type(exc).__name__}: {exc})") from None
    raise DataError(f"{path}: unknown table format {path.suffix!r} (use .csv or .parquet)")


def read_table(path, meta: Meta | None = None) -> Dataset:
    """Read and validate a measurement table (CSV or Parquet, by suffix).

    Parameters
    ----------
    path : str or Path
        ``.csv`` or ``.parquet``/``.pq``.
    meta : Meta, optional
        The metadata; by default read from the sidecar :func:`sidecar_path` (``data.toml``
        beside ``data.csv``).

    Raises
    ------
    DataError
        Naming the file, row (header = row 1) and column of the first problem.
    """
    path = Path(path)
    if meta is None:
        if not path.exists():
            raise DataError(f"{path}: file not found")
        meta = read_meta(sidecar_path(path))
    raw = _read_raw(path)
    frame = _validate_frame(raw, meta, path)
    return Dataset(frame=frame, meta=meta)


# ---------------------------------------------------------------- writing
def _csv_text(frame: pd.DataFrame) -> pd.DataFrame:
    """Every cell as text: floats by ``repr`` (exact round trip), NaN as an empty cell."""
    out = {}
    for c in frame.columns:
        col = frame[c]
        if c in ("experiment", "component"):
            out[c] = [str(int(v)) for v in col.to_numpy()]
        elif c == "sensor":
            out[c] = [str(v) for v in col.to_numpy(dtype=object)]
        else:
            out[c] = ["" if math.isnan(v) else repr(float(v)) for v in col.to_numpy(dtype=np.float64)]
    return pd.DataFrame(out, columns=list(frame.columns))


def write_table(dataset: Dataset, path) -> tuple[Path, Path]:
    """Write the table (CSV or Parquet by suffix) and its sidecar TOML, atomically.

    Both are first written to temporary files in the target folder, then moved into
    place with ``os.replace``; on any error the temporary files are removed and no
    target file is touched. The dataset is validated again before writing.

    Returns
    -------
    (table_path, sidecar_path)
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".parquet", ".pq"):
        raise DataError(f"{path}: unknown table format {path.suffix!r} (use .csv or .parquet)")
    if not path.parent.exists():
        raise DataError(f"{path}: folder {path.parent} does not exist")
    frame = _validate_frame(dataset.frame, dataset.meta, path)
    side = sidecar_path(path)
    toml_text = _toml_dumps(_meta_doc(dataset.meta, side))
    tomllib.loads(toml_text)  # never write a sidecar we could not read back

    def write_frame(tmp):
        if suffix == ".csv":
            _csv_text(frame).to_csv(tmp, index=False, lineterminator="\n")
        else:
            pq_frame = frame.copy()
            pq_frame["sensor"] = pq_frame["sensor"].astype(str)
            pq_frame.to_parquet(tmp, index=False, engine="pyarrow")

    atomic_write_many(
        {path: write_frame, side: lambda tmp: Path(tmp).write_text(toml_text)}, error=DataError
    )
    return path, side


# ---------------------------------------------------------------- building in code
def _same_robot(a: Robot, b: Robot) -> bool:
    import jax

    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def make_dataset(
    robot,
    sensors: Mapping,
    q,
    wrench,
    readings: Mapping,
    *,
    sigma: Mapping | None = None,
    experiment_ids=None,
    robot_ref: str | None = None,
    loads: Mapping | None = None,
    prior: Mapping | None = None,
) -> Dataset:
    """Build a validated :class:`Dataset` from arrays.

    Parameters
    ----------
    robot : Robot or str
        A robot, or a built-in name / robot TOML path (then loaded).
    sensors : mapping name -> sensor
    q : (E, n) joint configurations [rad]
    wrench : (E, 6) TCP wrenches, base frame [N, Nm]
    readings : mapping name -> (E, m) differential readings of that sensor (all its
        components); NaN marks a reading that was not taken (no row is written).
    sigma : mapping name -> float or (E, m), optional
        Per-reading σ; writes a ``sigma`` column (NaN where a sensor has none).
    experiment_ids : (E,) int, optional
        Default 0 .. E-1.
    robot_ref : str, optional
        How the sidecar names the robot; default ``robot.name`` when that is a built-in
        robot (a robot that is not must be given a ``robot_ref`` path to its TOML).
    loads, prior : optional sidecar tables (see :class:`Meta`).
    """
    if isinstance(robot, (str, os.PathLike)):
        robot_ref = str(robot) if robot_ref is None else robot_ref
        robot = load_robot(robot)
    if robot_ref is None:
        if robot.name not in list_robots():
            raise ConfigurationError(
                f"argument 'robot_ref': robot {robot.name!r} is not built in; give the path of its TOML file"
            )
        if not _same_robot(robot, load_robot(robot.name)):
            raise ConfigurationError(
                f"argument 'robot_ref': this robot differs from the built-in {robot.name!r} (tool, masses, ...); "
                "give the path of a robot TOML file that describes it"
            )
        robot_ref = robot.name
    n = robot.n_joints
    q = np.asarray(q, dtype=np.float64)
    wrench = np.asarray(wrench, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != n:
        raise ConfigurationError(f"argument 'q': expected shape (E, {n}), got {q.shape}")
    e = q.shape[0]
    if wrench.shape != (e, 6):
        raise ConfigurationError(f"argument 'wrench': expected shape ({e}, 6), got {wrench.shape}")
    ids = np.arange(e) if experiment_ids is None else np.asarray(experiment_ids)
    if ids.shape != (e,) or len(np.unique(ids)) != e:
        raise ConfigurationError(f"argument 'experiment_ids': expected {e} distinct integers")
    sensors = dict(sensors)
    for name in readings:
        if name not in sensors:
            raise ConfigurationError(f"argument 'readings': unknown sensor {name!r} (sensors: {', '.join(sensors)})")
    rows: dict[str, list] = {c: [] for c in columns_for(n, sigma=sigma is not None)}
    for name, vals in readings.items():
        m = _n_components(sensors[name], n)
        vals = np.asarray(vals, dtype=np.float64)
        if vals.ndim == 1 and m == 1:
            vals = vals[:, None]
        if vals.shape != (e, m):
            raise ConfigurationError(f"argument 'readings[{name!r}]': expected shape ({e}, {m}), got {vals.shape}")
        sig = None
        if sigma is not None:
            s = sigma.get(name, np.nan)
            sig = np.broadcast_to(np.asarray(s, dtype=np.float64), (e, m))
        for i in range(e):
            for c in range(m):
                if np.isnan(vals[i, c]):
                    continue
                rows["experiment"].append(int(ids[i]))
                for j, col in enumerate(joint_columns(n)):
                    rows[col].append(q[i, j])
                for j, col in enumerate(WRENCH_COLUMNS):
                    rows[col].append(wrench[i, j])
                rows["sensor"].append(name)
                rows["component"].append(c)
                rows["value"].append(vals[i, c])
                if sig is not None:
                    rows["sigma"].append(sig[i, c])
    frame = pd.DataFrame(rows)
    meta = Meta(
        robot=robot,
        robot_ref=robot_ref,
        sensors=sensors,
        loads=dict(loads or {}),
        source=None,
        prior=_check_prior(dict(prior or {}), n, "argument 'prior'"),
    )
    where = "make_dataset"
    try:
        frame = _validate_frame(frame, meta, where)
    except DataError as exc:
        raise ConfigurationError(str(exc)) from None
    frame = frame.sort_values(["experiment"], kind="stable").reset_index(drop=True)
    return Dataset(frame=frame, meta=meta)

r"""The measurement table: the :class:`Dataset` type, CSV/Parquet I/O, building one in code (DESIGN §7).

One row per scalar reading (long format)::

    experiment, q1_rad .. qn_rad, fx_N, fy_N, fz_N, mx_Nm, my_Nm, mz_Nm,
    sensor, component, value[, sigma][, bracket][, sd_fx_N .. sd_mz_Nm]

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
- ``sd_fx_N, sd_fy_N, sd_fz_N, sd_mx_Nm, sd_my_Nm, sd_mz_Nm`` (optional, all six or
  none): the wrench was *measured* (a load cell, the wrist F/T): ``fx_N .. mz_Nm`` is a
  noisy observation of the true load, w_meas = w_true + η with η ~ N(0, diag(sd²)),
  per experiment (constant over its rows), sd ≥ 0 [N, N m]; 0 = that component is
  exactly known (a nominal load). :attr:`Dataset.wrench_sd`; the fit treats the true
  load as latent (:mod:`stiffbayes.inference.measured_loads`).

What the rows refer to (robot, sensors, loads, prior) is the sidecar TOML beside the
table, :mod:`stiffbayes.data.sidecar`; the columns and their validation (a
:class:`~stiffbayes.errors.DataError` naming the file, the spreadsheet row with the
header as row 1, and the column) are :mod:`stiffbayes.data.schema`.

CSV floats are written with Python's shortest round-trip ``repr``, so a write/read
round trip is exact bit for bit; Parquet stores float64 natively. Both files (table
and sidecar) are written to temporary files first and moved into place with
``os.replace``: an error leaves nothing half-written.
"""

from __future__ import annotations

import csv
import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, NamedTuple

import numpy as np
import pandas as pd

from stiffbayes._io import atomic_write_many
from stiffbayes.data.schema import (
    WRENCH_COLUMNS,
    WRENCH_SD_COLUMNS,
    _n_components,
    _validate_frame,
    _where,
    columns_for,
    joint_columns,
)
from stiffbayes.data.sidecar import (
    Meta,
    _check_prior,
    _meta_doc,
    _toml_dumps,
    read_meta,
    sidecar_path,
)
from stiffbayes.errors import ConfigurationError, DataError
from stiffbayes.kinematics.robot import Robot
from stiffbayes.kinematics.robots import list_robots, load_robot

__all__ = [
    "Dataset",
    "DesignArrays",
    "read_table",
    "load_dataset",
    "write_table",
    "make_dataset",
]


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
    wrench_sd : (E, 6) sd of each experiment's measured wrench [N, N m] (0 = exact), or
        None when the table has no wrench-sd columns (every load nominal)
    """

    q: np.ndarray
    wrench: np.ndarray
    experiment: np.ndarray
    sensor: np.ndarray
    component: np.ndarray
    value: np.ndarray
    sigma: np.ndarray
    sensor_names: tuple
    wrench_sd: np.ndarray | None = None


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

    @property
    def wrench_sd(self) -> np.ndarray | None:
        """(E, 6) standard deviations [N, N m] of the measured wrenches (experiments sorted
        by id, the rows of ``arrays().wrench``; 0 = exactly known), or None when the table
        has no ``sd_fx_N .. sd_mz_Nm`` columns."""
        if WRENCH_SD_COLUMNS[0] not in self.frame.columns:
            return None
        f = self.frame
        _, first = np.unique(f["experiment"].to_numpy(dtype=np.int64), return_index=True)
        return f[list(WRENCH_SD_COLUMNS)].to_numpy(dtype=np.float64)[first]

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
            wrench_sd=self.wrench_sd,
        )

    def experiment_ids(self) -> np.ndarray:
        """The experiment ids, sorted: row e of ``arrays().q`` is experiment ``ids[e]``."""
        return np.unique(self.frame["experiment"].to_numpy(dtype=np.int64))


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

def load_dataset(table_or_path, meta=None) -> Dataset:
    """A :class:`Dataset` from a path (CSV/Parquet + sidecar) or as is.

    ``meta`` (a :class:`~stiffbayes.data.sidecar.Meta` or a sidecar path) overrides the
    sidecar beside the table.
    """
    if isinstance(table_or_path, Dataset):
        return table_or_path
    if isinstance(table_or_path, (str, os.PathLike)):
        if meta is not None and isinstance(meta, (str, os.PathLike)):
            meta = read_meta(meta)
        return read_table(Path(table_or_path), meta=meta)
    raise ConfigurationError(f"argument 'table_or_path': expected a path or a Dataset, got {type(table_or_path).__name__}")


# ---------------------------------------------------------------- writing
def _csv_text(frame: pd.DataFrame) -> pd.DataFrame:
    """Every cell as text: floats by ``repr`` (exact round trip), NaN as an empty cell."""
    out = {}
    for c in frame.columns:
        col = frame[c]
        if c in ("experiment", "component", "bracket"):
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
    wrench_sd=None,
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
    wrench_sd : (E, 6), optional
        The sd [N, N m] of each measured wrench (>= 0; 0 = exact): writes the
        ``sd_fx_N .. sd_mz_Nm`` columns.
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
    if wrench_sd is not None:
        wrench_sd = np.asarray(wrench_sd, dtype=np.float64)
        if wrench_sd.shape != (e, 6):
            raise ConfigurationError(f"argument 'wrench_sd': expected shape ({e}, 6), got {wrench_sd.shape}")
    ids = np.arange(e) if experiment_ids is None else np.asarray(experiment_ids)
    if ids.shape != (e,) or len(np.unique(ids)) != e:
        raise ConfigurationError(f"argument 'experiment_ids': expected {e} distinct integers")
    sensors = dict(sensors)
    for name in readings:
        if name not in sensors:
            raise ConfigurationError(f"argument 'readings': unknown sensor {name!r} (sensors: {', '.join(sensors)})")
    rows: dict[str, list] = {c: [] for c in columns_for(n, sigma=sigma is not None, wrench_sd=wrench_sd is not None)}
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
                if wrench_sd is not None:
                    for j, col in enumerate(WRENCH_SD_COLUMNS):
                        rows[col].append(wrench_sd[i, j])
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

r"""The measurement table's schema: its columns, the conversion of cells, the validation of a frame.

The columns, in the order written (long format, one row per scalar reading; the meaning
of each is in :mod:`stiffbayes.data.table`)::

    experiment, q1_rad .. qn_rad, fx_N, fy_N, fz_N, mx_Nm, my_Nm, mz_Nm,
    sensor, component, value[, sigma][, bracket][, sd_fx_N .. sd_mz_Nm]

:func:`_validate_frame` types a raw frame (text cells of a CSV or the columns of a
Parquet file) against its :class:`~stiffbayes.data.sidecar.Meta` and refuses every
problem with a :class:`~stiffbayes.errors.DataError` naming the file, the row and the
column: wrong-unit, duplicate, missing or unknown columns, cells that are not finite
numbers or integers, unknown sensors, components out of range, σ ≤ 0, some but not all
of the six wrench-sd columns, a wrench sd < 0, and experiments whose rows disagree on the
pose, the wrench or its sd. **Row convention**: rows are numbered as
a spreadsheet shows them, the header is row 1 and the first data row is row 2 (for a
Parquet file too, so that an exported CSV of it has the same numbers).
"""

from __future__ import annotations

import math
import re
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from stiffbayes.errors import ConfigurationError, DataError

if TYPE_CHECKING:
    from stiffbayes.data.sidecar import Meta

__all__ = ["WRENCH_COLUMNS", "WRENCH_SD_COLUMNS", "joint_columns", "columns_for"]

#: the wrench columns, in order (base frame, [f; m] at the TCP)
WRENCH_COLUMNS = ("fx_N", "fy_N", "fz_N", "mx_Nm", "my_Nm", "mz_Nm")
#: the optional standard deviations of a measured wrench (per experiment, >= 0; 0 = exactly known)
WRENCH_SD_COLUMNS = tuple(f"sd_{c}" for c in WRENCH_COLUMNS)
_OPTIONAL = ("sigma", "bracket") + WRENCH_SD_COLUMNS  # bracket: 1 = read unloaded-loaded-unloaded (campaign option)
_WRENCH_RE = re.compile(r"^(f[xyz]|m[xyz])(_.*)?$", re.IGNORECASE)
_JOINT_RE = re.compile(r"^q(\d+)(_.*)?$", re.IGNORECASE)


def joint_columns(n: int) -> tuple[str, ...]:
    """``('q1_rad', ..., 'qn_rad')``."""
    return tuple(f"q{i + 1}_rad" for i in range(n))


def columns_for(n: int, *, sigma: bool = False, wrench_sd: bool = False) -> tuple[str, ...]:
    """The table's columns, in the order written, for an n-joint robot (``bracket``, when
    present, goes between ``sigma`` and the wrench-sd columns)."""
    cols = ("experiment",) + joint_columns(n) + WRENCH_COLUMNS + ("sensor", "component", "value")
    return cols + (("sigma",) if sigma else ()) + (WRENCH_SD_COLUMNS if wrench_sd else ())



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
            raise DataError(f"{_where(path, col=c)}: unknown column (allowed: {', '.join(required)}, {', '.join(_OPTIONAL)})")
    sd_have = [c for c in WRENCH_SD_COLUMNS if c in seen]
    if sd_have and len(sd_have) != len(WRENCH_SD_COLUMNS):
        missing = next(c for c in WRENCH_SD_COLUMNS if c not in seen)
        raise DataError(f"{_where(path, col=missing)}: missing column (a measured wrench has all six sd columns "
                        f"{' '.join(WRENCH_SD_COLUMNS)} or none)")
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
    if "bracket" in raw.columns:  # the reading's protocol: 1 = loaded − mean of the unloaded before and after
        br = _int_column(raw["bracket"], "bracket", path)
        bad = (br != 0) & (br != 1)
        if bad.any():
            i = int(np.argmax(bad))
            raise DataError(f"{_where(path, i, 'bracket')}: bracket must be 0 or 1, got {int(br[i])}")
        out["bracket"] = br
    has_wsd = WRENCH_SD_COLUMNS[0] in raw.columns
    if has_wsd:  # the measured wrench's sd per component [N, N m]; 0 = exactly known
        for c in WRENCH_SD_COLUMNS:
            sd = _float_column(raw[c], c, path)
            bad = sd < 0
            if bad.any():
                i = int(np.argmax(bad))
                raise DataError(f"{_where(path, i, c)}: a wrench sd must be >= 0, got {float(sd[i])!r}")
            out[c] = sd
    frame = pd.DataFrame(out)
    frame["sensor"] = frame["sensor"].astype(object)
    # one pose and one wrench (and its sd) per experiment
    pose_cols = list(joint_columns(n) + WRENCH_COLUMNS + (WRENCH_SD_COLUMNS if has_wsd else ()))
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
            + (" (and wrench sd)" if has_wsd else "")
        )
    order = list(columns_for(n, sigma=has_sigma)) + (["bracket"] if "bracket" in frame.columns else [])
    return frame[order + (list(WRENCH_SD_COLUMNS) if has_wsd else [])]


def _n_components(sensor, n: int) -> int:
    m = getattr(sensor, "n_components", None)
    if m is None:
        raise ConfigurationError(f"sensor {sensor!r} has no n_components")
    return int(m)


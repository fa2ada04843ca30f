"""The campaign store's file format: its tables, versions and statuses, and how values become rows.

A campaign store (:class:`stiffbayes.campaign.store.CampaignStore`) is one SQLite file,
marked by ``PRAGMA application_id`` (:data:`APPLICATION_ID`, "SBST") and versioned by
``PRAGMA user_version`` (:data:`SCHEMA_VERSION`). This module owns what the file holds
and how a Python value is written into it; the store owns the transactions.

Tables
------
``campaign``   one row: config (JSON), robot (reference as written: a built-in name
               or a path), sensors (JSON: the sidecar tables of DESIGN §7), rig
               (JSON), created, updated, status (``running`` | ``finished`` |
               ``stopped`` | ``failed``).
``experiment`` one row per planned experiment: idx, q (JSON, rad), load (JSON, the
               sidecar table of :func:`stiffbayes.mechanics.loads.load_to_dict`), load_index,
               wrench (JSON [f; m], N and Nm, base frame), status (``planned`` |
               ``measured`` | ``failed`` | ``refused``), reason, criterion, score,
               planned_at, updated_at, measured_at.
``reading``    one row per scalar reading: experiment, sensor, component, unloaded,
               loaded, value = loaded - unloaded (SI), sigma (NULL when unknown),
               good (0/1), recorded_at.
``refusal``    every motion the safety layer refused: experiment (or NULL), q, load,
               reason, at.
``fit``        step, method, summary (JSON), posterior (netCDF bytes or NULL),
               posterior_path (or NULL), created, checks (JSON of the fit's model
               checks, :mod:`stiffbayes.inference.checks`, or NULL; since version 2).

Since version 3 the ``experiment`` row also has: measured_wrench (JSON [f; m] the
force meter measured under the load, N and Nm, base frame, or NULL when the load
was taken at its nominal ``wrench``), wrench_sd (JSON (6,) standard deviations of
that measurement, or NULL), batch (the id of the load batch the experiment was
planned in, or NULL) and batch_order (its place in the batch's route, or NULL).

Versions: 1 (the first), 2 (``fit.checks``), 3 (measured loads, batches). Opening a store of an older version
applies the statements of :data:`MIGRATIONS` in one transaction (nullable columns
only: an old store's rows stay as they were).

Values are stored as JSON text (arrays as lists, non-finite floats as null, paths as
text); q and wrench vectors must be finite, loads and sensors are stored as their
sidecar tables, a robot as its reference (a built-in name or an absolute TOML path).

:class:`StoreError` (a :class:`~stiffbayes.errors.DataError`) is the one error of every
store module: a file that is not a store, a newer schema, a locked database, a store in
use by another session, a bad argument; its one-line message names the path or argument.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from pathlib import Path

import numpy as np

from stiffbayes.errors import DataError

__all__ = [
    "StoreError",
    "SCHEMA_VERSION",
    "MIGRATIONS",
    "APPLICATION_ID",
    "EXPERIMENT_STATUSES",
    "CAMPAIGN_STATUSES",
    "WRENCH_COLUMNS",
]

#: schema version written to ``PRAGMA user_version``
SCHEMA_VERSION = 3
#: version -> the statements that bring a store of that version to the next one
MIGRATIONS = {
    1: ("ALTER TABLE fit ADD COLUMN checks TEXT",),
    2: ("ALTER TABLE experiment ADD COLUMN measured_wrench TEXT", "ALTER TABLE experiment ADD COLUMN wrench_sd TEXT",
        "ALTER TABLE experiment ADD COLUMN batch INTEGER", "ALTER TABLE experiment ADD COLUMN batch_order INTEGER"),
}
#: ``PRAGMA application_id`` of a stiffbayes store ("SBST")
APPLICATION_ID = 0x53425354
EXPERIMENT_STATUSES = ("planned", "measured", "failed", "refused")
CAMPAIGN_STATUSES = ("running", "finished", "stopped", "failed")
#: the wrench columns of the measurement table (DESIGN §7)
WRENCH_COLUMNS = ("fx_N", "fy_N", "fz_N", "mx_Nm", "my_Nm", "mz_Nm")

_SCHEMA = """
CREATE TABLE campaign (
    id INTEGER PRIMARY KEY CHECK (id = 1),
    config TEXT NOT NULL,
    robot TEXT NOT NULL,
    n_joints INTEGER NOT NULL,
    sensors TEXT NOT NULL,
    rig TEXT,
    created TEXT NOT NULL,
    updated TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('running', 'finished', 'stopped', 'failed'))
);
CREATE TABLE experiment (
    idx INTEGER PRIMARY KEY,
    q TEXT NOT NULL,
    load TEXT,
    load_index INTEGER,
    wrench TEXT,
    status TEXT NOT NULL CHECK (status IN ('planned', 'measured', 'failed', 'refused')),
    reason TEXT,
    criterion TEXT,
    score REAL,
    planned_at TEXT NOT NULL,
    updated_at TEXT NOT NULL,
    measured_at TEXT,
    measured_wrench TEXT,
    wrench_sd TEXT,
    batch INTEGER,
    batch_order INTEGER
);
CREATE TABLE reading (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    experiment INTEGER NOT NULL REFERENCES experiment(idx),
    sensor TEXT NOT NULL,
    component INTEGER NOT NULL,
    unloaded REAL NOT NULL,
    loaded REAL NOT NULL,
    value REAL NOT NULL,
    sigma REAL,
    good INTEGER NOT NULL CHECK (good IN (0, 1)),
    recorded_at TEXT NOT NULL
);
CREATE INDEX reading_experiment ON reading(experiment);
CREATE TABLE refusal (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    experiment INTEGER,
    q TEXT,
    load TEXT,
    reason TEXT NOT NULL,
    at TEXT NOT NULL
);
CREATE TABLE fit (
    step INTEGER NOT NULL,
    method TEXT NOT NULL,
    summary TEXT NOT NULL,
    posterior BLOB,
    posterior_path TEXT,
    n_experiments INTEGER,
    created TEXT NOT NULL,
    checks TEXT,
    PRIMARY KEY (step, method)
);
"""


class StoreError(DataError):
    """The campaign store cannot be used (not a store, newer schema, locked, bad call)."""


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="microseconds")


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):
        return _jsonable(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _dumps(obj) -> str:
    try:
        return json.dumps(_jsonable(obj), allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise StoreError(f"cannot store value as JSON ({exc})") from None


def _vector(x, name: str, *, n: int | None = None) -> list[float]:
    try:
        arr = np.asarray(x, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise StoreError(f"argument {name!r}: not a numeric vector") from None
    if n is not None and arr.size != n:
        raise StoreError(f"argument {name!r}: expected {n} values, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise StoreError(f"argument {name!r}: non-finite value")
    return [float(v) for v in arr]


def _load_dict(load):
    if load is None or isinstance(load, dict):
        return load
    from stiffbayes.mechanics.loads import load_to_dict

    return load_to_dict(load)


def _sensor_dicts(sensors) -> dict:
    """Sensors as sidecar tables (DESIGN §7): dicts pass through, objects are converted."""
    if not isinstance(sensors, dict) or not sensors:
        raise StoreError("argument 'sensors': expected a non-empty dict name -> sensor")
    out = {}
    for name, s in sensors.items():
        if isinstance(s, dict):
            out[str(name)] = dict(s)
            continue
        from stiffbayes.mechanics import sensors as _sensors

        to_dict = getattr(_sensors, "sensor_to_dict", None)
        if to_dict is None:
            raise StoreError(f"argument 'sensors': cannot serialise sensor {name!r} (no sensors.sensor_to_dict)")
        out[str(name)] = to_dict(s)
    return out


def _robot_ref(robot) -> tuple[str, int | None]:
    if isinstance(robot, (str, Path)):
        p = Path(robot)
        if p.suffix == ".toml" or p.exists():
            return str(p.resolve()), None  # paths are stored absolute (the sidecar resolves them)
        return str(robot), None
    name = getattr(robot, "name", None)
    n = getattr(robot, "n_joints", None)
    if name is None or n is None:
        raise StoreError("argument 'robot': expected a robot reference (name or path) or a Robot")
    source = getattr(robot, "source", "")
    # a robot loaded from a file keeps its path in ``source`` only for custom files;
    # the built-in ones are referenced by name
    from stiffbayes.kinematics.robots import list_robots

    if name in list_robots():
        return name, int(n)
    if source and Path(str(source)).suffix == ".toml" and Path(str(source)).exists():
        return str(source), int(n)
    raise StoreError(f"argument 'robot': robot {name!r} is not built in; pass its TOML path as 'robot'")


"""The campaign store: one SQLite file per campaign (DESIGN §10).

Every reading goes to the store *before anything else happens* (the robot does not
move again until :meth:`CampaignStore.record_reading` has returned): each write is
one transaction, committed before the method returns, on a database in WAL mode
with ``synchronous=FULL`` (:class:`stiffbayes.campaign.store_db.StoreConnection`, the
connection under :class:`CampaignStore`), so a campaign killed at any point (SIGKILL,
power loss) loses no reading it has recorded and resumes from the file.

The file's tables and the encoding of values into them are
:mod:`stiffbayes.campaign.store_schema`.

The measurement table (DESIGN §7) is :meth:`CampaignStore.readings_table`: the good
readings of measured experiments, with the sidecar as a dict;
:func:`stiffbayes.campaign.export.export_table` writes it as CSV/Parquet plus ``data.toml``.

One campaign session (a run or a resume) at a time: :meth:`CampaignStore.session`
holds the store's session lock (:func:`stiffbayes.campaign.store_lock.session_lock`).
Readers (``export``, ``report``, ``summary``) do not take it.

Errors a user can cause (a file that is not a store, a store written by a newer
stiffbayes, a locked database, a store in use by another session, an unknown
experiment) raise :class:`~stiffbayes.campaign.store_schema.StoreError`, a
:class:`~stiffbayes.errors.DataError`, whose one-line message names the path.
"""

from __future__ import annotations

import dataclasses
import json
import sqlite3
from pathlib import Path

import numpy as np
import pandas as pd

from stiffbayes.campaign.store_db import StoreConnection
from stiffbayes.campaign.store_lock import session_lock
from stiffbayes.campaign.store_schema import (
    CAMPAIGN_STATUSES,
    EXPERIMENT_STATUSES,
    WRENCH_COLUMNS,
    StoreError,
    _dumps,
    _load_dict,
    _now,
    _robot_ref,
    _sensor_dicts,
    _vector,
)

#: the measured wrench's sd columns of the measurement table (N, N m)
WRENCH_SD_COLUMNS = tuple(f"sd_{c}" for c in WRENCH_COLUMNS)

__all__ = [
    "WRENCH_SD_COLUMNS",
    "CampaignStore",
    "StoreRecords",
    "open_campaign_store",
    "is_store_url",
    "ResumeState",
    "integrity_check",
]


@dataclasses.dataclass(frozen=True)
class ResumeState:
    """Where a campaign stands in its store (what :meth:`CampaignStore.resume_state` returns).

    Attributes
    ----------
    status : campaign status
    n_experiments : number of experiment rows
    measured : indices of the measured experiments (their readings are complete)
    pending : indices still ``planned`` (interrupted or not started: redo them)
    failed, refused : indices of failed / refused experiments
    next_index : index the next new experiment gets
    n_readings : number of good readings of measured experiments
    last_fit_step : step of the newest fit (or None)
    config : the campaign config dict
    """

    status: str
    n_experiments: int
    measured: tuple
    pending: tuple
    failed: tuple
    refused: tuple
    next_index: int
    n_readings: int
    last_fit_step: int | None
    config: dict


class StoreRecords:
    """The campaign's records, whatever database holds them: how values become rows and rows values.

    Every record method builds its rows here and hands them to the connection layer
    through two calls only: ``self._write(what, fn)`` runs ``fn(con)`` in one
    transaction committed before it returns (``con.execute(sql, params)`` with ``?``
    placeholders, returning a cursor with ``fetchone``/``fetchall``/``rowcount``/
    ``lastrowid``) and ``self._read(sql, params)`` returns the rows of a query; plus
    ``self._where`` (the store's name in messages) and ``self.path``. The SQLite layer is
    :class:`~stiffbayes.campaign.store_db.StoreConnection` (:class:`CampaignStore`); the
    fleet's PostgreSQL store (:mod:`stiffbayes.fleet.store_pg`) provides the same calls
    over one campaign of a shared database, so both backends write the same rows.
    """

    def session(self):
        """:func:`session_lock` of this store (a context manager), for a run or a resume."""
        return session_lock(self.path)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ campaign
    def create_campaign(self, robot, sensors, *, config: dict | None = None, rig: dict | None = None, n_joints: int | None = None) -> None:
        """Write the campaign record (once per store).

        Parameters
        ----------
        robot : str, Path or Robot
            The robot reference as the sidecar writes it (a built-in name or a TOML
            path), or a built-in :class:`~stiffbayes.kinematics.robot.Robot`.
        sensors : dict
            name -> sensor object or its sidecar table (DESIGN §7).
        config : dict
            The campaign configuration (JSON-serialisable).
        rig : dict, optional
            The rig description (JSON-serialisable).
        n_joints : int, optional
            Number of joints, required when ``robot`` is a string that is not built in.
        """
        ref, n = _robot_ref(robot)
        if n is None:
            if n_joints is None:
                from stiffbayes.kinematics.robots import load_robot

                try:
                    n = load_robot(ref).n_joints
                except Exception as exc:  # noqa: BLE001 - any failure means we cannot infer n
                    raise StoreError(f"argument 'robot': cannot load {ref!r} to count its joints ({exc}); pass n_joints") from None
            else:
                n = int(n_joints)
        sens = _dumps(_sensor_dicts(sensors))
        cfg = _dumps(config or {})
        rig_json = None if rig is None else _dumps(rig)

        def fn(con):
            if con.execute("SELECT COUNT(*) FROM campaign").fetchone()[0]:
                raise StoreError(f"{self._where}: the store already holds a campaign (resume it instead)")
            now = _now()
            con.execute(
                "INSERT INTO campaign (id, config, robot, n_joints, sensors, rig, created, updated, status) VALUES (1, ?, ?, ?, ?, ?, ?, ?, 'running')",
                (cfg, ref, n, sens, rig_json, now, now),
            )

        self._write("creating the campaign", fn)

    def has_campaign(self) -> bool:
        """Whether the campaign record exists."""
        return bool(self._read("SELECT COUNT(*) FROM campaign")[0][0])

    def campaign(self) -> dict:
        """The campaign record: config, robot, n_joints, sensors, rig, created, updated, status."""
        rows = self._read("SELECT config, robot, n_joints, sensors, rig, created, updated, status FROM campaign WHERE id = 1")
        if not rows:
            raise StoreError(f"{self._where}: the store holds no campaign yet")
        cfg, robot, n, sens, rig, created, updated, status = rows[0]
        return {
            "config": json.loads(cfg),
            "robot": robot,
            "n_joints": int(n),
            "sensors": json.loads(sens),
            "rig": None if rig is None else json.loads(rig),
            "created": created,
            "updated": updated,
            "status": status,
        }

    def set_status(self, status: str) -> None:
        """Set the campaign status (``running`` | ``finished`` | ``stopped`` | ``failed``)."""
        if status not in CAMPAIGN_STATUSES:
            raise StoreError(f"argument 'status': must be one of {CAMPAIGN_STATUSES}, got {status!r}")
        self._require_campaign()
        self._write("setting the campaign status", lambda con: con.execute("UPDATE campaign SET status = ?, updated = ? WHERE id = 1", (status, _now())))

    def _require_campaign(self) -> int:
        rows = self._read("SELECT n_joints FROM campaign WHERE id = 1")
        if not rows:
            raise StoreError(f"{self._where}: the store holds no campaign yet (call create_campaign first)")
        return int(rows[0][0])

    # ---------------------------------------------------------------- experiments
    def add_experiment(self, q, load=None, *, wrench=None, load_index: int | None = None, criterion: str | None = None, score: float | None = None, index: int | None = None,
                       batch: int | None = None, batch_order: int | None = None) -> int:
        """Plan an experiment (status ``planned``) and return its index.

        Parameters
        ----------
        q : (n,) joint configuration [rad]
        load : HangingMass, ForcePull, dict or None
            The load case (stored as its sidecar table).
        wrench : (6,) optional
            [f; m] at the TCP in the base frame [N, Nm]; may also be given (or
            replaced) when the experiment is marked measured.
        load_index : index of the load in the rig's list (optional)
        criterion, score : how it was chosen (optional)
        batch, batch_order : the load batch it was planned in and its place in the batch's route (optional)
        index : explicit index (default: one more than the largest so far)
        """
        n = self._require_campaign()
        qj = _dumps(_vector(q, "q", n=n))
        lj = None if load is None else _dumps(_load_dict(load))
        wj = None if wrench is None else _dumps(_vector(wrench, "wrench", n=6))
        sc = None if score is None else float(score)

        def fn(con):
            idx = index
            if idx is None:
                idx = con.execute("SELECT COALESCE(MAX(idx) + 1, 0) FROM experiment").fetchone()[0]
            elif con.execute("SELECT 1 FROM experiment WHERE idx = ?", (int(idx),)).fetchone():
                raise StoreError(f"{self._where}: experiment {idx} already exists")
            now = _now()
            con.execute(
                "INSERT INTO experiment (idx, q, load, load_index, wrench, status, criterion, score, planned_at, updated_at, batch, batch_order) "
                "VALUES (?, ?, ?, ?, ?, 'planned', ?, ?, ?, ?, ?, ?)",
                (int(idx), qj, lj, None if load_index is None else int(load_index), wj, criterion, sc, now, now,
                 None if batch is None else int(batch), None if batch_order is None else int(batch_order)),
            )
            return int(idx)

        return self._write("adding an experiment", fn)

    def _check_experiment(self, con, experiment: int) -> str:
        row = con.execute("SELECT status FROM experiment WHERE idx = ?", (int(experiment),)).fetchone()
        if row is None:
            raise StoreError(f"{self._where}: no experiment {experiment}")
        return row[0]

    def mark_experiment(self, experiment: int, status: str, reason: str | None = None, *, q=None, wrench=None) -> None:
        """Set an experiment's status (``planned|measured|failed|refused``) and reason.

        ``q`` and ``wrench`` replace the planned values (e.g. the actual joint
        configuration reported by the robot and the wrench applied there).
        """
        if status not in EXPERIMENT_STATUSES:
            raise StoreError(f"argument 'status': must be one of {EXPERIMENT_STATUSES}, got {status!r}")
        n = self._require_campaign()
        qj = None if q is None else _dumps(_vector(q, "q", n=n))
        wj = None if wrench is None else _dumps(_vector(wrench, "wrench", n=6))

        def fn(con):
            self._check_experiment(con, experiment)
            now = _now()
            con.execute(
                "UPDATE experiment SET status = ?, reason = ?, updated_at = ?, measured_at = CASE WHEN ? = 'measured' THEN ? ELSE measured_at END, "
                "q = COALESCE(?, q), wrench = COALESCE(?, wrench) WHERE idx = ?",
                (status, reason, now, status, now, qj, wj, int(experiment)),
            )

        self._write(f"marking experiment {experiment}", fn)

    def record_measured_load(self, experiment: int, wrench, sd) -> None:
        """Store the wrench a force meter measured under the experiment's load, and its sd.

        ``wrench`` (6,) [f; m] at the TCP, base frame [N, N m], and ``sd`` (6,) >= 0, both
        finite (:mod:`stiffbayes.campaign.measured_load`); the nominal ``wrench`` stays.
        """
        wj = _dumps(_vector(wrench, "measured wrench", n=6))
        sv = _vector(sd, "wrench sd", n=6)
        if min(sv) < 0:
            raise StoreError(f"record_measured_load: 'sd' must be >= 0 for experiment {experiment}")
        sj = _dumps(sv)

        def fn(con):
            self._check_experiment(con, experiment)
            con.execute("UPDATE experiment SET measured_wrench = ?, wrench_sd = ?, updated_at = ? WHERE idx = ?",
                        (wj, sj, _now(), int(experiment)))

        self._write(f"recording the measured load of experiment {experiment}", fn)

    def experiments(self) -> pd.DataFrame:
        """All experiments as a DataFrame (q, wrench, measured_wrench, wrench_sd as arrays or None; load as its table)."""
        rows = self._read("SELECT idx, q, load, load_index, wrench, status, reason, criterion, score, planned_at, measured_at, "
                          "measured_wrench, wrench_sd, batch, batch_order FROM experiment ORDER BY idx")
        cols = ["experiment", "q", "load", "load_index", "wrench", "status", "reason", "criterion", "score", "planned_at", "measured_at",
                "measured_wrench", "wrench_sd", "batch", "batch_order"]
        recs = []
        for r in rows:
            rec = dict(zip(cols, r))
            rec["q"] = np.asarray(json.loads(rec["q"]))
            rec["load"] = None if rec["load"] is None else json.loads(rec["load"])
            for c in ("wrench", "measured_wrench", "wrench_sd"):
                rec[c] = None if rec[c] is None else np.asarray(json.loads(rec[c]))
            recs.append(rec)
        return pd.DataFrame.from_records(recs, columns=cols)

    def completed_experiments(self) -> list[int]:
        """Indices of the measured experiments (their readings are all committed)."""
        return [int(r[0]) for r in self._read("SELECT idx FROM experiment WHERE status = 'measured' ORDER BY idx")]

    # ------------------------------------------------------------------ readings
    def record_reading(self, experiment: int, sensor: str, unloaded, loaded, *, sigma=None, good: bool = True, components=None) -> list[int]:
        """Store one sensor reading (all its components) in one committed transaction.

        Parameters
        ----------
        experiment : experiment index
        sensor : sensor name (a key of the campaign's sensors)
        unloaded, loaded : scalar or (m,) absolute readings [SI]
        sigma : scalar or (m,), optional noise scale [SI] (NULL when unknown)
        good : False for a reading taken across a fault (kept, never used)
        components : (m,) ints, optional (default 0..m-1)

        Returns
        -------
        The row ids. ``value = loaded - unloaded`` is stored alongside.
        """
        u = np.atleast_1d(np.asarray(unloaded, dtype=np.float64)).reshape(-1)
        lo = np.atleast_1d(np.asarray(loaded, dtype=np.float64)).reshape(-1)
        if u.shape != lo.shape:
            raise StoreError(f"record_reading: 'unloaded' has {u.size} values but 'loaded' has {lo.size}")
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(lo))):
            raise StoreError(f"record_reading: non-finite reading for sensor {sensor!r} in experiment {experiment}")
        m = u.size
        comps = np.arange(m) if components is None else np.asarray(components).reshape(-1)
        if comps.size != m:
            raise StoreError(f"record_reading: 'components' has {comps.size} entries, expected {m}")
        if sigma is None:
            sig = [None] * m
        else:
            s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (m,))
            if np.any(~np.isfinite(s)) or np.any(s <= 0):
                raise StoreError(f"record_reading: 'sigma' must be positive and finite for sensor {sensor!r}")
            sig = [float(v) for v in s]
        sensors = self.campaign()["sensors"]
        if str(sensor) not in sensors:
            raise StoreError(f"record_reading: unknown sensor {sensor!r}; the campaign has {sorted(sensors)}")

        def fn(con):
            self._check_experiment(con, experiment)
            now = _now()
            ids = []
            for c, a, b, s in zip(comps, u, lo, sig):
                cur = con.execute(
                    "INSERT INTO reading (experiment, sensor, component, unloaded, loaded, value, sigma, good, recorded_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (int(experiment), str(sensor), int(c), float(a), float(b), float(b - a), s, int(bool(good)), now),
                )
                ids.append(int(cur.lastrowid))
            return ids

        return self._write(f"recording a reading of experiment {experiment}", fn)

    def readings(self) -> pd.DataFrame:
        """Every stored reading (good or not, any experiment status) as a DataFrame."""
        rows = self._read("SELECT id, experiment, sensor, component, unloaded, loaded, value, sigma, good, recorded_at FROM reading ORDER BY id")
        cols = ["id", "experiment", "sensor", "component", "unloaded", "loaded", "value", "sigma", "good", "recorded_at"]
        df = pd.DataFrame.from_records(rows, columns=cols)
        df["good"] = df["good"].astype(bool)
        return df

    def invalidate_readings(self, experiment: int, reason: str | None = None) -> int:
        """Flag every reading of ``experiment`` as not good (e.g. taken across a fault)."""

        def fn(con):
            self._check_experiment(con, experiment)
            cur = con.execute("UPDATE reading SET good = 0 WHERE experiment = ?", (int(experiment),))
            if reason is not None:
                con.execute("UPDATE experiment SET reason = ?, updated_at = ? WHERE idx = ?", (reason, _now(), int(experiment)))
            return int(cur.rowcount)

        return self._write(f"invalidating the readings of experiment {experiment}", fn)

    # ------------------------------------------------------------------ refusals
    def log_refusal(self, q, reason: str, *, experiment: int | None = None, load=None) -> int:
        """Log a motion the safety layer refused; marks ``experiment`` refused if given."""
        if not reason:
            raise StoreError("log_refusal: 'reason' must be a non-empty text")
        qj = None if q is None else _dumps(_vector(q, "q"))
        lj = None if load is None else _dumps(_load_dict(load))

        def fn(con):
            now = _now()
            if experiment is not None:
                self._check_experiment(con, experiment)
                con.execute("UPDATE experiment SET status = 'refused', reason = ?, updated_at = ? WHERE idx = ?", (reason, now, int(experiment)))
            cur = con.execute("INSERT INTO refusal (experiment, q, load, reason, at) VALUES (?, ?, ?, ?, ?)", (experiment, qj, lj, str(reason), now))
            return int(cur.lastrowid)

        return self._write("logging a refusal", fn)

    def refusals(self) -> pd.DataFrame:
        """Every logged refusal (experiment, q, load, reason, at)."""
        rows = self._read("SELECT id, experiment, q, load, reason, at FROM refusal ORDER BY id")
        recs = [
            {"id": r[0], "experiment": r[1], "q": None if r[2] is None else np.asarray(json.loads(r[2])), "load": None if r[3] is None else json.loads(r[3]), "reason": r[4], "at": r[5]}
            for r in rows
        ]
        return pd.DataFrame.from_records(recs, columns=["id", "experiment", "q", "load", "reason", "at"])

    # ---------------------------------------------------------------------- fits
    def record_fit(self, step: int, method: str, summary, *, posterior=None, n_experiments: int | None = None, checks=None) -> None:
        """Store a fit: its summary (a DataFrame or JSON-able dict), the posterior and its checks.

        ``posterior`` is netCDF bytes (embedded), a path to a ``.nc`` file (the path
        is stored, not the bytes), or None. ``checks``: the fit's model checks (a
        JSON-able dict, :mod:`stiffbayes.inference.checks`) or None. A second fit with
        the same (step, method) replaces the first.
        """
        if isinstance(summary, pd.DataFrame):
            summary = json.loads(summary.to_json(orient="split"))
        sj = _dumps(summary)
        blob, path = None, None
        if isinstance(posterior, (bytes, bytearray, memoryview)):
            blob = sqlite3.Binary(bytes(posterior))
        elif posterior is not None:
            path = str(posterior)

        def fn(con):
            # delete + insert in one transaction: INSERT OR REPLACE without its SQLite-only syntax
            con.execute("DELETE FROM fit WHERE step = ? AND method = ?", (int(step), str(method)))
            con.execute(
                "INSERT INTO fit (step, method, summary, posterior, posterior_path, n_experiments, created, checks) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (int(step), str(method), sj, blob, path, n_experiments, _now(), None if checks is None else _dumps(checks)),
            )

        self._write(f"recording fit {step}", fn)

    def fits(self) -> list[dict]:
        """All fits (step, method, summary, posterior bytes or None, posterior_path, n_experiments, created, checks or None)."""
        rows = self._read("SELECT step, method, summary, posterior, posterior_path, n_experiments, created, checks FROM fit ORDER BY step, created")
        return [
            {"step": r[0], "method": r[1], "summary": json.loads(r[2]), "posterior": None if r[3] is None else bytes(r[3]), "posterior_path": r[4],
             "n_experiments": r[5], "created": r[6], "checks": None if r[7] is None else json.loads(r[7])}
            for r in rows
        ]

    def latest_fit(self, method: str | None = None) -> dict | None:
        """The newest fit (optionally of one method), or None."""
        fits = [f for f in self.fits() if method is None or f["method"] == method]
        return fits[-1] if fits else None

    # -------------------------------------------------------------------- tables
    def readings_table(self) -> tuple[pd.DataFrame, dict]:
        """The measurement table of DESIGN §7 and its sidecar dict.

        One row per good scalar reading of a *measured* experiment, columns
        ``experiment, q1_rad..qn_rad, fx_N fy_N fz_N mx_Nm my_Nm mz_Nm, sensor,
        component, value, sigma`` (SI; ``sigma`` NaN where unknown). The sidecar has
        ``robot`` (the reference), ``sensors`` (their tables) and ``loads`` (one table
        per distinct load, named ``load<k>``).

        An experiment without a stored wrench gets it from its load and q through
        :func:`stiffbayes.mechanics.loads.wrench_base` (with the campaign's robot).
        An experiment whose load a force meter measured (``measured_wrench``, store
        schema 3) has the *measured* wrench in ``fx_N .. mz_Nm``; when any experiment has
        one the table also has ``sd_fx_N .. sd_mz_Nm`` (:data:`WRENCH_SD_COLUMNS`: the
        measurement's sd, 0 for an experiment taken at its nominal load: exactly known).
        """
        camp = self.campaign()
        n = camp["n_joints"]
        exps = self._read("SELECT idx, q, load, wrench, measured_wrench, wrench_sd FROM experiment WHERE status = 'measured' ORDER BY idx")
        rows = self._read(
            "SELECT r.experiment, r.sensor, r.component, r.value, r.sigma FROM reading r JOIN experiment e ON e.idx = r.experiment "
            "WHERE e.status = 'measured' AND r.good = 1 ORDER BY r.experiment, r.id"
        )
        exp_q, exp_w, exp_sd, loads = {}, {}, {}, {}
        robot = None
        for idx, qj, lj, wj, mj, sj in exps:
            q = np.asarray(json.loads(qj), dtype=np.float64)
            load = None if lj is None else json.loads(lj)
            if load is not None:
                key = json.dumps({k: v for k, v in load.items()}, sort_keys=True)
                loads.setdefault(key, load)
            if wj is not None:
                w = np.asarray(json.loads(wj), dtype=np.float64)
            elif load is None:
                w = np.zeros(6)
            else:
                from stiffbayes.kinematics.robots import load_robot
                from stiffbayes.mechanics.loads import load_from_dict, wrench_base

                if robot is None:
                    robot = load_robot(camp["robot"])
                w = np.asarray(wrench_base(robot, load_from_dict(load, where=f"{self._where}: experiment {idx} load"), q))
            if mj is not None:  # measured by the force meter: the table carries the measurement
                w = np.asarray(json.loads(mj), dtype=np.float64)
                exp_sd[idx] = np.asarray(json.loads(sj), dtype=np.float64) if sj is not None else np.full(6, np.nan)
            exp_q[idx], exp_w[idx] = q, w
        cols = ["experiment"] + [f"q{j + 1}_rad" for j in range(n)] + list(WRENCH_COLUMNS) + ["sensor", "component", "value", "sigma"]
        recs = []
        for e, sensor, comp, value, sigma in rows:
            recs.append([int(e), *exp_q[e].tolist(), *exp_w[e].tolist(), sensor, int(comp), float(value), np.nan if sigma is None else float(sigma)])
        frame = pd.DataFrame.from_records(recs, columns=cols)
        frame = frame.astype({"experiment": "int64", "component": "int64", "value": "float64", "sigma": "float64", **{c: "float64" for c in cols[1 : 1 + n + 6]}})
        frame["sensor"] = frame["sensor"].astype(object)
        if exp_sd:
            exact = np.zeros(6)  # a load taken at its nominal wrench: exactly known (sd 0, data.table)
            sd = np.stack([exp_sd.get(int(e), exact) for e in frame["experiment"]]) if len(frame) else np.zeros((0, 6))
            for j, c in enumerate(WRENCH_SD_COLUMNS):
                frame[c] = sd[:, j].astype(np.float64)
        if ((camp["config"] or {}).get("campaign") or {}).get("bracket"):
            frame["bracket"] = np.ones(len(frame), dtype=np.int64)  # read unloaded-loaded-unloaded (CampaignSettings.bracket)
        sidecar = {"robot": camp["robot"], "sensors": camp["sensors"]}
        if loads:
            sidecar["loads"] = {f"load{k}": v for k, v in enumerate(loads.values())}
        return frame, sidecar

    def resume_state(self) -> ResumeState:
        """Where the campaign stands (see :class:`ResumeState`)."""
        camp = self.campaign()
        rows = self._read("SELECT idx, status FROM experiment ORDER BY idx")
        by = {s: tuple(int(i) for i, st in rows if st == s) for s in EXPERIMENT_STATUSES}
        n_read = self._read(
            "SELECT COUNT(*) FROM reading r JOIN experiment e ON e.idx = r.experiment WHERE e.status = 'measured' AND r.good = 1"
        )[0][0]
        last = self._read("SELECT MAX(step) FROM fit")[0][0]
        return ResumeState(
            status=camp["status"],
            n_experiments=len(rows),
            measured=by["measured"],
            pending=by["planned"],
            failed=by["failed"],
            refused=by["refused"],
            next_index=(max(int(i) for i, _ in rows) + 1) if rows else 0,
            n_readings=int(n_read),
            last_fit_step=None if last is None else int(last),
            config=camp["config"],
        )

    def integrity_check(self) -> list[str]:
        """``PRAGMA integrity_check`` of this store: ``["ok"]`` when sound."""
        return [r[0] for r in self._read("PRAGMA integrity_check", what="checking integrity")]


class CampaignStore(StoreRecords, StoreConnection):
    """A campaign's SQLite store (WAL, ``synchronous=FULL``, one transaction per write).

    Parameters
    ----------
    path : str or Path
        The store file; created (with the schema) if it does not exist.
    timeout : float
        Seconds to wait for a lock held by another connection before failing with a
        :class:`StoreError` naming the path.
    create : bool
        If False, a missing file is an error instead of being created.

    Examples
    --------
    >>> store = CampaignStore("campaign.db")                      # doctest: +SKIP
    >>> store.create_campaign("ur5", {"tracker": {...}}, config={}) # doctest: +SKIP
    >>> i = store.add_experiment(q, load, wrench=w)                # doctest: +SKIP
    >>> store.record_reading(i, "tracker", unloaded, loaded, sigma=2e-5)  # doctest: +SKIP
    >>> store.mark_experiment(i, "measured")                       # doctest: +SKIP
    """

    def __repr__(self) -> str:
        return f"CampaignStore({self._where!r})"


def is_store_url(location) -> bool:
    """Whether ``location`` is a database URL (``postgresql://...``) rather than a store file."""
    return isinstance(location, str) and "://" in location


def open_campaign_store(location, *, create: bool = True):
    """Open the store at ``location``: a path (a :class:`CampaignStore`, SQLite) or a
    store location object (anything with ``open(create=...)`` and ``session()``, e.g. a
    fleet store on PostgreSQL, :func:`stiffbayes.fleet.store_pg.locate`), which opens itself.

    The campaign layer never imports a database driver: whoever names a database (the
    CLI) turns its URL into a location object first; a bare URL here is a StoreError.
    """
    if hasattr(location, "open") and hasattr(location, "session"):
        return location.open(create=create)
    if is_store_url(location):
        raise StoreError(f"{location.split('://')[0]}://...: a database URL; open it as a fleet store "
                         "(stiffbayes.fleet.store_pg.locate) and pass that, or use the CLI's --store")
    p = Path(location)
    if not create and not p.is_file():
        raise StoreError(f"{p}: store file not found")
    return CampaignStore(p, create=create)


def integrity_check(path) -> tuple[bool, list[str]]:
    """Run ``PRAGMA integrity_check`` on a store file; returns (ok, messages).

    Opens the file read-only (no schema is created, WAL content is included).
    """
    p = Path(path)
    if not p.is_file():
        raise StoreError(f"{p}: store file not found")
    try:
        con = sqlite3.connect(f"file:{p}?mode=ro", uri=True, timeout=10.0)
    except sqlite3.Error as exc:
        raise StoreError(f"{p}: cannot open store ({exc})") from None
    try:
        msgs = [r[0] for r in con.execute("PRAGMA integrity_check").fetchall()]
        fk = con.execute("PRAGMA foreign_key_check").fetchall()
    except sqlite3.Error as exc:
        raise StoreError(f"{p}: not a stiffbayes store or corrupted ({exc})") from None
    finally:
        con.close()
    msgs += [f"foreign key violation in table {r[0]} row {r[1]}" for r in fk]
    return msgs == ["ok"], msgs


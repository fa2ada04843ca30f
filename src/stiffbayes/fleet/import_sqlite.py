"""Bring SQLite campaign stores into a fleet store (``stiffbayes fleet import``), idempotently.

A SQLite store is read read-only (never migrated: an older schema's missing columns
stay NULL in the fleet) and copied row for row, its JSON text as it is, into one
transaction of the fleet store, through the same per-campaign views the campaign
loop writes through (:mod:`stiffbayes.fleet.pg`). Readings and refusals keep their
order (their ids are the fleet's own); experiments, fits and the campaign record keep
their keys.

The campaign's identity is ``source_key``: SHA-256 of its campaign record's
``created``, ``robot``, ``sensors`` and ``rig`` (a campaign is created once; a resume
changes none of them). Importing it again adds nothing: when the file's content (the
SHA-256 ``content_hash`` of every row) is unchanged the import is ``unchanged``; when
the SQLite campaign went on since (a resume added readings) its fleet copy is replaced
by the file's, in one transaction (``updated``). A campaign the fleet ran itself is
never touched.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sqlite3
from pathlib import Path

import psycopg

from stiffbayes.campaign.store_schema import APPLICATION_ID, SCHEMA_VERSION, StoreError
from stiffbayes.fleet.pg import RECORD_TABLES, Dialect, campaign_views, connect, ensure_schema, pg_error, use_campaign
from stiffbayes.fleet.store_pg import PgStoreLocation, RobotIdentity, _model_of, locate, register_campaign

__all__ = ["ImportResult", "import_sqlite", "read_sqlite_store"]

#: the columns a fleet row takes from a SQLite row (ids of readings and refusals are the fleet's)
_SKIP = {"reading": {"id"}, "refusal": {"id"}}
_ORDER = {"campaign": "id", "experiment": "idx", "reading": "id", "refusal": "id", "fit": "step, method"}


@dataclasses.dataclass(frozen=True)
class ImportResult:
    """What one import did: ``status`` is ``imported`` | ``unchanged`` | ``updated``."""

    source: str
    campaign: str
    serial: str
    status: str
    n_experiments: int
    n_readings: int


def read_sqlite_store(path) -> dict[str, tuple[list[str], list[tuple]]]:
    """The rows of a SQLite campaign store: table -> (columns, rows), opened read-only."""
    p = Path(path)
    if not p.is_file():
        raise StoreError(f"{p}: store file not found")
    try:
        con = sqlite3.connect(f"file:{p}?mode=ro", uri=True, timeout=10.0)
    except sqlite3.Error as exc:
        raise StoreError(f"{p}: cannot open store ({exc})") from None
    try:
        if con.execute("PRAGMA application_id").fetchone()[0] != APPLICATION_ID:
            raise StoreError(f"{p}: not a stiffbayes campaign store")
        version = con.execute("PRAGMA user_version").fetchone()[0]
        if version > SCHEMA_VERSION:
            raise StoreError(f"{p}: store schema version {version} is newer than this stiffbayes supports ({SCHEMA_VERSION}); upgrade stiffbayes")
        out = {}
        for t in RECORD_TABLES:
            cur = con.execute(f"SELECT * FROM {t} ORDER BY {_ORDER[t]}")
            cols = [d[0] for d in cur.description]
            out[t] = (cols, [tuple(bytes(v) if isinstance(v, memoryview) else v for v in r) for r in cur.fetchall()])
    except sqlite3.Error as exc:
        raise StoreError(f"{p}: not a stiffbayes store or corrupted ({exc})") from None
    finally:
        con.close()
    if not out["campaign"][1]:
        raise StoreError(f"{p}: the store holds no campaign")
    return out


def _digest(obj) -> str:
    def enc(v):
        return {"bytes": hashlib.sha256(v).hexdigest()} if isinstance(v, bytes) else v

    return hashlib.sha256(json.dumps(obj, default=enc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _keys(rows: dict) -> tuple[str, str]:
    cols, (camp,) = rows["campaign"][0], rows["campaign"][1]
    rec = dict(zip(cols, camp))
    source_key = _digest([rec["created"], rec["robot"], rec["sensors"], rec["rig"]])
    content = {t: [[v for c, v in zip(cols_, r) if c not in _SKIP.get(t, ())] for r in rs] for t, (cols_, rs) in rows.items()}
    return source_key, _digest(content)


def _copy(con: psycopg.Connection, rows: dict) -> None:
    d = Dialect(con)
    for t in RECORD_TABLES:
        cols, rs = rows[t]
        keep = [i for i, c in enumerate(cols) if c not in _SKIP.get(t, ())]
        names = [cols[i] for i in keep]
        sql = f"INSERT INTO {t} ({', '.join(names)}) VALUES ({', '.join('?' * len(names))})"
        for r in rs:
            d.execute(sql, [r[i] for i in keep])


def import_sqlite(path, store, *, robot: RobotIdentity, name: str | None = None) -> ImportResult:
    """Import the SQLite campaign store ``path`` into the fleet store ``store`` (URL or location).

    Parameters
    ----------
    path : the SQLite store file
    store : fleet store URL (``postgresql://...``) or :class:`PgStoreLocation`
    robot : the robot the campaign ran on (``model`` None: the campaign's robot reference)
    name : the campaign's name in the fleet (default ``<serial>-<file stem>-<8 hex of its key>``)

    Returns
    -------
    ImportResult (``imported``, ``unchanged`` when it was already there as it is, ``updated``
    when the file's campaign went on since the last import).
    """
    rows = read_sqlite_store(path)
    source_key, content_hash = _keys(rows)
    loc = store if isinstance(store, PgStoreLocation) else locate(store)
    where = f"{loc.database} (importing {path})"
    rec = dict(zip(rows["campaign"][0], rows["campaign"][1][0]))
    robot = dataclasses.replace(robot, model=robot.model or _model_of(rec["robot"]))
    measured = {r[rows["experiment"][0].index("idx")] for r in rows["experiment"][1]
                if r[rows["experiment"][0].index("status")] == "measured"}
    n_read = sum(1 for r in rows["reading"][1] if r[rows["reading"][0].index("experiment")] in measured
                 and r[rows["reading"][0].index("good")])
    con = connect(loc.conninfo, where)
    try:
        ensure_schema(con, where)
        campaign_views(con, where)
        with con.transaction():
            con.execute("SELECT pg_advisory_xact_lock(hashtextextended(%s, 0))", (source_key,))  # one importer of a campaign at a time
            row = con.execute(
                "SELECT c.campaign_id, c.name, c.content_hash, r.serial FROM stiffbayes.fleet_campaign c JOIN stiffbayes.robot r USING (robot_id) "
                "WHERE c.source_key = %s", (source_key,)).fetchone()
            if row is not None:
                cid, cname, old_hash, serial = row
                if serial != robot.serial:
                    raise StoreError(f"{where}: this campaign was imported as robot {serial}'s ({cname}), not {robot.serial}'s")
                if old_hash == content_hash:
                    status = "unchanged"
                else:
                    for t in reversed(RECORD_TABLES):
                        con.execute(f"DELETE FROM stiffbayes.{t} WHERE campaign_id = %s", (cid,))
                    use_campaign(con, cid)
                    _copy(con, rows)
                    con.execute("UPDATE stiffbayes.fleet_campaign SET content_hash = %s, source = %s WHERE campaign_id = %s",
                                (content_hash, str(Path(path).resolve()), cid))
                    status = "updated"
            else:
                cname = name or f"{robot.serial}-{Path(path).stem}-{source_key[:8]}"
                started = rec["created"]
                cid = register_campaign(con, name=cname, robot=robot, started=started, origin="import", source=str(Path(path).resolve()),
                                        source_key=source_key, content_hash=content_hash, where=where)
                use_campaign(con, cid)
                _copy(con, rows)
                status = "imported"
    except StoreError:
        raise
    except psycopg.Error as exc:
        raise pg_error(exc, where, "importing") from None
    finally:
        con.close()
    return ImportResult(str(path), cname, robot.serial, status, len(measured), n_read)

"""The fleet store's PostgreSQL layer: connecting, its tables, one campaign's view of them.

One PostgreSQL database holds the campaigns of many robots. Its tables live in the
schema ``stiffbayes``:

``robot``          one row per robot: robot_id, serial (unique: a serial number names
                   one robot of the fleet), model, controller_version and site (the
                   latest known), first_seen (timestamptz).
``fleet_campaign`` one row per campaign: campaign_id, uuid, name (unique), robot_id,
                   controller_version and site at that campaign, started (timestamptz,
                   the campaign's time), origin (``run`` | ``import``), source (the
                   imported file), source_key (an imported campaign's identity: SHA-256
                   of its SQLite campaign record's created, robot, sensors and rig),
                   content_hash (SHA-256 of every row imported), registered.
``campaign``, ``experiment``, ``reading``, ``refusal``, ``fit``
                   the records of :mod:`stiffbayes.campaign.store_schema`, the same
                   columns plus ``campaign_id`` (JSON as text, reals as double
                   precision, times as ISO text, posterior as bytea); keys are the SQLite
                   ones with ``campaign_id`` in front; ``reading.id`` and ``refusal.id``
                   are identities over the whole database.
``robot_lock``     who holds each robot's session lock (serial, holder ``user@host pid
                   N``, backend_pid, since); the lock itself is an advisory lock
                   (:mod:`stiffbayes.fleet.locks`).
``meta``           ``schema_version``: the record schema version
                   (:data:`~stiffbayes.campaign.store_schema.SCHEMA_VERSION`).

A connection working on one campaign sets ``stiffbayes.campaign_id`` (a session
setting) and gets temporary views ``campaign``, ``experiment``, ``reading``, ``refusal``,
``fit`` (:func:`campaign_views`): the base table's rows of that campaign, every column
but ``campaign_id``, which an insert through the view takes from the setting (the
column's default). PostgreSQL updates such simple views in place, so the SQL of
:class:`stiffbayes.campaign.store.StoreRecords` runs unchanged on either database
(:class:`Dialect` only swaps ``?`` for ``%s`` and adds ``RETURNING id`` where SQLite's
``lastrowid`` is read).

Credentials come from the URL, the ``PG*`` environment variables or ``~/.pgpass``
(libpq reads them); no password is ever printed (:func:`masked`).
"""

from __future__ import annotations

import re
from functools import lru_cache
from urllib.parse import urlsplit, urlunsplit

import psycopg

from stiffbayes.campaign.store_schema import MIGRATIONS, SCHEMA_VERSION, StoreError

__all__ = ["connect", "ensure_schema", "campaign_views", "use_campaign", "Dialect", "masked", "pg_error", "RECORD_TABLES"]

#: key of the advisory lock taken while creating or migrating the schema
_SCHEMA_LOCK = 0x5342_5354_0000_0001
#: the record tables (those of the SQLite store), in the order rows refer to each other
RECORD_TABLES = ("campaign", "experiment", "reading", "refusal", "fit")

_CID = "current_setting('stiffbayes.campaign_id')::bigint"

_DDL = f"""
CREATE SCHEMA IF NOT EXISTS stiffbayes;
CREATE TABLE stiffbayes.meta (key text PRIMARY KEY, value text NOT NULL);
CREATE TABLE stiffbayes.robot (
    robot_id bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    serial text NOT NULL UNIQUE,
    model text NOT NULL,
    controller_version text,
    site text,
    first_seen timestamptz NOT NULL DEFAULT now()
);
CREATE TABLE stiffbayes.fleet_campaign (
    campaign_id bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    uuid uuid NOT NULL UNIQUE,
    name text NOT NULL UNIQUE,
    robot_id bigint NOT NULL REFERENCES stiffbayes.robot,
    controller_version text,
    site text,
    started timestamptz NOT NULL,
    origin text NOT NULL CHECK (origin IN ('run', 'import')),
    source text,
    source_key text UNIQUE,
    content_hash text,
    registered timestamptz NOT NULL DEFAULT now()
);
CREATE INDEX fleet_campaign_robot ON stiffbayes.fleet_campaign (robot_id);
CREATE TABLE stiffbayes.campaign (
    campaign_id bigint PRIMARY KEY DEFAULT {_CID} REFERENCES stiffbayes.fleet_campaign ON DELETE CASCADE,
    id integer NOT NULL DEFAULT 1 CHECK (id = 1),
    config text NOT NULL,
    robot text NOT NULL,
    n_joints integer NOT NULL,
    sensors text NOT NULL,
    rig text,
    created text NOT NULL,
    updated text NOT NULL,
    status text NOT NULL CHECK (status IN ('running', 'finished', 'stopped', 'failed'))
);
CREATE TABLE stiffbayes.experiment (
    campaign_id bigint NOT NULL DEFAULT {_CID} REFERENCES stiffbayes.fleet_campaign ON DELETE CASCADE,
    idx integer NOT NULL,
    q text NOT NULL,
    load text,
    load_index integer,
    wrench text,
    status text NOT NULL CHECK (status IN ('planned', 'measured', 'failed', 'refused')),
    reason text,
    criterion text,
    score double precision,
    planned_at text NOT NULL,
    updated_at text NOT NULL,
    measured_at text,
    measured_wrench text,
    wrench_sd text,
    batch integer,
    batch_order integer,
    PRIMARY KEY (campaign_id, idx)
);
CREATE TABLE stiffbayes.reading (
    id bigint GENERATED BY DEFAULT AS IDENTITY PRIMARY KEY,
    campaign_id bigint NOT NULL DEFAULT {_CID},
    experiment integer NOT NULL,
    sensor text NOT NULL,
    component integer NOT NULL,
    unloaded double precision NOT NULL,
    loaded double precision NOT NULL,
    value double precision NOT NULL,
    sigma double precision,
    good integer NOT NULL CHECK (good IN (0, 1)),
    recorded_at text NOT NULL,
    FOREIGN KEY (campaign_id, experiment) REFERENCES stiffbayes.experiment (campaign_id, idx) ON DELETE CASCADE
);
CREATE INDEX reading_campaign_experiment ON stiffbayes.reading (campaign_id, experiment);
CREATE TABLE stiffbayes.refusal (
    id bigint GENERATED BY DEFAULT AS IDENTITY PRIMARY KEY,
    campaign_id bigint NOT NULL DEFAULT {_CID} REFERENCES stiffbayes.fleet_campaign ON DELETE CASCADE,
    experiment integer,
    q text,
    load text,
    reason text NOT NULL,
    at text NOT NULL
);
CREATE INDEX refusal_campaign ON stiffbayes.refusal (campaign_id);
CREATE TABLE stiffbayes.fit (
    campaign_id bigint NOT NULL DEFAULT {_CID} REFERENCES stiffbayes.fleet_campaign ON DELETE CASCADE,
    step integer NOT NULL,
    method text NOT NULL,
    summary text NOT NULL,
    posterior bytea,
    posterior_path text,
    n_experiments integer,
    created text NOT NULL,
    checks text,
    PRIMARY KEY (campaign_id, step, method)
);
CREATE TABLE stiffbayes.robot_lock (
    serial text PRIMARY KEY,
    holder text NOT NULL,
    backend_pid integer NOT NULL,
    since timestamptz NOT NULL DEFAULT now()
);
"""

#: the version the tables of :data:`_DDL` are at (the SQLite schema they mirror)
_DDL_VERSION = 3
_PG_TYPES = {"TEXT": "text", "INTEGER": "integer", "REAL": "double precision", "BLOB": "bytea"}


def masked(url: str) -> str:
    """``url`` with its password replaced by ``***`` (for messages)."""
    try:
        parts = urlsplit(url)
    except ValueError:
        return "postgresql://..."
    if parts.password is None:
        return url
    netloc = parts.netloc.rsplit("@", 1)
    user = netloc[0].split(":", 1)[0]
    return urlunsplit((parts.scheme, f"{user}:***@{netloc[1]}", parts.path, parts.query, parts.fragment))


def pg_error(exc: psycopg.Error, where: str, what: str) -> StoreError:
    """A one-line :class:`StoreError` for a database error (no password in it)."""
    msg = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, psycopg.errors.IntegrityError):
        return StoreError(f"{where}: {what} refused by the store ({msg})")
    if isinstance(exc, psycopg.OperationalError):
        return StoreError(f"{where}: {what} failed: the fleet database is unreachable or the connection was lost ({msg})")
    return StoreError(f"{where}: {what} failed ({msg})")


def connect(conninfo: str, where: str) -> psycopg.Connection:
    """An autocommit connection to the fleet database (libpq reads the URL, ``PG*``, ``.pgpass``).

    TCP keepalives both ways (client options and the server's ``tcp_keepalives_*``) let
    the server notice a holder that vanished without closing its socket (a robot PC
    that lost power) within about half a minute, and drop its robot lock.
    """
    try:
        con = psycopg.connect(conninfo, autocommit=True, connect_timeout=10, application_name="stiffbayes",
                              keepalives=1, keepalives_idle=10, keepalives_interval=5, keepalives_count=3)
    except psycopg.Error as exc:
        raise pg_error(exc, where, "connecting") from None
    try:
        con.execute("SET tcp_keepalives_idle = 10; SET tcp_keepalives_interval = 5; SET tcp_keepalives_count = 3")
    except psycopg.Error as exc:
        con.close()
        raise pg_error(exc, where, "connecting") from None
    return con


def _pg_migration(stmt: str) -> str:
    """A SQLite migration statement (``ALTER TABLE t ADD COLUMN c TYPE``) for the fleet tables."""
    m = re.fullmatch(r"\s*ALTER TABLE (\w+) ADD COLUMN (\w+) (\w+)\s*", stmt, re.I)
    if m is None or m.group(3).upper() not in _PG_TYPES:
        raise StoreError(f"fleet store: cannot apply the store migration {stmt!r} to PostgreSQL (only 'ADD COLUMN' of a plain type)")
    return f"ALTER TABLE stiffbayes.{m.group(1)} ADD COLUMN IF NOT EXISTS {m.group(2)} {_PG_TYPES[m.group(3).upper()]}"


def ensure_schema(con: psycopg.Connection, where: str) -> None:
    """Create the fleet tables in a fresh database, or migrate older ones (one transaction,
    under an advisory lock so that concurrent first connections create them once)."""
    try:
        row = con.execute("SELECT value FROM stiffbayes.meta WHERE key = 'schema_version'").fetchone()
        if row is not None and int(row[0]) == SCHEMA_VERSION:
            return
    except psycopg.errors.UndefinedTable:
        pass
    except psycopg.Error as exc:
        raise pg_error(exc, where, "opening the fleet store") from None
    try:
        with con.transaction():
            con.execute("SELECT pg_advisory_xact_lock(%s)", (_SCHEMA_LOCK,))
            exists = con.execute("SELECT to_regclass('stiffbayes.meta') IS NOT NULL").fetchone()[0]
            if not exists:
                con.execute(_DDL)
                version = _DDL_VERSION
                con.execute("INSERT INTO stiffbayes.meta (key, value) VALUES ('schema_version', %s)", (str(version),))
            else:
                version = int(con.execute("SELECT value FROM stiffbayes.meta WHERE key = 'schema_version'").fetchone()[0])
            if version > SCHEMA_VERSION:
                raise StoreError(f"{where}: fleet store schema version {version} is newer than this stiffbayes supports "
                                 f"({SCHEMA_VERSION}); upgrade stiffbayes")
            while version < SCHEMA_VERSION:
                for stmt in MIGRATIONS.get(version, ()):
                    con.execute(_pg_migration(stmt))
                version += 1
            con.execute("UPDATE stiffbayes.meta SET value = %s WHERE key = 'schema_version'", (str(version),))
    except StoreError:
        raise
    except psycopg.Error as exc:
        raise pg_error(exc, where, "creating the fleet tables") from None


def campaign_views(con: psycopg.Connection, where: str) -> None:
    """Create this session's temporary views of one campaign's records (module docstring).

    Their columns are read from the catalogue, so a migrated table's new column shows
    at once. The campaign is the one :func:`use_campaign` sets (none, 0, at first).
    """
    try:
        con.execute("SELECT set_config('stiffbayes.campaign_id', '0', false)")
        rows = con.execute(
            "SELECT table_name, column_name FROM information_schema.columns WHERE table_schema = 'stiffbayes' "
            "AND table_name = ANY(%s) AND column_name <> 'campaign_id' ORDER BY table_name, ordinal_position",
            (list(RECORD_TABLES),),
        ).fetchall()
        cols: dict[str, list[str]] = {}
        for t, c in rows:
            cols.setdefault(t, []).append(c)
        with con.transaction():
            for t in RECORD_TABLES:
                con.execute(f"CREATE OR REPLACE TEMP VIEW {t} AS SELECT {', '.join(cols[t])} FROM stiffbayes.{t} "
                            f"WHERE campaign_id = {_CID}")
    except psycopg.Error as exc:
        raise pg_error(exc, where, "opening the fleet store") from None


def use_campaign(con: psycopg.Connection, campaign_id: int) -> None:
    """Point this session's views (and inserts through them) at one campaign.

    Inside a transaction the setting lasts until it ends (and is undone if it rolls back).
    """
    con.execute("SELECT set_config('stiffbayes.campaign_id', %s, false)", (str(int(campaign_id)),))


class _Cursor:
    """The cursor :class:`Dialect` returns: psycopg's, with SQLite's ``lastrowid``."""

    __slots__ = ("_cur", "lastrowid")

    def __init__(self, cur, lastrowid):
        self._cur, self.lastrowid = cur, lastrowid

    def fetchone(self):
        return self._cur.fetchone()

    def fetchall(self):
        return self._cur.fetchall()

    @property
    def rowcount(self) -> int:
        return self._cur.rowcount


@lru_cache(maxsize=256)
def _translate(sql: str) -> tuple[str, bool]:
    # the record layer's SQL is plain SQL with ``?`` placeholders and no literal '?' or '%'
    returning = re.match(r"\s*INSERT INTO (reading|refusal)\b", sql, re.I) is not None
    q = sql.replace("%", "%%").replace("?", "%s")
    return (q + " RETURNING id" if returning else q), returning


class Dialect:
    """The ``con`` a :class:`~stiffbayes.campaign.store.StoreRecords` write function gets,
    over a psycopg connection: ``execute(sql, params)`` with SQLite's ``?`` placeholders."""

    __slots__ = ("_con",)

    def __init__(self, con: psycopg.Connection):
        self._con = con

    def execute(self, sql: str, params=()):
        q, returning = _translate(sql)
        cur = self._con.cursor()
        cur.execute(q, tuple(params))
        return _Cursor(cur, cur.fetchone()[0] if returning else None)

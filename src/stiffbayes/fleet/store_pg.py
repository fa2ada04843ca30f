"""The fleet store: the campaigns of many robots in one PostgreSQL database (psycopg 3).

The records are those of the SQLite campaign store, written by the same code
(:class:`stiffbayes.campaign.store.StoreRecords`); :class:`PgCampaignStore` gives it a
PostgreSQL connection layer over one campaign of the shared database
(:mod:`stiffbayes.fleet.pg`: the tables and the per-campaign views). Each write is one
transaction committed before it returns, as in the SQLite store, so a campaign killed
at any point loses no reading it has recorded; many campaign processes on many robots
write at once (their rows never conflict: each campaign has its own keys). A robot is
named by its serial number; its identity (model, controller version, site) and each
campaign's time are kept beside the records (``robot``, ``fleet_campaign``).

A store location is a URL::

    postgresql://[user[:password]@]host[:port]/dbname?campaign=NAME&serial=SN[&model=M][&controller=V][&site=S]

``campaign``, ``serial``, ``model``, ``controller``, ``site`` are stiffbayes's; every other
parameter (``sslmode``, ``connect_timeout`` ...) goes to libpq, which also reads the
password from the URL, ``PGPASSWORD`` or ``~/.pgpass`` and the rest from ``PG*``
variables. ``campaign run`` needs the robot's ``serial`` (``model`` defaults to the rig's
robot, the campaign name to ``<serial>-<UTC time>``); ``campaign resume`` needs the
``campaign``. :func:`locate` parses it into a :class:`PgStoreLocation`, which the
campaign loop opens (``open(create=...)``) and locks (``session()``: the robot's lock,
:mod:`stiffbayes.fleet.locks`).

:class:`FleetStore` reads the whole fleet: its robots, its campaigns with their robot's
identity, one campaign's readings.

Examples
--------
>>> loc = locate("postgresql://lab@db.example/fleet?serial=UR5-0042&site=hall-2")  # doctest: +SKIP
>>> run_campaign(cfg, loc)                                   # doctest: +SKIP  (stiffbayes.campaign.loop)
>>> with FleetStore.connect("postgresql://lab@db.example/fleet") as fleet:   # doctest: +SKIP
...     fleet.campaigns()                                    # one row per campaign, robot identity included
...     frame, sidecar = fleet.readings_table("UR5-0042-20261218T061500")
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import uuid as _uuid
from pathlib import Path
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

import pandas as pd
import psycopg

from stiffbayes.campaign.store import StoreRecords
from stiffbayes.campaign.store_schema import StoreError, _robot_ref
from stiffbayes.fleet.locks import robot_lock
from stiffbayes.fleet.pg import Dialect, campaign_views, connect, ensure_schema, masked, pg_error, use_campaign

__all__ = ["PgStoreLocation", "PgCampaignStore", "FleetStore", "RobotIdentity", "locate", "open_store", "register_campaign"]

#: the URL parameters stiffbayes reads (the others go to libpq)
URL_KEYS = ("campaign", "serial", "model", "controller", "site")


@dataclasses.dataclass(frozen=True)
class RobotIdentity:
    """A robot of the fleet: model (e.g. ``ur5``), serial number (its key), controller version, site."""

    serial: str
    model: str | None = None
    controller_version: str | None = None
    site: str | None = None


@dataclasses.dataclass(frozen=True)
class PgStoreLocation:
    """One campaign of a fleet store (what :func:`locate` returns; the campaign layer opens it).

    Attributes
    ----------
    conninfo : the libpq URL without the stiffbayes parameters (may hold a password: never printed)
    campaign : the campaign's name (unique in the database)
    robot : RobotIdentity or None (a resume finds the robot from the campaign)
    started : the campaign's time (default: when it is created); a simulated fleet sets it
    store_class : the class :meth:`open` builds (a subclass may observe the writes)
    """

    conninfo: str
    campaign: str | None = None
    robot: RobotIdentity | None = None
    started: _dt.datetime | None = None
    store_class: type = dataclasses.field(default=None, compare=False, repr=False)

    @property
    def database(self) -> str:
        """The database's URL without password nor stiffbayes parameters."""
        return masked(self.conninfo)

    def __str__(self) -> str:
        q = {"campaign": self.campaign} if self.campaign else {}
        if self.robot is not None:
            q["serial"] = self.robot.serial
        base = urlsplit(self.database)
        extra = urlencode(q)
        return urlunsplit(base._replace(query="&".join(p for p in (base.query, extra) if p)))

    def open(self, *, create: bool = True) -> "PgCampaignStore":
        """Connect to the campaign (``create``: register it on its first write if it is not there)."""
        return (self.store_class or PgCampaignStore)(self, create=create)

    def session(self):
        """The robot's session lock (:func:`stiffbayes.fleet.locks.robot_lock`), a context manager."""
        serial = self.robot.serial if self.robot is not None else None
        if serial is None:
            with self.open(create=False) as st:
                serial = st.robot_identity().serial
        return robot_lock(self.conninfo, serial, where=str(self))


def locate(url: str, *, campaign: str | None = None, robot: RobotIdentity | None = None,
           started: _dt.datetime | None = None) -> PgStoreLocation:
    """Parse a fleet store URL (module docstring); keyword arguments override its parameters.

    Raises StoreError (one line, no password) for a URL that is not ``postgresql://``
    or that libpq cannot parse.
    """
    try:
        parts = urlsplit(url)
    except ValueError as exc:
        raise StoreError(f"{masked(url)}: not a database URL ({exc})") from None
    if parts.scheme not in ("postgresql", "postgres"):
        raise StoreError(f"{masked(url)}: a fleet store URL starts with postgresql:// (got {parts.scheme or 'no'} scheme)")
    ours, theirs = {}, []
    for k, v in parse_qsl(parts.query, keep_blank_values=True):
        if k in URL_KEYS:
            ours[k] = v
        else:
            theirs.append((k, v))
    conninfo = urlunsplit(parts._replace(query=urlencode(theirs), fragment=""))
    try:
        psycopg.conninfo.conninfo_to_dict(conninfo)
    except psycopg.Error as exc:
        raise StoreError(f"{masked(conninfo)}: not a valid PostgreSQL URL ({' '.join(str(exc).split())})") from None
    if robot is None and ours.get("serial"):
        robot = RobotIdentity(ours["serial"], ours.get("model") or None, ours.get("controller") or None, ours.get("site") or None)
    return PgStoreLocation(conninfo, campaign or ours.get("campaign") or None, robot, started)


def open_store(url_or_path, *, create: bool = True):
    """A store from a URL (a fleet store campaign) or a path (a SQLite :class:`CampaignStore`)."""
    from stiffbayes.campaign.store import is_store_url, open_campaign_store

    return open_campaign_store(locate(url_or_path) if is_store_url(url_or_path) else Path(url_or_path), create=create)


def _model_of(ref: str) -> str:
    """A robot model from the campaign's robot reference: a built-in name, or a TOML file's stem."""
    return Path(ref).stem if ref.endswith(".toml") else ref


def register_campaign(con: psycopg.Connection, *, name: str, robot: RobotIdentity, started=None, origin: str = "run",
                      source: str | None = None, source_key: str | None = None, content_hash: str | None = None, where: str) -> int:
    """Register a campaign (and its robot, by serial) inside the caller's transaction; its campaign_id.

    The robot's row keeps the latest controller version and site given; a serial
    already registered as another model is refused.
    """
    if not robot.model:
        raise StoreError(f"{where}: robot {robot.serial}: no model")
    row = con.execute(
        "INSERT INTO stiffbayes.robot (serial, model, controller_version, site) VALUES (%s, %s, %s, %s) "
        "ON CONFLICT (serial) DO UPDATE SET controller_version = COALESCE(EXCLUDED.controller_version, robot.controller_version), "
        "site = COALESCE(EXCLUDED.site, robot.site) RETURNING robot_id, model",
        (robot.serial, robot.model, robot.controller_version, robot.site)).fetchone()
    if row[1] != robot.model:
        raise StoreError(f"{where}: robot {robot.serial} is a {row[1]} in this fleet store, not a {robot.model}")
    started = started or _dt.datetime.now(_dt.timezone.utc)
    return int(con.execute(
        "INSERT INTO stiffbayes.fleet_campaign (uuid, name, robot_id, controller_version, site, started, origin, source, source_key, content_hash) "
        "VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s, %s) RETURNING campaign_id",
        (_uuid.uuid4(), name, row[0], robot.controller_version, robot.site, started, origin, source, source_key, content_hash)).fetchone()[0])


class PgCampaignStore(StoreRecords):
    """One campaign of a fleet store, with the whole :class:`~stiffbayes.campaign.store.CampaignStore` API.

    Parameters
    ----------
    location : PgStoreLocation
    create : bool
        If False, a campaign not in the database is an error; if True it is registered
        (with its robot) in the transaction that writes its campaign record.
    """

    def __init__(self, location: PgStoreLocation, *, create: bool = True):
        self.location = self.path = location
        self._where = str(location)
        self.campaign_id: int | None = None
        self._con = connect(location.conninfo, self._where)
        try:
            ensure_schema(self._con, self._where)
            campaign_views(self._con, self._where)
            self._attach(create)
        except BaseException:
            self._con.close()
            raise

    def _attach(self, create: bool) -> None:
        loc = self.location
        if loc.campaign is None:
            if not create:
                raise StoreError(f"{self._where}: name the campaign (?campaign=NAME; `stiffbayes fleet list --store URL` lists them)")
            if loc.robot is None:
                raise StoreError(f"{self._where}: name the robot of a new campaign (?serial=SERIAL)")
            stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S")
            self.location = self.path = loc = dataclasses.replace(loc, campaign=f"{loc.robot.serial}-{stamp}")
            self._where = str(loc)
        row = self._con.execute(
            "SELECT c.campaign_id, r.serial FROM stiffbayes.fleet_campaign c JOIN stiffbayes.robot r USING (robot_id) WHERE c.name = %s",
            (loc.campaign,)).fetchone()
        if row is not None:
            if loc.robot is not None and loc.robot.serial != row[1]:
                raise StoreError(f"{self._where}: campaign {loc.campaign!r} is on robot {row[1]}, not {loc.robot.serial}")
            self.campaign_id = int(row[0])
            use_campaign(self._con, self.campaign_id)
        elif not create:
            raise StoreError(f"{self._where}: no campaign {loc.campaign!r} in this fleet store")
        elif loc.robot is None:
            raise StoreError(f"{self._where}: campaign {loc.campaign!r} is new: name its robot (?serial=SERIAL)")

    # ------------------------------------------------------- the connection layer
    def _write(self, what: str, fn):
        """Run ``fn(con)`` in one transaction, committed before returning (the campaign is
        registered in the same transaction when this is its first write)."""
        try:
            with self._con.transaction():
                if self.campaign_id is None:
                    if what != "creating the campaign":
                        raise StoreError(f"{self._where}: the store holds no campaign yet (call create_campaign first)")
                    cid = register_campaign(self._con, name=self.location.campaign, robot=self._new_robot, started=self.location.started,
                                            where=self._where)
                    use_campaign(self._con, cid)
                    result = fn(Dialect(self._con))
                    self.campaign_id = cid
                else:
                    result = fn(Dialect(self._con))
        except StoreError:
            if self.campaign_id is None:
                use_campaign(self._con, 0)
            raise
        except psycopg.Error as exc:
            raise pg_error(exc, self._where, what) from None
        return result

    def _read(self, sql: str, params=(), what: str = "reading the store"):
        try:
            return Dialect(self._con).execute(sql, params).fetchall()
        except psycopg.Error as exc:
            raise pg_error(exc, self._where, what) from None

    def close(self) -> None:
        """Close the connection (everything is already committed)."""
        self._con.close()

    def __repr__(self) -> str:
        return f"PgCampaignStore({self._where!r})"

    # ------------------------------------------------------------- fleet parts
    def create_campaign(self, robot, sensors, **kw) -> None:
        """:meth:`StoreRecords.create_campaign`, registering the campaign and its robot (model:
        the URL's ``model``, else the campaign's robot reference) in the same transaction."""
        if self.campaign_id is None:
            ident = self.location.robot
            self._new_robot = dataclasses.replace(ident, model=ident.model or _model_of(_robot_ref(robot)[0]))
        super().create_campaign(robot, sensors, **kw)

    def session(self):
        """The robot's session lock (:func:`stiffbayes.fleet.locks.robot_lock`)."""
        serial = self.location.robot.serial if self.campaign_id is None else self.robot_identity().serial
        return robot_lock(self.location.conninfo, serial, where=self._where)

    def robot_identity(self) -> RobotIdentity:
        """The campaign's robot (controller version and site as at this campaign)."""
        row = self._read("SELECT r.serial, r.model, c.controller_version, c.site FROM stiffbayes.fleet_campaign c "
                         "JOIN stiffbayes.robot r USING (robot_id) WHERE c.campaign_id = ?", (self.campaign_id or 0,))
        if not row:
            raise StoreError(f"{self._where}: the store holds no campaign yet")
        return RobotIdentity(*row[0])

    def integrity_check(self) -> list[str]:
        """The database enforces the keys; this checks that every reading's experiment exists
        in the same campaign and that the campaign record is there: ``["ok"]`` when sound."""
        msgs = []
        if self.campaign_id is not None and not self.has_campaign():
            msgs.append("campaign registered without its campaign record")
        orphans = self._read("SELECT COUNT(*) FROM reading r LEFT JOIN experiment e ON e.idx = r.experiment WHERE e.idx IS NULL")[0][0]
        if orphans:
            msgs.append(f"{orphans} readings of no experiment")
        return msgs or ["ok"]


class FleetStore:
    """The whole fleet store, for reading: robots, campaigns with their robot's identity, readings.

    ``FleetStore.connect(url)`` (a context manager too); the URL's stiffbayes parameters are ignored.
    """

    def __init__(self, location: PgStoreLocation):
        self.location = location
        self._where = location.database
        self._con = connect(location.conninfo, self._where)
        try:
            ensure_schema(self._con, self._where)
        except BaseException:
            self._con.close()
            raise

    @classmethod
    def connect(cls, url: str) -> "FleetStore":
        return cls(locate(url))

    def __enter__(self) -> "FleetStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._con.close()

    def _frame(self, sql: str, params=()) -> pd.DataFrame:
        try:
            cur = self._con.execute(sql, params)
            return pd.DataFrame.from_records(cur.fetchall(), columns=[d.name for d in cur.description])
        except psycopg.Error as exc:
            raise pg_error(exc, self._where, "reading the fleet") from None

    def robots(self) -> pd.DataFrame:
        """One row per robot: serial, model, controller_version, site, first_seen, n_campaigns."""
        return self._frame("SELECT r.serial, r.model, r.controller_version, r.site, r.first_seen, COUNT(c.campaign_id) AS n_campaigns "
                           "FROM stiffbayes.robot r LEFT JOIN stiffbayes.fleet_campaign c USING (robot_id) GROUP BY r.robot_id ORDER BY r.serial")

    def campaigns(self, *, model: str | None = None, serial: str | None = None) -> pd.DataFrame:
        """One row per campaign (oldest first): name, uuid, serial, model, controller_version,
        site, started (timestamptz), origin, source, status, robot (its reference), n_joints,
        n_measured (experiments), n_readings (good readings of measured experiments).
        Optionally of one model or one robot."""
        return self._frame(
            "SELECT c.name, c.uuid::text AS uuid, r.serial, r.model, c.controller_version, c.site, c.started, c.origin, c.source, "
            "k.status, k.robot, k.n_joints, "
            "(SELECT COUNT(*) FROM stiffbayes.experiment e WHERE e.campaign_id = c.campaign_id AND e.status = 'measured') AS n_measured, "
            "(SELECT COUNT(*) FROM stiffbayes.reading g JOIN stiffbayes.experiment e ON e.campaign_id = g.campaign_id AND e.idx = g.experiment "
            " WHERE g.campaign_id = c.campaign_id AND e.status = 'measured' AND g.good = 1) AS n_readings "
            "FROM stiffbayes.fleet_campaign c JOIN stiffbayes.robot r USING (robot_id) "
            "LEFT JOIN stiffbayes.campaign k ON k.campaign_id = c.campaign_id "
            "WHERE (%(m)s::text IS NULL OR r.model = %(m)s) AND (%(s)s::text IS NULL OR r.serial = %(s)s) ORDER BY c.started, c.campaign_id",
            {"m": model, "s": serial})

    def open_campaign(self, name: str) -> PgCampaignStore:
        """One campaign as a store (every :class:`~stiffbayes.campaign.store.CampaignStore` reader:
        ``readings_table()``, ``experiments()``, ``fits()``, ``campaign()`` ...); close it after use."""
        return PgCampaignStore(dataclasses.replace(self.location, campaign=name, robot=None), create=False)

    def readings_table(self, name: str) -> tuple[pd.DataFrame, dict]:
        """The measurement table (DESIGN §7) and sidecar of one campaign (``CampaignStore.readings_table``)."""
        with self.open_campaign(name) as st:
            return st.readings_table()

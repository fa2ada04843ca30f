"""The SQLite connection under a campaign store: open, create or migrate, one transaction per write.

:class:`StoreConnection` opens a store file (refusing a directory, a file of another
application, a newer schema), creates the schema of
:mod:`stiffbayes.campaign.store_schema` in a fresh file, migrates an older one
(:data:`~stiffbayes.campaign.store_schema.MIGRATIONS`), and runs the database in WAL
mode with ``synchronous=FULL``: each write is one ``BEGIN IMMEDIATE`` transaction,
committed before :meth:`StoreConnection._write` returns, so nothing recorded is lost
when the process dies. A lock held too long by another connection, or a file that is
not a database, becomes a one-line :class:`~stiffbayes.campaign.store_schema.StoreError`
naming the path. :class:`stiffbayes.campaign.store.CampaignStore` builds the
campaign's records on it.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

from stiffbayes.campaign.store_schema import _SCHEMA, APPLICATION_ID, MIGRATIONS, SCHEMA_VERSION, StoreError

__all__ = ["StoreConnection"]


class StoreConnection:
    """An open store file (the base of :class:`~stiffbayes.campaign.store.CampaignStore`,
    whose docstring gives the parameters)."""

    def __init__(self, path, *, timeout: float = 10.0, create: bool = True):
        self.path = Path(path)
        self._where = str(self.path)
        exists = self.path.exists()
        if not exists and not create:
            raise StoreError(f"{self._where}: store file not found")
        if exists and self.path.is_dir():
            raise StoreError(f"{self._where}: is a directory, not a store file")
        try:
            self._con = sqlite3.connect(str(self.path), timeout=float(timeout), isolation_level=None)
        except sqlite3.Error as exc:
            raise StoreError(f"{self._where}: cannot open store ({exc})") from None
        try:
            self._setup(fresh=not exists or self.path.stat().st_size == 0)
        except BaseException:
            self._con.close()
            raise

    def _error(self, exc: sqlite3.Error, what: str) -> StoreError:
        msg = str(exc)
        if "locked" in msg or "busy" in msg:
            return StoreError(f"{self._where}: store is locked by another process ({what})")
        if "not a database" in msg or "malformed" in msg:
            return StoreError(f"{self._where}: not a stiffbayes store or corrupted ({msg})")
        return StoreError(f"{self._where}: {what} failed ({msg})")

    def _setup(self, fresh: bool) -> None:
        con = self._con
        try:
            if not fresh:
                app_id = con.execute("PRAGMA application_id").fetchone()[0]
                version = con.execute("PRAGMA user_version").fetchone()[0]
                if app_id == 0 and version == 0 and not con.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()[0]:
                    fresh = True  # an empty database (e.g. killed before the schema was committed)
                elif app_id != APPLICATION_ID:
                    raise StoreError(f"{self._where}: not a stiffbayes campaign store (an SQLite file of another application)")
                if version > SCHEMA_VERSION:
                    raise StoreError(
                        f"{self._where}: store schema version {version} is newer than this stiffbayes supports ({SCHEMA_VERSION}); upgrade stiffbayes"
                    )
            mode = con.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise StoreError(f"{self._where}: cannot switch the store to WAL mode (got {mode!r})")
            con.execute("PRAGMA synchronous=FULL")
            con.execute("PRAGMA foreign_keys=ON")
            if fresh:
                con.execute("BEGIN IMMEDIATE")
                if not con.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()[0]:  # nobody else made it meanwhile
                    for stmt in filter(None, (s.strip() for s in _SCHEMA.split(";"))):
                        con.execute(stmt)
                    con.execute(f"PRAGMA application_id={APPLICATION_ID}")
                    con.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
                con.execute("COMMIT")
            else:
                self._migrate()
        except StoreError:
            raise
        except sqlite3.Error as exc:
            if con.in_transaction:
                con.execute("ROLLBACK")
            raise self._error(exc, "opening the store") from None

    def _migrate(self) -> None:
        """Bring an older store to :data:`SCHEMA_VERSION` (:data:`MIGRATIONS`, one transaction)."""
        con = self._con
        if con.execute("PRAGMA user_version").fetchone()[0] >= SCHEMA_VERSION:
            return
        con.execute("BEGIN IMMEDIATE")
        version = con.execute("PRAGMA user_version").fetchone()[0]  # another process may have done it
        while version < SCHEMA_VERSION:
            for stmt in MIGRATIONS.get(version, ()):
                con.execute(stmt)
            version += 1
        con.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        con.execute("COMMIT")

    def _write(self, what: str, fn):
        """Run ``fn(con)`` in one IMMEDIATE transaction, committed before returning."""
        con = self._con
        try:
            con.execute("BEGIN IMMEDIATE")
        except sqlite3.Error as exc:
            raise self._error(exc, what) from None
        try:
            result = fn(con)
            con.execute("COMMIT")
        except StoreError:
            con.execute("ROLLBACK")
            raise
        except sqlite3.IntegrityError as exc:
            con.execute("ROLLBACK")
            raise StoreError(f"{self._where}: {what} refused by the store ({exc})") from None
        except sqlite3.Error as exc:
            if con.in_transaction:
                con.execute("ROLLBACK")
            raise self._error(exc, what) from None
        return result

    def _read(self, sql: str, params=(), what: str = "reading the store"):
        try:
            return self._con.execute(sql, params).fetchall()
        except sqlite3.Error as exc:
            raise self._error(exc, what) from None

    def close(self) -> None:
        """Close the connection (everything is already committed)."""
        self._con.close()

"""The per-robot session lock of a fleet store: one campaign session per robot at a time.

In a fleet store the session lock of a SQLite store (:mod:`stiffbayes.campaign.store_lock`)
becomes a lock per *robot* in the database: :func:`robot_lock` takes the PostgreSQL
session-level advisory lock :func:`lock_key` of the robot's serial number on a
connection of its own and keeps it for the session's life, so a second ``campaign
run``/``resume`` on the same robot (which would command it from two processes) is
refused with the holder's name, ``user@host pid N`` (kept in ``stiffbayes.robot_lock``),
while campaigns on other robots run beside it. The server drops an advisory lock
when the session holding it ends, however its process dies: a SIGKILLed process's
socket is closed by its kernel at once; a machine that vanished is noticed by the TCP
keepalives of :func:`stiffbayes.fleet.pg.connect`. A dead holder's lock is thereby
released, and its stale ``robot_lock`` row is overwritten by the next holder.

Re-entrant within a process (the hardware session takes it before connecting to the
robot and the campaign loop again inside), like :func:`~stiffbayes.campaign.store_lock.session_lock`.
"""

from __future__ import annotations

import contextlib
import getpass
import hashlib
import os
import socket
import time

import psycopg

from stiffbayes.campaign.store_schema import StoreError
from stiffbayes.fleet.pg import connect, ensure_schema, pg_error

__all__ = ["robot_lock", "lock_key", "holder_name", "lock_holder"]

_HELD: dict[tuple[str, str], int] = {}  # (conninfo, serial) -> nesting depth, in this process


def lock_key(serial: str) -> int:
    """The advisory-lock key of a robot: 64 bits of BLAKE2b of its serial number (signed)."""
    h = hashlib.blake2b(b"stiffbayes robot\x00" + str(serial).encode("utf-8"), digest_size=8).digest()
    return int.from_bytes(h, "big", signed=True)


def holder_name() -> str:
    """This session's name in a refusal: ``user@host pid N``."""
    try:
        user = getpass.getuser()
    except Exception:  # noqa: BLE001 - no user name (a container without passwd entry)
        user = str(os.getuid()) if hasattr(os, "getuid") else "unknown"
    return f"{user}@{socket.gethostname()} pid {os.getpid()}"


def lock_holder(con: psycopg.Connection, serial: str) -> str | None:
    """The recorded holder of a robot's lock, if its session is still alive (else None)."""
    row = con.execute(
        "SELECT l.holder, l.since FROM stiffbayes.robot_lock l JOIN pg_stat_activity a ON a.pid = l.backend_pid "
        "WHERE l.serial = %s", (str(serial),)).fetchone()
    return None if row is None else f"{row[0]}, since {row[1]:%Y-%m-%d %H:%M:%S %Z}"


@contextlib.contextmanager
def robot_lock(conninfo: str, serial: str, *, where: str):
    """Hold robot ``serial``'s session lock in the fleet database ``conninfo`` (non-blocking).

    Raises
    ------
    StoreError
        Another session holds it: the message names it (``user@host pid N``).
    """
    key = (conninfo, str(serial))
    if key in _HELD:
        _HELD[key] += 1
        try:
            yield
        finally:
            _HELD[key] -= 1
        return
    con = connect(conninfo, where)
    try:
        ensure_schema(con, where)
        k = lock_key(serial)
        try:
            if not con.execute("SELECT pg_try_advisory_lock(%s)", (k,)).fetchone()[0]:
                holder = lock_holder(con, serial)
                if holder is None:  # it has the lock but has not written its name yet
                    time.sleep(0.2)
                    holder = lock_holder(con, serial) or "holder unknown"
                raise StoreError(f"{where}: robot {serial} is in use by another campaign session ({holder}); "
                                 "wait for it to finish or stop it, then resume")
            con.execute(
                "INSERT INTO stiffbayes.robot_lock (serial, holder, backend_pid, since) VALUES (%s, %s, pg_backend_pid(), now()) "
                "ON CONFLICT (serial) DO UPDATE SET holder = EXCLUDED.holder, backend_pid = EXCLUDED.backend_pid, since = EXCLUDED.since",
                (str(serial), holder_name()))
        except psycopg.Error as exc:
            raise pg_error(exc, where, f"locking robot {serial}") from None
        _HELD[key] = 1
        try:
            yield
        finally:
            del _HELD[key]
            with contextlib.suppress(psycopg.Error):  # a lost connection has released it already
                con.execute("DELETE FROM stiffbayes.robot_lock WHERE serial = %s AND backend_pid = pg_backend_pid()", (str(serial),))
                con.execute("SELECT pg_advisory_unlock(%s)", (k,))
    finally:
        con.close()

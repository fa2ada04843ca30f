"""The session lock of a campaign store: one run or resume per store at a time.

:func:`session_lock` holds an exclusive ``flock`` on the sidecar ``<store>.lock``
(:func:`lock_path`) for the session's life, so a second ``campaign run``/``resume`` on
the same store (which would command the robot from two processes) is refused with the
first one's pid. The kernel drops the lock when its holder dies, however it dies, so a
killed campaign resumes at once. Readers (``export``, ``report``, ``summary``) do not
take it. On a system without ``fcntl`` (not POSIX) the lock only counts the holders of
this process.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

try:
    import fcntl
except ImportError:  # not POSIX: no session lock
    fcntl = None

from stiffbayes.campaign.store_schema import StoreError

__all__ = ["lock_path", "session_lock", "store_session"]


_SESSIONS: dict[str, int] = {}  # lock files this process holds -> nesting depth


def lock_path(store_path) -> Path:
    """The sidecar file whose ``flock`` marks a running session: ``<store>.lock``."""
    p = Path(store_path)
    return p.with_name(p.name + ".lock")


@contextlib.contextmanager
def session_lock(store_path):
    """Hold the store's session lock (exclusive, non-blocking) for a run or a resume.

    Re-entrant within a process (the hardware driver holds it across its pauses and
    the resumes it makes). The file keeps the holder's pid while it is held.

    Raises
    ------
    StoreError
        Another process holds it: its pid is in the message.
    """
    path = lock_path(store_path)
    key = os.path.realpath(path)
    if fcntl is None or key in _SESSIONS:
        _SESSIONS[key] = _SESSIONS.get(key, 0) + 1
        try:
            yield path
        finally:
            _SESSIONS[key] -= 1
            if not _SESSIONS[key]:
                del _SESSIONS[key]
        return
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise StoreError(f"{path}: cannot open the session lock ({exc.strerror})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode("ascii", "replace").strip() or "unknown"
            raise StoreError(
                f"{store_path}: another campaign session (pid {holder}) is running on this store; "
                "wait for it to finish or stop it, then resume"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
        _SESSIONS[key] = 1
        try:
            yield path
        finally:
            del _SESSIONS[key]
            os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def store_session(location):
    """The session lock of a store location: :func:`session_lock` of a store file, or the
    location's own ``session()`` (a fleet store on PostgreSQL locks its robot in the
    database, :mod:`stiffbayes.fleet.locks`)."""
    if hasattr(location, "session") and hasattr(location, "open"):
        return location.session()
    return session_lock(location)

"""A throwaway PostgreSQL cluster on 127.0.0.1 for the fleet-store tests (and experiments).

:class:`PgCluster` runs Debian's PostgreSQL binaries (``/usr/lib/postgresql/<v>/bin``:
``initdb``, ``pg_ctl``; or ``$STIFFBAYES_PG_BINDIR``, or the ones on ``PATH``) in a
fresh temporary directory: a cluster with trust authentication for local (unix socket
in that directory) and 127.0.0.1 connections only, listening on a free port of
127.0.0.1. ``initdb`` refuses to run as root, so as root everything runs as the
unprivileged ``postgres`` user (``runuser -u postgres --``), which owns the directory.
Missing binaries are an error with the fix in its message, never a skip
(``.ci/run`` installs Debian's ``postgresql`` package on a clean machine).

Use it as a pytest fixture (``pg_cluster``, session scope, in ``tests/conftest.py`` style)
or as a context manager: ``with PgCluster() as pg: url = pg.create_database("x")``.
"""

from __future__ import annotations

import glob
import os
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

__all__ = ["PgCluster", "find_bindir"]


class PgClusterError(RuntimeError):
    """The throwaway cluster cannot be started (the message says what to install or fix)."""


def find_bindir() -> Path:
    """The folder of ``initdb`` and ``pg_ctl``: ``$STIFFBAYES_PG_BINDIR``, the newest
    ``/usr/lib/postgresql/*/bin``, or ``PATH``."""
    env = os.environ.get("STIFFBAYES_PG_BINDIR")
    cands = [Path(env)] if env else []
    cands += sorted((Path(p).parent for p in glob.glob("/usr/lib/postgresql/*/bin/initdb")),
                    key=lambda p: int(p.parent.name) if p.parent.name.isdigit() else 0, reverse=True)
    which = shutil.which("initdb")
    if which:
        cands.append(Path(which).parent)
    for c in cands:
        if (c / "initdb").is_file() and (c / "pg_ctl").is_file():
            return c
    raise PgClusterError("PostgreSQL server binaries (initdb, pg_ctl) not found in /usr/lib/postgresql/*/bin, "
                         "$STIFFBAYES_PG_BINDIR or PATH: install them (Debian: apt-get install -y postgresql) "
                         "to run the fleet-store tests")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PgCluster:
    """A temporary PostgreSQL cluster (module docstring); ``url(db)`` names a database in it."""

    def __init__(self, user: str = "postgres"):
        self.bindir = find_bindir()
        self.root = os.geteuid() == 0
        self.user = user
        self.dir = Path(tempfile.mkdtemp(prefix="stiffbayes-pg-"))
        self.port = None
        self._started = False

    def _run(self, *args, check=True, timeout=120):
        cmd = [str(a) for a in args]
        if self.root:
            cmd = ["runuser", "-u", self.user, "--", *cmd]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        if check and res.returncode != 0:
            raise PgClusterError(f"{' '.join(cmd)} failed ({res.returncode}): {(res.stderr or res.stdout)[-1500:]}")
        return res

    def start(self) -> "PgCluster":
        if self.root:
            if shutil.which("runuser") is None:
                raise PgClusterError("running as root, the cluster must run as an unprivileged user, but 'runuser' is missing")
            shutil.chown(self.dir, self.user, self.user)
        os.chmod(self.dir, 0o700)
        data = self.dir / "data"
        self._run(self.bindir / "initdb", "-D", data, "-U", "postgres", "-A", "trust", "-E", "UTF8", "--no-sync", "--locale=C")
        # trust on the unix socket of this folder and on 127.0.0.1 only
        hba = "local all all trust\nhost all all 127.0.0.1/32 trust\n"
        (data / "pg_hba.conf").write_text(hba)
        if self.root:
            shutil.chown(data / "pg_hba.conf", self.user, self.user)
        for _ in range(5):  # the port may be taken between choosing and binding it
            self.port = _free_port()
            opts = (f"-c listen_addresses=127.0.0.1 -c port={self.port} -c unix_socket_directories={self.dir} "
                    "-c max_connections=200 -c fsync=on -c log_min_messages=warning")
            res = self._run(self.bindir / "pg_ctl", "-D", data, "-l", self.dir / "server.log", "-o", opts, "-w", "-t", "60",
                            "start", check=False)
            if res.returncode == 0:
                self._started = True
                return self
        log = (self.dir / "server.log").read_text()[-1500:] if (self.dir / "server.log").exists() else ""
        raise PgClusterError(f"the throwaway PostgreSQL cluster did not start: {res.stderr[-800:]} {log}")

    def stop(self) -> None:
        if self._started:
            self._run(self.bindir / "pg_ctl", "-D", self.dir / "data", "-m", "immediate", "-w", "stop", check=False)
            self._started = False
        shutil.rmtree(self.dir, ignore_errors=True)

    def __enter__(self) -> "PgCluster":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def url(self, database: str = "postgres") -> str:
        """``postgresql://postgres@127.0.0.1:PORT/database`` (trust: no password)."""
        return f"postgresql://postgres@127.0.0.1:{self.port}/{database}"

    def create_database(self, name: str) -> str:
        """Create a fresh database (dropping one of that name) and return its URL."""
        import psycopg

        with psycopg.connect(self.url(), autocommit=True) as con:
            con.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
            con.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

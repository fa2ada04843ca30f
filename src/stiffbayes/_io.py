"""Atomic file output: nothing half-written, whatever fails.

Every file the package writes for a user (tables, sidecars, posteriors, figures,
reports) goes through :func:`atomic_write`: the content is written to a temporary
file in the destination folder, then renamed over the destination with
``os.replace``, so a reader sees either the old file or the complete new one. The
temporary file gets the usual permissions (0666 minus the umask), not mkstemp's 0600.
"""

from __future__ import annotations

import os
import tempfile
import tomllib
from pathlib import Path
from typing import Callable, Mapping

from stiffbayes.errors import ConfigurationError, StiffbayesError

__all__ = ["atomic_write", "atomic_write_many", "atomic_write_bytes", "atomic_write_text"]


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write_many(
    writers: Mapping[Path, Callable[[str], None]], *, error: type[StiffbayesError] = ConfigurationError
) -> None:
    """Write several files, then publish them all; on any failure none is replaced.

    Parameters
    ----------
    writers : mapping path -> write(tmp_path)
        Each callable writes the complete content to the temporary path it is given.
    error : StiffbayesError subclass
        Raised (one line, naming the path) when the folder is missing or a write fails.
    """
    tmps: dict[Path, str] = {}
    mode = _umask_mode()
    current = None
    try:
        for path, write in writers.items():
            current = path = Path(path)
            folder = path.parent if str(path.parent) else Path(".")
            if not folder.is_dir():
                raise error(f"{path}: cannot write (folder {folder} does not exist)")
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
            os.close(fd)
            tmps[path] = tmp
            os.chmod(tmp, mode)
            write(tmp)
        for path, tmp in list(tmps.items()):
            current = path
            os.replace(tmp, path)
            del tmps[path]
    except OSError as exc:
        raise error(f"{current}: cannot write ({exc.strerror or exc})") from None
    finally:
        for tmp in tmps.values():
            try:
                os.unlink(tmp)
            except OSError:
                pass


def atomic_write(path, write: Callable[[str], None], *, error: type[StiffbayesError] = ConfigurationError) -> Path:
    """Write one file through ``write(tmp_path)`` and publish it with ``os.replace``."""
    path = Path(path)
    atomic_write_many({path: write}, error=error)
    return path


def atomic_write_bytes(path, data: bytes, *, error: type[StiffbayesError] = ConfigurationError) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda tmp: Path(tmp).write_bytes(data), error=error)


def atomic_write_text(path, text: str, *, error: type[StiffbayesError] = ConfigurationError) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"), error=error)


def read_toml(path, what: str) -> tuple[Path, dict]:
    """Read a TOML file for a loader: (path, document), or a one-line ConfigurationError
    starting with the path (``<path>: <what> not found``, ``cannot read <what>``,
    ``malformed TOML``)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigurationError(f"{p}: {what} not found")
    try:
        return p, tomllib.loads(p.read_text())
    except OSError as exc:
        raise ConfigurationError(f"{p}: cannot read {what} ({exc.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigurationError(f"{p}: malformed TOML ({' '.join(str(exc).split())})") from None

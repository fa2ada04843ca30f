"""JAX's persistent compilation cache for stiffbayes, and the JAX settings the package needs.

Every ``stiffbayes`` command, notebook and test compiles the same few XLA executables
(the kinematics kernels, the numpyro potential, the NUTS step, the design scores).
JAX can keep them on disk; this module turns that on by default.

Where
    ``$STIFFBAYES_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/stiffbayes/jax``, else
    ``~/.cache/stiffbayes/jax``. ``STIFFBAYES_CACHE=0`` turns the cache off.
Keyed
    JAX's own key covers the computation, the compile options, the XLA flags, the
    jaxlib version and the platform. On the CPU, XLA compiles for the host's
    instruction set, which that key does not name, and stiffbayes's compiled kernel
    (``kinematics/_kinematics_cpu``) is called by name, so a changed kernel would not
    change the key either. Executables therefore live in a sub-folder named after the
    jax, jaxlib and stiffbayes versions, a fingerprint of the CPU (model and feature
    flags) and a hash of the kernel's shared object: a different machine, version or
    kernel never loads another's executable.
Failures
    An unwritable cache directory gives one warning line on stderr and the run goes on
    without the cache; a full disk (a failed write) the same, once.

:func:`configure` is called by each subpackage that computes with JAX before its first
``import jax`` use (so ``import stiffbayes`` itself stays light); it also enables
float64 (deflections of 1e-5 m on 1 m poses).
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import shutil
import sys
import threading
import warnings
from pathlib import Path

__all__ = ["configure", "cache_root", "cache_dir", "cache_enabled", "cache_info", "clear_cache"]

_lock = threading.RLock()  # re-entered: cache_dir() imports stiffbayes.kinematics, whose __init__ configures
_configured = False
_warned = False
#: compile time [s] above which an executable is written (JAX's default is 1 s; most of
#: ours compile in 0.05-1 s, and tracing them again is what a second run should not pay)
MIN_COMPILE_TIME_S = 0.0


def cache_enabled() -> bool:
    """False when ``STIFFBAYES_CACHE`` is ``0``/``false``/``no``/``off``."""
    return os.environ.get("STIFFBAYES_CACHE", "1").strip().lower() not in ("0", "false", "no", "off")


def cache_root() -> Path:
    """The cache's root folder (before the version/CPU sub-folder)."""
    env = os.environ.get("STIFFBAYES_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "stiffbayes" / "jax"


def _cpu_fingerprint() -> str:
    """Model name and feature flags of the first CPU (Linux), else what ``platform`` says."""
    text = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                key = line.split(":", 1)[0].strip()
                if key in ("model name", "flags", "Features", "CPU implementer", "CPU part", "vendor_id"):
                    text += line
                if not line.strip() and text:
                    break  # the first processor is enough
    except OSError:
        pass
    text += platform.machine() + platform.processor()
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _kernel_path() -> str | None:
    """The compiled kernel's file, found without importing ``stiffbayes.kinematics``
    (which imports jax: the console entry asks for this folder before jax is loaded)."""
    from importlib.machinery import EXTENSION_SUFFIXES

    folder = Path(__file__).resolve().parent / "kinematics"
    for suffix in EXTENSION_SUFFIXES:
        path = folder / f"_kinematics_cpu{suffix}"
        if path.is_file():
            return str(path)
    return None


def _kernel_hash() -> str:
    origin = _kernel_path()
    if origin is None:
        return "nokernel"
    h = hashlib.sha256()
    with open(origin, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:12]


def _versions() -> str:
    from importlib.metadata import PackageNotFoundError, version

    out = []
    for dist in ("jax", "jaxlib", "stiffbayes"):
        try:
            out.append(f"{dist}{version(dist)}")
        except PackageNotFoundError:
            out.append(f"{dist}-none")
    return "-".join(out)


@functools.cache
def _folder_name() -> str:
    # versions, CPU and kernel do not change within a process: read /proc/cpuinfo and hash
    # the kernel once, not at every new traced program (stiffbayes._traces asks per key)
    return f"{_versions()}-cpu{_cpu_fingerprint()}-k{_kernel_hash()}"


def cache_dir() -> Path:
    """The folder this process's executables go to: ``cache_root()/<versions>-cpu<fp>-k<hash>``."""
    return cache_root() / _folder_name()


def _warn_once(message: str) -> None:
    global _warned
    if not _warned:
        _warned = True
        print(f"stiffbayes: warning: {message}", file=sys.stderr)


def _writable(path: Path) -> str | None:
    """None if ``path`` can be created and written, else the reason."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".probe-{os.getpid()}"
        probe.write_bytes(b"0")
        probe.unlink()
    except OSError as exc:
        return exc.strerror or type(exc).__name__
    return None


def _showwarning_wrapper(original):
    def show(message, category, filename, lineno, file=None, line=None):
        text = str(message)
        if "persistent compilation cache" in text:
            reason = text.rsplit(": ", 1)[-1]
            _warn_once(f"the compilation cache could not be written or read ({reason}); going on without it")
            _disable()
            return
        original(message, category, filename, lineno, file, line)

    show._stiffbayes = True  # type: ignore[attr-defined]
    return show


def _disable() -> None:
    try:
        import jax

        jax.config.update("jax_enable_compilation_cache", False)
    except Exception:  # noqa: BLE001 - turning the cache off must never fail a run
        pass


def _atomic_entries() -> None:
    """Make JAX's cache write each entry atomically (a temporary file, then ``os.replace``).

    ``jax._src.lru_cache.LRUCache.put`` writes an entry with a plain ``write_bytes``:
    another process (the suite's subprocesses, a campaign's fake controller, Dask
    workers, a second terminal) can read it half-written, and a process killed while
    writing leaves it truncated for good; either way the next read deserialises a
    truncated executable, which crashed the interpreter (a segmentation fault in
    ``compilation_cache.get_executable_and_time`` in a full-suite run). JAX has no option
    for atomic writes, hence this wrapper of its private class (only where its own
    eviction lock is off, which is how this module configures it).
    """
    try:
        from jax._src import lru_cache
    except ImportError:  # pragma: no cover - a jax without the module: its own writes then
        return
    cls = lru_cache.LRUCache
    if getattr(cls.put, "_stiffbayes", False):
        return
    original = cls.put

    def put(self, key: str, value: bytes) -> None:
        if not key or self.eviction_enabled:
            return original(self, key, value)
        folder = Path(str(self.path))
        path = folder / f"{key}{lru_cache._CACHE_SUFFIX}"
        if path.exists():
            return None
        tmp = folder / f".{key}.{os.getpid()}.{threading.get_ident()}.tmp"
        try:
            tmp.write_bytes(value)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        return None

    put._stiffbayes = True
    cls.put = put


def configure() -> None:
    """Enable float64 and (unless ``STIFFBAYES_CACHE=0``) the persistent cache; idempotent."""
    global _configured
    if _configured:
        return
    with _lock:
        if _configured:
            return
        import jax

        jax.config.update("jax_enable_x64", True)
        if cache_enabled():
            path = cache_dir()
            reason = _writable(path)
            if reason is not None:
                _warn_once(f"compilation cache {path} is not writable ({reason}); going on without it")
            else:
                jax.config.update("jax_compilation_cache_dir", str(path))
                jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
                jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
                _atomic_entries()
                if not getattr(warnings.showwarning, "_stiffbayes", False):
                    warnings.showwarning = _showwarning_wrapper(warnings.showwarning)
        _configured = True


def cache_info() -> dict:
    """What the cache holds: root, this process's folder, entries and bytes (all folders)."""
    root = cache_root()
    folders = []
    total_n = total_b = 0
    if root.is_dir():
        for sub in sorted(p for p in root.iterdir() if p.is_dir()):
            files = [f for f in sub.rglob("*") if f.is_file()]
            n, b = len(files), sum(f.stat().st_size for f in files)
            folders.append({"folder": sub.name, "entries": n, "bytes": b})
            total_n += n
            total_b += b
    return {
        "enabled": cache_enabled(),
        "root": str(root),
        "current": cache_dir().name,
        "entries": total_n,
        "bytes": total_b,
        "folders": folders,
    }


def clear_cache() -> int:
    """Remove every cached executable under :func:`cache_root`; returns the bytes freed."""
    info = cache_info()
    root = Path(info["root"])
    if root.is_dir():
        for sub in root.iterdir():
            if sub.is_dir():
                shutil.rmtree(sub, ignore_errors=True)
            else:
                sub.unlink(missing_ok=True)
    return int(info["bytes"])

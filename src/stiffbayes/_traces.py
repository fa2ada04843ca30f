"""Traced programs kept on disk: a second run skips Python tracing as well as compilation.

JAX's persistent cache (:mod:`stiffbayes._cache`) keeps compiled executables, but every
process still *traces* each function again before it can look one up: for the NUTS
driver or the Laplace optimiser that is seconds of Python, more than the sampling
itself. :func:`traced` wraps a jittable function so that its trace is exported once
(``jax.export``: StableHLO, serialised) and later processes deserialise it instead of
tracing; the executable then comes from the compilation cache as usual.

Keyed so that nothing stale is ever loaded: the file name hashes the function's name and
static options, the structure, shapes and dtypes of its arguments, the versions of jax,
jaxlib, numpyro, optimistix, equinox and lineax, whether the compiled kinematics kernel
is on, and the bytes of every ``.py`` file of this package (a changed line of stiffbayes
is a different key). The traces live beside the executables, in ``_cache.cache_dir()``,
under ``traces/``; ``STIFFBAYES_CACHE=0`` keeps them in memory only. Every call goes
through the exported program, cache on or off, so results are bit-identical either way.

Why not :func:`jax.jit` alone: it keeps traces only in memory. Why our own wrapper and not a
library: JAX ships the serialisation (``jax.export``) but no on-disk trace cache.
"""

from __future__ import annotations

import hashlib
import os
import threading
from pathlib import Path
from typing import Callable

__all__ = ["mappings_used", "memo", "prefetch", "source_fingerprint", "traced", "write_prefetch"]

_lock = threading.Lock()
_memory: dict[str, object] = {}
_compiled: dict[str, object] = {}  # key -> the program compiled for its shapes (this process)
_pending: dict[str, threading.Event] = {}  # key -> set when the thread preparing it is done
_used: dict[str, str] = {}  # key -> file name of each program this process ran, in order (write_prefetch)
_fingerprint: str | None = None
_DISTS = ("jax", "jaxlib", "numpyro", "optimistix", "equinox", "lineax", "stiffbayes")


def source_fingerprint() -> str:
    """Hash of this package's Python sources, the traced libraries' versions and the kernel switch."""
    global _fingerprint
    if _fingerprint is None:
        from importlib.metadata import PackageNotFoundError, version

        h = hashlib.sha256()
        for dist in _DISTS:
            try:
                h.update(f"{dist}={version(dist)};".encode())
            except PackageNotFoundError:
                h.update(f"{dist}=none;".encode())
        h.update(f"native={os.environ.get('STIFFBAYES_NATIVE', '1')};".encode())
        root = Path(__file__).resolve().parent
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root)).encode())
            h.update(path.read_bytes())
        _fingerprint = h.hexdigest()
    return _fingerprint


def _key(name: str, static, treedef, avals) -> str:
    h = hashlib.sha256()
    h.update(source_fingerprint().encode())
    h.update(name.encode())
    h.update(repr(static).encode())
    h.update(str(treedef).encode())
    h.update(repr(avals).encode())
    return h.hexdigest()[:40]


def _folder() -> Path | None:
    from stiffbayes import _cache

    if not _cache.cache_enabled():
        return None
    return _cache.cache_dir() / "traces"


def _load(path: Path):
    import jax

    try:
        return jax.export.deserialize(bytearray(path.read_bytes()))
    except Exception:  # noqa: BLE001 - a damaged or foreign file is traced again, never trusted
        return None


def _write(path: Path, data: bytes) -> None:
    """``data`` to ``path`` atomically (:func:`stiffbayes._io.atomic_write_bytes`), its folder
    created; a failure (unwritable, full) is the cache's one warning, never an error."""
    from stiffbayes import _cache, _io
    from stiffbayes.errors import StiffbayesError

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        _io.atomic_write_bytes(path, data)
    except (OSError, StiffbayesError) as exc:
        reason = (exc.strerror or exc) if isinstance(exc, OSError) else exc
        _cache._warn_once(f"the compilation cache could not be written ({reason}); going on without it")


def _store(path: Path, exported) -> None:
    _write(path, exported.serialize())


def traced(name: str, fn: Callable, *, static=(), custom_calls: tuple[str, ...] = (), prepare: Callable | None = None) -> Callable:
    """``fn`` (jittable, arrays in, a tuple/list/dict of arrays out) with its trace cached.

    Parameters
    ----------
    name : a stable, unique name of the function (part of the key)
    fn : the function; its arguments are pytrees of arrays (equinox modules, NamedTuples);
        its result must be built of tuples, lists, dicts and arrays (what ``jax.export``
        serialises)
    static : the options ``fn`` closes over (hashable, part of the key)
    custom_calls : FFI targets the trace may contain (stiffbayes's own kernel), allowed
        through ``jax.export``'s safety check
    prepare : called before every call (e.g. registering those FFI targets, which tracing
        would otherwise have done: a program loaded from disk is not traced)
    """

    keys: set[str] = set()

    def call(*args):
        import jax
        import numpy as np

        if prepare is not None:
            prepare()
        leaves, treedef = jax.tree_util.tree_flatten(args)
        # device_put, not jnp.asarray: jnp.asarray of a NumPy array compiles (and loads from
        # the cache) a one-operation executable per shape and dtype, ~10 ms each in a fresh
        # process; device_put only copies. Same dtypes (x64 on), same values.
        leaves = [x if isinstance(x, jax.Array) else jax.device_put(np.asarray(x)) for x in leaves]
        avals = tuple((tuple(x.shape), str(x.dtype)) for x in leaves)
        key = _key(name, static, treedef, avals)
        exp = _memory.get(key)
        if exp is None:
            with _lock:
                exp = _memory.get(key)
                if exp is None:
                    folder = _folder()
                    path = None if folder is None else folder / f"{name}-{key}.exported"
                    if path is not None and path.is_file():
                        exp = _load(path)
                    if exp is None:
                        def flat(*xs):
                            return fn(*jax.tree_util.tree_unflatten(treedef, list(xs)))

                        checks = [jax.export.DisabledSafetyCheck.custom_call(t) for t in custom_calls]
                        exp = jax.export.export(jax.jit(flat), disabled_checks=checks)(
                            *[jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves])
                        if path is not None:
                            _store(path, exp)
                    _memory[key] = exp
        keys.add(key)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):  # inside a trace: the exported call itself
            return exp.call(*leaves)
        if key not in _used:
            with _lock:
                _used.setdefault(key, f"{name}-{key}.exported")
        return _executable(key, exp)(*leaves)

    call.__name__ = name
    call.__wrapped__ = fn
    call._cache_size = lambda: len(keys)  # distinct traced signatures (as jax.jit's _cache_size)
    return call


def _executable(key: str, exp):
    """The compiled program of ``exp`` for these argument shapes (one per key and process).

    Compiled ahead of time (``jax.jit(exp.call).lower(...).compile()``: the executable
    comes from the persistent cache when it is warm) so that a :func:`prefetch` thread
    can prepare it before the program is first called; a call that finds its program
    being prepared by that thread waits for it instead of loading it twice.
    """
    while key not in _compiled:
        mine = _claim(key)
        if mine is None:  # being compiled by another thread: wait, then look again (it may have failed)
            busy = _pending.get(key)
            if busy is not None:
                busy.wait()
            continue
        try:
            _compiled[key] = _compile(exp)
        finally:
            _release(key, mine)
    return _compiled[key]


def mappings_used() -> float | None:
    """Fraction of the kernel's limit on memory mappings this process holds (None off Linux).

    ``len(/proc/self/maps) / vm.max_map_count``: the quantity whose approach to 1 makes XLA
    fail mid-compile (see :func:`release_compiled`); reading it costs a few milliseconds.
    """
    try:
        with open("/proc/self/maps", "rb") as maps:
            held = sum(1 for _ in maps)
        with open("/proc/sys/vm/max_map_count") as limit:
            return held / int(limit.read())
    except (OSError, ValueError, ZeroDivisionError):
        return None


def release_compiled() -> int:
    """Drop this process's compiled programs (they load again from the cache when next called).

    Each XLA:CPU executable keeps its machine code in its own memory mappings; a process
    that compiles hundreds of programs (the test suite, a long notebook session) can reach
    the kernel's limit on mappings (``vm.max_map_count``, 65 530 by default), after which
    XLA aborts or crashes mid-compile. Returns how many were dropped; programs being
    loaded by a prefetch are kept.
    """
    with _lock:
        keys = [k for k in _compiled if k not in _pending]
        for k in keys:
            del _compiled[k]
    return len(keys)


def _claim(key: str) -> threading.Event | None:
    """The key's event if this thread is now to compile it; None if it is compiled or being compiled."""
    with _lock:
        if key in _compiled or key in _pending:
            return None
        busy = _pending[key] = threading.Event()
        return busy


def _release(key: str, busy: threading.Event) -> None:
    """The compile of ``key`` is over (done or failed): wake whoever waits for it."""
    with _lock:
        _pending.pop(key, None)
    busy.set()


def _compile(exp):
    import jax

    return jax.jit(exp.call).lower(*[jax.ShapeDtypeStruct(a.shape, a.dtype) for a in exp.in_avals]).compile()


# ------------------------------------------------------------------- prefetch
def _hint_path(command: tuple[str, ...]) -> Path | None:
    folder = _folder()
    if folder is None:
        return None
    h = hashlib.sha256("\0".join(command).encode()).hexdigest()[:24]
    return folder.parent / "prefetch" / f"{h}.json"


def write_prefetch(command: tuple[str, ...]) -> None:
    """Remember which programs this process ran, for the next run of ``command``.

    ``command``: the words that identify a command line (the console entry's
    :func:`stiffbayes.cli._prefetch_key`). Kept beside the traces (``prefetch/``); never
    a failure (an unwritable cache is the cache's one warning).
    """
    import json

    path = _hint_path(command)
    with _lock:
        used = list(_used.values())
    if path is not None and used:
        _write(path, json.dumps(used).encode())


def prefetch(command: tuple[str, ...], prepare: Callable | None = None) -> threading.Thread | None:
    """Prepare, in a thread, the programs the last run of ``command`` ran.

    Started by the console entry before the command's own imports: the thread imports
    jax, configures the cache, then deserialises each program the hint names (those
    that still exist: a changed source or version names other files) and compiles it
    from the persistent cache, while the main thread imports its modules and reads its
    files. Executables load in C++ without the GIL, so on a multi-core machine this takes
    them off the command's critical path. A missing or damaged hint prefetches nothing;
    any failure only means the program is loaded when it is first called, as without it.
    ``prepare``: called in the thread before the first program is compiled (the console
    entry registers the compiled kinematics kernel, which the programs may call).
    """
    import json

    def run():
        try:
            path = _hint_path(command)  # before importing jax: most commands without a hint need none
            if path is None or not path.is_file():
                return
            names = [n for n in json.loads(path.read_text()) if isinstance(n, str) and n.endswith(".exported")]
            from stiffbayes import _cache

            _cache.configure()
            if prepare is not None:
                prepare()
            folder = _folder()
            # the largest first: the slowest to load (a design's refinement, a fit's NUTS
            # driver); the small ones needed early the main thread loads itself if it gets
            # to them first (a program is never loaded twice: _pending)
            sizes = {}
            for fname in names:
                try:
                    sizes[fname] = (folder / Path(fname).name).stat().st_size
                except OSError:
                    pass
            for fname in sorted(sizes, key=sizes.get, reverse=True):
                key = fname[: -len(".exported")].rsplit("-", 1)[-1]
                busy = _claim(key)
                if busy is None:
                    continue
                try:
                    exp = _load(folder / Path(fname).name)
                    if exp is not None:
                        _compiled[key] = _compile(exp)
                        with _lock:
                            _memory.setdefault(key, exp)
                except Exception:  # noqa: BLE001 - the caller loads it itself
                    pass
                finally:
                    _release(key, busy)
        except Exception:  # noqa: BLE001 - a head start only
            return

    t = threading.Thread(target=run, name="stiffbayes-prefetch", daemon=True)
    t.start()
    return t


def _content_key(name: str, args) -> str:
    """Hash of a name, this package's sources and the content of ``args`` (pytrees: structure and leaf bytes)."""
    import jax
    import numpy as np

    leaves, treedef = jax.tree_util.tree_flatten(args)
    h = hashlib.sha256()
    h.update(source_fingerprint().encode())
    h.update(name.encode())
    h.update(str(treedef).encode())
    for leaf in leaves:
        a = np.asarray(leaf)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:40]


def memo(name: str, fn: Callable, *args):
    """``fn(*args)`` (a JSON value: numbers, lists, dicts, strings), kept on disk by content.

    For the few deterministic facts of a robot or rig that every command recomputes
    (the sampled reach of the default envelope, the joints a rig cannot excite): a
    warm process reads them instead of loading and running their programs. Keyed by
    :func:`_content_key` (this package's sources and every leaf of ``args``), so a
    changed robot, rig or line of stiffbayes computes them again; kept beside the
    traces (``memo/``), in memory only with ``STIFFBAYES_CACHE=0``; a damaged file is
    recomputed, an unwritable folder is the cache's one warning.
    """
    import json

    key = f"{name}-{_content_key(name, args)}"
    if key in _memory:
        return _memory[key]
    folder = _folder()
    path = None if folder is None else folder.parent / "memo" / f"{key}.json"
    value = None
    if path is not None and path.is_file():
        try:
            value = json.loads(path.read_text())
        except (OSError, ValueError):
            value = None
    if value is None:
        value = fn(*args)
        if path is not None:
            _write(path, json.dumps(value).encode())
    _memory[key] = value
    return value

"""Replicates of a study, in this process or fanned out through Dask distributed.

The long studies in ``experiments/`` (SBC, coverage, model-check calibration, model
comparison, the design benchmark) repeat one independent computation per replicate
index i = 0..n-1. :func:`map_replicates` runs ``fn(i)`` for every index

- in this process (``serial=True``),
- on a ``distributed.LocalCluster`` of ``workers`` processes on 127.0.0.1 (the default;
  one worker per CPU core the process may use), or
- on a running cluster (``scheduler="tcp://host:8786"``; start it with
  ``dask scheduler`` and ``dask worker tcp://host:8786 --nthreads 1`` on each machine,
  with stiffbayes installed there),

and returns the results as a list in the order of ``indices``, whatever order the
workers finished in. A replicate must take all of its randomness from its own index
(:func:`replicate_rng`, :func:`replicate_seed`, or the study's own rule such as
``seed + i``), never from a stream shared between replicates: then the results are the
same, bit for bit, for any number of workers, and a replicate whose worker died is
recomputed elsewhere to the same value.

Each worker process runs JAX with one intra-op thread (``XLA_FLAGS``) and one BLAS/OpenMP
thread: a replicate is small, and the parallelism is across replicates (one worker per
core). Float64 and the persistent compilation cache are switched on in each worker
before its first task (``stiffbayes._cache.configure``, what importing a stage does), so
the workers share this machine's compiled programs. The serial path runs under the same
thread settings when :func:`pin_threads` ran before JAX was imported (the studies call
it first thing): XLA:CPU may split a reduction across threads, and only the same thread
count guarantees the same bits.

Dask distributed is the optional extra ``studies`` (``pip install -e '.[studies]'``);
``--serial`` needs nothing beyond the package.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import sys
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from typing import Any

#: flags XLA:CPU reads at start-up: one intra-op thread, no Eigen thread pool
XLA_ONE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
#: Dask settings of the local workers: no statistical profiler, a slower memory monitor
WORKER_CONFIG = {"distributed.worker.profile.enabled": False, "distributed.worker.memory.monitor-interval": "1s"}
#: the BLAS / OpenMP libraries NumPy and SciPy may load
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
                "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


def worker_environment(base: dict[str, str] | None = None) -> dict[str, str]:
    """The environment variables of a replicate process: one XLA, BLAS and OpenMP thread.

    Flags already in ``base["XLA_FLAGS"]`` (default: this process's) are kept, ours
    appended unless the same flag is already set.
    """
    base = dict(os.environ if base is None else base)
    flags = base.get("XLA_FLAGS", "").split()
    for f in XLA_ONE_THREAD.split():
        name = f.split("=")[0]
        if not any(g.split("=")[0] == name for g in flags):
            flags.append(f)
    env = {"XLA_FLAGS": " ".join(flags)}
    for v in _THREAD_VARS:
        env[v] = base.get(v, "1")
    return env


def pin_threads() -> bool:
    """Give this process the workers' thread settings; call it before JAX is imported.

    Returns False (and changes nothing) when JAX is already imported: XLA has read its
    flags, and a serial run may then differ in the last bits from the workers' runs.
    """
    if "jax" in sys.modules or "jaxlib" in sys.modules:
        return False
    os.environ.update(worker_environment())
    return True


def replicate_rng(seed: int, index: int) -> np.random.Generator:
    """The NumPy generator of replicate ``index`` of a study seeded ``seed``.

    ``SeedSequence(seed, spawn_key=(index,))`` is the ``index``-th child of
    ``SeedSequence(seed).spawn``: independent streams, a function of (seed, index) alone.
    """
    import numpy as np

    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(int(index),)))


def replicate_seed(seed: int, index: int) -> int:
    """An integer seed (for a JAX PRNGKey or a fit's ``seed=``) of replicate ``index``: < 2**31."""
    import numpy as np

    return int(np.random.SeedSequence(seed, spawn_key=(int(index),)).generate_state(1)[0] >> 1)


def _setup_worker() -> str:
    """Run in a worker before a replicate: threads (if JAX is not loaded yet), float64, the cache."""
    if "jax" not in sys.modules:
        os.environ.update(worker_environment())
    from stiffbayes import _cache

    _cache.configure()
    import jax

    if not jax.config.jax_enable_x64:
        raise RuntimeError("float64 is off in a replicate worker")
    return os.environ.get("XLA_FLAGS", "")


def _warm_worker() -> None:
    """Import what every study's replicates use, while the parent is still preparing them."""
    _setup_worker()
    import stiffbayes.inference.fits  # noqa: F401 - JAX, numpyro, ArviZ: seconds of import


def _run_chunk(fn, chunk):
    """A worker's task: the replicates of one chunk of indices, in order."""
    _setup_worker()
    return [fn(i) for i in chunk]


def _chunks(idx: list, n_workers: int, per_worker: int) -> list[list]:
    """Contiguous chunks of ``idx``: ``per_worker`` per worker (fewer when there are fewer indices).

    One task per replicate costs a scheduler round trip each (milliseconds, far more on
    a loaded machine) against fits of tens of milliseconds; a few chunks per worker keep
    the overhead small and still balance the load.
    """
    m = max(1, min(len(idx), n_workers * per_worker))
    bounds = [round(j * len(idx) / m) for j in range(m + 1)]
    return [idx[a:b] for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


class _Shipped:
    """A callable that travels by value (cloudpickle), whatever module defined it.

    Dask pickles a task with plain pickle first, which names a function by its module;
    a worker cannot import a study module (a script's ``__main__``, a file loaded by
    path, this helper). Pickled, this object becomes ``cloudpickle.loads(bytes)`` with
    those modules' functions inside the bytes, so a worker needs only stiffbayes.
    """

    def __init__(self, fn):
        self.fn = fn

    def __call__(self, *args):
        return self.fn(*args)

    def __reduce__(self):
        import cloudpickle

        mods = {sys.modules[__name__]} | _study_modules(self.fn)
        fresh = [m for m in mods if m.__name__ not in cloudpickle.list_registry_pickle_by_value()]
        for m in fresh:
            cloudpickle.register_pickle_by_value(m)
        try:
            return (cloudpickle.loads, (cloudpickle.dumps(self.fn),))
        finally:
            for m in fresh:
                cloudpickle.unregister_pickle_by_value(m)


def _study_modules(fn) -> set:
    """The modules of ``fn`` (and of what a partial wraps) that a worker could not import.

    A module counts as importable when ``importlib.util.find_spec`` finds it under its own
    name at the same file (an installed package such as stiffbayes); ``__main__`` is left
    to cloudpickle, which ships it by value already.
    """
    import functools
    import importlib.util

    out, todo = set(), [fn]
    while todo:
        f = todo.pop()
        if isinstance(f, functools.partial):
            todo += [f.func, *f.args, *f.keywords.values()]
            continue
        mod = sys.modules.get(getattr(f, "__module__", None) or "")
        if mod is None or mod.__name__ == "__main__" or not getattr(mod, "__file__", None):
            continue
        try:
            spec = importlib.util.find_spec(mod.__name__)
        except (ImportError, ValueError):
            spec = None
        if spec is None or spec.origin != mod.__file__:
            out.add(mod)
    return out


def _available_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _client(scheduler: str | None, workers: int | None):
    """(client, cluster or None) for a scheduler address or a new LocalCluster."""
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:  # the optional extra
        raise RuntimeError("Dask distributed is not installed: pip install -e '.[studies]', or run with --serial") from exc
    if scheduler is not None:
        client = Client(scheduler, set_as_default=False)
        return client, None
    import dask

    n = workers or _available_cores()
    # the scheduler always serves HTTP (health, metrics; the dashboard when bokeh is there):
    # on the loopback interface at a free port, like the scheduler and workers themselves
    # A worker's statistical profiler samples the running task's stack every 10 ms under
    # the GIL; on a loaded machine those wake-ups cost the replicates dearly: off (the
    # nannies hand this configuration to their workers).
    with dask.config.set(WORKER_CONFIG):
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address="127.0.0.1:0", env=worker_environment(), silence_logs=40)
    return Client(cluster, set_as_default=False), cluster


def map_replicates(fn: Callable[[int], Any], indices: Iterable[int], *, scheduler: str | None = None,
                   workers: int | None = None, serial: bool = False, progress: str | None = None,
                   client=None, chunks_per_worker: int = 4) -> list:
    """``[fn(i) for i in indices]``, run serially or on Dask workers; results in index order.

    Parameters
    ----------
    fn : callable
        One replicate: ``fn(i)`` for an integer index; picklable (a module-level function
        or a ``functools.partial`` of one; cloudpickle also takes functions of a script's
        ``__main__``). Its result must be picklable (arrays, dicts, numbers).
    indices : iterable of int
        The replicate indices; the output follows their order.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:8786``); default a LocalCluster.
    workers : int, optional
        Worker processes of the LocalCluster (default: the usable CPU cores).
    serial : bool
        Run in this process, no Dask (nothing to install, the reference for bit-identity).
    progress : str, optional
        A label: print ``label: done/n`` to stderr every 10 % of the replicates.
    client : distributed.Client, optional
        An existing client (its cluster is left running); overrides scheduler/workers.
    chunks_per_worker : int
        The indices go out as this many contiguous chunks per worker (one task each):
        fewer round trips through the scheduler; the results do not depend on it.

    Returns
    -------
    list
        ``fn(i)`` for each i of ``indices``, in that order.
    """
    idx = [int(i) for i in indices]
    n = len(idx)
    step = max(1, n // 10)
    t0 = time.perf_counter()

    def report(done: int) -> None:
        if progress and (done // step != report.last // step or done == n):
            report.last = done
            print(f"  {progress}: {done}/{n} replicates, {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)

    report.last = 0
    if serial or n == 0:
        out = []
        for i in idx:
            out.append(fn(i))
            report(len(out))
        return out
    own = client is None
    if own:
        client, cluster = _client(scheduler, workers)
    try:
        from distributed import as_completed

        tag = uuid.uuid4().hex[:8]
        n_workers = max(1, len(client.scheduler_info().get("workers", {})))
        chunks = _chunks(idx, n_workers, chunks_per_worker)
        task = _Shipped(functools.partial(_run_chunk, fn))
        futures = client.map(task, chunks, key=[f"replicates-{tag}-{p}" for p in range(len(chunks))], pure=False)
        position = {f.key: p for p, f in enumerate(futures)}
        parts: list = [None] * len(chunks)
        done = 0
        for fut in as_completed(futures, loop=client.loop):
            parts[position[fut.key]] = fut.result()  # raises the replicate's own exception
            done += len(parts[position[fut.key]])
            report(done)
        return [r for part in parts for r in part]
    finally:
        if own:
            client.close()
            if cluster is not None:
                cluster.close()


@contextlib.contextmanager
def session(opts: dict | None = None):
    """One cluster for a whole study: ``with session(opts) as rep: map_replicates(fn, idx, **rep)``.

    ``opts`` as :func:`options` gives (``None``: serial). A LocalCluster starts once
    (its workers import JAX and load the compiled programs once) and closes at the end.
    """
    opts = dict(opts or {"serial": True})
    if opts.get("serial"):
        yield {"serial": True}
        return
    client, cluster = _client(opts.get("scheduler"), opts.get("workers"))
    try:
        # the workers import while this process sets the study up (not waited for)
        warm = [client.submit(_Shipped(_warm_worker), workers=[w], pure=False, key=f"warm-{uuid.uuid4().hex[:8]}")
                for w in client.scheduler_info().get("workers", {})]
        yield {"client": client}
        del warm
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``--workers / --scheduler / --serial`` options of a study's command line."""
    g = parser.add_argument_group("replicates (Dask distributed; experiments/_replicates.py)")
    g.add_argument("--workers", type=int, default=None, help="worker processes of the local cluster (default: one per core)")
    g.add_argument("--scheduler", default=None, help="address of a running Dask scheduler, e.g. tcp://host:8786")
    g.add_argument("--serial", action="store_true", help="run the replicates in this process, without Dask")


def options(args: argparse.Namespace) -> dict:
    """The keyword arguments of :func:`map_replicates` from :func:`add_arguments`'s options."""
    return {"scheduler": args.scheduler, "workers": args.workers, "serial": bool(args.serial)}


def describe(opts: dict) -> str:
    """How the replicates ran, for a study's JSON: serial, local:N or the scheduler address."""
    if opts.get("serial"):
        return "serial"
    if opts.get("scheduler"):
        return str(opts["scheduler"])
    return f"local:{opts.get('workers') or _available_cores()}"


def digest(results: Sequence) -> str:
    """SHA-256 of the replicates' numbers (arrays in order): equal digests = bit-identical results."""
    import hashlib

    import numpy as np

    h = hashlib.sha256()

    def feed(v):
        if isinstance(v, dict):
            for k in sorted(v):
                h.update(str(k).encode())
                feed(v[k])
        elif isinstance(v, (list, tuple)):
            for x in v:
                feed(x)
        elif isinstance(v, (np.ndarray, np.generic, float, int, bool)):
            a = np.asarray(v)
            h.update(str(a.dtype).encode() + str(a.shape).encode())
            h.update(np.ascontiguousarray(a).tobytes())
        else:
            h.update(repr(v).encode())

    feed(list(results))
    return h.hexdigest()

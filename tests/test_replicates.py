"""experiments/_replicates.py: a study's replicates give the same bits serially and on Dask workers.

A tiny SBC (experiments/sbc.py, twelve exact conjugate fits drawing 1000 posterior
samples each with JAX, loaded from its file the
way tests/test_sbc_small.py does, so the workers cannot import it by name and receive it
by value) runs in this process and on a 2-worker LocalCluster (worker processes on
127.0.0.1, nothing outside): the ranks and the digest of every replicate's numbers are
bit-identical (a worker's cost is its start: importing JAX and the package), and the
results come back in index order even when the workers finish out of order. The workers
run with one XLA thread and float64 on.
"""

from __future__ import annotations

import functools
import importlib.util
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")

_EXP = Path(__file__).resolve().parents[1] / "experiments"
if str(_EXP) not in sys.path:
    sys.path.insert(0, str(_EXP))
import _replicates as R  # noqa: E402

_spec = importlib.util.spec_from_file_location("sbc_for_replicates", _EXP / "sbc.py")
sbc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(sbc)


@pytest.fixture(scope="module")
def cluster():
    with R.session({"workers": 2}) as rep:
        assert len(rep["client"].scheduler_info()["workers"]) == 2
        yield rep


def _slow_square(i: int, n: int = 6):
    time.sleep(0.05 * (n - i))  # the last index finishes first
    return i * i, os.getpid()


def _worker_state(i: int):
    import jax

    return os.environ.get("XLA_FLAGS", ""), bool(jax.config.jax_enable_x64), os.getpid()


@pytest.mark.timeout(150)
def test_a_tiny_sbc_is_bit_identical_serially_and_on_two_workers(cluster):
    kw = dict(n=12, n_draws=19, bins=4, seed=2)
    serial = sbc.run_sbc("exact-linear", **kw)
    dask = sbc.run_sbc("exact-linear", replicates=cluster, **kw)
    assert serial["ranks"] == dask["ranks"]
    assert serial["replicates_sha256"] == dask["replicates_sha256"]
    assert {k: v["chi2"] for k, v in serial["parameters"].items()} == {k: v["chi2"] for k, v in dask["parameters"].items()}
    # the digest sees the numbers: another seed gives other ranks and another digest
    other = sbc.run_sbc("exact-linear", **dict(kw, seed=3))
    assert other["ranks"] != serial["ranks"] and other["replicates_sha256"] != serial["replicates_sha256"]


def test_results_come_back_in_index_order_from_both_workers(cluster):
    out = R.map_replicates(functools.partial(_slow_square, n=6), range(6), **cluster)
    assert [v for v, _ in out] == [i * i for i in range(6)]
    pids = {p for _, p in out}
    assert len(pids) == 2 and os.getpid() not in pids  # two worker processes did the work
    for per in (1, 2):  # contiguous chunks of indices per task: the same list whatever the chunking
        again = R.map_replicates(functools.partial(_slow_square, n=6), range(6), chunks_per_worker=per, **cluster)
        assert [v for v, _ in again] == [v for v, _ in out]
    assert R._chunks(list(range(10)), 2, 2) == [[0, 1], [2, 3, 4], [5, 6, 7], [8, 9]]
    assert R._chunks([4], 2, 4) == [[4]]
    assert R.map_replicates(_slow_square, [3, 0, 2], serial=True) == [(9, os.getpid()), (0, os.getpid()), (4, os.getpid())]


def test_workers_run_one_xla_thread_with_float64(cluster):
    flags, x64, pid = R.map_replicates(_worker_state, [0], **cluster)[0]
    assert "--xla_cpu_multi_thread_eigen=false" in flags and "intra_op_parallelism_threads=1" in flags
    assert x64 and pid != os.getpid()


def test_replicate_streams_are_the_seed_sequence_children():
    kids = np.random.SeedSequence(7).spawn(3)
    for i, kid in enumerate(kids):
        assert np.array_equal(R.replicate_rng(7, i).standard_normal(4), np.random.default_rng(kid).standard_normal(4))
    seeds = [R.replicate_seed(7, i) for i in range(50)]
    assert len(set(seeds)) == 50 and all(0 <= s < 2**31 for s in seeds)
    assert R.replicate_seed(7, 3) == R.replicate_seed(7, 3) != R.replicate_seed(8, 3)


def test_flags_already_set_are_kept():
    env = R.worker_environment({"XLA_FLAGS": "--xla_force_host_platform_device_count=4 intra_op_parallelism_threads=2"})
    assert env["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=4", "intra_op_parallelism_threads=2",
                                        "--xla_cpu_multi_thread_eigen=false"]
    assert env["OMP_NUM_THREADS"] == "1"

"""_traces: programs compiled once per process, and prefetched from the last run's hint."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stiffbayes import _traces
from stiffbayes.cli import _prefetch_key


@pytest.fixture
def fresh(monkeypatch, tmp_path):
    """A new process's view of _traces, with its own cache folder."""
    monkeypatch.setenv("STIFFBAYES_CACHE_DIR", str(tmp_path / "c"))
    monkeypatch.delenv("STIFFBAYES_CACHE", raising=False)

    def restart():
        for name in ("_memory", "_compiled", "_pending", "_used"):
            monkeypatch.setattr(_traces, name, {})

    restart()
    return restart


def _program():
    return _traces.traced("t-prefetch", lambda x, y: (2.0 * x + y, x.sum()))


def test_the_last_run_s_programs_are_prefetched_and_never_compiled_twice(fresh):
    f = _program()
    x, y = np.arange(4.0), np.ones(4)
    out = f(x, y)
    np.testing.assert_array_equal(np.asarray(out[0]), 2.0 * x + y)
    assert float(out[1]) == 6.0
    _traces.write_prefetch(("cmd", "--opt", "3"))
    hint = _traces._hint_path(("cmd", "--opt", "3"))
    names = json.loads(hint.read_text())
    assert len(names) == 1 and names[0].startswith("t-prefetch-") and names[0].endswith(".exported")
    key = names[0][: -len(".exported")].rsplit("-", 1)[1]

    fresh()  # the next run of the same command line
    t = _traces.prefetch(("cmd", "--opt", "3"))
    t.join(60)
    assert key in _traces._compiled and key in _traces._memory  # loaded by the thread
    before = _traces._compiled[key]
    out2 = _program()(x, y)
    assert _traces._compiled[key] is before  # the call used it, compiled nothing again
    np.testing.assert_array_equal(np.asarray(out2[0]), np.asarray(out[0]))

    fresh()  # another command line: no hint, nothing loaded ahead
    _traces.prefetch(("other",)).join(60)
    assert _traces._compiled == {}


def test_a_damaged_or_stale_hint_prefetches_nothing_and_the_call_still_works(fresh):
    f = _program()
    x, y = np.arange(3.0), np.zeros(3)
    f(x, y)
    _traces.write_prefetch(("cmd",))
    hint = _traces._hint_path(("cmd",))
    for text in ("{not json", json.dumps(["t-prefetch-0000.exported", 7])):  # damaged; names a missing file
        hint.write_text(text)
        fresh()
        _traces.prefetch(("cmd",)).join(60)
        assert _traces._compiled == {}
        np.testing.assert_array_equal(np.asarray(_program()(x, y)[0]), 2.0 * x)


def test_nothing_is_written_with_the_cache_off(fresh, monkeypatch):
    monkeypatch.setenv("STIFFBAYES_CACHE", "0")
    _program()(np.arange(2.0), np.ones(2))
    _traces.write_prefetch(("cmd",))
    assert _traces._hint_path(("cmd",)) is None


def test_the_prefetch_key_leaves_out_file_arguments(tmp_path):
    table = tmp_path / "data"
    table.write_text("")
    assert _prefetch_key(["fit", "data.csv", "--method", "nuts", "--out", "out/post.nc", "--no-progress"]) == \
        ("fit", "--method", "nuts", "--out", "--no-progress")
    assert _prefetch_key(["design", str(table), "--n-candidates", "1024"]) == ("design", "--n-candidates", "1024")


def test_released_programs_load_again_and_free_their_mappings():
    """release_compiled drops the process's executables (their memory mappings go with
    them) and the next call compiles or loads the program again, with the same result."""
    import gc

    import jax
    import numpy as np

    from stiffbayes import _traces
    from stiffbayes.kinematics.robots import load_robot
    from stiffbayes.design.criteria import design_matrices
    from stiffbayes.mechanics.loads import HangingMass
    from stiffbayes.mechanics.sensors import PointTracker

    def maps():
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)

    with open("/proc/sys/vm/max_map_count") as f:
        limit = int(f.read())
    robot = load_robot("ur5")
    args = (robot, {"t": PointTracker((0.1, 0.0, 0.0), 1e-5)}, np.zeros((3, 6)) + 0.3, [HangingMass(2.0, (0.2, 0.0, 0.0))])
    first = design_matrices(*args)
    before = maps()
    assert abs(_traces.mappings_used() - before / limit) < 200 / limit  # the conftest's trigger
    assert _traces.release_compiled() >= 1 and not _traces._compiled
    jax.clear_caches()
    gc.collect()
    assert maps() < before
    np.testing.assert_array_equal(design_matrices(*args), first)

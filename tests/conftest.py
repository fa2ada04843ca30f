"""Suite-wide fixtures.

Each XLA:CPU executable keeps its machine code in memory mappings of its own. The whole
suite in one process compiles well over a thousand programs, and a module such as
``test_design_nuisance.py`` alone leaves ~6 000 mappings; past the kernel's limit
(``vm.max_map_count``, 65 530 by default, not ours to raise on a CI machine) XLA aborts or
segfaults in the middle of a compile (seen at ~80 % of a fresh-clone run). After a test
module that leaves the process holding more than ``RELEASE_AT`` of that limit, the compiled
programs are dropped (``stiffbayes._traces.release_compiled``, ``jax.clear_caches``); the
next module loads what it needs from the persistent cache. Not after every module: each
release makes the next modules retrace and reload what they share (the suite took 1 489 s
on CI releasing after every module, 963 s before), and one module adds at most ~6 500
mappings (``test_design_nuisance.py``), so a third of the limit leaves room for several.
Where the count cannot be read (not Linux) every module releases.

Campaign tests whose fake instruments are threads of this process (a sensor's 0.5 s
time-out) fail when the machine is loaded by other jobs, whichever release is used: seen
with a release per module too, while a study ran beside the suite (its ``nice`` counted
for nothing across sessions: the kernel's autogroup scheduling shares the CPUs between
sessions first).
"""

from __future__ import annotations

import gc

import pytest

RELEASE_AT = 1 / 3  # fraction of vm.max_map_count held after a module that triggers a release


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    yield
    import sys

    if "jax" not in sys.modules:  # a module that never computed: nothing to drop
        return
    import jax

    from stiffbayes import _traces

    used = _traces.mappings_used()
    if used is not None and used < RELEASE_AT:
        return
    _traces.release_compiled()
    jax.clear_caches()
    gc.collect()

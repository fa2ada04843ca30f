"""Suite-wide fixtures.

Each XLA:CPU executable keeps its machine code in memory mappings of its own. The whole
suite in one process compiles well over a thousand programs, and a module such as
``test_design_nuisance.py`` alone leaves ~6 000 mappings; past the kernel's limit
(``vm.max_map_count``, 65 530 by default, not ours to raise on a CI machine) XLA aborts or
segfaults in the middle of a compile (seen at ~80 % of a fresh-clone run). After every
test module the compiled programs are dropped (``stiffbayes._traces.release_compiled``,
``jax.clear_caches``); the next module loads what it needs from the persistent cache.

Tried and dropped: releasing only when the process holds more than a third of the limit
(``stiffbayes._traces.mappings_used``). The suite ran ~5 min faster (1 033 s against
~1 360 s in a fresh clone), but three campaign tests whose fake instruments are threads
of this process then missed a sensor's 0.5 s time-out (``test_a_killed_campaign_resumes``
and two others, in two runs, also with ``gc.freeze`` after every module, so not the
collector's pauses alone). Until that is understood, every module releases.
"""

from __future__ import annotations

import gc

import pytest


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    yield
    import sys

    if "jax" not in sys.modules:  # a module that never computed: nothing to drop
        return
    import jax

    from stiffbayes import _traces

    _traces.release_compiled()
    jax.clear_caches()
    gc.collect()

"""Which experiment to run next (pipeline stage 5).

``criteria`` (A, D, worst, task, EIG: one signature), ``proposals`` (candidates,
next_experiment, offline designs), ``protocols`` (random and thesis designs).
"""

from stiffbayes import _cache

_cache.configure()  # float64 and the compilation cache before anything computes

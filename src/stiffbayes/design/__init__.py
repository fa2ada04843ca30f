"""Which experiment to run next (pipeline stage 5).

``criteria`` (A, D, worst, worst_rel, task, EIG: one signature), ``proposals`` (candidates,
next_experiment, offline designs, the plan strategy's proposal), ``optimal`` (the optimal
approximate design: the fewest experiments that meet the stopping rule, with a duality
gap), ``protocols`` (random and thesis designs).
"""

from stiffbayes import _cache

_cache.configure()  # float64 and the compilation cache before anything computes

"""What a load does to the arm and what an instrument sees (pipeline stage 2).

``loads`` (hanging masses, pulls, their wrench at the TCP), ``elastostatics`` (the VJM:
joint torques, linear and exact deflection, Cartesian compliance), ``sensors`` (the
instruments' readings, linearisations and the design matrix H of value = H x).
"""

from stiffbayes import _cache

_cache.configure()  # float64 and the compilation cache before anything computes

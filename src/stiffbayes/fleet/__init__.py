"""Fleets of robots of one model: the population model, wear flags, the fleet report, the fleet store.

Stage ``fleet``: may import ``campaign`` and every stage below it (``tests/test_layout.py``).
Modules: :mod:`~stiffbayes.fleet.population` (log k_{r,j} ~ N(μ_j, τ_j²) over the
robots of one model, the predictive prior of a new robot), :mod:`~stiffbayes.fleet.wear`
(a joint's latest stiffness against its own history and the population),
:mod:`~stiffbayes.fleet.simulate` (a simulated fleet), :mod:`~stiffbayes.fleet.report`
(the fleet report); the fleet store on PostgreSQL: :mod:`~stiffbayes.fleet.store_pg`
(campaigns of many robots in one database, :class:`~stiffbayes.fleet.store_pg.FleetStore`
to read them), :mod:`~stiffbayes.fleet.pg` (its tables and connections),
:mod:`~stiffbayes.fleet.locks` (the per-robot session lock),
:mod:`~stiffbayes.fleet.import_sqlite` (SQLite stores brought in).
"""

from stiffbayes import _cache

_cache.configure()

"""From measurements to a posterior of the joint stiffness (pipeline stage 4).

``priors``, ``model`` (the numpyro model), the fits (NUTS, emcee, Laplace, exact linear),
``posterior`` (:class:`Posterior` over ArviZ InferenceData), ``classical`` (the thesis's
least-squares methods).
"""

from stiffbayes import _cache

_cache.configure()  # float64 and the compilation cache before anything computes

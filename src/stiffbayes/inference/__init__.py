"""From measurements to a posterior of the joint stiffness (pipeline stage 4).

``priors``, ``model`` (the numpyro model), ``fits`` (the entry point) and its methods
``mcmc`` (NUTS, emcee), ``laplace``, ``exact_linear`` on the shared ``potential``, ``idata``
(the InferenceData of the draws), ``posterior`` (:class:`Posterior` over ArviZ
InferenceData), ``classical`` (the thesis's least-squares methods).
"""

from stiffbayes import _cache

_cache.configure()  # float64 and the compilation cache before anything computes

"""The draws of the model's nuisance parameters that a campaign's design marginalises (issue 12 part 4).

The design (:func:`stiffbayes.design.proposals.next_experiment`) takes, besides the log-k
draws, the draws of what the campaign's model also estimates: the fixture geometry δg
(nuisance term ``fixture``) and the hd curve's shape (model ``hd``). They come from the
loop's Laplace state (:class:`stiffbayes.inference.laplace.LaplaceState`), rows aligned
with its log-k draws; before the first experiment, from their priors, as the log-k
draws come from theirs (``_Fitter.prior_draws``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["fixture_draws", "hd_draws"]


def fixture_draws(state, rig, settings, step: int) -> np.ndarray | None:
    """δg draws (S, p) [m, rad] of a model with the ``fixture`` term, else None.

    Of the state (δg = sd · z, the fit's standardised site); before the first experiment,
    of the prior N(0, tolerance²) (:func:`stiffbayes.inference.models.fixture_sd`).
    """
    if "fixture" not in settings.nuisance:
        return None
    if state is None:
        from stiffbayes.inference.models import fixture_sd

        sd = fixture_sd(dict(rig.sensors))
        rng = np.random.default_rng(np.random.SeedSequence([settings.seed, step, 0xF1C]))
        return rng.standard_normal((settings.laplace_draws, sd.size)) * sd[None, :]
    z, extra = state.draws.get("fixture"), state.design.extra or {}
    return None if z is None or "fixture_sd" not in extra else np.asarray(z) * np.asarray(extra["fixture_sd"])[None, :]


def hd_draws(state, rig, settings, step: int) -> np.ndarray | None:
    """Draws (S, 4, n) of the hd curve (sites :data:`stiffbayes.inference.models.HD_SITES`) of model ``hd``, else None.

    Of the state; before the first experiment, of the catalogue priors
    (:func:`stiffbayes.inference.models.hd_prior_draws`).
    """
    from stiffbayes.inference.models import HD_SITES, hd_prior_draws

    if settings.model != "hd":
        return None
    if state is None:
        rng = np.random.default_rng(np.random.SeedSequence([settings.seed, step, 0x4D]))
        return hd_prior_draws(rig.robot, settings.laplace_draws, rng)
    return np.stack([np.asarray(state.draws[k]) for k in HD_SITES], axis=1)

r"""What a campaign measures itself by: the stopping quantity and the result it returns.

Stopping rule
-------------
With the equal-tailed credible interval [k_lo, k_hi] at probability p (0.95) and the
median k_med of each joint's stiffness, the relative half-width is

.. math:: h_j = \frac{k_{hi,j} - k_{lo,j}}{2\,k_{med,j}}

(:meth:`stiffbayes.inference.posterior.Posterior.summary`); the campaign stops when
h_j ≤ ``target`` (default 0.10, i.e. "within ±10 % of its median") for every joint the
rig can excite (:func:`stiffbayes.design.proposals.unexcitable_joints` names the others: they
keep their prior, are reported, and never block the rule), or after
``max_experiments`` measured experiments. The rule is checked on the Laplace
approximation after every experiment and confirmed on the final fit; if the final
fit misses it and the budget allows, the loop goes on.

:func:`relative_halfwidths` computes h from log-k draws, :func:`target_reached` the rule;
:class:`CampaignResult` is what :func:`stiffbayes.campaign.loop.run_campaign` and
:func:`~stiffbayes.campaign.loop.resume_campaign` return (the final posterior and the
history of h).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

__all__ = ["relative_halfwidths", "target_reached", "CampaignResult"]


def relative_halfwidths(log_k_draws, prob: float = 0.95) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    r"""(h, median, lo, hi) per joint from log-k draws: h = (k_hi − k_lo) / (2 k_med).

    The equal-tailed interval at ``prob`` of k = exp(θ), as
    :meth:`stiffbayes.inference.posterior.Posterior.summary` computes it.
    """
    k = np.exp(np.asarray(log_k_draws, dtype=np.float64))
    lo, med, hi = np.quantile(k, [(1 - prob) / 2, 0.5, (1 + prob) / 2], axis=0)
    return (hi - lo) / (2 * med), med, lo, hi


def target_reached(halfwidths, identifiable, target: float) -> bool:
    """Every identifiable joint's relative half-width ≤ target."""
    h = np.asarray(halfwidths)
    idx = np.asarray(identifiable, dtype=int)
    return bool(idx.size == 0 or np.all(h[idx] <= target))


# ==================================================================== results
@dataclasses.dataclass(frozen=True, eq=False)
class CampaignResult:
    """What a campaign returns (immutable).

    Attributes
    ----------
    posterior : stiffbayes.inference.posterior.Posterior, the final fit
    n_experiments : number of measured experiments
    history_n : (T,) measured experiments at each update
    history : (T, n) relative half-widths of every joint at each update
    stopped_reason : "target" (rule met), "max_experiments" (budget spent)
    reached_target : whether the final posterior meets the rule
    identifiable : joints (0-based) the rule applies to
    unexcitable : joints the rig cannot excite (reported, prior only)
    store_path : the campaign store
    strategy, criterion, target : as run
    n_refused : experiments the safety layer refused
    wall_s : wall time of this call [s]
    """

    posterior: object
    n_experiments: int
    history_n: np.ndarray
    history: np.ndarray
    stopped_reason: str
    reached_target: bool
    identifiable: tuple
    unexcitable: tuple
    store_path: Path
    strategy: str
    criterion: str
    target: float
    n_refused: int = 0
    wall_s: float = 0.0

    def __post_init__(self):
        for name in ("history_n", "history"):
            a = np.array(getattr(self, name))
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    def summary(self, prob: float = 0.95):
        """The final posterior's per-joint summary (a DataFrame)."""
        return self.posterior.summary(prob, warn=False)

    def experiments_to_target(self) -> int | None:
        """The first experiment count at which the rule held (None if never)."""
        idx = np.asarray(self.identifiable, dtype=int)
        for n_e, h in zip(self.history_n, self.history):
            if idx.size == 0 or np.all(h[idx] <= self.target):
                return int(n_e)
        return None

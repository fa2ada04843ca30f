r"""Wear: each joint's latest stiffness against its own history and against the population.

For robot r and joint j, with the Gaussian summaries (m, v) of log k_j from the robot's
first campaign (its baseline, the robot as delivered) and its latest one (independent
campaigns), the relative drop d = 1 − k_latest / k_first has

.. math:: P(d > f) = P\bigl(\log k_{first} - \log k_{latest} > -\log(1 - f)\bigr)
          = \Phi\!\left(\frac{m_{first} - m_{latest} + \log(1 - f)}{\sqrt{v_{first} + v_{latest}}}\right)

and the joint is **flagged** when P(d > f) > ``prob`` (default f = 0.05, prob = 0.95),
both campaigns having informed the joint (posterior sd below half the prior sd).

What the rule can see: the difference of two campaigns has sd sqrt(v_first + v_latest).
A loss ℓ is flagged reliably (in ≈ 95 % of the cases) when −log(1 − ℓ) + log(1 − f) ≳
3.3 sd, and an unchanged joint stays unflagged (false-flag rate ≲ 0.1 %) when
−log(1 − f) ≳ 1.4 sd: with f = 5 % and ℓ = 15 %, sd ≲ 0.034, i.e. each campaign
measuring the joint to about ±5 % (95 % half-width). Campaigns stopped at ±10 % leave
sd ≈ 0.07 on their worst joint: a 15 % loss there is flagged about half the time.
(:mod:`experiments.fleet_benchmark` measures it.)

Against the population (:class:`~stiffbayes.fleet.population.PopulationPosterior`):
the latest log k's standard score under the predictive of a new robot,
z = (m_latest − E)/sqrt(sd_pred² + v_latest), and its percentile Φ(z). A low percentile
alone is no flag (robots of one model differ by τ); it says where the robot sits.
"""

from __future__ import annotations

import math

import numpy as np

from stiffbayes.errors import ConfigurationError

__all__ = ["wear_table", "DEFAULT_DROP", "DEFAULT_PROB"]

#: the relative stiffness drop a flag is about (default)
DEFAULT_DROP = 0.05
#: the posterior probability above which a drop is flagged
DEFAULT_PROB = 0.95


def _phi(x):
    from scipy.special import ndtr

    return ndtr(x)


def wear_table(records, population=None, *, drop: float = DEFAULT_DROP, prob: float = DEFAULT_PROB):
    """One row per (robot, joint): latest stiffness, its history, the drop, the flag.

    Parameters
    ----------
    records : :class:`~stiffbayes.fleet.population.RobotRecord` s (any number per robot, any order)
    population : :class:`~stiffbayes.fleet.population.PopulationPosterior` or None
    drop : f, the relative drop a flag is about, in (0, 1)
    prob : the posterior probability threshold, in (0.5, 1)

    Returns
    -------
    pandas.DataFrame with columns robot_id, model, joint (1-based), n_campaigns,
    first_time, latest_time [years], k_first, k_latest [Nm/rad] (posterior medians,
    exp of the mean of log k), k_latest_low, k_latest_high (95 %), drop_median
    (1 − k_latest/k_first), p_drop (P(d > f)), flagged, pop_z, pop_percentile (NaN
    without a population).
    """
    import pandas as pd

    if not (isinstance(drop, (int, float)) and 0 < drop < 1):
        raise ConfigurationError(f"argument 'drop': must be a fraction in (0, 1), got {drop!r}")
    if not (isinstance(prob, (int, float)) and 0.5 < prob < 1):
        raise ConfigurationError(f"argument 'prob': must be in (0.5, 1), got {prob!r}")
    by: dict[str, list] = {}
    for r in records:
        by.setdefault(r.robot_id, []).append(r)
    pm = ps = None
    if population is not None:
        pm, ps = population.predictive()
    rows = []
    thr = math.log1p(-float(drop))
    for rid in sorted(by):
        hist = sorted(by[rid], key=lambda r: r.time)
        first, last = hist[0], hist[-1]
        m0, m1 = first.log_k_mean, last.log_k_mean
        v0, v1 = np.diag(first.log_k_cov), np.diag(last.log_k_cov)
        informed = first.identified() & last.identified()
        sd = np.sqrt(v0 + v1)
        p_drop = _phi((m0 - m1 + thr) / sd) if len(hist) > 1 else np.zeros_like(m0)
        flagged = (p_drop > prob) & informed & (len(hist) > 1)
        if pm is not None and pm.shape == m1.shape:
            z = (m1 - pm) / np.sqrt(ps**2 + v1)
            pct = _phi(z)
        else:
            z = pct = np.full_like(m1, np.nan)
        s1 = np.sqrt(v1)
        for j in range(m1.size):
            rows.append({
                "robot_id": rid, "model": last.model, "joint": j + 1, "n_campaigns": len(hist), "first_time": first.time,
                "latest_time": last.time, "k_first": float(np.exp(m0[j])), "k_latest": float(np.exp(m1[j])),
                "k_latest_low": float(np.exp(m1[j] - 1.959964 * s1[j])), "k_latest_high": float(np.exp(m1[j] + 1.959964 * s1[j])),
                "drop_median": float(-math.expm1(m1[j] - m0[j])) if len(hist) > 1 else 0.0, "p_drop": float(p_drop[j]),
                "flagged": bool(flagged[j]), "informed": bool(informed[j]), "pop_z": float(z[j]), "pop_percentile": float(pct[j]),
            })
    cols = ["robot_id", "model", "joint", "n_campaigns", "first_time", "latest_time", "k_first", "k_latest", "k_latest_low",
            "k_latest_high", "drop_median", "p_drop", "flagged", "informed", "pop_z", "pop_percentile"]
    df = pd.DataFrame(rows, columns=cols)
    df.attrs.update({"drop": float(drop), "prob": float(prob)})
    return df

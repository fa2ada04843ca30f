r"""Experiment design: which pose and which load to measure next (DESIGN §9).

Candidates are joint configurations drawn uniformly inside the joint limits and kept
only if they pass the safety envelope (:func:`stiffbayes.hardware.safety.pose_ok`), crossed
with the rig's load cases. Each (pose, load) pair is scored by a *criterion*; every
criterion has the same positional signature

.. code-block:: python

    criterion(draws, robot, sensors, q, loads, **context) -> scores   # (C, L), higher = better

with ``draws`` (S, n) posterior draws of θ = log k, ``q`` (C, n) candidate poses and
``loads`` a list of L load cases; keyword ``context`` (``cov``, ``task``, ...) has
defaults (bind it with :func:`functools.partial` or :func:`get_criterion`).

The criteria, their linear model and their batched evaluation are in
:mod:`stiffbayes.design.criteria` (re-exported here).

:func:`refine` polishes the best few candidates by gradient ascent through the
kinematics (Adam on central differences; q = lo + (hi − lo)·sigmoid(u) keeps every
iterate inside the joint limits), re-checks them with ``pose_ok`` and discards any
refined pose that leaves the envelope. :func:`next_experiment` returns a
:class:`Proposal`; :func:`offline_design` is the classical batch D-optimal design
(greedy + exchange, at the prior mean); :func:`unexcitable_joints` names the joints
the rig cannot excite at all (reported, never silently ignored).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from stiffbayes.design import criteria as _criteria
from stiffbayes.design.criteria import (  # noqa: F401  (re-exported through __all__)
    _LINEAR_KINDS,
    CRITERIA,
    EIG_INNER,
    EIG_OUTER,
    _candidates,
    _context,
    _draws,
    _linear,
    _load_arrays,
    _sensor_tuple,
    _task_matrix,
    _whitened_design,
    criterion_a,
    criterion_d,
    criterion_eig,
    criterion_task,
    criterion_worst,
    criterion_worst_rel,
    design_matrices,
    get_criterion,
    linear_gaussian_eig,
    nested_mc_eig,
    joint_covariance,
    posterior_covariance,
    variance_reduction,
)
from stiffbayes.mechanics.sensor_geometry import geometry_size
from stiffbayes.errors import ConfigurationError, SafetyError
from stiffbayes.hardware.safety import describe_reasons, pose_ok
from stiffbayes.design.refine import _REFINABLE, _load_refinement, refine, refine_candidates

__all__ = [
    # the criteria (stiffbayes.design.criteria), re-exported
    *(n for n in _criteria.__all__ if n not in ("EIG_OUTER", "EIG_INNER")),
    "Proposal",
    "OfflineDesign",
    "candidate_poses",
    "refine",
    "refine_candidates",
    "next_experiment",
    "offline_design",
    "unexcitable_joints",
]


# ================================================================ candidates
def _bucket(n: int) -> int:
    return max(1024, 1 << (int(n) - 1).bit_length())


def candidate_poses(robot, envelope, n: int, *, seed: int = 0, max_tries: int | None = None) -> np.ndarray:
    """``n`` joint configurations drawn uniformly inside the limits that pass the envelope.

    Draws fixed-size batches (so that :func:`stiffbayes.hardware.safety.pose_ok` compiles
    once), keeps the poses ``pose_ok`` accepts, and tops up until ``n`` have passed.

    Parameters
    ----------
    robot : Robot
    envelope : stiffbayes.hardware.envelope.Envelope
    n : number of candidates wanted (>= 1)
    seed : seed of the NumPy generator
    max_tries : give up after this many drawn poses (default max(100 n, 10^5))

    Returns
    -------
    (n, n_joints) array [rad], every row accepted by ``pose_ok``.

    Raises
    ------
    SafetyError
        Fewer than ``n`` poses passed within ``max_tries``; the message gives the
        acceptance rate and the checks that refused most.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ConfigurationError(f"argument 'n': number of candidates must be a positive integer, got {n!r}")
    n = int(n)
    max_tries = max(100 * n, 100_000) if max_tries is None else int(max_tries)
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(robot.lower), np.asarray(robot.upper)
    batch = _bucket(n)
    kept, total, tried = [], 0, 0
    reasons = np.zeros(32, dtype=np.int64)
    while total < n and tried < max_tries:
        q = rng.uniform(lo, hi, size=(batch, robot.n_joints))
        mask, codes = pose_ok(robot, envelope, q)
        mask, codes = np.asarray(mask), np.asarray(codes)
        kept.append(q[mask])
        total += int(mask.sum())
        tried += batch
        for bit in range(5):
            reasons[bit] += int(np.sum((codes >> bit) & 1))
    if total < n:
        worst = [describe_reasons(1 << b)[0] for b in np.argsort(-reasons)[:2] if reasons[b] > 0]
        raise SafetyError(
            f"candidate_poses: only {total} of {tried} random poses pass the safety envelope, {n} needed "
            f"(refused mostly by: {', '.join(worst) or 'none'}); widen the envelope or ask for fewer candidates"
        )
    return np.concatenate(kept)[:n]


# ==================================================================== results
@dataclasses.dataclass(frozen=True, eq=False)
class Proposal:
    """The next experiment (what :func:`next_experiment` returns).

    Attributes
    ----------
    q : (n,) joint configuration [rad] (passes the safety envelope)
    load : the load case to apply
    load_index : its index in the rig's loads
    load_name : its name in the rig
    score : criterion value (higher = better; units of the criterion; for "plan" the
        experiments the plan gives this candidate)
    criterion : "A" | "D" | "eig" | "worst" | "worst_rel" | "task" | "plan"
    why : a short text: which joints it informs most, and what the rig cannot excite
    variance_before : (n,) current Var(log k_j) (from the draws)
    variance_reduction : (n,) expected reduction of each Var(log k_j) (linearised)
    refined : whether gradient refinement improved on the best random candidate
    n_candidates : number of (pose) candidates scored
    unexcitable : joint indices (0-based) this rig cannot excite at all
    plan_q : (m, n) poses of the plan's support (``plan=True``; else None), largest weight first
    plan_load_index : (m,) their load indices
    plan_weights : (m,) experiments the optimal approximate design puts on each
        (:mod:`stiffbayes.design.optimal`; they sum to ``plan_n_remaining``): a natural
        batch for load batches and routes
    plan_n_remaining : N* of the experiments still needed (relaxed), under the current posterior
    plan_gap : the duality gap of N* over the whole candidate pool
    """

    q: np.ndarray
    load: object
    load_index: int
    load_name: str
    score: float
    criterion: str
    why: str
    variance_before: np.ndarray
    variance_reduction: np.ndarray
    refined: bool
    n_candidates: int
    unexcitable: tuple
    plan_q: np.ndarray | None = None
    plan_load_index: np.ndarray | None = None
    plan_weights: np.ndarray | None = None
    plan_n_remaining: float | None = None
    plan_gap: float | None = None

    def to_dict(self) -> dict:
        """A JSON-ready dict (q in rad and deg)."""
        from stiffbayes.mechanics.loads import load_to_dict

        return {
            "q_rad": [float(v) for v in self.q],
            "q_deg": [float(v) for v in np.rad2deg(self.q)],
            "load_index": int(self.load_index),
            "load_name": self.load_name,
            "load": load_to_dict(self.load),
            "score": float(self.score),
            "criterion": self.criterion,
            "why": self.why,
            "variance_before": [float(v) for v in self.variance_before],
            "variance_reduction": [float(v) for v in self.variance_reduction],
            "refined": bool(self.refined),
            "n_candidates": int(self.n_candidates),
            "unexcitable_joints": [int(j) + 1 for j in self.unexcitable],  # 1-based joint numbers
            **({} if self.plan_q is None else {
                "plan": {"q_rad": np.asarray(self.plan_q).tolist(), "load_index": [int(i) for i in self.plan_load_index],
                         "weights": [float(w) for w in self.plan_weights], "n_remaining": float(self.plan_n_remaining),
                         "gap": float(self.plan_gap)}}),
        }


@dataclasses.dataclass(frozen=True, eq=False)
class OfflineDesign:
    """A batch design fixed in advance (what :func:`offline_design` returns).

    Attributes
    ----------
    q : (N, n) joint configurations [rad]
    load_indices : (N,) indices into the rig's loads
    loads : tuple of the N loads
    log_det : log det of the final information matrix (prior precision included)
    log_det_greedy : the same after the greedy phase, before exchanges
    n_exchanges : number of exchange moves that improved the design
    """

    q: np.ndarray
    load_indices: np.ndarray
    loads: tuple
    log_det: float
    log_det_greedy: float
    n_exchanges: int


# ============================================================ next experiment
def _why(kind, score, var_before, red, unexcitable, load_name) -> str:
    """One line: the score, the (up to 3) joints whose Var(log k) shrinks most, the blind ones."""
    frac = np.where(var_before > 0, red / np.where(var_before > 0, var_before, 1.0), 0.0)
    order = [int(j) for j in np.argsort(-red) if red[j] > 0.01 * max(float(red.max()), 1e-300)][:3]
    units = {"A": "", "D": " nats", "eig": " nats", "worst": "", "worst_rel": "", "task": " m^2", "plan": " experiments"}[kind]
    parts = [f"criterion {kind} = {score:.4g}{units} with load {load_name!r}"]
    if order:
        parts.append("informs most " + ", ".join(f"joint {j + 1} (Var(log k) {var_before[j]:.3g} -> {var_before[j] - red[j]:.3g}, -{100 * frac[j]:.0f}%)" for j in order))
    else:
        parts.append("informs no joint noticeably")
    if unexcitable:
        parts.append("the rig cannot excite joint(s) " + ", ".join(str(j + 1) for j in unexcitable) + " at all (their variance stays the prior's)")
    return "; ".join(parts)


@functools.lru_cache(maxsize=16)
def _unexcitable_cached(rig, n_samples: int, seed: int, rtol: float) -> tuple:
    # kept on disk per rig content and version: every design and campaign start asks
    from stiffbayes._traces import memo

    facts = (rig.robot, rig.envelope, _sensor_tuple(rig.sensors)[0], tuple(rig.loads))
    return tuple(memo("unexcitable-joints", lambda *_: list(_unexcitable_now(rig, n_samples, seed, rtol)),
                      facts, np.int64(n_samples), np.int64(seed), np.float64(rtol)))


def _unexcitable_now(rig, n_samples: int, seed: int, rtol: float) -> tuple:
    q = candidate_poses(rig.robot, rig.envelope, n_samples, seed=seed)
    h = design_matrices(rig.robot, rig.sensors, q, list(rig.loads), whiten=False)  # (C, L, M, n)
    n = rig.robot.n_joints
    total = np.zeros(n)
    row = 0
    for sensor in _sensor_tuple(rig.sensors)[0]:  # the rule of sensors.blind_joints
        block = h[:, :, row : row + sensor.n_components, :].reshape(-1, n)
        row += sensor.n_components
        col = np.linalg.norm(block, axis=0)
        if col.max() > 0:
            total += (col / col.max()) ** 2
    return tuple(int(j) for j in np.flatnonzero(np.sqrt(total) <= rtol))


def unexcitable_joints(rig, *, n_samples: int = 256, seed: int = 0, rtol: float = 1e-9) -> tuple:
    """Joints (0-based) that no load and no sensor of the rig can excite, at any safe pose.

    Stacks the design matrices H of every load at ``n_samples`` safe poses
    (:func:`candidate_poses`) and applies the rule of
    :func:`stiffbayes.mechanics.sensors.blind_joints` (each sensor's block scaled by its largest
    column norm; joint j is blind when its scaled column norm is <= ``rtol``), e.g.
    UR5 joint 1 (index 0) when the rig only hangs masses (a vertical force has no
    moment about the vertical axis of joint 1). Their stiffness cannot be identified
    with this rig; the design reports them (:attr:`Proposal.unexcitable`, ``why``).
    Cached per rig.
    """
    return _unexcitable_cached(rig, int(n_samples), int(seed), float(rtol))


def next_experiment(
    posterior_or_draws,
    rig,
    *,
    criterion: str = "A",
    n_candidates: int = 2000,
    n_draws: int = 64,
    seed: int = 0,
    refine: bool = True,
    n_refine: int = 4,
    candidates=None,
    batch_size: int = 128,
    eig_samples: tuple = (EIG_OUTER, EIG_INNER),
    target: float = 0.10,
    prob: float = 0.95,
    plan: bool = False,
    load_sd: float = 0.0,
    fixture=None,
    hd=None,
) -> Proposal:
    """Propose the next (pose, load) for a rig given the current posterior.

    Parameters
    ----------
    posterior_or_draws : a Posterior (``log_k_draws()``) or an (S, n) array of log-k draws
    rig : stiffbayes.campaign.rig.Rig
    criterion : "A" | "D" | "eig" | "worst" | "task" (module docstring)
    n_candidates : number of random safe poses (each crossed with every load)
    n_draws : draws the linearised criteria average over (a random subset; Σ uses all)
    seed : seed of the candidates and of the draw subset
    refine : polish the best ``n_refine`` (pose, load) pairs by gradient (:func:`refine`)
    candidates : (C, n) poses to use instead of random ones (those failing the
        envelope are dropped)
    eig_samples : (outer, inner) sizes of the nested MC of criterion "eig"
    target, prob : the stopping rule (criterion "worst_rel" and ``plan``)
    plan : plan the whole remaining campaign instead of one greedy step: the optimal
        approximate design for the experiments still needed under the current
        posterior (:func:`stiffbayes.design.optimal.plan_design`, pseudo-Bayesian over
        ``n_draws`` draws); the proposal is its candidate of largest weight, and
        ``plan_q``/``plan_load_index``/``plan_weights`` expose the plan (``criterion``
        is then ignored and reported as "plan"; no refinement)
    load_sd : sd of each experiment's load factor (1 + ε), marginalised in the linearised
        criteria (:mod:`stiffbayes.design.criteria`; the campaign passes the model's when
        its nuisance terms include ``loads``); 0 = the nominal loads are exact
    fixture : (S, p) draws of the fixture geometry δg [m, rad], rows aligned with the
        log-k draws (default: ``posterior_or_draws.fixture_draws()`` of a fit with the
        ``fixture`` term); the linearised criteria are then taken on the stiffness block
        with the geometry marginalised (:func:`stiffbayes.design.criteria.joint_covariance`).
        Not with ``plan`` nor criterion "eig"
    hd : (S, 4, n) draws of the hd model's curve parameters (log K1/K2, log K3/K2, log T1,
        log T2 per joint; default ``posterior_or_draws.hd_draws()`` of an hd fit): the
        candidates are scored with the hd model's readings, the gravity preload of each
        pose included, on its K2 block with the curve marginalised, so that the load
        magnitudes of the rig compete on where their torques land on the curve
        (:mod:`stiffbayes.design.criteria`); criteria A, D, worst, worst_rel

    Returns
    -------
    Proposal — every proposed pose passes :func:`stiffbayes.hardware.safety.pose_ok`.
    """
    robot = rig.robot
    n = robot.n_joints
    if criterion not in CRITERIA:
        raise ConfigurationError(f"argument 'criterion': must be one of {', '.join(CRITERIA)}, got {criterion!r}")
    if fixture is None and hasattr(posterior_or_draws, "fixture_draws"):
        fixture = posterior_or_draws.fixture_draws()
    if hd is None and hasattr(posterior_or_draws, "hd_draws"):
        hd = posterior_or_draws.hd_draws()
    draws = _draws(posterior_or_draws, n, "posterior_or_draws")
    if draws.shape[0] < 2:
        raise ConfigurationError("argument 'posterior_or_draws': needs at least two draws (a covariance)")
    cov = _design_covariance(draws, fixture, hd, rig, criterion, plan)
    rng = np.random.default_rng(seed)
    pick = slice(None) if draws.shape[0] <= n_draws else rng.choice(draws.shape[0], int(n_draws), replace=False)
    sub, sub_hd = draws[pick], None if hd is None else np.asarray(hd, dtype=np.float64)[pick]
    loading = None
    if refine and n_refine > 0 and not plan and criterion in _REFINABLE:
        loading = _load_refinement(criterion, sub, robot, rig, cov, int(n_refine), target, prob, load_sd, sub_hd)
    if candidates is None:
        q = candidate_poses(robot, rig.envelope, int(n_candidates), seed=seed)
    else:
        q = _candidates(candidates, n)
        mask, _ = pose_ok(robot, rig.envelope, q)
        q = q[np.asarray(mask)]
        if q.shape[0] == 0:
            raise SafetyError("argument 'candidates': no candidate pose passes the safety envelope")
    loads = list(rig.loads)
    task = rig.task
    if plan:
        return _plan_proposal(draws, rig, q, cov, target=target, prob=prob, n_draws=n_draws, seed=seed)
    tsd = None
    if criterion == "worst_rel":
        tsd = _criteria.target_log_sd(target, prob)
    if criterion == "task":
        _task_matrix(robot, task)  # refuse early without a task
    if criterion == "eig":
        if load_sd:
            raise ConfigurationError("argument 'load_sd': criterion 'eig' (nested Monte Carlo) does not marginalise a load factor; "
                                     "use A, D, worst, worst_rel or task")
        scores = criterion_eig(draws, robot, rig.sensors, q, loads, n_outer=eig_samples[0], n_inner=eig_samples[1], seed=seed)
    else:
        scores = _linear(criterion, sub, robot, rig.sensors, q, loads, cov, batch_size, _task_matrix(robot, task) if criterion == "task" else None, tsd,
                         load_sd, sub_hd)
    flat = np.argsort(-scores, axis=None)
    best_c, best_l = np.unravel_index(flat[0], scores.shape)
    q_best, l_best, s_best, refined = q[best_c], int(best_l), float(scores[best_c, best_l]), False
    if loading is not None:
        loading.join()
    if refine and n_refine > 0:
        top = flat[: int(n_refine)]
        tc, tl = np.unravel_index(top, scores.shape)
        q_ref, ok = refine_candidates(criterion, sub, robot, rig.sensors, q[tc], loads, tl, rig.envelope, cov=cov, task=task, target_sd=tsd,
                                      load_sd=load_sd, hd=sub_hd)
        if np.any(ok):
            idx = np.flatnonzero(ok)
            for i in idx:  # a few (≤ n_refine) re-scorings with the true criterion
                qi, li = q_ref[i][None], [loads[int(tl[i])]]
                if criterion == "eig":
                    s = float(criterion_eig(draws, robot, rig.sensors, qi, li, n_outer=eig_samples[0], n_inner=eig_samples[1], seed=seed)[0, 0])
                else:
                    s = float(_linear(criterion, sub, robot, rig.sensors, qi, li, cov, 1, _task_matrix(robot, task) if criterion == "task" else None, tsd,
                                      load_sd, sub_hd)[0, 0])
                if s > s_best:
                    q_best, l_best, s_best, refined = q_ref[i], int(tl[i]), s, True
    mask, codes = pose_ok(robot, rig.envelope, q_best[None])
    if not bool(np.asarray(mask)[0]):  # pragma: no cover - candidates and refined poses are checked
        raise SafetyError(f"next_experiment: the proposed pose fails the envelope ({describe_reasons(int(np.asarray(codes)[0]))})")
    red = variance_reduction(sub, robot, rig.sensors, q_best[None], [loads[l_best]], cov=cov, load_sd=load_sd, hd=sub_hd)[0, 0]
    unexc = unexcitable_joints(rig)
    var_before = np.diag(cov)[:n].copy()
    name = rig.load_names[l_best]
    return Proposal(
        q=np.asarray(q_best, dtype=np.float64),
        load=loads[l_best],
        load_index=l_best,
        load_name=name,
        score=s_best,
        criterion=criterion,
        why=_why(criterion, s_best, var_before, red, unexc, name),
        variance_before=var_before,
        variance_reduction=red,
        refined=refined,
        n_candidates=int(q.shape[0]),
        unexcitable=unexc,
    )


def _design_covariance(draws, fixture, hd, rig, criterion, plan) -> np.ndarray:
    """Σ of θ, or the joint Σ of (θ, hd parameters, δg) when their draws are given (a fixture not all zero)."""
    if fixture is not None and not np.any(np.asarray(fixture, dtype=np.float64)):
        fixture = None
    if fixture is None and hd is None:
        return posterior_covariance(draws)
    if fixture is not None:
        p = sum(geometry_size(s) for s in rig.sensors.values())
        if np.ndim(fixture) != 2 or np.shape(fixture)[1] != p:
            raise ConfigurationError(f"argument 'fixture': the draws have {np.shape(fixture)[-1] if np.ndim(fixture) else 0} geometry "
                                     f"parameters but the rig's sensors have {p} (offset, anchor or axis of each, in the rig's order)")
    what = "the fixture geometry" if hd is None else "the hd model's curve"
    if plan or criterion == "eig":
        raise ConfigurationError(f"argument {'fixture' if hd is None else 'hd'!r}: {what} is marginalised by the linearised criteria "
                                 f"(A, D, worst, worst_rel{', task' if hd is None else ''}), not by {'plan' if plan else 'criterion eig'}")
    return joint_covariance(draws, fixture, hd)


def _plan_proposal(draws, rig, q, cov, *, target, prob, n_draws, seed) -> Proposal:
    """The plan's next experiment (``next_experiment(..., plan=True)``)."""
    from stiffbayes.design.optimal import plan_design

    unexc = unexcitable_joints(rig)
    joints = [j for j in range(rig.robot.n_joints) if j not in unexc]
    loads = list(rig.loads)
    n_loads = len(loads)
    des, info = plan_design(draws, rig, q, target=target, prob=prob, joints=joints, n_draws=n_draws, seed=seed)
    var_before = np.diag(cov).copy()
    if des.support.size:
        k = int(des.support[0])
    else:  # the linearised posterior already meets the rule, the draws do not: the candidate
        # that shrinks the variance of the joint furthest from it most (relative to its target)
        j = max(joints, key=lambda i: var_before[i] / des.targets[i]) if joints else int(np.argmax(var_before))
        post = np.linalg.inv(np.linalg.inv(cov)[None] + info)[:, j, j]
        k = int(np.argmin(post))
    c, l = divmod(k, n_loads)
    sup = des.support
    red = variance_reduction(draws[:: max(1, draws.shape[0] // int(n_draws))], rig.robot, rig.sensors, q[c][None], [loads[l]], cov=cov)[0, 0]
    name = rig.load_names[l]
    why = (f"plan: {des.n_experiments:.2f} experiments still needed (optimal approximate design over {q.shape[0]} poses x {n_loads} loads, "
           f"duality gap {des.gap:.1e}), {sup.size} in its support; this one carries {des.u[k]:.2f} of them. "
           + _why("plan", float(des.u[k]), var_before, red, unexc, name).split("; ", 1)[1])
    return Proposal(
        q=np.asarray(q[c], dtype=np.float64), load=loads[l], load_index=int(l), load_name=name, score=float(des.u[k]), criterion="plan",
        why=why, variance_before=var_before, variance_reduction=red, refined=False, n_candidates=int(q.shape[0]), unexcitable=unexc,
        plan_q=np.asarray(q[sup // n_loads], dtype=np.float64), plan_load_index=(sup % n_loads).astype(np.int64),
        plan_weights=des.u[sup].copy(), plan_n_remaining=float(des.n_experiments), plan_gap=float(des.gap),
    )


# ============================================================ offline design
def _prior_moments(robot, prior) -> tuple[np.ndarray, np.ndarray]:
    n = robot.n_joints
    if prior is None:
        from stiffbayes.inference.priors import default_prior

        prior = default_prior(robot)
    if hasattr(prior, "log_k_mean") and hasattr(prior, "log_k_sd"):
        mean, sd = np.asarray(prior.log_k_mean, dtype=np.float64), np.asarray(prior.log_k_sd, dtype=np.float64)
        cov = np.diag(np.broadcast_to(sd, (n,)) ** 2)
    elif isinstance(prior, tuple) and len(prior) == 2:
        mean = np.asarray(prior[0], dtype=np.float64)
        sd = np.asarray(prior[1], dtype=np.float64)
        cov = sd if sd.ndim == 2 else np.diag(np.broadcast_to(sd, (n,)) ** 2)
    else:
        d = _draws(prior, n, "prior")
        mean, cov = d.mean(axis=0), posterior_covariance(d)
    if mean.shape != (n,) or cov.shape != (n, n) or not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise ConfigurationError(f"argument 'prior': expected {n} log-k means and sds (or a Prior, or (S, {n}) draws)")
    return mean, cov


def offline_design(robot, rig, n: int, prior=None, *, n_candidates: int = 2000, seed: int = 0, exchange: bool = True, max_passes: int = 10) -> OfflineDesign:
    r"""The classical batch D-optimal design at the prior mean (greedy, then exchange).

    With G_c = −R^{-1/2} H_c diag(exp(−θ₀)) linearised at the prior mean θ₀ (seed 000
    eq. 97) and the information matrix of a design ξ

    .. math:: M(\xi) = \Sigma_0^{-1} + \sum_{c \in \xi} G_c^T G_c

    (the prior precision Σ₀⁻¹ keeps it regular when a joint is not excited: Bayesian
    D-optimality), the greedy phase adds the (pose, load) pair that most increases
    log det M, N times (repeats allowed); the exchange phase (Fedorov) then replaces
    any point by a better candidate while log det M increases.

    Parameters
    ----------
    robot : Robot (the rig's robot unless you want another model of it)
    rig : stiffbayes.campaign.rig.Rig — sensors, loads and envelope
    n : number of experiments N
    prior : a stiffbayes.inference.priors.Prior, (mean, sd) of log k, (S, n) draws, or None
        (the robot's default prior)
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ConfigurationError(f"argument 'n': number of experiments must be a positive integer, got {n!r}")
    mean, cov0 = _prior_moments(robot, prior)
    q = candidate_poses(robot, rig.envelope, int(n_candidates), seed=seed)
    h = design_matrices(robot, rig.sensors, q, list(rig.loads))  # (C, L, M, nj) whitened
    g = h * np.exp(-mean)[None, None, None, :]
    c_count, l_count = g.shape[:2]
    g = g.reshape(c_count * l_count, g.shape[2], g.shape[3])
    info = np.einsum("kai,kaj->kij", g, g)  # G^T G per candidate
    m0 = np.linalg.inv(cov0)
    chosen: list[int] = []
    m = m0.copy()
    for _ in range(int(n)):
        ld = np.linalg.slogdet(m[None] + info)[1]
        k = int(np.argmax(ld))
        chosen.append(k)
        m = m + info[k]
    ld_greedy = float(np.linalg.slogdet(m)[1])
    swaps = 0
    if exchange:
        for _ in range(int(max_passes)):
            improved = False
            for i in range(len(chosen)):
                m_minus = m - info[chosen[i]]
                ld = np.linalg.slogdet(m_minus[None] + info)[1]
                k = int(np.argmax(ld))
                if ld[k] > np.linalg.slogdet(m)[1] + 1e-10:
                    chosen[i] = k
                    m = m_minus + info[k]
                    swaps += 1
                    improved = True
            if not improved:
                break
    chosen_arr = np.asarray(chosen)
    ci, li = np.divmod(chosen_arr, l_count)
    return OfflineDesign(
        q=q[ci],
        load_indices=li.astype(np.int64),
        loads=tuple(rig.loads[int(l)] for l in li),
        log_det=float(np.linalg.slogdet(m)[1]),
        log_det_greedy=ld_greedy,
        n_exchanges=swaps,
    )

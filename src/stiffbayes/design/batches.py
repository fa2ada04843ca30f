r"""Load batches: the poses to measure under one load before the next load change.

On a real rig the load change is the slow step (an operator walks in and hangs a mass
or re-routes a cable, 30-120 s) and a reading costs a motion and a few seconds of
settling. A *batch* hangs one load once: the arm visits B poses unloaded (route
r_1 … r_B), the load goes on, the arm comes back r_B … r_1 reading loaded, the load
comes off (:func:`stiffbayes.design.cost.batch_time`).

Choice (information per second)
-------------------------------
For every load l, a greedy sequence conditioned on what the batch has already
planned: with Σ_0 the posterior covariance of θ = log k (of the draws),

.. math:: c_b = \arg\max_c \frac{I(c, l \mid \Sigma_{b-1})}{\Delta t(c)}, \qquad
          \Sigma_b = \big(\Sigma_{b-1}^{-1} + \overline{D_s \tilde H_{c_b l}^T \tilde H_{c_b l} D_s}\big)^{-1}

where I is the campaign's criterion (:data:`stiffbayes.design.criteria.CRITERIA`,
A by default: expected reduction of Σ_j Var θ_j, evaluated with ``cov=Σ_{b-1}`` and the
draws' linearisation points D_s = diag(exp(−θ_s))), Δt the time the pose adds
(:func:`stiffbayes.design.cost.experiment_time` for the first pose — the load change
included —, :func:`stiffbayes.design.cost.marginal_time` after it), and the Fisher
information of the chosen experiment averaged over the draws updates Σ (the
linear-Gaussian update; the batch's own readings are not known yet). The batch of
load l keeps all B poses (the trailing ones that add less than 0.01 % of its
information dropped: a prefix maximising the batch's own rate would stop after one pose
early in a campaign, and every pose left out costs a load change later); the load
whose batch has the highest rate Σ_i I_i / Σ_i Δt_i wins. The poses are then ordered by
:func:`stiffbayes.design.route.safe_route` (nearest neighbour + 2-opt in moveJ time,
every leg through check_motion, unloaded and with the load's payload) and the batch
is timed exactly by :func:`stiffbayes.design.cost.batch_time`.

With B = 1 this is the time-aware per-experiment design: the criterion per second of
:func:`~stiffbayes.design.cost.experiment_time` from the arm's current pose.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from stiffbayes.design.cost import CostModel, batch_time, experiment_time, marginal_time
from stiffbayes.errors import ConfigurationError

__all__ = ["Batch", "propose_batch"]

#: a pose adding less than this fraction of the batch's information ends the batch there
_NEGLIGIBLE = 1e-4
#: a plan batch holds up to this many times the plan's experiments under its load: the
#: linearised plan is optimistic (the plan strategy needs ~1.4x its N*, issue 17), and a
#: pose more under a hung load costs seconds where a later load change costs minutes
PLAN_MARGIN = 1.5


@dataclasses.dataclass(frozen=True)
class Batch:
    """A proposed load batch.

    Attributes
    ----------
    load_index : the load hung once for the whole batch
    q : (B, n) poses in the route's order (the unloaded pass; the loaded pass runs back)
    pool_index : (B,) candidates of the pool, same order
    info : (B,) the criterion value each pose was chosen with (conditioned on the poses
        chosen before it in the greedy sequence), same order
    time_s : predicted time of the batch [s] (:func:`~stiffbayes.design.cost.batch_time`)
    greedy_time_s : the greedy sum of Δt it was chosen with [s]
    rate : Σ info / time_s [criterion units per s]
    criterion : the criterion's name
    rates : (L,) the best rate of every load (why this load)
    unsafe_legs : route legs check_motion refused (the campaign then routes them via home)
    """

    load_index: int
    q: np.ndarray
    pool_index: np.ndarray
    info: np.ndarray
    time_s: float
    greedy_time_s: float
    rate: float
    criterion: str
    rates: np.ndarray
    unsafe_legs: tuple = ()

    @property
    def size(self) -> int:
        return int(self.q.shape[0])


def _fisher_update(cov: np.ndarray, h: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Σ' = (Σ⁻¹ + mean_s D_s H̃ᵀ H̃ D_s)⁻¹, h (M, n) whitened, x (S, n) compliances of the draws."""
    f = (h.T @ h) * (x.T @ x / x.shape[0])
    ci = np.linalg.inv(cov)
    out = np.linalg.inv(0.5 * (ci + ci.T) + f)
    return 0.5 * (out + out.T)


def _plan_batches(draws, rig, pool, h_all, q_start, cost, mask, n_b, *, target, prob, n_draws, seed):
    r"""The batch of the optimal approximate design (:func:`stiffbayes.design.optimal.plan_design`):
    the plan u over (pose, load) for the experiments still needed; for each load l its
    W_l = Σ_c u_cl experiments, measured at its round(W_l) (1 … B) largest-weight poses;
    the load whose batch has the most planned experiments per second of
    :func:`~stiffbayes.design.cost.batch_time` (NN + 2-opt route) wins. Returns
    (best, rates) as the greedy loop of :func:`propose_batch` does."""
    from stiffbayes.design.optimal import optimal_design, plan_design
    from stiffbayes.design.proposals import unexcitable_joints
    from stiffbayes.design.route import route_order

    c, n_l, m, n = h_all.shape
    unexc = unexcitable_joints(rig)
    joints = [j for j in range(n) if j not in unexc]
    h_used = np.array(h_all)
    h_used[mask] = 0.0

    des0, f0 = plan_design(draws, rig, pool, target=target, prob=prob, joints=joints, n_draws=n_draws, seed=seed, h=h_used.reshape(-1, m, n))
    f0 = np.asarray(f0).reshape(c, n_l, n, n)
    cov_d = np.cov(np.asarray(draws), rowvar=False)
    prec = np.linalg.inv(0.5 * (cov_d + cov_d.T))
    t_sd = np.where(np.isfinite(des0.targets), np.sqrt(np.where(np.isfinite(des0.targets), des0.targets, 1.0)), 1.0)

    def solve(loads_on):  # the same plan (information, precision, targets) with some loads left out
        if len(loads_on) == n_l:
            return des0, np.asarray(des0.u, dtype=np.float64).reshape(c, n_l)
        f = f0.copy()
        f[:, [i for i in range(n_l) if i not in loads_on]] = 0.0
        des = optimal_design(f.reshape(-1, n, n), prec, t_sd, joints=joints)
        return des, np.asarray(des.u, dtype=np.float64).reshape(c, n_l)

    # the time of a plan: a load change (on and off) per load it uses, and a per-pose time
    # (two moves of ~2 s, two settles, the readings) per experiment; loads are dropped
    # while the plan without the least used one is quicker (the fixed charge of a load
    # change makes the time-optimal design non-convex: this is its greedy elimination)
    u_ix = cost.unloaded_index
    t_pose = 2.0 * (2.0 + cost.settle_s) + cost.unloaded_s + cost.dwell_s + cost.overhead_s

    def plan_time(des, u):
        w = u.sum(0)
        return float(sum(cost.change[u_ix, i] + cost.change[i, u_ix] + cost.settle_s for i in range(n_l) if w[i] > 0.05)) + des.n_experiments * t_pose

    excite = np.sqrt(np.max(np.sum(h_used**2, axis=2), axis=0))  # (L, n): how much each load can excite each joint
    on = set(range(n_l))
    des, u = solve(on)
    t_now = plan_time(des, u)
    while True:
        w = u.sum(0)
        used = [i for i in on if w[i] > 1e-6]
        if len(used) <= 1:
            break
        drop = min(used, key=lambda i: w[i])
        rest = sorted(on - {drop})
        if not np.all(excite[rest][:, joints].max(axis=0) > 1e-9 * excite.max()):
            break  # a joint only the dropped load excites
        try:
            des2, u2 = solve(on - {drop})
        except ConfigurationError:  # the target cannot be met without it
            break
        if not (des2.status == des.status and math.isfinite(des2.n_experiments)) or plan_time(des2, u2) >= t_now:
            break
        on, des, u, t_now = on - {drop}, des2, u2, plan_time(des2, u2)
    u = u.copy()
    u[mask] = 0.0
    rates, best = np.zeros(n_l), None
    if not np.any(u > 0):  # the linearised plan is done but the draws are not: the fallback of the plan strategy
        var = np.diag(np.cov(np.asarray(draws), rowvar=False))
        j = max(joints, key=lambda i: var[i] / des.targets[i]) if joints else int(np.argmax(var))
        ci = np.linalg.inv(np.cov(np.asarray(draws), rowvar=False))
        x = np.exp(-np.asarray(draws))
        xx = x.T @ x / x.shape[0]
        hh = np.einsum("clmi,clmj->clij", h_all, h_all) * xx
        post = np.linalg.inv(ci + hh)[..., j, j]
        post[mask] = np.inf
        k = np.unravel_index(int(np.argmin(post)), post.shape)
        u[k] = 1.0
    for li in range(n_l):
        w = float(u[:, li].sum())
        if w <= 1e-6:
            continue
        order = np.argsort(-u[:, li])
        keep = order[u[order, li] > 1e-3 * u[order[0], li]]
        k = int(np.clip(round(w), 1, min(n_b, keep.size)))
        chosen = [int(i) for i in keep[:k]]
        poses = pool[chosen]
        t = float(batch_time(cost, q_start, poses[route_order(cost, q_start, poses)], li))
        rates[li] = min(w, k) / t
        if best is None or rates[li] > best[0]:
            best = (rates[li], li, chosen, [float(u[i, li]) for i in chosen], t, w)
    return best, rates


def propose_batch(draws, rig, pool, *, q_start, criterion: str = "A", batch_size: int = 8, n_draws: int = 64, seed: int = 0,
                  target: float = 0.10, prob: float = 0.95, cost: CostModel | None = None, excluded=(), check_route: bool = True,
                  rule: str = "greedy") -> Batch:
    """The next load batch (module docstring): greedy information per second, then the route.

    Parameters
    ----------
    draws : (S, n) log-k draws of the current posterior (or a Posterior)
    rig : stiffbayes.campaign.rig.Rig (robot, sensors, loads, envelope, cost)
    pool : (C, n) candidate poses (each passes pose_ok: the campaign's pool)
    q_start : (n,) the arm's pose before the batch
    criterion : a name of :data:`stiffbayes.design.criteria.CRITERIA`
    batch_size : largest number of poses B
    n_draws : draws the criterion averages over (subsampled, seeded)
    cost : the cost model (default the rig's)
    excluded : pool indices not to use (refused before)
    check_route : order the poses with check_motion on every leg
    rule : "greedy" (the criterion per second, module docstring) or "plan" (the optimal
        approximate design's experiments per second: :func:`_plan_batches`)
    """
    from stiffbayes.design.criteria import _draws, design_matrices, get_criterion, posterior_covariance
    from stiffbayes.design.route import route_order, safe_route

    robot, loads = rig.robot, list(rig.loads)
    cost = rig.cost if cost is None else cost
    pool = np.asarray(pool, dtype=np.float64)
    q_start = np.asarray(q_start, dtype=np.float64)
    d = d_all = _draws(draws, robot.n_joints)
    rng = np.random.default_rng(seed)
    if d.shape[0] > n_draws:
        d = d[rng.choice(d.shape[0], n_draws, replace=False)]
    cov0 = posterior_covariance(d)
    x = np.exp(-d)
    ctx = {"target": target, "prob": prob} if criterion == "worst_rel" else {}
    crit = get_criterion(criterion, rig=rig, **ctx)
    h_all = design_matrices(robot, rig.sensors, pool, loads)  # (C, L, M, n), whitened
    mask = np.zeros(pool.shape[0], bool)
    mask[list(excluded)] = True
    n_b = max(1, min(int(batch_size), int((~mask).sum())))
    best = None
    rates = np.zeros(len(loads))
    forced, n_load = [], {}
    if rule == "plan":
        (_, li_plan, forced, _, _, w_plan), rates = _plan_batches(d_all, rig, pool, h_all, q_start, cost, mask, n_b, target=target, prob=prob,
                                                               n_draws=n_draws, seed=seed)
        # the plan's poses, then greedy ones up to PLAN_MARGIN x its experiments under that load
        n_load = {li_plan: int(np.clip(math.ceil(PLAN_MARGIN * w_plan - 1e-9), len(forced), n_b))}
    for li in (n_load if rule == "plan" else range(len(loads))):
        k_max = n_load.get(li, n_b)
        cov, chosen, infos, dts = cov0, [], [], []
        t_first = experiment_time(cost, q_start, pool, li)
        # the load change (on, settle, off) is shared by the batch's poses: each pose's
        # price is its own time plus 1/B of it, so that the choice inside a batch is
        # not dominated by the first pose paying for the whole change
        share = float(cost.change[cost.unloaded_index, li] + cost.change[li, cost.unloaded_index] + cost.settle_s)
        for b in range(k_max):
            sc = np.asarray(crit(d, robot, rig.sensors, pool, [loads[li]], cov=cov), dtype=np.float64)[:, 0]
            dt = t_first if b == 0 else marginal_time(cost, pool[chosen[-1]], pool)
            price = (t_first - share + share / k_max) if b == 0 else dt + share / k_max
            r = np.maximum(sc, 0.0) / price
            r[mask] = -np.inf
            r[chosen] = -np.inf
            c = forced[b] if b < len(forced) else int(np.argmax(r))
            chosen.append(c), infos.append(max(float(sc[c]), 0.0)), dts.append(float(dt[c]))
            cov = _fisher_update(cov, h_all[c, li], x)
        cum_i, cum_t = np.cumsum(infos), np.cumsum(dts)
        # the whole batch unless the last poses add (next to) nothing: a batch's rate
        # would favour one pose (the first of a campaign carries most of the prior's
        # variance), but the poses left out would cost a load change each later
        keep = np.nonzero(np.asarray(infos) > _NEGLIGIBLE * cum_i[-1])[0]
        k = max(int(keep[-1]) if keep.size else 0, len(forced) - 1)
        if rule != "plan":
            rates[li] = cum_i[k] / cum_t[k]
        if best is None or rates[li] > best[0]:
            best = (rates[li], li, chosen[: k + 1], infos[: k + 1], float(cum_t[k]))
    _, li, chosen, infos, t_greedy = best
    poses = pool[chosen]
    unsafe = ()
    if check_route:
        order, bad = safe_route(cost, robot, rig.envelope, q_start, poses, payloads=(0.0, float(loads[li].payload_kg)))
        unsafe = tuple(f"leg to pose {int(k) + 1}: {err}" for k, err in bad)
    else:
        order = route_order(cost, q_start, poses)
    t = float(batch_time(cost, q_start, poses[order], li))
    info = np.asarray(infos)[order]
    return Batch(load_index=int(li), q=poses[order], pool_index=np.asarray(chosen, dtype=int)[order], info=info, time_s=t,
                 greedy_time_s=t_greedy, rate=float(info.sum() / t), criterion=criterion, rates=rates, unsafe_legs=unsafe)

r"""The optimal approximate design: the fewest experiments any design from a pool needs.

Problem
-------
Candidates c = (pose, load) of a pool, each with its Fisher information about
θ = log k, averaged over draws θ_s (pseudo-Bayesian; with x_s = exp(−θ_s) and the
whitened design matrix H̃_c of :func:`stiffbayes.design.criteria.design_matrices`):

.. math:: F_c = \frac1S \sum_s D_s \tilde H_c^T \tilde H_c D_s
              = (\tilde H_c^T \tilde H_c) \circ \overline{x x^T}, \qquad D_s = \mathrm{diag}(x_s)

(Hadamard product with the second moment of x). With P the precision of the current
posterior (the prior's at the start) and u_c ≥ 0 the number of times candidate c is
measured (relaxed to reals), the linearised posterior covariance is
(P + Σ_c u_c F_c)⁻¹ and the fewest experiments that put every joint j ∈ J inside the
stopping rule's width s_j are

.. math:: N^* = \min_{u \ge 0} \mathbf 1^T u \quad \text{s.t.} \quad
          e_j^T \big(P + \textstyle\sum_c u_c F_c\big)^{-1} e_j \le s_j^2 \quad (j \in J)

a convex problem (the matrix-fractional function is convex); each constraint is the
linear matrix inequality [[P + Σ u_c F_c, e_j], [e_jᵀ, s_j²]] ⪰ 0 (Schur complement).
It is the minimax-diagonal problem of the normalised design w = u / N
(:func:`minimax_design`: min_w max_j [(P + N M(w))⁻¹]_jj at fixed N) with the
bisection on N done exactly: N* is the smallest N whose minimax value is ≤ s²
(:func:`bisect_n` checks it). The stopping rule's width: a log-normal marginal with
sd σ has the relative half-width sinh(z σ) (z the normal quantile of the interval),
so h ≤ target ⇔ σ ≤ asinh(target) / z (:func:`target_log_sd`).

Solver and certificate
----------------------
Column generation over the pool with Clarabel (an interior-point conic solver,
called through its own interface; cvxpy only for :func:`minimax_design`, a check) on
a restricted set of candidates: the restricted SDP is small (tens of
candidates, |J| LMIs of size n+1), solved to 1e-8 in tens of milliseconds, whereas the
whole pool (thousands of candidates) costs seconds to canonicalise and solve. The
multipliers λ_j of the LMIs (the bottom-right entries of their dual matrices) give, for
*every* candidate of the pool, the sensitivity

.. math:: g_c = \sum_j \lambda_j\, z_j^T F_c z_j, \qquad z_j = (P + \textstyle\sum u F)^{-1} e_j

(the equivalence theorem: u is optimal over the pool iff g_c ≤ 1 for all c, with
equality on the support). Candidates with g_c > 1 join the restricted set until none
is left. For any λ ≥ 0 and γ = max(1, max_c g_c), weak duality gives the lower bound

.. math:: N^* \ge D = \sum_j \frac{\lambda_j}{\gamma} \big(2 z_{jj} - z_j^T P z_j - s_j^2\big)

(from e_jᵀM⁻¹e_j = max_z 2zᵀe_j − zᵀMz), so the reported duality gap 1ᵀu − D bounds
the distance to the optimum over the whole pool, not just the restricted set.
A first-order (multiplicative / Frank–Wolfe) method needs no dependency but converges
sublinearly on this nonsmooth max-of-variances problem; with a few dozen support
candidates the interior-point solve is both faster and certified to high accuracy.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from stiffbayes.design.criteria import design_matrices, target_log_sd
from stiffbayes.errors import ConfigurationError

__all__ = [
    "OptimalDesign",
    "target_log_sd",
    "information_matrices",
    "optimal_design",
    "minimax_design",
    "bisect_n",
    "design_limit",
    "exact_design",
    "plan_design",
]


@dataclasses.dataclass(frozen=True, eq=False)
class OptimalDesign:
    """An optimal approximate design (what :func:`optimal_design` returns).

    Attributes
    ----------
    n_experiments : N* = Σ u, the fewest experiments (relaxed) that meet every target
    u : (K,) experiments per candidate (≥ 0; the design measure times N*)
    weights : (K,) the design measure u / N* (zeros when N* = 0)
    support : indices of the candidates with u_c > 1e-3 max u, largest first
    lower_bound : the dual bound D ≤ N* over the whole pool
    gap : n_experiments − lower_bound (the certificate; it can be negative by the
        solver's feasibility tolerance, ~1e-8 relative, the variances meeting the targets to it)
    max_sensitivity : max_c g_c (≤ 1 + tol at the optimum)
    variances : (n,) the linearised posterior variances of log k at the design
    targets : (n,) s_j² (inf for joints without a target)
    multipliers : (n,) λ_j (0 for joints without a target or with a slack constraint)
    rounds : column-generation rounds; restricted : size of the final restricted set
    status : the solver's status of the last restricted problem
    counts : (K,) integer experiments per candidate of an exact design meeting the targets
        (:func:`exact_design`), when :func:`plan_design` computed one; else None
    """

    n_experiments: float
    u: np.ndarray
    weights: np.ndarray
    support: np.ndarray
    lower_bound: float
    gap: float
    max_sensitivity: float
    variances: np.ndarray
    targets: np.ndarray
    multipliers: np.ndarray
    rounds: int
    restricted: int
    status: str
    counts: np.ndarray | None = None

    def rounded(self, n: int | None = None) -> np.ndarray:
        """Efficient rounding (Pukelsheim & Rieder 1992) of the measure to ``n`` experiments
        (default ⌈N*⌉): integer counts (K,) summing to n, on the support."""
        n = math.ceil(self.n_experiments - 1e-9) if n is None else int(n)
        counts = np.zeros(self.u.size, dtype=np.int64)
        sup = self.support
        if n <= 0 or sup.size == 0:
            return counts
        w = self.weights[sup] / self.weights[sup].sum()
        c = np.ceil((n - 0.5 * sup.size) * w).astype(np.int64).clip(min=0)
        while c.sum() < n:
            i = int(np.argmin(c / w))
            c[i] += 1
        while c.sum() > n:
            i = int(np.argmax((c - 1) / w))
            c[i] -= 1
        counts[sup] = c
        return counts


def information_matrices(h, draws) -> np.ndarray:
    r"""F_c = (H̃_cᵀ H̃_c) ∘ mean_s x_s x_sᵀ, x_s = exp(−θ_s): shape (K, n, n).

    ``h`` (..., M, n) whitened design matrices (flattened to K candidates);
    ``draws`` (S, n) or (n,) log-k draws (the Fisher information of θ = log k averaged
    over the draws: G_s = −H̃ diag(x_s)).
    """
    h = np.asarray(h, dtype=np.float64)
    n = h.shape[-1]
    h = h.reshape(-1, h.shape[-2], n)
    d = np.atleast_2d(np.asarray(draws, dtype=np.float64))
    if d.shape[1] != n or not np.all(np.isfinite(d)):
        raise ConfigurationError(f"argument 'draws': expected finite (S, {n}) log-k draws, got shape {d.shape}")
    x = np.exp(-d)
    x2 = x.T @ x / x.shape[0]
    return np.einsum("kai,kaj->kij", h, h) * x2[None]


def _targets(n: int, target_sd, joints) -> np.ndarray:
    s = np.broadcast_to(np.asarray(target_sd, dtype=np.float64), (n,)).copy()
    if np.any(~(s > 0)):
        raise ConfigurationError("argument 'target_sd': every target sd must be > 0")
    t = np.full(n, np.inf)
    idx = np.arange(n) if joints is None else np.asarray(sorted({int(j) for j in joints}), dtype=int)
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise ConfigurationError(f"argument 'joints': joint indices must be in 0..{n - 1}")
    t[idx] = s[idx] ** 2
    return t


def _svec_index(m: int):
    """Clarabel's PSD-triangle order (upper triangle, column by column) and its √2 scaling."""
    rows, cols = [], []
    for c in range(m):
        for r in range(c + 1):
            rows.append(r), cols.append(c)
    rows, cols = np.array(rows), np.array(cols)
    return rows, cols, np.where(rows == cols, 1.0, math.sqrt(2.0))


def _solve_restricted(f, p, t2, idx):
    """min 1ᵀu s.t. [[P + Σ u F, e_j], [e_jᵀ, t_j]] ⪰ 0 (j in idx) over the candidates ``f``.

    Clarabel's own interface (no modelling layer: the problem is built in microseconds):
    A x + s = b with s in the nonnegative cone (u ≥ 0) and one PSD-triangle cone per
    joint, s = svec(M_j(u)) = svec(M_j(0)) + Σ u_c svec([[F_c, 0], [0, 0]]).
    Returns (u, λ, status); λ_j the bottom-right entry of the j-th dual matrix.
    """
    import clarabel
    import scipy.sparse as sp

    k, n = f.shape[0], f.shape[1]
    m = n + 1
    r, c, w = _svec_index(m)
    inner = (r < n) & (c < n)
    fsv = np.zeros((r.size, k))
    fsv[inner] = (f[:, r[inner], c[inner]] * w[inner]).T
    blocks, rhs = [-sp.identity(k, format="csc")], [np.zeros(k)]
    for j in idx:
        m0 = np.zeros((m, m))
        m0[:n, :n] = p
        m0[j, n] = m0[n, j] = 1.0
        m0[n, n] = t2[j]
        blocks.append(sp.csc_matrix(-fsv))
        rhs.append(m0[r, c] * w)
    a = sp.vstack(blocks, format="csc")
    b = np.concatenate(rhs)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-9
    cones = [clarabel.NonnegativeConeT(k)] + [clarabel.PSDTriangleConeT(m) for _ in idx]
    sol = clarabel.DefaultSolver(sp.csc_matrix((k, k)), np.ones(k), a, b, cones, settings).solve()
    status = str(sol.status)
    if sol.status not in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved):
        return None, None, status
    z = np.asarray(sol.z)
    lam = np.array([max(0.0, float(z[k + (i + 1) * r.size - 1])) for i in range(len(idx))])
    return np.clip(np.asarray(sol.x, dtype=np.float64), 0.0, None), lam, status


def _certificate(f, p, u, lam, t2, idx):
    """Covariance, sensitivities g (K,) of every candidate, and the dual lower bound.

    The bound is evaluated for the solver's multipliers and for multipliers refitted to
    the stationarity conditions on the support (g_c = 1 where u_c > 0, non-negative least
    squares); both are valid lower bounds, the larger is kept (and its g returned).
    """
    from scipy.optimize import nnls

    cov = np.linalg.inv(p + np.einsum("k,kij->ij", u, f))
    cov = 0.5 * (cov + cov.T)
    z = cov[:, idx]  # (n, J): z_j = cov e_j
    a = np.einsum("kab,aj,bj->kj", f, z, z, optimize=True)  # z_jᵀ F_c z_j
    base = 2.0 * np.diag(cov)[idx] - np.einsum("aj,ab,bj->j", z, p, z) - t2[idx]
    sup = np.flatnonzero(u > 1e-3 * max(float(u.max(initial=0.0)), 1e-300))
    cands = [np.asarray(lam, dtype=np.float64)]
    if sup.size:
        cands.append(nnls(a[sup], np.ones(sup.size))[0])
    best = None
    for lm in cands:
        g = a @ lm
        bound = float(np.sum(lm / max(1.0, float(g.max(initial=0.0))) * base))
        if best is None or bound > best[1]:
            best = (g, bound)
    return cov, best[0], best[1]


def optimal_design(info, precision, target_sd, *, joints=None, tol: float = 1e-6, max_rounds: int = 30,
                   start: int = 12, add: int = 24) -> OptimalDesign:
    r"""The fewest experiments (relaxed) that meet every joint's target: N* and its design (module docstring).

    Parameters
    ----------
    info : (K, n, n) information matrices F_c of the candidates (:func:`information_matrices`)
    precision : (n, n) precision P of the current posterior (or the prior)
    target_sd : the target sd of log k, a scalar or (n,) (:func:`target_log_sd`)
    joints : joint indices (0-based) that must meet it (default all; leave out the ones
        the rig cannot excite)
    tol : the optimality tolerance on the sensitivities (max_c g_c ≤ 1 + tol)
    start, add : candidates per joint in the first restricted set; violators added per round

    Returns
    -------
    OptimalDesign — with its duality gap over the whole pool.
    """
    f = np.asarray(info, dtype=np.float64)
    if f.ndim != 3 or f.shape[1] != f.shape[2] or f.shape[0] < 1 or not np.all(np.isfinite(f)):
        raise ConfigurationError(f"argument 'info': expected finite (K, n, n) information matrices, got shape {f.shape}")
    k, n = f.shape[0], f.shape[1]
    p = np.asarray(precision, dtype=np.float64)
    if p.shape != (n, n) or not np.all(np.isfinite(p)):
        raise ConfigurationError(f"argument 'precision': expected a finite ({n}, {n}) matrix, got shape {p.shape}")
    p = 0.5 * (p + p.T)
    t2 = _targets(n, target_sd, joints)
    idx = np.flatnonzero(np.isfinite(t2))
    # scale: constraints e_jᵀ (P + Σ u F)⁻¹ e_j ≤ t_j become ≤ 1 after M -> D M D, D = diag(sqrt(t))
    sc = np.where(np.isfinite(t2), np.sqrt(np.where(np.isfinite(t2), t2, 1.0)), 1.0)
    fs, ps = f * np.outer(sc, sc)[None], p * np.outer(sc, sc)
    one = np.where(np.isfinite(t2), 1.0, np.inf)
    cov0 = np.linalg.inv(ps)
    if idx.size == 0 or np.all(np.diag(cov0)[idx] <= 1.0 + 1e-12):
        var = np.diag(np.linalg.inv(p))
        return OptimalDesign(0.0, np.zeros(k), np.zeros(k), np.zeros(0, dtype=int), 0.0, 0.0, 0.0, var, t2, np.zeros(n), 0, 0, "prior meets the target")
    # first restricted set: per constrained joint, the candidates that shrink its variance
    # most under the current correlations, and those with the most direct information on it
    red = np.einsum("kab,aj,bj->kj", fs, cov0[:, idx], cov0[:, idx], optimize=True)  # (Σ F Σ)_jj
    red = red / (1.0 + np.einsum("kjj->kj", fs)[:, idx] * np.diag(cov0)[idx])
    direct = np.einsum("kjj->kj", fs)[:, idx]
    rank_direct = np.argsort(-direct, axis=0)
    sel = set()
    for col in red.T:
        sel.update(int(i) for i in np.argsort(-col)[:start])
    sel.update(int(i) for i in rank_direct[:start].ravel())
    sel = np.array(sorted(sel))
    u_full = np.zeros(k)
    status, rounds, depth = "", 0, start
    while rounds < max_rounds:
        rounds += 1
        u_s, lam, status = _solve_restricted(fs[sel], ps, one, idx)
        if u_s is None:  # the restricted set cannot meet the target (too few directions): widen it
            if sel.size == k:
                raise ConfigurationError(
                    f"optimal_design: the target cannot be met with these candidates (solver status {status}); "
                    "a joint the rig cannot excite must be left out of 'joints'")
            depth *= 4
            sel = np.union1d(sel, rank_direct[:depth].ravel())
            if depth >= k:
                sel = np.arange(k)
            continue
        u_full[:] = 0.0
        u_full[sel] = u_s
        _, g, bound = _certificate(fs, ps, u_full, lam, one, idx)
        viol = np.flatnonzero(g > 1.0 + tol)
        viol = viol[~np.isin(viol, sel)]
        if viol.size == 0:
            break
        sel = np.union1d(sel, viol[np.argsort(-g[viol])[:add]])
    if lam is None:
        raise ConfigurationError(f"optimal_design: no feasible restricted design within {max_rounds} rounds")
    n_star = float(u_full.sum())
    lam_full = np.zeros(n)
    lam_full[idx] = lam
    order = np.argsort(-u_full)
    support = order[u_full[order] > 1e-3 * max(float(u_full.max()), 1e-300)]
    var = np.diag(np.linalg.inv(p + np.einsum("k,kij->ij", u_full, f)))
    return OptimalDesign(
        n_experiments=n_star, u=u_full, weights=u_full / n_star if n_star > 0 else np.zeros(k), support=support,
        lower_bound=bound, gap=n_star - bound, max_sensitivity=float(g.max()), variances=var, targets=t2,
        multipliers=lam_full, rounds=rounds, restricted=int(sel.size), status=str(status),
    )


def _ratios(p, f, counts, t2, idx):
    """max_j var_j / t_j of the integer design ``counts`` (K,) (inf where singular)."""
    m = p + np.einsum("k,kij->ij", counts.astype(np.float64), f)
    try:
        var = np.diag(np.linalg.inv(m))
    except np.linalg.LinAlgError:
        return math.inf
    return float(np.max(var[idx] / t2[idx]))


def _ratios_after(p, f, counts, t2, idx, cands, sign=1.0):
    """max_j var_j / t_j after one experiment more (``sign`` = 1) or fewer (−1) on each of ``cands``."""
    m = p + np.einsum("k,kij->ij", counts.astype(np.float64), f)
    mm = m[None] + sign * f[cands]
    try:
        var = np.diagonal(np.linalg.inv(mm), axis1=1, axis2=2)
    except np.linalg.LinAlgError:  # a singular trial: evaluate one by one
        var = np.full((len(cands), m.shape[0]), np.inf)
        for i, c in enumerate(cands):
            try:
                var[i] = np.diag(np.linalg.inv(mm[i]))
            except np.linalg.LinAlgError:
                pass
    return np.max(var[:, idx] / t2[idx][None], axis=1)


def exact_design(info, precision, target_sd, *, joints=None, design: OptimalDesign | None = None,
                 max_extra: int = 50, exchanges: int = 40, pairs: bool = False) -> np.ndarray:
    r"""An exact design: integer counts (K,) whose linearised variances meet every target.

    The approximate optimum's measure u (:func:`optimal_design`) is rounded to
    n = ⌈N*⌉ experiments (Pukelsheim–Rieder efficient rounding,
    :meth:`OptimalDesign.rounded`); while a target is missed, the candidate of the pool
    that lowers max_j Var_j / s_j² most is added (greedy repair); then exchange steps
    (Fedorov-type, on the worst ratio ρ = max_j Var_j / s_j²): drop a unit whose removal
    keeps ρ ≤ 1, else move one unit from the support to the pool candidate that lowers ρ
    most, as long as ρ falls. ``pairs``: then also try every pair of units for one
    replacement candidate that keeps ρ ≤ 1 (two-for-one; O(n²K) inversions, for limits
    rather than for every planning step). The result meets the targets with
    Σ counts ≥ ⌈N*⌉ (N* bounds every exact design from below); Σ counts − N* bounds the
    integrality cost from above.
    """
    f = np.asarray(info, dtype=np.float64)
    k, n = f.shape[0], f.shape[1]
    p = 0.5 * (np.asarray(precision, dtype=np.float64) + np.asarray(precision, dtype=np.float64).T)
    t2 = _targets(n, target_sd, joints)
    idx = np.flatnonzero(np.isfinite(t2))
    d = optimal_design(f, p, target_sd, joints=joints) if design is None else design
    counts = d.rounded()
    if idx.size == 0 or d.n_experiments <= 0:
        return counts
    rho = _ratios(p, f, counts, t2, idx)
    every = np.arange(k)
    extra = 0
    while rho > 1.0 + 1e-9 and extra < max_extra:  # greedy repair over the whole pool
        r = _ratios_after(p, f, counts, t2, idx, every)
        c = int(np.argmin(r))
        counts[c] += 1
        rho, extra = float(r[c]), extra + 1
    for _ in range(exchanges):
        sup = np.flatnonzero(counts > 0)
        if sup.size == 0:
            break
        r_drop = _ratios_after(p, f, counts, t2, idx, sup, sign=-1.0)
        if np.min(r_drop) <= 1.0 + 1e-9:  # a unit to spare: drop the one that costs least
            c = int(sup[np.argmin(r_drop)])
            counts[c] -= 1
            rho = float(np.min(r_drop))
            continue
        # exchange: remove the unit whose loss hurts least, add the best pool candidate
        c_out = int(sup[np.argmin(r_drop)])
        counts[c_out] -= 1
        r_add = _ratios_after(p, f, counts, t2, idx, every)
        r_add[c_out] = np.inf
        c_in = int(np.argmin(r_add))
        if r_add[c_in] < rho - 1e-12:
            counts[c_in] += 1
            rho = float(r_add[c_in])
        else:
            counts[c_out] += 1
            break
    improved = pairs
    while improved:
        improved = False
        units = np.repeat(np.flatnonzero(counts), counts[counts > 0])
        for a in range(units.size):
            for b in range(a + 1, units.size):
                trial = counts.copy()
                trial[units[a]] -= 1
                trial[units[b]] -= 1
                r = _ratios_after(p, f, trial, t2, idx, every)
                if r.min() <= 1.0 + 1e-9:
                    trial[int(np.argmin(r))] += 1
                    counts, improved = trial, True
                    break
            if improved:
                break
    return counts


def minimax_design(info, precision, n_experiments: float, *, joints=None, target_sd=1.0):
    r"""At fixed N: min over design measures w of max_j [(P + N Σ_c w_c F_c)⁻¹]_jj / s_j².

    .. math:: \min_{w \ge 0,\ \mathbf 1^T w = 1,\ t} t \quad \text{s.t.} \quad
              \begin{bmatrix} P + N \sum_c w_c F_c & e_j / s_j \\ e_j^T / s_j & t \end{bmatrix} \succeq 0

    over the whole pool (one Clarabel SDP; meant for small pools and checks). Returns
    (t*, w (K,)).
    """
    import cvxpy as cp

    f = np.asarray(info, dtype=np.float64)
    p = np.asarray(precision, dtype=np.float64)
    k, n = f.shape[0], f.shape[1]
    t2 = _targets(n, target_sd, joints)
    idx = np.flatnonzero(np.isfinite(t2))
    w = cp.Variable(k, nonneg=True)
    t = cp.Variable()
    mat = 0.5 * (p + p.T) + float(n_experiments) * cp.reshape(f.reshape(k, n * n).T @ w, (n, n), order="C")
    mat = 0.5 * (mat + mat.T)
    cons = [cp.sum(w) == 1]
    for j in idx:
        e = np.zeros((n, 1))
        e[j, 0] = 1.0 / math.sqrt(t2[j])
        cons.append(cp.bmat([[mat, e], [e.T, cp.reshape(t, (1, 1), order="C")]]) >> 0)
    prob = cp.Problem(cp.Minimize(t), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    return float(t.value), np.clip(np.asarray(w.value, dtype=np.float64), 0.0, None)


def bisect_n(info, precision, target_sd, *, joints=None, n_max: float = 1e4, rtol: float = 1e-6):
    """The smallest N whose minimax value (:func:`minimax_design`) is ≤ 1, by bisection.

    Returns (N, [(N_i, t_i), ...] the evaluated points). A check of :func:`optimal_design`
    (the same N* without bisection).
    """
    hist = []

    def val(nn):
        t, _ = minimax_design(info, precision, nn, joints=joints, target_sd=target_sd)
        hist.append((float(nn), t))
        return t

    lo, hi = 0.0, 1.0
    if val(lo) <= 1.0:
        return 0.0, hist
    while val(hi) > 1.0:
        lo, hi = hi, 2.0 * hi
        if hi > n_max:
            raise ConfigurationError(f"bisect_n: no N <= {n_max:g} meets the target")
    while hi - lo > rtol * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if val(mid) > 1.0 else (lo, mid)
    return hi, hist


def _pool_matrices(rig, q):
    h = design_matrices(rig.robot, rig.sensors, q, list(rig.loads))  # (C, L, M, n) whitened
    return h.reshape(-1, h.shape[-2], h.shape[-1])


def design_limit(rig, q, log_k, prior, *, target: float = 0.10, prob: float = 0.95, joints=None) -> OptimalDesign:
    """The limit: N* of the pool ``q`` × the rig's loads at the stiffness ``log_k`` (n,) (or
    draws (S, n)) with the prior ``prior`` (a Prior, or an (n, n) precision), every joint
    (or ``joints``: leave out those :func:`stiffbayes.design.proposals.unexcitable_joints`
    names) to the stopping rule's width."""
    n = rig.robot.n_joints
    if hasattr(prior, "log_k_sd"):
        p = np.diag(1.0 / np.broadcast_to(np.asarray(prior.log_k_sd, dtype=np.float64), (n,)) ** 2)
    else:
        p = np.asarray(prior, dtype=np.float64)
    f = information_matrices(_pool_matrices(rig, np.asarray(q, dtype=np.float64)), log_k)
    return optimal_design(f, p, target_log_sd(target, prob), joints=joints)


#: how :func:`plan_design` chooses the next experiment (``support[0]``): "exact" (default) —
#: of the exact design's candidates (:func:`exact_design`), the one that lowers the worst
#: joint's Var_j / s_j² most now; "weight" — the largest weight of the approximate design
PLAN_PICK = "exact"


def plan_design(draws, rig, q, *, target: float = 0.10, prob: float = 0.95, joints=None, n_draws: int = 64, seed: int = 0,
                h=None, pick: str | None = None) -> tuple[OptimalDesign, np.ndarray]:
    r"""The plan for the experiments still needed under the current posterior.

    ``draws`` (S, n) log-k draws: P = Cov(draws)⁻¹, F_c averaged over a random subset
    of ``n_draws`` draws. Each joint's target sd is the rule's width
    (:func:`target_log_sd`), tightened where the empirical half-width of the draws is
    wider than their sd implies (a skewed or heavy-tailed marginal):
    s_j = s · min(1, sd_j / (asinh(h_j) / z)). ``h``: the pool's whitened design
    matrices (K, M, n), if already computed. Returns (design, (K, n, n) information).

    ``pick`` (default :data:`PLAN_PICK`) orders ``design.support`` so that its first entry
    is the next experiment. "weight": the largest u_c. "exact": the approximate measure
    has more support points than experiments when N* is small (≈ 11 points for N* ≈ 5-8
    on the demo rig), so taking the largest weight step by step rounds it badly; the
    exact design (rounded, repaired, exchanged: :func:`exact_design`, kept in
    ``design.counts``) is the plan, and of its candidates the one that lowers
    ρ = max_j Var_j / s_j² most is measured first — the joint furthest from its width
    gets its information early, while the posterior it is planned under is still wide.
    """
    from statistics import NormalDist  # the stdlib's: scipy.stats costs ~0.5 s of import

    pick = PLAN_PICK if pick is None else pick
    if pick not in ("exact", "weight"):
        raise ConfigurationError(f"argument 'pick': expected 'exact' or 'weight', got {pick!r}")
    n = rig.robot.n_joints
    d = np.asarray(draws, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != n or d.shape[0] < 2:
        raise ConfigurationError(f"argument 'draws': expected (S >= 2, {n}) log-k draws, got shape {d.shape}")
    rng = np.random.default_rng(seed)
    sub = d if d.shape[0] <= n_draws else d[rng.choice(d.shape[0], int(n_draws), replace=False)]
    hh = _pool_matrices(rig, np.asarray(q, dtype=np.float64)) if h is None else np.asarray(h)
    f = information_matrices(hh, sub)
    cov = np.atleast_2d(np.cov(d, rowvar=False))
    p = np.linalg.inv(0.5 * (cov + cov.T))
    z = NormalDist().inv_cdf(0.5 * (1.0 + prob))
    k = np.exp(d)
    lo, med, hi = np.quantile(k, [(1 - prob) / 2, 0.5, (1 + prob) / 2], axis=0)
    sd_emp = np.arcsinh((hi - lo) / (2 * med)) / z
    s = target_log_sd(target, prob) * np.minimum(1.0, np.sqrt(np.diag(cov)) / np.maximum(sd_emp, 1e-300))
    des = optimal_design(f, p, s, joints=joints)
    if pick == "exact" and des.support.size:
        counts = exact_design(f, p, s, joints=joints, design=des)
        cands = np.flatnonzero(counts)
        if cands.size:
            t2 = _targets(n, s, joints)
            idx = np.flatnonzero(np.isfinite(t2))
            r = _ratios_after(p, f, np.zeros_like(counts), t2, idx, cands)
            first = int(cands[np.argmin(r)])
            des = dataclasses.replace(des, support=np.concatenate([[first], des.support[des.support != first]]).astype(des.support.dtype),
                                      counts=counts)
    return des, f

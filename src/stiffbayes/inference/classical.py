r"""The thesis's two classical identification methods, faithful including their weaknesses.

Both use the linear VJM model of seed 000 §3.2: rigid links, joints linear torsional
springs, K_C neglected (eq. 90), the measured deflection is the loaded − unloaded
reading.

**Adopted method (Dumas et al., seed 000 §3.2.2, eq. 94-103).** With the compliances
x = [1/k_1 .. 1/k_n]ᵀ (95), a test at pose q with wrench w deflects the TCP by
δd = J K⁻¹ Jᵀ w (94) = A x (97) with

.. math:: A_{ij} = J_{ij} \sum_l J_{lj} w_l \qquad (98)

i.e. A = J diag(Jᵀw). For a partial sensor the rows are the sensor's linear model,
A = S(q) diag(Jᵀw) (:func:`stiffbayes.mechanics.sensors.design_matrix`). Stacking the tests
B = [A_1; ..; A_T] (100), c = [δd_1; ..; δd_T] (101) gives B x = c (99), solved by
least squares (102):

.. math:: x_0 = (B^T B)^{-1} B^T c \qquad (103)

Here rows are weighted by 1/σ when every reading has a σ (from the table's ``sigma``
column or the sensor's σ); with equal σ that is exactly (103). The covariance is
σ² (BᵀB)⁻¹: with the data's σ when known, else σ̂² = ‖r‖²/(M − rank) from the
residuals. k = 1/x, with the delta-method sd(k) = sd(x)/x².

**Developed method (seed 000 §3.3, eq. 104-105).** One 6-D test gives the joint
deflections from the TCP screw, δq = J⁻¹ δd (104), and the torques τ = Jᵀw (64); then

.. math:: k_j = \tau_j / \delta q_j \qquad (105)

With a sensor that reads fewer than n components the thesis (§5.3, eq. 121) takes
six *similar* configurations, one component each, and solves

.. math:: \delta x_j = \{J_{11} .. J_{16}\}_j\, \delta\theta, \qquad j = 1..6 \qquad (121)

for one δθ *assumed common to the six tests*. Here consecutive tests (sorted by
experiment id) are grouped until a group has at least n readings; each group gives
one δθ (least squares on the stacked sensor rows S(q_j)) and one k = τ̄/δθ with τ̄
the mean torque of the group. A full 6-D test is a group of one and reproduces
(104-105) exactly. The common-δθ assumption is the method's weakness: different
poses under the same load deflect differently, so the estimate is biased.

**Identifiability.** A joint whose column of B (or of a group's S) is zero — a sensor
that cannot see the joint (a point on its axis), or a load that puts no torque on it
(a hanging mass about a vertical axis) — or that lies in the null space of a
rank-deficient B is reported ``identified=False`` with NaN stiffness and a note,
never a number. Columns are normalised before the rank test, so units do not matter.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from stiffbayes.errors import ConfigurationError, DataError
from stiffbayes.kinematics.chain import jacobian_base
from stiffbayes.mechanics import sensors as _sensors

__all__ = ["ClassicalResult", "fit_classical", "dumas", "developed", "METHODS"]

#: the method names accepted by :func:`fit_classical`
METHODS = ("dumas", "developed")

#: a column whose normalised norm is below this is zero (the joint is not seen)
ZERO_COLUMN_RTOL = 1e-9
#: singular values below this fraction of the largest (normalised columns) are zero
RANK_RTOL = 1e-10


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class ClassicalResult:
    """Result of a classical identification (immutable; arrays are read-only).

    Attributes
    ----------
    method : "dumas" or "developed"
    stiffness : (n,) k_j [Nm/rad]; NaN where not identified
    stiffness_sd : (n,) delta-method standard deviation of k_j; NaN where unknown
    compliance : (n,) x_j = 1/k_j [rad/Nm]; NaN where not identified
    compliance_cov : (n, n) covariance of x; NaN rows/columns where not identified
    residuals : (M,) reading − model, SI, in table row order
    identified : (n,) bool
    notes : tuple of str, what the method assumed or could not do
    per_test_stiffness : (G, n) the developed method's k per test group (eq. 105);
        (0, n) for the Dumas method
    sigma_source : "data" (σ of the readings), "residuals" (σ̂ from the fit) or
        "none" (no degree of freedom left: covariance NaN)
    dof : residual degrees of freedom (readings − rank)
    """

    method: str
    stiffness: np.ndarray
    stiffness_sd: np.ndarray
    compliance: np.ndarray
    compliance_cov: np.ndarray
    residuals: np.ndarray
    identified: np.ndarray
    notes: tuple = ()
    per_test_stiffness: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    sigma_source: str = "none"
    dof: int = 0

    def to_dict(self) -> dict:
        """JSON-ready dict (NaN -> None) for reports and ``stiffbayes fit --json``."""

        def clean(a):
            a = np.asarray(a)
            if a.dtype == bool:
                return a.tolist()
            return [clean(x) for x in a] if a.ndim else (None if not np.isfinite(a) else float(a))

        return {
            "method": self.method,
            "stiffness": clean(self.stiffness),
            "stiffness_sd": clean(self.stiffness_sd),
            "compliance": clean(self.compliance),
            "compliance_cov": clean(self.compliance_cov),
            "identified": self.identified.tolist(),
            "notes": list(self.notes),
            "per_test_stiffness": clean(self.per_test_stiffness),
            "sigma_source": self.sigma_source,
            "dof": int(self.dof),
            "rms_residual": float(np.sqrt(np.mean(self.residuals**2))) if self.residuals.size else None,
        }


# ------------------------------------------------------------------- linear algebra
def _solve(b, c, *, rtol_zero=ZERO_COLUMN_RTOL, rtol_rank=RANK_RTOL):
    r"""Least squares B x = c with column normalisation and an identifiability test.

    Returns (x, cov_unit, identified, zero, rank) where cov_unit = (BᵀB)⁺ (unit σ)
    restricted to identified joints (NaN elsewhere), ``zero`` marks zero columns.
    Joint j is identified when e_j lies in the row space of B (then e_jᵀx is the
    same for every least-squares solution: an estimable function).
    """
    m, n = b.shape
    scale = np.linalg.norm(b, axis=0)
    zero = scale <= rtol_zero * (scale.max() if scale.size and scale.max() > 0 else 1.0)
    if scale.max(initial=0.0) == 0.0:
        zero = np.ones(n, dtype=bool)
    nz = ~zero
    x = np.full(n, np.nan)
    cov = np.full((n, n), np.nan)
    identified = np.zeros(n, dtype=bool)
    if not nz.any():
        return x, cov, identified, zero, 0, np.zeros(n)
    bn = b[:, nz] / scale[nz]
    u, s, vt = np.linalg.svd(bn, full_matrices=True)
    keep = s > rtol_rank * s[0]
    rank = int(keep.sum())
    v = vt.T
    v_null = v[:, rank:]
    estimable = np.linalg.norm(v_null, axis=1) < 1e-6 if v_null.size else np.ones(nz.sum(), bool)
    coef = (u[:, :rank].T @ c) / s[:rank]
    xn = v[:, :rank] @ coef  # minimum-norm solution in normalised coordinates
    covn = (v[:, :rank] / s[:rank] ** 2) @ v[:, :rank].T
    x_all = np.zeros(n)
    x_all[nz] = xn / scale[nz]
    cov_all = np.zeros((n, n))
    idx = np.flatnonzero(nz)
    cov_all[np.ix_(idx, idx)] = covn / np.outer(scale[nz], scale[nz])
    identified[idx[estimable]] = True
    x[identified] = x_all[identified]
    cov[np.ix_(identified, identified)] = cov_all[np.ix_(identified, identified)]
    return x, cov, identified, zero, rank, x_all


def _stiffness_from_compliance(x, cov):
    with np.errstate(divide="ignore", invalid="ignore"):
        k = 1.0 / x
        sd = np.sqrt(np.diag(cov)) / x**2
    return k, sd


def _joint_list(mask) -> str:
    return ", ".join(str(j + 1) for j in np.flatnonzero(mask))


# ------------------------------------------------------------------- table -> rows
def _row_models(dataset):
    """Per reading: design-matrix row H (M, n) and sensor-Jacobian row S (M, n);
    per experiment: torques τ = Jᵀw (E, n); per reading: σ (M,) (NaN if unknown)."""
    arr = dataset.arrays()
    robot = dataset.meta.robot
    n = robot.n_joints
    m_rows = arr.value.shape[0]
    h = np.zeros((m_rows, n))
    s_rows = np.zeros((m_rows, n))
    sigma = np.array(arr.sigma, dtype=np.float64)
    q = arr.q
    w = arr.wrench
    jac = None
    for si, name in enumerate(arr.sensor_names):
        rows = np.flatnonzero(arr.sensor == si)
        if rows.size == 0:
            continue
        sensor = dataset.meta.sensors[name]
        jac, sj = _jacobians(robot, sensor, q)  # (E, 6, n), (E, m, n)
        exp, comp = arr.experiment[rows], arr.component[rows]
        s_rows[rows] = sj[exp, comp]
        h[rows] = s_rows[rows] * np.einsum("eij,ei->ej", jac, w)[exp]  # H = S diag(Jᵀw), eq. 98
        sens_sigma = getattr(sensor, "sigma", None)
        if sens_sigma is not None and float(sens_sigma) > 0:
            missing = rows[np.isnan(sigma[rows])]
            sigma[missing] = float(sens_sigma)
    if jac is None:
        jac, _ = _jacobians(robot, _sensors.JointEncoders(n), q)
    tau = np.einsum("eij,ei->ej", jac, w)  # τ = Jᵀw, seed 000 eq. 64
    return arr, h, s_rows, tau, sigma


#: poses per call of the compiled kernel (the last chunk is padded): one compilation
#: per robot and sensor type, whatever the number of tests
_CHUNK = 64


@eqx.filter_jit
def _jacobians_kernel(robot, sensor, q):
    return jacobian_base(robot, q), _sensors.sensor_jacobian(robot, sensor, q)


def _without_sigma(sensor):
    """The sensor with σ replaced by 0 (σ does not enter S; one compilation for any σ)."""
    if not hasattr(sensor, "sigma"):
        return sensor
    return eqx.tree_at(lambda s: s.sigma, sensor, jnp.zeros(()), is_leaf=lambda x: x is None)


def _jacobians(robot, sensor, q):
    """(J (E, 6, n), S (E, m, n)) in chunks of :data:`_CHUNK` poses (pure; batched by vmap)."""
    sensor = _without_sigma(sensor)
    e = q.shape[0]
    pad = (-e) % _CHUNK
    qp = np.concatenate([q, np.zeros((pad, q.shape[1]))]) if pad else q
    outs = [_jacobians_kernel(robot, sensor, jnp.asarray(qp[i : i + _CHUNK])) for i in range(0, qp.shape[0], _CHUNK)]
    jac = np.concatenate([np.asarray(o[0]) for o in outs])[:e]
    sj = np.concatenate([np.asarray(o[1]) for o in outs])[:e]
    return jac, sj


def _weights(sigma):
    """Row weights 1/σ if every reading has a σ > 0, else ones (eq. 102 unweighted)."""
    if sigma.size and np.all(np.isfinite(sigma)) and np.all(sigma > 0):
        return 1.0 / sigma, True
    return np.ones_like(sigma), False


# ------------------------------------------------------------------- the methods
def dumas(dataset) -> ClassicalResult:
    r"""Dumas et al.'s least squares on all readings (seed 000 eq. 97-103).

    B x = c with one row per reading, B rows = S(q) diag(J(q)ᵀw) (eq. 98, 100),
    c = the readings (101); x₀ = (BᵀB)⁻¹Bᵀc (103); Cov(x₀) = σ²(BᵀB)⁻¹.
    See the module docstring for weighting, σ and identifiability.
    """
    arr, h, _, tau, sigma = _row_models(dataset)
    n = dataset.n_joints
    c = arr.value
    wts, known = _weights(sigma)
    x, cov_unit, identified, zero, rank, x_all = _solve(h * wts[:, None], c * wts)
    resid = c - h @ x_all
    dof = c.size - rank
    notes = ["linear VJM model, K_C neglected (seed 000 eq. 90, 94)"]
    if known:
        cov = cov_unit
        source = "data"
        if dof > 0:
            chi2 = float(np.sum((resid * wts) ** 2) / dof)
            notes.append(f"weighted by the readings' σ; reduced chi-square {chi2:.3g}")
    elif dof > 0:
        s2 = float(np.sum(resid**2) / dof)
        cov = cov_unit * s2
        source = "residuals"
        notes.append(f"σ not known for every reading: unweighted least squares (eq. 102), σ̂ = {np.sqrt(s2):.3g} from the residuals")
    else:
        cov = np.full((n, n), np.nan)
        source = "none"
        notes.append("as many unknowns as readings and no σ: no residual to estimate the covariance")
    _identification_notes(notes, identified, zero, tau, arr)
    return _result("dumas", x, cov, identified, notes, resid, np.zeros((0, n)), source, dof)


def _groups(arr, n):
    """Consecutive experiments (sorted) grouped until each group has >= n readings."""
    counts = np.bincount(arr.experiment, minlength=arr.q.shape[0])
    groups, current, total = [], [], 0
    for e in range(arr.q.shape[0]):
        if counts[e] == 0:
            continue
        current.append(e)
        total += counts[e]
        if total >= n:
            groups.append(current)
            current, total = [], 0
    return groups, current


def developed(dataset) -> ClassicalResult:
    r"""The thesis's developed method (seed 000 eq. 104-105) and its one-component variant (121).

    Per test group g (module docstring): δθ_g from the stacked sensor rows
    S(q_j) δθ = y_j (eq. 104 for one 6-D test, eq. 121 for six one-component tests),
    torques τ̄_g = mean_j J(q_j)ᵀ w_j (eq. 64), k_g = τ̄_g / δθ_g (eq. 105).
    Over G groups: x = mean_g (δθ_g / τ̄_g); Cov(x) = sample covariance / G when
    G >= 2 (the spread between tests, which is how the thesis judged its results);
    for one group, the σ of the readings (or of the residuals) propagated through
    the least squares. k = 1/x, sd by the delta method.
    """
    arr, _, s_rows, tau, sigma = _row_models(dataset)
    n = dataset.n_joints
    c = arr.value
    groups, leftover = _groups(arr, n)
    notes = ["linear VJM model, K_C neglected (seed 000 eq. 90); δq from the readings (104), k = τ/δq (105)"]
    if not groups:
        raise DataError(
            f"{dataset.meta.source or 'dataset'}: the developed method needs at least {n} readings "
            f"(one 6-D test or {n} one-component tests); the table has {c.size}"
        )
    if leftover:
        notes.append(f"{len(leftover)} trailing test(s) with fewer than {n} readings in total were not used")
    if any(len(g) > 1 for g in groups):
        size = max(len(g) for g in groups)
        notes.append(
            f"eq. 121 variant: up to {size} tests per group share one δθ (the thesis's assumption of "
            "similar configurations; biased when the poses differ)"
        )
    exp_of_group = np.full(arr.q.shape[0], -1)
    for gi, g in enumerate(groups):
        exp_of_group[g] = gi
    row_group = exp_of_group[arr.experiment]
    wts, known = _weights(sigma)
    x_g = np.full((len(groups), n), np.nan)
    ok_g = np.zeros((len(groups), n), dtype=bool)
    resid = np.zeros_like(c)
    blind_any = np.zeros(n, dtype=bool)
    no_torque_any = np.zeros(n, dtype=bool)
    single_cov = None
    dof_total = 0
    for gi, g in enumerate(groups):
        rows = np.flatnonzero(row_group == gi)
        s_g = s_rows[rows] * wts[rows, None]
        dq, cov_unit, ident, zero, rank, dq_all = _solve(s_g, c[rows] * wts[rows])
        resid[rows] = c[rows] - s_rows[rows] @ dq_all
        dof_total += rows.size - rank
        tau_g = tau[g].mean(axis=0)
        loaded = np.abs(tau_g) > ZERO_COLUMN_RTOL * np.abs(tau_g).max(initial=0.0)
        blind_any |= zero
        no_torque_any |= ~loaded
        ok = ident & loaded
        with np.errstate(divide="ignore", invalid="ignore"):
            x_g[gi, ok] = dq[ok] / tau_g[ok]
        ok_g[gi] = ok
        if len(groups) == 1:
            single_cov = (cov_unit, tau_g, rows.size - rank, rows)
    identified = ok_g.any(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        per_test_k = np.where(ok_g, 1.0 / x_g, np.nan)
    x = np.full(n, np.nan)
    cov = np.full((n, n), np.nan)
    counts = ok_g.sum(axis=0)
    for j in np.flatnonzero(identified):
        x[j] = x_g[ok_g[:, j], j].mean()
    source = "none"
    if len(groups) >= 2:
        both = ok_g[:, :, None] & ok_g[:, None, :]
        nb = both.sum(axis=0)
        dev = np.where(ok_g, x_g - x, 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            cov_s = np.einsum("gi,gj->ij", dev, dev) / (nb - 1)
            cov = np.where(nb >= 2, cov_s / nb, np.nan)
        source = "groups"
        notes.append(f"{len(groups)} test groups: covariance from their spread (sample covariance / G)")
        if np.any(identified & (counts < 2)):
            notes.append(f"joint(s) {_joint_list(identified & (counts < 2))} identified in one group only: sd unknown")
    else:
        cov_unit, tau_g, dof, rows = single_cov
        dq_cov = None
        if known:
            dq_cov, source = cov_unit, "data"
        elif dof > 0:
            s2 = float(np.sum(resid[rows] ** 2) / dof)
            dq_cov, source = cov_unit * s2, "residuals"
        else:
            notes.append("one test, as many unknowns as readings and no σ: no covariance")
        if dq_cov is not None:
            with np.errstate(divide="ignore", invalid="ignore"):
                cov = dq_cov / np.outer(tau_g, tau_g)
    if np.any(blind_any & ~identified):
        notes.append(f"joint(s) {_joint_list(blind_any & ~identified)}: the sensor cannot see their rotation (zero column): not identified")
    if np.any(no_torque_any & ~identified & ~blind_any):
        notes.append(f"joint(s) {_joint_list(no_torque_any & ~identified & ~blind_any)}: the load puts no torque on them (τ_j = 0): not identified")
    rest = ~identified & ~blind_any & ~no_torque_any
    if np.any(rest):
        notes.append(f"joint(s) {_joint_list(rest)}: the tests' sensor rows are rank deficient (eq. 121 system singular): not identified")
    return _result("developed", x, cov, identified, notes, resid, per_test_k, source, dof_total)


def _result(method, x, cov, identified, notes, resid, per_test_k, source, dof) -> ClassicalResult:
    """Mask the unidentified joints, turn compliances into stiffness (delta method), freeze."""
    x, cov = _mask(x, cov, identified)
    k, sd = _stiffness_from_compliance(x, cov)
    _sign_notes(notes, x, identified)
    return ClassicalResult(
        method=method,
        stiffness=_frozen(k),
        stiffness_sd=_frozen(sd),
        compliance=_frozen(x),
        compliance_cov=_frozen(cov),
        residuals=_frozen(resid),
        identified=_frozen_bool(identified),
        notes=tuple(notes),
        per_test_stiffness=_frozen(per_test_k),
        sigma_source=source,
        dof=int(dof),
    )


def _mask(x, cov, identified):
    x = np.where(identified, x, np.nan)
    cov = np.where(identified[:, None] & identified[None, :], cov, np.nan)
    return x, cov


def _frozen_bool(a):
    a = np.array(a, dtype=bool, copy=True)
    a.setflags(write=False)
    return a


def _identification_notes(notes, identified, zero, tau, arr):
    no_torque = np.all(np.abs(tau) <= ZERO_COLUMN_RTOL * np.abs(tau).max(initial=0.0), axis=0)
    z_t = zero & no_torque
    z_s = zero & ~no_torque
    if z_t.any():
        notes.append(f"joint(s) {_joint_list(z_t)}: no test puts a torque on them (τ_j = 0 in every test, e.g. a hanging mass about a vertical axis): not identified")
    if z_s.any():
        notes.append(f"joint(s) {_joint_list(z_s)}: the sensor cannot see their rotation in any test (zero column of B): not identified")
    rd = ~identified & ~zero
    if rd.any():
        notes.append(f"joint(s) {_joint_list(rd)}: B is rank deficient, these compliances cannot be separated: not identified")


def _sign_notes(notes, x, identified):
    bad = identified & ~(x > 0)
    if bad.any():
        notes.append(f"joint(s) {_joint_list(bad)}: estimated compliance <= 0, the stiffness is not physical (noise or model error larger than the deflection)")


def fit_classical(dataset, method: str = "dumas") -> ClassicalResult:
    """Identify the joint stiffness with one of the thesis's methods.

    Parameters
    ----------
    dataset : stiffbayes.data.table.Dataset or path
        The measurement table (a path is read with :func:`stiffbayes.data.table.read_table`).
    method : "dumas" | "developed"
        ``dumas``: :func:`dumas` (seed 000 eq. 97-103); ``developed``: :func:`developed`
        (eq. 104-105, 121).
    """
    from stiffbayes.data.table import Dataset, read_table

    if not isinstance(dataset, Dataset):
        dataset = read_table(dataset)
    if method == "dumas":
        return dumas(dataset)
    if method == "developed":
        return developed(dataset)
    raise ConfigurationError(f"argument 'method': must be one of {', '.join(METHODS)}, got {method!r}")

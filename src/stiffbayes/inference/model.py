r"""The numpyro model of a stiffness campaign (DESIGN §8), as a plain function.

Parameters θ_j = log k_j (k in Nm/rad), compliances x_j = 1/k_j = e^{-θ_j}. Every
reading i (one scalar, loaded − unloaded, DESIGN §7) of sensor s(i) at experiment
e(i) is

.. math:: y_i = c_{l(i)}\, \big(H x\big)_i + \varepsilon_i, \qquad
          H = S(q_e)\, \mathrm{diag}\big(J(q_e)^T w_e\big)

for the linear forward model (seed 000 eq. 94-98, generalised to partial sensors by
:func:`stiffbayes.mechanics.sensors.design_matrix`), or the exact differential reading
``predict_exact(q_unloaded, q_loaded)`` of the exact equilibrium
(:func:`stiffbayes.mechanics.elastostatics.deflection_exact`, DESIGN §5) for
``forward="exact"``.

- Prior: :class:`stiffbayes.inference.priors.Prior` (log k_j ~ N(μ_j, s_j²), default μ =
  log of ``robot.nominal_stiffness``, s = log 10).
- Noise: ε_i ~ N(0, σ_i²) (``likelihood="normal"``) or Student-t with ν = 4 degrees
  of freedom and scale σ_i (``"student_t"``: outliers, harmonic-drive lost motion).
  σ_i is the row's ``sigma`` column if present, else the sensor's sidecar ``sigma``,
  else the sensor's inferred σ_s ~ LogNormal(log σ_med, t²) (or HalfNormal,
  :mod:`stiffbayes.inference.priors`).
- Measured loads: when the table gives the wrench's sd (``sd_fx_N .. sd_mz_Nm``), the
  true load is latent and integrated out (:mod:`stiffbayes.inference.measured_loads`).
- Uncertain load: with ``load_scale_sd`` set, each load case l (one of the
  sidecar's ``[loads.NAME]`` matched to the experiment's wrench, else experiments
  whose applied force has the same magnitude, e.g. one hanging mass) has a factor
  c_l ~ LogNormal(0, load_scale_sd²) multiplying its force; otherwise c = 1.

The data enter through a :class:`Design` — an immutable pytree of arrays built once
from a data set (:func:`design_from_dataset`). Its rows are padded to a bucketed
length (a power of two, at least 16) with a mask, so that a campaign that adds a
reading at a time does not recompile the jitted fits at every step.

Joints whose column of H carries no information (Fisher information of log k_j from
the data below 1e-3 of the prior's, e.g. a zero column) are flagged
``identified=False``: they keep their prior and are never reported as measured.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from stiffbayes._buckets import MIN_BUCKET, bucket
from stiffbayes._validate import device_array
from stiffbayes.errors import ConfigurationError, DataError
from stiffbayes.inference.priors import Prior

__all__ = [
    "Design",
    "stiffness_model",
    "design_from_rows",
    "design_from_dataset",
    "design_from_arrays",
    "identified_joints",
    "design_rows",
    "predict_mean",
    "bucket_size",
    "STUDENT_T_NU",
    "IDENTIFIED_INFO_RATIO",
]

#: degrees of freedom of the Student-t likelihood
STUDENT_T_NU = 4.0
#: a joint is identified when the data's Fisher information on log k_j exceeds this
#: fraction of the prior's (1 / s_j²)
IDENTIFIED_INFO_RATIO = 1e-3
#: rows and poses are padded to at least this many (one compiled shape for a whole
#: demo-sized campaign: its 3..60 readings all fit 64)
_MIN_BUCKET = MIN_BUCKET
_HALFNORMAL_MEDIAN = 0.6744897501960817


def bucket_size(m: int, minimum: int = _MIN_BUCKET) -> int:
    """Padded length for ``m`` rows: the next power of two, at least ``minimum``
    (:func:`stiffbayes._buckets.bucket` without its upper limit: a fit's rows are always padded)."""
    return bucket(m, minimum, maximum=None)


class _Names(tuple):
    """A tuple of names that compares (and hashes) by length only.

    Used for the static name fields of :class:`Design`: the names label results but
    never enter the traced maths, so two data sets with the same shapes but other
    sensor names share one compiled sampler.
    """

    def __eq__(self, other):
        return isinstance(other, tuple) and len(self) == len(other)

    def __ne__(self, other):
        return not self.__eq__(other)

    def __hash__(self):
        return hash(("_Names", len(self)))


class Design(eqx.Module):
    r"""The data of one fit as arrays (immutable pytree; rows padded to a bucket).

    Attributes
    ----------
    H : (M, n) linear model rows, value ≈ H x with x = 1/k [reading unit per rad/Nm]
    value : (M,) differential readings [SI]
    sensor : (M,) index into ``sensor_names``
    sigma : (M,) known noise sd of each row [SI] (1 where inferred or padding)
    sigma_known : (M,) bool, the row's σ is known
    sigma_slot : (M,) index into the inferred sensors (``infer_names``)
    infer_override : (S_inf,) index of each inferred sensor's entry in
        ``prior.sigma_overrides`` (-1: the prior's default σ prior)
    load_case : (M,) index of the row's load case (0..L-1)
    load_case_real : (L,) bool, the load cases that exist (L is padded to a bucket)
    mask : (M,) bool, real row (False = padding)
    identified : (n,) bool, the data inform log k_j
    experiment, component : (M,) int, the row's experiment and sensor component
    q : (E, n) experiment poses [rad]; force_base (E, 3) [N]; offset_tool (E, 3) [m]
        (the applied force and its tool-frame point) — only for ``forward="exact"``,
        else a (1, ·) placeholder so that the shapes do not depend on the data set
    robot : the robot (None for a design built from rows alone)
    sensors : the sensors (tuple, order of ``sensor_names``) for ``forward="exact"``
    extra : dict of the arrays of a model other than vjm, or of nuisance terms
        (:func:`stiffbayes.inference.models.attach_model`); None for vjm
    load_noise : (M, 6, n) L_i = D_e^{1/2} T_i of a measured load
        (:mod:`stiffbayes.inference.measured_loads`), None when every load is nominal
    sensor_names, infer_names : static tuples of names (compared by length only)
    n_load_cases : static int, padded number of load cases L
    """

    H: jnp.ndarray
    value: jnp.ndarray
    sensor: jnp.ndarray
    sigma: jnp.ndarray
    sigma_known: jnp.ndarray
    sigma_slot: jnp.ndarray
    infer_override: jnp.ndarray
    load_case: jnp.ndarray
    load_case_real: jnp.ndarray
    mask: jnp.ndarray
    identified: jnp.ndarray
    experiment: jnp.ndarray
    component: jnp.ndarray
    q: jnp.ndarray
    force_base: jnp.ndarray
    offset_tool: jnp.ndarray
    robot: object = None
    sensors: tuple = ()
    extra: object = None
    load_noise: object = None
    sensor_names: tuple = eqx.field(static=True, default=())
    infer_names: tuple = eqx.field(static=True, default=())
    n_load_cases: int = eqx.field(static=True, default=1)

    @property
    def n_joints(self) -> int:
        """Number of joints n."""
        return int(self.H.shape[1])

    @property
    def n_rows(self) -> int:
        """Number of real (unpadded) readings."""
        return int(np.sum(np.asarray(self.mask)))

    @property
    def n_padded(self) -> int:
        """Padded number of rows M."""
        return int(self.H.shape[0])

    @property
    def n_load_cases_real(self) -> int:
        """Number of load cases in the data (unpadded)."""
        return int(np.sum(np.asarray(self.load_case_real)))

    @property
    def has_geometry(self) -> bool:
        """Whether the design carries the exact model's geometry (``forward="exact"``)."""
        return bool(self.sensors)

    def rows(self) -> np.ndarray:
        """Indices of the real rows (numpy)."""
        return np.flatnonzero(np.asarray(self.mask))

    def with_values(self, value) -> "Design":
        """The same design with other readings (unpadded (m,) or padded (M,))."""
        v = np.zeros(self.n_padded)
        value = np.asarray(value, dtype=np.float64)
        v[self.rows() if value.shape[0] != self.n_padded else slice(None)] = value
        return eqx.tree_at(lambda d: d.value, self, jnp.asarray(v))


# ------------------------------------------------------------------------ building
def identified_joints(H, sigma, prior: Prior, *, ratio: float = IDENTIFIED_INFO_RATIO) -> np.ndarray:
    r"""Joints the data inform: Fisher information on log k_j at the prior median.

    .. math:: I_j = \sum_i \big(H_{ij}\, x_{0,j} / \sigma_i\big)^2, \qquad
              \text{identified} \iff I_j > \text{ratio} / s_j^2

    with x_0 = e^{-μ} the prior-median compliance and s_j the prior width. A zero
    column of H (a joint the experiments cannot see) gives I_j = 0.
    """
    H = np.asarray(H, dtype=np.float64)
    x0 = np.exp(-np.asarray(prior.log_k_mean))
    info = np.sum((H * x0[None, :] / np.asarray(sigma)[:, None]) ** 2, axis=0)
    return info > ratio / np.asarray(prior.log_k_sd) ** 2


def _load_cases(force_norm: np.ndarray) -> np.ndarray:
    """Group experiments by applied force magnitude (9 significant digits)."""
    key = np.array([float(f"{f:.9g}") for f in force_norm])
    _, inv = np.unique(key, return_inverse=True)
    return inv.astype(np.int32)


def design_from_rows(
    H,
    value,
    *,
    prior: Prior,
    sensor=None,
    sigma=None,
    sensor_names=("sensor",),
    load_case=None,
    experiment=None,
    component=None,
    q=None,
    force_base=None,
    offset_tool=None,
    robot=None,
    sensors=(),
    pad: bool | int = True,
    load_noise=None,
) -> Design:
    """Build a :class:`Design` from linear rows (the core builder; SI units).

    Parameters
    ----------
    H : (m, n) rows of the linear model; value : (m,) readings
    prior : the prior (used for the σ placeholder of the identifiability test)
    sensor : (m,) sensor index (default 0); sigma : (m,) known σ, NaN = infer
    load_case : (m,) load-case index (default all 0)
    load_noise : (m, 6, n), optional, a measured load's rows (:mod:`stiffbayes.inference.measured_loads`)
    pad : True (bucketed length), False (no padding) or an explicit length
    """
    H = np.asarray(H, dtype=np.float64)
    if H.ndim != 2:
        raise ConfigurationError(f"argument 'H': expected shape (m, n), got {H.shape}")
    m, n = H.shape
    prior.check_joints(n, where="argument 'prior'")
    value = np.asarray(value, dtype=np.float64).reshape(-1)
    if value.shape != (m,):
        raise ConfigurationError(f"argument 'value': expected {m} readings, got {value.shape}")
    if not (np.all(np.isfinite(H)) and np.all(np.isfinite(value))):
        raise DataError("design: non-finite value in the readings or the linear model")
    sensor = np.zeros(m, np.int32) if sensor is None else np.asarray(sensor, np.int32)
    sigma = np.full(m, np.nan) if sigma is None else np.asarray(sigma, dtype=np.float64).reshape(-1)
    if np.any(sigma[np.isfinite(sigma)] <= 0):
        raise DataError("design: a known noise sd sigma must be > 0")
    names = tuple(str(s) for s in sensor_names)
    known = np.isfinite(sigma)
    infer_names = tuple(names[s] for s in sorted(set(sensor[~known].tolist())))
    slot_of = {nm: i for i, nm in enumerate(infer_names)}
    slot = np.array([slot_of.get(names[s], 0) for s in sensor], dtype=np.int32)
    load_case = np.zeros(m, np.int32) if load_case is None else np.asarray(load_case, np.int32)
    n_cases = int(load_case.max()) + 1 if m else 1
    l_size = bucket_size(n_cases, minimum=4) if pad is not False else n_cases
    over = [o[0] for o in prior.sigma_overrides]
    infer_override = np.array([over.index(nm) if nm in over else -1 for nm in infer_names], dtype=np.int32)
    med, _ = prior.sigma_arrays(names)
    sigma_for_id = np.where(known, sigma, med[sensor] if m else 1.0)
    ident = identified_joints(H, sigma_for_id, prior)
    experiment = np.zeros(m, np.int32) if experiment is None else np.asarray(experiment, np.int32)
    component = np.zeros(m, np.int32) if component is None else np.asarray(component, np.int32)
    geometry = q is not None and len(sensors) > 0
    q = np.asarray(q, np.float64) if geometry else np.zeros((1, n))
    force_base = np.asarray(force_base, np.float64) if geometry else np.zeros((1, 3))
    offset_tool = np.asarray(offset_tool, np.float64) if geometry else np.zeros((1, 3))

    size = m if pad is False else (bucket_size(m) if pad is True else int(pad))
    if size < m:
        raise ConfigurationError(f"argument 'pad': {size} rows is fewer than the {m} readings")
    e_size = q.shape[0] if (pad is False or not geometry) else bucket_size(q.shape[0])

    def padrows(a, fill):
        out = np.full((size,) + a.shape[1:], fill, dtype=a.dtype)
        out[:m] = a
        return device_array(out)

    def padexp(a):
        out = np.zeros((e_size,) + a.shape[1:], dtype=a.dtype)
        out[: a.shape[0]] = a
        if a.shape[0] and e_size > a.shape[0]:
            out[a.shape[0]:] = a[0]  # a valid pose, never read (keeps the exact solver finite)
        return device_array(out)

    return Design(
        H=padrows(H, 0.0),
        value=padrows(value, 0.0),
        sensor=padrows(sensor, 0),
        sigma=padrows(np.where(known, sigma, 1.0), 1.0),
        sigma_known=padrows(known, True),
        sigma_slot=padrows(slot, 0),
        infer_override=device_array(infer_override),
        load_case=padrows(load_case, 0),
        load_case_real=device_array(np.arange(l_size) < n_cases),
        mask=padrows(np.ones(m, bool), False),
        identified=device_array(ident),
        experiment=padrows(experiment, 0),
        component=padrows(component, 0),
        q=padexp(q),
        force_base=padexp(force_base),
        offset_tool=padexp(offset_tool),
        robot=robot,
        sensors=tuple(sensors) if geometry else (),
        load_noise=None if load_noise is None else padrows(np.asarray(load_noise, np.float64), 0.0),
        sensor_names=_Names(names),
        infer_names=_Names(infer_names),
        n_load_cases=max(l_size, 1),
    )


def _force_and_point(robot, q, wrench, loads=None):
    r"""The applied force f (base frame) and its tool point r of every experiment.

    Each experiment whose wrench equals ``wrench_base(robot, load, q)`` of one of the
    sidecar's ``loads`` (to 1e-9 relative) gets that load's exact (f, r)
    (:func:`stiffbayes.mechanics.loads.force_and_offset`). Otherwise (f, r) is recovered from
    the wrench: m = r_b × f with r_b = R r, and the point of the line of action
    nearest the TCP is r_b = f × m / |f|². That is exact for the linear model; for
    the exact model it misplaces r along f, which changes the moment only at second
    order (through the deflection's rotation).

    Returns
    -------
    force (E, 3), offset_tool (E, 3), case (E,) int load-case index (the matched
    load's index, else groups of equal force magnitude)
    """

    q = np.asarray(q, dtype=np.float64)
    wrench = np.asarray(wrench, dtype=np.float64)
    e = q.shape[0]
    f_out = np.zeros((e, 3))
    r_out = np.zeros((e, 3))
    case = np.full(e, -1, dtype=np.int64)
    matched = np.zeros(e, bool)
    if loads and e:
        from stiffbayes.mechanics.loads import force_and_offset, wrench_base

        for li, load in enumerate(dict(loads).values()):
            w_l = np.asarray(wrench_base(robot, load, q))
            ok = np.all(np.abs(w_l - wrench) <= 1e-9 * (np.abs(wrench) + 1.0), axis=1) & ~matched
            if np.any(ok):
                f, r = force_and_offset(robot, load)
                f_out[ok], r_out[ok], case[ok] = np.asarray(f), np.asarray(r), li
                matched |= ok
    f_rec, r_rec = _reconstruct_force_point(robot, q, wrench)
    f_out[~matched], r_out[~matched] = f_rec[~matched], r_rec[~matched]
    if np.any(~matched):
        base = int(case.max()) + 1 if np.any(matched) else 0
        case[~matched] = base + _load_cases(np.linalg.norm(f_rec[~matched], axis=1))
    _, case = np.unique(case, return_inverse=True)
    return f_out, r_out, case.astype(np.int32).reshape(-1)


def _reconstruct_force_point(robot, q, wrench):
    """(f, r_tool) from the wrench alone (see :func:`_force_and_point`)."""
    from stiffbayes.kinematics.chain import fk

    f = wrench[:, :3]
    mom = wrench[:, 3:]
    f2 = np.sum(f * f, axis=1)
    safe = np.where(f2 > 0, f2, 1.0)
    r_base = np.cross(f, mom) / safe[:, None]
    rot = np.asarray(fk(robot, q))[:, :3, :3]
    r_tool = np.einsum("eji,ej->ei", rot, r_base)
    return f, r_tool


_DM_JIT = None


def design_rows(robot, sensor, q, wrench) -> np.ndarray:
    """:func:`stiffbayes.mechanics.sensors.design_matrix` at poses (E, n), jitted, (E, m, n) numpy.

    The batch is padded to a bucketed size (power of two, at least 4) so that one
    compilation per sensor type and bucket serves every campaign step.
    """
    global _DM_JIT
    if _DM_JIT is None:  # a traced program: a warm process loads it from disk (stiffbayes._traces)
        from stiffbayes._traces import traced
        from stiffbayes.kinematics import _native
        from stiffbayes.mechanics.sensors import design_matrix

        _DM_JIT = traced("design_rows", design_matrix, custom_calls=(_native.TARGET,), prepare=_native.available)
    q = np.asarray(q, dtype=np.float64)
    wrench = np.asarray(wrench, dtype=np.float64)
    e = q.shape[0]
    size = bucket_size(e)
    qp = np.concatenate([q, np.repeat(q[:1], size - e, axis=0)]) if size > e else q
    wp = np.concatenate([wrench, np.zeros((size - e, 6))]) if size > e else wrench
    return np.asarray(_DM_JIT(robot, sensor, device_array(qp), device_array(wp)))[:e]


def design_from_arrays(
    robot, sensors: dict, arrays, prior: Prior, *, sigma=None, loads=None, forward="linear", pad=True, where="data"
) -> Design:
    """Build a :class:`Design` from a data set's :class:`~stiffbayes.data.table.DesignArrays`.

    ``sensors`` maps name -> sensor model (``sensor.sigma`` None = infer). ``sigma``
    (dict name -> float) overrides the sidecar's σ of some sensors. ``forward="exact"``
    keeps the experiments' geometry (poses, forces, sensors) for the exact model.
    The rows of H
    come from :func:`stiffbayes.mechanics.sensors.design_matrix` of each sensor at every
    experiment (one batched call per sensor), gathered by (experiment, component).
    """
    names = tuple(arrays.sensor_names)
    missing = [s for s in names if s not in sensors]
    if missing:
        raise DataError(f"{where}: the table names sensor {missing[0]!r}, which the sidecar does not define")
    sigma = dict(sigma or {})
    for s in sigma:
        if s not in names:
            raise ConfigurationError(f"argument 'sigma': unknown sensor {s!r} (the data has {', '.join(names)})")
    q = np.asarray(arrays.q, dtype=np.float64)
    wrench = np.asarray(arrays.wrench, dtype=np.float64)
    exp_idx = np.asarray(arrays.experiment, dtype=np.int64)
    sens_idx = np.asarray(arrays.sensor, dtype=np.int64)
    comp = np.asarray(arrays.component, dtype=np.int64)
    value = np.asarray(arrays.value, dtype=np.float64)
    row_sigma = np.asarray(arrays.sigma, dtype=np.float64).copy()
    n = robot.n_joints
    H = np.zeros((value.shape[0], n))
    for si, name in enumerate(names):
        rows = np.flatnonzero(sens_idx == si)
        if rows.size == 0:
            continue
        sensor = sensors[name]
        mcomp = sensor.n_components
        if np.any(comp[rows] >= mcomp) or np.any(comp[rows] < 0):
            raise DataError(f"{where}: sensor {name!r} has {mcomp} components, a row has component {int(comp[rows].max())}")
        used = np.unique(exp_idx[rows])
        h = design_rows(robot, sensor, q[used], wrench[used])  # (E_s, m, n)
        pos = np.searchsorted(used, exp_idx[rows])
        H[rows] = h[pos, comp[rows]]
        fixed = sigma.get(name, None if sensor.sigma is None else float(sensor.sigma))
        if fixed is not None:
            if not np.isfinite(fixed) or fixed <= 0:
                raise ConfigurationError(f"sensor {name!r}: sigma must be > 0 for a fit, got {fixed}")
            absent = rows[~np.isfinite(row_sigma[rows])]
            row_sigma[absent] = fixed
            if name in sigma:
                row_sigma[rows] = fixed
    if np.any(np.isfinite(row_sigma) & (row_sigma <= 0)):
        i = int(np.argmax(np.isfinite(row_sigma) & (row_sigma <= 0)))
        raise DataError(f"{where}: row {i}: sigma must be > 0 for a fit, got {row_sigma[i]}")
    force, point, cases = _force_and_point(robot, q, wrench, loads)
    from stiffbayes.inference.measured_loads import load_noise_rows

    noise = load_noise_rows(robot, sensors, names, q, getattr(arrays, "wrench_sd", None), exp_idx, sens_idx, comp, where=where)
    return design_from_rows(
        H,
        value,
        prior=prior,
        sensor=sens_idx,
        sigma=row_sigma,
        sensor_names=names,
        load_case=cases[exp_idx],
        experiment=exp_idx,
        component=comp,
        q=q if forward == "exact" else None,
        force_base=force,
        offset_tool=point,
        robot=robot,
        sensors=tuple(_strip_sigma(sensors[s]) for s in names) if forward == "exact" else (),
        pad=pad,
        load_noise=noise,
    )


def _strip_sigma(sensor):
    """The sensor with sigma=None (the design keeps σ in its own arrays)."""
    if getattr(sensor, "sigma", None) is None:
        return sensor
    return eqx.tree_at(lambda s: s.sigma, sensor, None, is_leaf=lambda x: x is None)


def design_from_dataset(dataset, prior: Prior, *, sigma=None, forward="linear", pad=True) -> Design:
    """:func:`design_from_arrays` of a :class:`stiffbayes.data.table.Dataset`."""
    meta = dataset.meta
    where = str(getattr(meta, "source", None) or "data")
    return design_from_arrays(
        meta.robot,
        dict(meta.sensors),
        dataset.arrays(),
        prior,
        sigma=sigma,
        loads=getattr(meta, "loads", None),
        forward=forward,
        pad=pad,
        where=where,
    )


# --------------------------------------------------------------------- forward model
#: fixed-point iterations of the exact equilibrium (module docstring of _equilibrium)
EXACT_ITERATIONS = 6


def _equilibrium(robot, q, force, offset, k, *, gravity=True, iterations=EXACT_ITERATIONS):
    r"""Exact static deflection by fixed-point iteration (one pose), shape (n,).

    Solves the equilibrium of :func:`stiffbayes.mechanics.elastostatics.deflection_exact`,

    .. math:: K\,\delta q = J(q+\delta q)^T\, w(q+\delta q) + 	au_g(q+\delta q)

    (seed 000 eq. 64-67 at the deflected pose) by δq_{t+1} = K⁻¹ τ(q + δq_t) from
    δq_0 = K⁻¹ τ(q). The iteration contracts at the rate ρ = ‖K⁻¹ ∂τ/∂q‖ (the
    geometric-stiffening ratio of eq. 87-92, ~1e-3 for a UR5 near its nominal
    stiffness), so 6 iterations reach ρ⁶ ≈ 1e-18 relative error; unrolled, it is
    cheap to differentiate (NUTS gradients, Laplace Hessians), unlike an implicit
    root-finder solve.
    """
    from stiffbayes.kinematics.chain import fk, jacobian_base
    from stiffbayes.mechanics.elastostatics import gravity_torques
    from stiffbayes.mechanics.loads import wrench_from_pose

    def tau(qq):
        w = wrench_from_pose(fk(robot, qq), force, offset)
        t = jacobian_base(robot, qq).T @ w
        return t + gravity_torques(robot, qq) if gravity else t

    def step(dq, _):
        return tau(q + dq) / k, None

    dq, _ = jax.lax.scan(step, tau(q) / k, None, length=iterations)
    return dq


def _exact_readings(design: Design, k, load_scale, *, gravity: bool = True):
    r"""Exact differential readings of every row (M,), through the exact equilibrium.

    For each experiment e: δq_u is the unloaded (gravity-only) sag, δq_l the
    deflection under the load c_l f_e at its tool point r_e plus gravity
    (:func:`_equilibrium`); the reading is ``predict_exact(q + δq_u, q + δq_l)``
    (DESIGN §5) — what :class:`stiffbayes.hardware.sim.SimulatedRobot` measures.
    """
    from stiffbayes.mechanics.sensors import predict_exact

    robot = design.robot
    exp_case = jnp.zeros(design.q.shape[0], jnp.int32).at[design.experiment].set(design.load_case)
    scale = load_scale[exp_case]
    zero = jnp.zeros(3)

    def one(q, f, r, c):
        # unloaded (gravity only) and loaded states in one batched solve
        forces = jnp.stack([zero, c * f])
        offsets = jnp.stack([zero, r])
        dq = jax.vmap(lambda ff, rr: _equilibrium(robot, q, ff, rr, k, gravity=gravity))(forces, offsets)
        return q + dq[0], q + dq[1]

    q_u, q_l = jax.vmap(one)(design.q, design.force_base, design.offset_tool, scale)
    out = jnp.zeros(design.value.shape[0])
    for si, sensor in enumerate(design.sensors):
        pred = predict_exact(robot, sensor, q_u, q_l)  # (E, m_s)
        comp = jnp.clip(design.component, 0, pred.shape[1] - 1)
        vals = pred[design.experiment, comp]
        out = jnp.where(design.sensor == si, vals, out)
    return out


def predict_mean(design: Design, log_k, load_scale=None, *, forward: str = "linear"):
    r"""Noise-free readings (M,) for log-stiffness ``log_k`` (n,).

    Linear: c_{l(i)} (H x)_i with x = e^{-log k} (seed 000 eq. 97); exact: see
    :func:`_exact_readings`.
    """
    if forward == "linear":
        mean = design.H @ jnp.exp(-log_k)
        return mean if load_scale is None else mean * load_scale[design.load_case]
    if forward == "exact":
        if design.robot is None or not design.sensors:
            raise ConfigurationError("forward='exact' needs a design built with forward='exact' from a data set (robot and sensors)")
        if load_scale is None:
            load_scale = jnp.ones(design.n_load_cases)
        return _exact_readings(design, jnp.exp(log_k), load_scale)
    raise ConfigurationError(f"argument 'forward': must be 'linear' or 'exact', got {forward!r}")


def _compliance_prior_logdensity(prior: Prior, log_k):
    r"""log N(x; m, v) + log|dx/dθ| for x = e^{-θ} (truncation to x > 0 is implicit)."""
    import numpyro.distributions as dist  # numpyro only where a model is traced (a warm process loads programs)

    mu, s = prior.log_k_mean, prior.log_k_sd
    mean = jnp.exp(-mu + 0.5 * s**2)
    sd = mean * jnp.sqrt(jnp.expm1(s**2))
    x = jnp.exp(-log_k)
    return jnp.sum(dist.Normal(mean, sd).log_prob(x) - log_k)


def _sigma_prior(prior: Prior, design: Design):
    """σ prior of the inferred sensors, per ``design.infer_override`` (traceable)."""
    import numpyro.distributions as dist

    idx = design.infer_override
    if prior.sigma_overrides:
        o_med = jnp.asarray([o[1] for o in prior.sigma_overrides])
        o_lsd = jnp.asarray([o[2] for o in prior.sigma_overrides])
        safe = jnp.clip(idx, 0, len(prior.sigma_overrides) - 1)
        med = jnp.where(idx >= 0, o_med[safe], prior.sigma_median)
        lsd = jnp.where(idx >= 0, o_lsd[safe], prior.sigma_log_sd)
    else:
        med = jnp.broadcast_to(prior.sigma_median, idx.shape)
        lsd = jnp.broadcast_to(prior.sigma_log_sd, idx.shape)
    if prior.sigma_family == "lognormal":
        return dist.LogNormal(jnp.log(med), lsd).to_event(1)
    return dist.HalfNormal(med / _HALFNORMAL_MEDIAN).to_event(1)


def stiffness_model(
    design: Design,
    prior: Prior,
    *,
    likelihood: str = "normal",
    forward: str = "linear",
    load_scale_sd: float | None = None,
    nu: float = STUDENT_T_NU,
    observations=None,
    model: str = "vjm",
    nuisance: tuple = (),
):
    r"""The numpyro model (module docstring for the equations).

    Sample sites: ``log_k`` (n,), ``sigma`` (one per inferred sensor, in the order of
    ``design.infer_names``), ``load_scale`` (one per padded load case, only with
    ``load_scale_sd``; padding cases have no data and keep their prior), ``obs`` (M, masked to the real rows); deterministic ``k``.
    ``observations=None`` draws readings from the prior predictive (used by SBC).
    ``model`` / ``nuisance``: :mod:`stiffbayes.inference.models` (``"vjm"`` and no
    nuisance: the model above, unchanged; the others need ``design.extra``).
    """
    import numpyro


    import numpyro.distributions as dist

    n = design.H.shape[1]
    if prior.space == "log_k":
        log_k = numpyro.sample("log_k", dist.Normal(prior.log_k_mean, prior.log_k_sd).to_event(1))
    elif prior.space == "compliance":
        log_k = numpyro.sample("log_k", dist.ImproperUniform(dist.constraints.real_vector, (), (n,)))
        numpyro.factor("compliance_prior", _compliance_prior_logdensity(prior, log_k))
    else:  # pragma: no cover - Prior validates
        raise ConfigurationError(f"prior.space: unknown {prior.space!r}")
    numpyro.deterministic("k", jnp.exp(log_k))
    if load_scale_sd is not None:
        load_scale = numpyro.sample("load_scale", dist.LogNormal(0.0, load_scale_sd).expand([design.n_load_cases]).to_event(1))
    else:
        load_scale = None
    if design.infer_names:
        sigma_inf = numpyro.sample("sigma", _sigma_prior(prior, design))
        sig = jnp.where(design.sigma_known, design.sigma, sigma_inf[design.sigma_slot])
    else:
        sig = design.sigma
    if model == "vjm" and not nuisance:
        mean = predict_mean(design, log_k, load_scale, forward=forward)
    else:  # the models of issue 12 (their own sample sites)
        from stiffbayes.inference.models import model_mean

        mean = model_mean(design, log_k, load_scale, model=model, nuisance=nuisance)
    if design.load_noise is not None:  # a measured load: its error integrated out (measured_loads)
        from stiffbayes.inference.measured_loads import correlation_logdensity, marginal_variance

        if observations is not None and likelihood == "normal":
            numpyro.factor("load_noise", correlation_logdensity(design, observations, mean, sig, log_k, load_scale))
        sig = jnp.sqrt(marginal_variance(design, log_k, sig, load_scale))
    if likelihood == "normal":
        noise = dist.Normal(mean, sig)
    elif likelihood == "student_t":
        noise = dist.StudentT(nu, mean, sig)
    else:
        raise ConfigurationError(f"argument 'likelihood': must be 'normal' or 'student_t', got {likelihood!r}")
    with numpyro.plate("reading", design.value.shape[0]):
        numpyro.sample("obs", noise.mask(design.mask), obs=observations)


def check_options(likelihood: str, forward: str, load_scale_sd) -> None:
    """Refuse unknown model options with a one-line :class:`ConfigurationError`."""
    if likelihood not in ("normal", "student_t"):
        raise ConfigurationError(f"argument 'likelihood': must be 'normal' or 'student_t', got {likelihood!r}")
    if forward not in ("linear", "exact"):
        raise ConfigurationError(f"argument 'forward': must be 'linear' or 'exact', got {forward!r}")
    if load_scale_sd is not None and (not math.isfinite(float(load_scale_sd)) or float(load_scale_sd) <= 0):
        raise ConfigurationError(f"argument 'load_scale_sd': must be > 0, got {load_scale_sd}")

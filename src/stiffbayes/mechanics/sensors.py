r"""Sensor models: what an instrument reads at a pose, and for a deflection (DESIGN §6).

A sensor is an immutable pytree (``equinox.Module``) with a ``kind`` (class-level
str, the ``type`` key of the sidecar TOML, DESIGN §7), an ``n_components`` m and a
noise scale ``sigma`` (SI; ``None`` = "to be inferred"). ``sigma`` is the standard
deviation of one *differential* reading (loaded − unloaded), the ``value`` of the
measurement table.

Tracked point: s(q) = p(q) + R(q) r, with r = ``offset_tool`` (TCP frame) and
(R, p) = fk(q).

==================  ====  ======================================  ==========================
kind                m     absolute ``reading``                    linear model S(q) (m × n)
==================  ====  ======================================  ==========================
pose_tracker        6     [s; rotvec(R)]                          [J_s; J_ω]
point_tracker       3     s                                       J_s = J_v − [R r]× J_ω
wire_potentiometer  1     |s − a|  (a = ``anchor_base``)          uᵀ J_s, u = (s − a)/|s − a|
dial_gauge          1     e · s    (e = ``axis_base``, unit)      eᵀ J_s
joint_encoders      n     q (link side)                           I_n
==================  ====  ======================================  ==========================

The differential reading of the pose tracker is [s_l − s_u; log(R_l R_uᵀ)] (base
frame; see :func:`predict_exact` and :func:`differential`), whose linearisation is
the geometric Jacobian (seed 000 eq. 49-50, 68). With δq = K⁻¹ Jᵀ w (eq. 64-69) the
linear differential reading is linear in the compliances x = 1/k (eq. 95-98):

.. math:: y = S(q)\, \delta q = S(q)\, \mathrm{diag}(J(q)^T w)\, x = H x

which for a 6-D pose sensor at the TCP (S = J) is the thesis's A of eq. (97-98); for
partial sensors it is the same with the sensor's rows (the one-component variant,
eq. 121). A column of H that is zero is a joint the experiment cannot see
(:func:`blind_joints`).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from stiffbayes._validate import device_array, is_traced, vector3
from stiffbayes.errors import ConfigurationError, DataError
from stiffbayes.kinematics.chain import fk, jacobian_base
from stiffbayes.kinematics.transforms import log_so3, skew

__all__ = [
    "Sensor",
    "PoseTracker",
    "PointTracker",
    "WirePotentiometer",
    "DialGauge",
    "JointEncoders",
    "SENSOR_KINDS",
    "reading",
    "predict_exact",
    "differential",
    "sensor_jacobian",
    "predict_linear",
    "design_matrix",
    "blind_joints",
    "potentiometer_volts_to_metres",
    "potentiometer_metres_to_volts",
    "sensor_from_dict",
    "sensor_to_dict",
    "rotvec_from_matrix",
    "matrix_from_rotvec",
]


# ----------------------------------------------------------------- validation helpers
def _sigma(sigma, where):
    if sigma is None:
        return None
    if is_traced(sigma):
        return jnp.asarray(sigma, dtype=jnp.float64)
    try:
        s = np.asarray(sigma, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigurationError(f"{where}: argument 'sigma' must be a number or None (infer), got {sigma!r}") from None
    if s.shape != ():
        raise ConfigurationError(f"{where}: argument 'sigma' must be a scalar, got shape {s.shape}")
    if not np.isfinite(s) or s < 0:
        raise ConfigurationError(f"{where}: argument 'sigma' must be finite and >= 0, got {float(s)}")
    return device_array(float(s))


def _offset(offset_tool, where):
    if is_traced(offset_tool):
        return jnp.asarray(offset_tool, dtype=jnp.float64)
    return device_array(vector3(offset_tool, "offset_tool", where))


# ----------------------------------------------------------------------- sensor types
class Sensor(eqx.Module):
    """Base class of the sensor models (no fields; see the concrete classes)."""

    kind: ClassVar[str] = ""

    @property
    def n_components(self) -> int:  # pragma: no cover - overridden by every concrete sensor
        raise TypeError(f"{type(self).__name__} is abstract: use PoseTracker, PointTracker, WirePotentiometer, "
                        "DialGauge or JointEncoders")


class PoseTracker(Sensor):
    """6-D pose tracker of a tool point (components δx, δy, δz, δrx, δry, δrz, base frame).

    Parameters
    ----------
    offset_tool : (3,) tracked point in the TCP frame [m]
    sigma : float or None — sd of one differential component (m for 0-2, rad for 3-5)
    """

    offset_tool: jnp.ndarray
    sigma: jnp.ndarray | None
    kind: ClassVar[str] = "pose_tracker"

    def __init__(self, offset_tool=(0.0, 0.0, 0.0), sigma=None):
        self.offset_tool = _offset(offset_tool, "PoseTracker")
        self.sigma = _sigma(sigma, "PoseTracker")

    @property
    def n_components(self) -> int:
        return 6


class PointTracker(Sensor):
    """Laser-tracker reflector (or any 3-D point sensor) at a tool offset (3 components, base frame)."""

    offset_tool: jnp.ndarray
    sigma: jnp.ndarray | None
    kind: ClassVar[str] = "point_tracker"

    def __init__(self, offset_tool=(0.0, 0.0, 0.0), sigma=None):
        self.offset_tool = _offset(offset_tool, "PointTracker")
        self.sigma = _sigma(sigma, "PointTracker")

    @property
    def n_components(self) -> int:
        return 3


class WirePotentiometer(Sensor):
    """Wire potentiometer: wire from a fixed anchor (base frame) to a tool point; reads |s − a|.

    The thesis's LX-PA sensor (seed 000 §4.1.2); volts to metres with
    :func:`potentiometer_volts_to_metres` (eq. 112). The differential reading is the
    exact change of distance |s_l − a| − |s_u − a| (not its projection).

    ``range_m`` = (lo, hi) [m], optional: the anchor–attachment distances |s − a| over
    which the wire measures (its stroke, from the datasheet, less a margin). A rig with
    it refuses every pose and every motion that would take the wire outside
    (:class:`stiffbayes.hardware.envelope.Envelope` ``wires``): pulling a wire past its stroke
    breaks the sensor.
    """

    anchor_base: jnp.ndarray
    offset_tool: jnp.ndarray
    sigma: jnp.ndarray | None
    range_m: tuple | None = eqx.field(static=True, default=None)
    kind: ClassVar[str] = "wire_potentiometer"

    def __init__(self, anchor_base, offset_tool=(0.0, 0.0, 0.0), sigma=None, range_m=None):
        where = "WirePotentiometer"
        self.anchor_base = jnp.asarray(anchor_base, dtype=jnp.float64) if is_traced(anchor_base) else jnp.asarray(vector3(anchor_base, "anchor_base", where))
        self.offset_tool = _offset(offset_tool, where)
        self.sigma = _sigma(sigma, where)
        self.range_m = _wire_range(range_m, where)

    @property
    def n_components(self) -> int:
        return 1


def _wire_range(r, where):
    if r is None:
        return None
    try:
        a = np.asarray(r, dtype=np.float64)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != (2,) or not np.all(np.isfinite(a)) or not 0.0 <= a[0] < a[1]:
        raise ConfigurationError(f"{where}: 'range_m' must be [lo, hi] metres with 0 <= lo < hi, got {r!r}")
    return (float(a[0]), float(a[1]))


class DialGauge(Sensor):
    """Dial gauge (or any 1-D probe) along a fixed unit axis e (base frame); reads e · s."""

    axis_base: jnp.ndarray
    offset_tool: jnp.ndarray
    sigma: jnp.ndarray | None
    kind: ClassVar[str] = "dial_gauge"

    def __init__(self, axis_base, offset_tool=(0.0, 0.0, 0.0), sigma=None):
        where = "DialGauge"
        if is_traced(axis_base):
            e = jnp.asarray(axis_base, dtype=jnp.float64)
            self.axis_base = e / jnp.linalg.norm(e)
        else:
            e = vector3(axis_base, "axis_base", where)
            norm = float(np.linalg.norm(e))
            if norm < 1e-12:
                raise ConfigurationError(f"{where}: argument 'axis_base' is a zero vector, expected a direction")
            self.axis_base = jnp.asarray(e if abs(norm - 1.0) <= 1e-12 else e / norm)
        self.offset_tool = _offset(offset_tool, where)
        self.sigma = _sigma(sigma, where)

    @property
    def n_components(self) -> int:
        return 1


class JointEncoders(Sensor):
    """Link-side joint encoders (secondary encoders after the gear): read the link-side q.

    The differential reading is the joint deflection δq itself (n components).
    """

    n: int = eqx.field(static=True)
    sigma: jnp.ndarray | None
    kind: ClassVar[str] = "joint_encoders"

    def __init__(self, n, sigma=None):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ConfigurationError(f"JointEncoders: argument 'n' must be a positive integer, got {n!r}")
        self.n = int(n)
        self.sigma = _sigma(sigma, "JointEncoders")

    @property
    def n_components(self) -> int:
        return self.n


SENSOR_KINDS = {c.kind: c for c in (PoseTracker, PointTracker, WirePotentiometer, DialGauge, JointEncoders)}



def _check_sensor(robot, sensor):
    if not isinstance(sensor, Sensor):
        raise ConfigurationError(f"argument 'sensor': expected a sensor model, got {type(sensor).__name__}")
    if isinstance(sensor, JointEncoders) and sensor.n != robot.n_joints:
        raise ConfigurationError(f"argument 'sensor': JointEncoders(n={sensor.n}) on a robot with {robot.n_joints} joints")


def _check_joint_array(robot, x, name):
    if is_traced(x):
        return jnp.asarray(x)
    a = np.asarray(x, dtype=np.float64)
    n = robot.n_joints
    if a.ndim == 0 or a.shape[-1] != n:
        raise ConfigurationError(f"argument {name!r}: last dimension must be {n} (joints of {robot.name!r}), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigurationError(f"argument {name!r}: non-finite value")
    return jnp.asarray(a)


def _check_wrench(w):
    if is_traced(w):
        return jnp.asarray(w)
    a = np.asarray(w, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != 6:
        raise ConfigurationError(f"argument 'wrench': last dimension must be 6 ([f; m]), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigurationError("argument 'wrench': non-finite value")
    return jnp.asarray(a)


# ------------------------------------------------------------------------- rotations
def matrix_from_rotvec(w):
    r"""exp([w]×) by Rodrigues' formula, smooth at w = 0 (..., 3) -> (..., 3, 3)."""
    w = jnp.asarray(w, dtype=jnp.float64)
    t2 = jnp.sum(w * w, axis=-1)
    small = t2 < 1e-12
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    a = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - t2 / 24.0, (1.0 - jnp.cos(t)) / jnp.where(small, 1.0, t2))
    k = skew(w)
    return jnp.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def rotvec_from_matrix(r):
    r"""Rotation vector (axis · angle, angle in [0, π]) of a rotation matrix, robust everywhere.

    Through the unit quaternion (Shepperd's method: the largest of the four
    diagonal combinations), then w = 2 atan2(|v|, q_w) v / |v|; accurate near 0 and
    near π, unlike a trace-based log. ``matrix_from_rotvec(rotvec_from_matrix(R)) = R``.
    """
    r = jnp.asarray(r, dtype=jnp.float64)
    r00, r11, r22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    d21, d02, d10 = r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]
    s01, s02, s12 = r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1]
    t = jnp.stack([1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22], -1)
    s = 2.0 * jnp.sqrt(jnp.clip(t, 1e-30, None))  # 4 |q_i|
    cands = jnp.stack(
        [
            jnp.stack([s[..., 0] / 4, d21 / s[..., 0], d02 / s[..., 0], d10 / s[..., 0]], -1),
            jnp.stack([d21 / s[..., 1], s[..., 1] / 4, s01 / s[..., 1], s02 / s[..., 1]], -1),
            jnp.stack([d02 / s[..., 2], s01 / s[..., 2], s[..., 2] / 4, s12 / s[..., 2]], -1),
            jnp.stack([d10 / s[..., 3], s02 / s[..., 3], s12 / s[..., 3], s[..., 3] / 4], -1),
        ],
        -2,
    )
    idx = jnp.argmax(t, axis=-1)
    quat = jnp.take_along_axis(cands, idx[..., None, None], axis=-2)[..., 0, :]
    quat = jnp.where(quat[..., :1] < 0, -quat, quat)
    qw, v = quat[..., 0], quat[..., 1:]
    vn2 = jnp.sum(v * v, axis=-1)
    small = vn2 < 1e-24
    vn = jnp.sqrt(jnp.where(small, 1.0, vn2))
    factor = jnp.where(small, 2.0 / jnp.where(qw > 0, qw, 1.0), 2.0 * jnp.arctan2(vn, qw) / vn)
    return factor[..., None] * v


# -------------------------------------------------------------------------- readings
def _point(robot, sensor, q):
    t = fk(robot, q)
    r_base = jnp.einsum("...ij,j->...i", t[..., :3, :3], sensor.offset_tool)
    return t, t[..., :3, 3] + r_base, r_base


def reading(robot, sensor, q):
    r"""Absolute reading of ``sensor`` at the (link-side) configuration q, shape (..., m).

    pose tracker [s; rotvec(R)] (6), point tracker s (3), wire |s − a| (1), dial
    e · s (1), encoders q (n); s = p + R r the tracked point (module docstring).
    Take differential readings with :func:`differential`, not by subtraction, for the
    pose tracker.
    """
    _check_sensor(robot, sensor)
    return _reading_jit(robot, sensor, _check_joint_array(robot, q, "q"))


def _reading_raw(robot, sensor, q):
    if isinstance(sensor, JointEncoders):
        return q
    t, s, _ = _point(robot, sensor, q)
    if isinstance(sensor, PointTracker):
        return s
    if isinstance(sensor, PoseTracker):
        return jnp.concatenate([s, rotvec_from_matrix(t[..., :3, :3])], -1)
    if isinstance(sensor, WirePotentiometer):
        return jnp.linalg.norm(s - sensor.anchor_base, axis=-1)[..., None]
    if isinstance(sensor, DialGauge):
        return (s @ sensor.axis_base)[..., None]
    raise ConfigurationError(f"argument 'sensor': unknown sensor type {type(sensor).__name__}")


_reading_jit = _reading_raw  # eager: cheaper to trace than to compile per call site


def differential(sensor, unloaded, loaded):
    r"""Differential reading (loaded − unloaded) from two absolute readings, shape (..., m).

    For the pose tracker the rotation part is log(R_l R_uᵀ) with R = exp([w]×) of the
    two absolute rotation vectors (base frame); for every other sensor it is the
    plain difference. This is the ``value`` of the measurement table (DESIGN §7).
    """
    unloaded = jnp.asarray(unloaded, dtype=jnp.float64)
    loaded = jnp.asarray(loaded, dtype=jnp.float64)
    if isinstance(sensor, PoseTracker):
        dr = matrix_from_rotvec(loaded[..., 3:]) @ jnp.swapaxes(matrix_from_rotvec(unloaded[..., 3:]), -1, -2)
        return jnp.concatenate([loaded[..., :3] - unloaded[..., :3], log_so3(dr)], -1)
    return loaded - unloaded


def predict_exact(robot, sensor, q_unloaded, q_loaded):
    r"""Exact differential reading between two link-side configurations, shape (..., m).

    reading(q_loaded) − reading(q_unloaded); for the pose tracker
    [s_l − s_u; log(R_l R_uᵀ)] in the base frame. Through fk: no linearisation.
    """
    _check_sensor(robot, sensor)
    q_unloaded = _check_joint_array(robot, q_unloaded, "q_unloaded")
    q_loaded = _check_joint_array(robot, q_loaded, "q_loaded")
    return _exact_jit(robot, sensor, q_unloaded, q_loaded)


def _exact_jit(robot, sensor, q_unloaded, q_loaded):
    if isinstance(sensor, PoseTracker):
        tu, su, _ = _point(robot, sensor, q_unloaded)
        tl, sl, _ = _point(robot, sensor, q_loaded)
        dr = tl[..., :3, :3] @ jnp.swapaxes(tu[..., :3, :3], -1, -2)
        return jnp.concatenate([sl - su, log_so3(dr)], -1)
    return _reading_raw(robot, sensor, q_loaded) - _reading_raw(robot, sensor, q_unloaded)


def sensor_jacobian(robot, sensor, q):
    r"""Linear model S(q) = ∂(differential reading)/∂q at q, shape (..., m, n).

    With J = [J_v; J_ω] the TCP geometric Jacobian (seed 000 eq. 49-50) and
    r_b = R r the tool offset in the base frame, the tracked point moves with
    J_s = J_v − [r_b]× J_ω. Rows: pose [J_s; J_ω], point J_s, wire uᵀ J_s with
    u = (s − a)/|s − a|, dial eᵀ J_s, encoders I_n.
    """
    _check_sensor(robot, sensor)
    return _jacobian_jit(robot, sensor, _check_joint_array(robot, q, "q"))


def _jacobian_raw(robot, sensor, q):
    n = robot.n_joints
    if isinstance(sensor, JointEncoders):
        return jnp.broadcast_to(jnp.eye(n), q.shape[:-1] + (n, n))
    jac = jacobian_base(robot, q)
    _, s, r_base = _point(robot, sensor, q)
    j_s = jac[..., :3, :] - skew(r_base) @ jac[..., 3:, :]
    if isinstance(sensor, PointTracker):
        return j_s
    if isinstance(sensor, PoseTracker):
        return jnp.concatenate([j_s, jac[..., 3:, :]], -2)
    if isinstance(sensor, WirePotentiometer):
        d = s - sensor.anchor_base
        u = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
        return jnp.einsum("...i,...ij->...j", u, j_s)[..., None, :]
    if isinstance(sensor, DialGauge):
        return jnp.einsum("i,...ij->...j", sensor.axis_base, j_s)[..., None, :]
    raise ConfigurationError(f"argument 'sensor': unknown sensor type {type(sensor).__name__}")


_jacobian_jit = _jacobian_raw


def predict_linear(robot, sensor, q, dq):
    r"""First-order differential reading y ≈ S(q) δq, shape (..., m) (seed 000 eq. 68)."""
    _check_sensor(robot, sensor)
    q = _check_joint_array(robot, q, "q")
    dq = _check_joint_array(robot, dq, "dq")
    return _linear_jit(robot, sensor, q, dq)


def _linear_jit(robot, sensor, q, dq):
    return jnp.einsum("...ij,...j->...i", _jacobian_raw(robot, sensor, q), dq)


def design_matrix(robot, sensor, q, wrench):
    r"""Linear model in the compliances x = 1/k: y = H x, shape (..., m, n).

    .. math:: H = S(q)\, \mathrm{diag}\big(J(q)^T w\big), \qquad
              H_{ij} = S_{ij} \sum_l J_{lj} w_l

    seed 000 eq. (96-98) (there S = J, the 6-D pose of the TCP), generalised to
    partial sensors. ``wrench`` (..., 6) is [f; m] at the TCP, base frame.
    """
    _check_sensor(robot, sensor)
    return _design_jit(robot, sensor, _check_joint_array(robot, q, "q"), _check_wrench(wrench))


def _design_jit(robot, sensor, q, wrench):
    tau = jnp.einsum("...ij,...i->...j", jacobian_base(robot, q), wrench)
    return _jacobian_raw(robot, sensor, q) * tau[..., None, :]


def _as_sensor_list(sensors):
    if isinstance(sensors, Sensor):
        return [sensors]
    if isinstance(sensors, dict):
        return list(sensors.values())
    try:
        out = list(sensors)
    except TypeError:
        raise ConfigurationError(f"argument 'sensors': expected a sensor, a list or a dict of sensors, got {type(sensors).__name__}") from None
    if not out:
        raise ConfigurationError("argument 'sensors': no sensor given")
    return out


def blind_joints(robot, sensors, q, wrenches, rtol: float = 1e-9) -> np.ndarray:
    r"""Joints that the experiments cannot see: columns of the stacked H that are ~0.

    H is :func:`design_matrix` of every sensor at every experiment (q (E, n) with
    wrenches (E, 6), or broadcastable). Each sensor's block is scaled by its largest
    column norm (so that units do not matter); joint j is blind when its scaled
    column norm is <= ``rtol``. Examples: a point on joint j's axis when only joint
    j rotates; a hanging mass about a vertical axis (UR5 joint 1: the weight has no
    moment about a vertical axis, so a horizontal pull is needed to identify k_1).

    Returns
    -------
    (n,) numpy bool array, True where the joint's stiffness is not identifiable.
    """
    if not np.isfinite(rtol) or rtol < 0:
        raise ConfigurationError(f"argument 'rtol' must be finite and >= 0, got {rtol}")
    n = robot.n_joints
    total = np.zeros(n)
    for sensor in _as_sensor_list(sensors):
        h = np.asarray(design_matrix(robot, sensor, q, wrenches)).reshape(-1, n)
        col = np.linalg.norm(h, axis=0)
        scale = col.max()
        if scale > 0:
            total += (col / scale) ** 2
    return np.sqrt(total) <= rtol


# --------------------------------------------------------------- wire potentiometer
def _positive(x, name):
    v = np.asarray(x, dtype=np.float64)
    if v.shape != () or not np.isfinite(v) or v <= 0:
        raise ConfigurationError(f"argument {name!r} must be a positive finite number, got {x!r}")
    return float(v)


def potentiometer_volts_to_metres(v_out, v_supply, length):
    r"""Wire extension x [m] from the potentiometer's output voltage (seed 000 eq. 110-112).

    A voltage divider: R_x / R_L = x / L (110), V_o = (x / L) V_s (111), hence

    .. math:: x = \frac{L}{V_s} V_o \qquad (112)

    ``v_out`` [V] may be an array; ``v_supply`` [V] and ``length`` L [m] (the full
    stroke) must be positive. Differences of x are differences of wire length.
    """
    vs, L = _positive(v_supply, "v_supply"), _positive(length, "length")
    v = np.asarray(v_out, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        raise ConfigurationError("argument 'v_out': non-finite voltage")
    return (L / vs) * v


def potentiometer_metres_to_volts(x, v_supply, length):
    r"""Output voltage for a wire extension x (seed 000 eq. 111, 113: V_o / x = V_s / L)."""
    vs, L = _positive(v_supply, "v_supply"), _positive(length, "length")
    x = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(x)):
        raise ConfigurationError("argument 'x': non-finite extension")
    return (vs / L) * x


# ------------------------------------------------------------------ sidecar TOML keys
_KEYS = {
    "pose_tracker": {"type", "offset", "sigma"},
    "point_tracker": {"type", "offset", "sigma"},
    "wire_potentiometer": {"type", "offset", "anchor", "sigma", "range"},
    "dial_gauge": {"type", "offset", "axis", "sigma"},
    "joint_encoders": {"type", "n", "sigma"},
}


def _dict_vec3(d, key, where, *, required):
    if key not in d:
        if required:
            raise DataError(f"{where}: missing key {key!r}")
        return np.zeros(3)
    v = d[key]
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{where}: key {key!r} must be a list of 3 numbers, got {v!r}") from None
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise DataError(f"{where}: key {key!r} must be a list of 3 finite numbers, got {v!r}")
    return a


def sensor_from_dict(d: dict, *, n_joints: int | None = None, where: str = "sensor") -> Sensor:
    """Build a sensor from its sidecar-TOML table (DESIGN §7).

    Keys: ``type`` (pose_tracker | point_tracker | wire_potentiometer | dial_gauge |
    joint_encoders), ``offset`` [m, tool frame; default 0], ``anchor`` [m, base frame;
    wire], ``range`` [lo, hi] m (wire, optional: its measuring range of |s − a|),
    ``axis`` [unit, base frame; dial], ``n`` (encoders; defaults to
    ``n_joints``), ``sigma`` (SI number, or ``"infer"``; absent = infer). Unknown
    keys are refused. Errors are :class:`DataError` naming ``where`` and the key.
    """
    if not isinstance(d, dict):
        raise DataError(f"{where}: expected a table, got {type(d).__name__}")
    kind = d.get("type")
    if kind not in _KEYS:
        raise DataError(f"{where}: key 'type' must be one of {sorted(_KEYS)}, got {kind!r}")
    extra = sorted(set(d) - _KEYS[kind])
    if extra:
        raise DataError(f"{where}: unknown key {extra[0]!r} for a {kind}")
    sig = d.get("sigma", "infer")
    if isinstance(sig, str):
        if sig != "infer":
            raise DataError(f"{where}: key 'sigma' must be a number or \"infer\", got {sig!r}")
        sig = None
    elif isinstance(sig, bool) or not isinstance(sig, (int, float)) or not np.isfinite(sig) or sig < 0:
        raise DataError(f"{where}: key 'sigma' must be a finite number >= 0 or \"infer\", got {sig!r}")
    try:
        if kind == "joint_encoders":
            n = d.get("n", n_joints)
            if n is None:
                raise DataError(f"{where}: missing key 'n'")
            if isinstance(n, bool) or not isinstance(n, int) or n < 1:
                raise DataError(f"{where}: key 'n' must be a positive integer, got {n!r}")
            if n_joints is not None and n != n_joints:
                raise DataError(f"{where}: key 'n' is {n} but the robot has {n_joints} joints")
            return JointEncoders(n, sig)
        off = _dict_vec3(d, "offset", where, required=False)
        if kind == "pose_tracker":
            return PoseTracker(off, sig)
        if kind == "point_tracker":
            return PointTracker(off, sig)
        if kind == "wire_potentiometer":
            rng = d.get("range")
            if rng is not None:
                ok = isinstance(rng, list) and len(rng) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in rng)
                if not ok or not (np.all(np.isfinite(rng)) and 0 <= rng[0] < rng[1]):
                    raise DataError(f"{where}: key 'range' must be [lo, hi] metres (anchor-to-attachment distance) with 0 <= lo < hi, got {rng!r}")
            return WirePotentiometer(_dict_vec3(d, "anchor", where, required=True), off, sig, range_m=rng)
        axis = _dict_vec3(d, "axis", where, required=True)
        if np.linalg.norm(axis) < 1e-12:
            raise DataError(f"{where}: key 'axis' is a zero vector")
        return DialGauge(axis, off, sig)
    except ConfigurationError as exc:  # pragma: no cover - the checks above come first
        raise DataError(f"{where}: {exc}") from None


def sensor_to_dict(sensor: Sensor) -> dict:
    """The sidecar-TOML table of a sensor (inverse of :func:`sensor_from_dict`)."""
    if not isinstance(sensor, Sensor):
        raise ConfigurationError(f"argument 'sensor': expected a sensor model, got {type(sensor).__name__}")
    out: dict = {"type": sensor.kind}
    if isinstance(sensor, JointEncoders):
        out["n"] = sensor.n
    else:
        out["offset"] = [float(x) for x in np.asarray(sensor.offset_tool)]
    if isinstance(sensor, WirePotentiometer):
        out["anchor"] = [float(x) for x in sensor.anchor_base]
        if sensor.range_m is not None:
            out["range"] = list(sensor.range_m)
    if isinstance(sensor, DialGauge):
        out["axis"] = [float(x) for x in sensor.axis_base]
    out["sigma"] = "infer" if sensor.sigma is None else float(sensor.sigma)
    return out

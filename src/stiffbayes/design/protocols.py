r"""Experiment protocols: which poses and loads a classical (non-adaptive) campaign uses.

- :func:`random_design` — uniform random configurations inside the joint limits,
  optionally filtered by a pose mask (a :class:`stiffbayes.hardware.envelope.Envelope` or any
  ``mask(q) -> bool`` function), the baseline of DESIGN §9.
- :func:`thesis_design` — the thesis's protocol (seed 000 §5.2-5.3): θ1 = 0, the
  wrist at θ4 = θ5 = 45°, (θ2, θ3) inside the dexterity zones of §5.2.1 (or outside
  them, Figure 28), a 1.904 kg mass on a 0.5 m cantilever kept parallel to the ground
  (§5.2.2, eq. 120; the cantilever is along the tool x axis and θ6 is turned so that
  this axis is horizontal — at the TCP on joint 6's axis θ6 does not change the
  Jacobian, so the zones of the θ1 = 0, θ4..θ6 = 45° map still apply), and the LX-PA
  wire potentiometer from a fixed anchor on the table to the flange (§4.1.2).

The thesis's zones (seed 000 §5.2.1, table after Figure 26), joint coordinates of its
DH table (Table 3, the same as ``load_robot("ur5")``)::

    Z1c: θ2 ∈ [-237°, -152°], θ3 ∈ [100°, 172°]
    Z2c: θ2 ∈ [-89°, 23°],    θ3 ∈ [100°, 172°]

With the corrected A5 of eq. (114.e) these boxes are not uniformly dexterous — θ3
near 172° is close to the elbow singularity at 180° — so ``inside`` keeps the poses
of the boxes whose :math:`k_F(J_N)^{-1}` (eq. 118) is at least ``ikf_inside``, and
``outside`` draws poses outside the boxes with :math:`k_F(J_N)^{-1}` at most
``ikf_outside`` (but above ``ikf_floor``, so that the tests remain solvable). Both
keep every joint origin, the TCP and the cantilever tip above the table (z ≥ 5 cm).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from stiffbayes.errors import ConfigurationError
from stiffbayes.kinematics.chain import fk, jacobian_base, joint_frames
from stiffbayes.kinematics.robot import Robot
from stiffbayes.mechanics.loads import THESIS_LOAD
from stiffbayes.mechanics.sensors import WirePotentiometer

__all__ = [
    "random_design",
    "thesis_design",
    "ThesisDesign",
    "THESIS_ZONES_DEG",
    "inverse_condition_normalised",
    "THESIS_L",
]

#: the thesis's dexterity zones (seed 000 §5.2.1): name -> ((θ2 lo, hi), (θ3 lo, hi)) [deg]
THESIS_ZONES_DEG = {"Z1c": ((-237.0, -152.0), (100.0, 172.0)), "Z2c": ((-89.0, 23.0), (100.0, 172.0))}
#: the thesis's normalising length for the UR5 [m] (seed 000, text after eq. 119)
THESIS_L = 0.8488
#: the thesis's fixed wrist angles θ4, θ5 (and θ6 of the dexterity map) [rad]
THESIS_WRIST = np.deg2rad(45.0)


def _mask_of(robot, envelope, q) -> np.ndarray:
    if envelope is None:
        return np.ones(q.shape[0], dtype=bool)
    if callable(envelope) and not hasattr(envelope, "table_z"):
        mask = np.asarray(envelope(q))
    else:
        from stiffbayes.hardware.safety import pose_ok

        mask = np.asarray(pose_ok(robot, envelope, q)[0])
    if mask.shape != (q.shape[0],) or mask.dtype != bool:
        raise ConfigurationError(f"argument 'envelope': the mask must be a bool array of shape ({q.shape[0]},), got {mask.dtype} {mask.shape}")
    return mask


def random_design(robot: Robot, n: int, *, seed: int, envelope=None, batch: int = 4096, max_batches: int = 64) -> np.ndarray:
    r"""n joint configurations drawn uniformly inside the joint limits, shape (n, dof).

    Parameters
    ----------
    robot : Robot
    n : number of poses (>= 1)
    seed : int, NumPy ``default_rng`` seed (the same seed gives the same poses)
    envelope : optional pose filter: a :class:`stiffbayes.hardware.envelope.Envelope` (poses that
        pass :func:`stiffbayes.hardware.safety.pose_ok`), or a function ``mask(q (N, dof)) ->
        (N,) bool``. Candidates are drawn in batches of ``batch`` and rejected until
        n pass.

    Raises
    ------
    ConfigurationError
        When fewer than n poses pass after ``max_batches`` batches.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ConfigurationError(f"argument 'n': must be a positive integer, got {n!r}")
    lo, hi = np.asarray(robot.lower), np.asarray(robot.upper)
    rng = np.random.default_rng(seed)
    if envelope is None:
        return rng.uniform(lo, hi, size=(int(n), robot.n_joints))
    found = []
    total = 0
    for _ in range(max_batches):
        q = rng.uniform(lo, hi, size=(batch, robot.n_joints))
        keep = q[_mask_of(robot, envelope, q)]
        found.append(keep)
        total += keep.shape[0]
        if total >= n:
            return np.concatenate(found)[: int(n)]
    raise ConfigurationError(
        f"argument 'envelope': only {total} of {batch * max_batches} random poses pass the pose filter, {n} needed"
    )


def inverse_condition_normalised(robot: Robot, q, length: float = THESIS_L):
    r""":math:`k_F(J_N)^{-1}` of the normalised Jacobian, shape (...,) (seed 000 eq. 89, 118-119).

    .. math:: J_N = [J_v / L;\ J_\omega], \quad
              k_F = \tfrac{1}{6}\sqrt{\mathrm{tr}(J_N^T J_N)\,\mathrm{tr}[(J_N^T J_N)^{-1}]}

    computed from the singular values (0 at a singularity). Uses
    :mod:`stiffbayes.kinematics.dexterity` when available.
    """
    return np.asarray(_inv_kf(jacobian_base(robot, q), length))


def _level_q6(robot: Robot, q) -> tuple[np.ndarray, np.ndarray]:
    r"""θ6 that makes the tool x axis horizontal, closest to the given q6; (q6, feasible).

    With R0 the TCP rotation at q6 = 0 (before the tool's own rotation T), axis a of
    joint 6 and t = T e_x: the base-frame z of x_tool(θ) = R0 Rot(a, θ) t is
    c0 + c1 cos θ + c2 sin θ (Rodrigues), with u = R0ᵀ e_z: c0 = (u·a)(a·t),
    c1 = u·t − c0, c2 = u·(a × t). Zero at θ = atan2(c2, c1) ± acos(−c0/ρ).
    """
    q = np.array(q, dtype=np.float64)
    q0 = q.copy()
    q0[..., -1] = 0.0
    frames = np.asarray(_frames_jit(robot, jnp.asarray(q0)))
    r0 = frames[..., -1, :3, :3]
    a = np.asarray(robot.axes[-1])
    t = np.asarray(robot.tool)[:3, :3] @ np.array([1.0, 0.0, 0.0])
    u = r0[..., 2, :]  # R0ᵀ e_z is the third row of R0
    c0 = (u @ a) * (a @ t)
    c1 = u @ t - c0
    c2 = u @ np.cross(a, t)
    rho = np.hypot(c1, c2)
    feasible = rho > 1e-9
    ratio = np.clip(-c0 / np.where(feasible, rho, 1.0), -1.0, 1.0)
    feasible &= np.abs(c0) <= rho + 1e-12
    phi = np.arctan2(c2, c1)
    want = q[..., -1]
    cands = [phi + sgn * np.arccos(ratio) for sgn in (1.0, -1.0)]
    cands = [want + (c - want + np.pi) % (2 * np.pi) - np.pi for c in cands]  # nearest turn
    best = np.where(np.abs(cands[0] - want) <= np.abs(cands[1] - want), cands[0], cands[1])
    return best, feasible


class ThesisDesign(NamedTuple):
    """The thesis's protocol as arrays (seed 000 §5.2-5.3).

    Attributes
    ----------
    q : (N, n) configurations [rad]
    load : the load of every test (:data:`stiffbayes.mechanics.loads.THESIS_LOAD`: 1.904 kg at
        0.5 m along the tool x axis, kept horizontal by q6)
    sensor : the wire potentiometer (anchor on the table below the mean TCP, wire to
        the flange centre; σ as given)
    zone : "inside" or "outside"
    inverse_condition : (N,) :math:`k_F(J_N)^{-1}` of each pose
    zone_name : (N,) str, the thesis zone of each pose ("Z1c", "Z2c", or "" outside)
    """

    q: np.ndarray
    load: object
    sensor: object
    zone: str
    inverse_condition: np.ndarray
    zone_name: tuple


def _in_box(q, box_deg):
    (a0, a1), (b0, b1) = box_deg
    t2, t3 = np.rad2deg(q[..., 1]), np.rad2deg(q[..., 2])
    return (t2 >= a0) & (t2 <= a1) & (t3 >= b0) & (t3 <= b1)


def thesis_design(
    robot: Robot,
    n: int = 6,
    *,
    zone: str = "inside",
    seed: int = 0,
    sigma: float | None = 5e-5,
    ikf_inside: float = 0.3,
    ikf_outside: float = 0.12,
    ikf_floor: float = 0.03,
    length: float = THESIS_L,
    clearance: float = 0.05,
    similar: int | None = None,
) -> ThesisDesign:
    r"""The thesis's configurations and load (seed 000 §5.2.1-5.3, module docstring).

    Parameters
    ----------
    robot : a 6-joint robot (the UR5 of seed 000)
    n : number of tests (the developed method's eq. 121 variant uses groups of six)
    zone : "inside" (the thesis's zones Z1c, Z2c, Figure 27) or "outside" (Figure 28)
    seed : NumPy seed for drawing (θ2, θ3)
    sigma : σ [m] of the wire potentiometer's differential reading (None = infer)
    ikf_inside, ikf_outside, ikf_floor : thresholds on :math:`k_F(J_N)^{-1}` (eq. 118)
    length : normalising length L [m] (eq. 119; the thesis's 0.8488 m)
    clearance : minimum height above the table (z = 0) of the joint origins, the TCP
        and the cantilever tip [m]
    similar : int, optional
        Draw the tests in blocks of ``similar`` *similar* configurations (the thesis's
        "six similar configurations" of §5.3, eq. 121): each block is a random pose of
        a pool of 256 accepted poses and its ``similar - 1`` nearest neighbours in
        the pool in (θ2, θ3) (~10° apart); n must be a multiple of ``similar``.
        Default: independent poses.
    """
    if robot.n_joints != 6:
        raise ConfigurationError(f"argument 'robot': the thesis's protocol is for a 6-joint arm, {robot.name!r} has {robot.n_joints}")
    if zone not in ("inside", "outside"):
        raise ConfigurationError(f"argument 'zone': must be 'inside' or 'outside', got {zone!r}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ConfigurationError(f"argument 'n': must be a positive integer, got {n!r}")
    if similar is not None and (isinstance(similar, bool) or not isinstance(similar, (int, np.integer)) or similar < 1 or n % similar):
        raise ConfigurationError(f"argument 'similar': must be a positive integer dividing n = {n}, got {similar!r}")
    need = int(n) if similar is None else max(int(n), 256)
    rng = np.random.default_rng(seed)
    found, found_ikf, found_tcp = [], [], []
    total = 0
    for _ in range(50):
        m = _BATCH
        q = np.zeros((m, 6))
        q[:, 3] = q[:, 4] = q[:, 5] = THESIS_WRIST
        if zone == "inside":
            which = rng.integers(0, len(THESIS_ZONES_DEG), m)
            boxes = np.array([THESIS_ZONES_DEG[z] for z in THESIS_ZONES_DEG])  # (Z, 2, 2)
            lo, hi = boxes[which, :, 0], boxes[which, :, 1]
            q[:, 1:3] = np.deg2rad(rng.uniform(lo, hi))
        else:
            q[:, 1:3] = rng.uniform(-np.pi, np.pi, (m, 2))
        q[:, 5], level = _level_q6(robot, q)
        frames, tcp, ikf = (np.asarray(a) for a in _features(robot, jnp.asarray(q), float(length)))
        in_boxes = np.zeros(m, dtype=bool)
        for box in THESIS_ZONES_DEG.values():
            in_boxes |= _in_box(q, box)
        if zone == "inside":
            ok = in_boxes & (ikf >= ikf_inside)
        else:
            ok = ~in_boxes & (ikf <= ikf_outside) & (ikf >= ikf_floor)
        ok &= level & _above_table(frames, tcp, clearance)
        ok &= np.all((q >= np.asarray(robot.lower)) & (q <= np.asarray(robot.upper)), axis=1)
        found.append(q[ok])
        found_ikf.append(ikf[ok])
        found_tcp.append(tcp[ok, :3, 3])
        total += int(ok.sum())
        if total >= need:
            break
    else:
        raise ConfigurationError(f"thesis_design: found only {total} poses {zone} the dexterity zones, {need} needed")
    if similar is None:
        pick = np.arange(int(n))
    else:
        pool = np.rad2deg(np.concatenate(found)[:need, 1:3])  # 256 poses: neighbours ~10° apart
        free = np.ones(len(pool), dtype=bool)
        pick = []
        for _ in range(int(n) // similar):
            centre = rng.choice(np.flatnonzero(free))
            d = np.where(free, np.linalg.norm(pool - pool[centre], axis=1), np.inf)
            block = np.argsort(d)[:similar]
            free[block] = False
            pick.extend(block.tolist())
        pick = np.array(pick)
    q = np.concatenate(found)[pick]
    ikf = np.concatenate(found_ikf)[pick]
    tcp = np.concatenate(found_tcp)[pick]
    names = tuple(next((z for z, box in THESIS_ZONES_DEG.items() if _in_box(q[i], box)), "") for i in range(len(q)))
    anchor = np.array([tcp[:, 0].mean(), tcp[:, 1].mean(), 0.0])
    sensor = WirePotentiometer(anchor, (0.0, 0.0, 0.0), sigma)
    return ThesisDesign(q=q, load=THESIS_LOAD, sensor=sensor, zone=zone, inverse_condition=ikf, zone_name=names)


def _above_table(frames, tcp, clearance) -> np.ndarray:
    tip = tcp[:, :3, 3] + tcp[:, :3, :3] @ np.asarray(THESIS_LOAD.offset_tool)
    z = np.concatenate([frames[:, :, 2, 3], tcp[:, 2:3, 3], tip[:, 2:3]], axis=1)
    return np.all(z >= clearance, axis=1)


#: candidate poses per compiled batch of :func:`thesis_design`
_BATCH = 2048


@eqx.filter_jit
def _frames_jit(robot, q):
    return joint_frames(robot, q)


@eqx.filter_jit
def _features(robot, q, length):
    """Joint frames, TCP pose and k_F(J_N)^-1 of a batch of poses (one compilation)."""
    jac = jacobian_base(robot, q)
    return joint_frames(robot, q), fk(robot, q), _inv_kf(jac, length)


def _inv_kf(jac, length):
    try:
        from stiffbayes.kinematics.dexterity import inverse_condition, normalized_jacobian
    except ImportError:  # pragma: no cover - dexterity is part of the package
        jn = jnp.concatenate([jac[..., :3, :] / length, jac[..., 3:, :]], axis=-2)
        s = jnp.linalg.svd(jn, compute_uv=False)
        prod = jnp.sum(s**2, -1) * jnp.sum(1.0 / s**2, -1)
        return jnp.where(jnp.isfinite(prod), s.shape[-1] / jnp.sqrt(prod), 0.0)
    return inverse_condition(normalized_jacobian(jac, length))

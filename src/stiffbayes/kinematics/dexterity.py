"""Dexterity: Frobenius condition number of the normalised Jacobian and joint-space maps.

Seed 000 §3.2.1 and §5.2.1. The condition number of a Jacobian whose rows mix
metres and radians is meaningless, so the translational rows are divided by a
normalising (characteristic) length L (eq. 119) before computing the Frobenius
condition number (eq. 89 / 118)

.. math:: k_F(M) = \\frac{1}{m} \\sqrt{\\mathrm{tr}(M M^T)\\,\\mathrm{tr}[(M M^T)^{-1}]}

whose inverse :math:`k_F^{-1} \\in [0, 1]` is 1 for an isotropic Jacobian and 0 at a
singularity. A dexterity map scans two joints with the others fixed (the thesis:
joints 2 and 3 of the UR5, θ1 = 0 and θ4 = θ5 = θ6 = 45°); the high-dexterity zones
are the connected regions of the map above a threshold, with their joint ranges.

All maths is batched over leading dimensions; the map is one vmapped Jacobian call.
"""

from __future__ import annotations

import io
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from stiffbayes._io import atomic_write_bytes
from stiffbayes.errors import ConfigurationError
from stiffbayes.kinematics.chain import _check_q, _joint_frames_single, jacobian_base
from stiffbayes.kinematics.robot import Robot

__all__ = [
    "normalized_jacobian",
    "condition_number_frobenius",
    "inverse_condition",
    "normalizing_length",
    "default_fixed_q",
    "DexterityMap",
    "DexterityZone",
    "dexterity_map",
    "high_dexterity_zones",
    "plot_dexterity_map",
]


# --------------------------------------------------------------------------- formulas
def normalized_jacobian(j, length):
    r"""Normalised Jacobian :math:`J_N = [J_v / L;\ J_\omega]`, shape (..., 6, n) (seed 000 §3.2.1, eq. 119).

    Rows [v; ω] as :func:`~stiffbayes.kinematics.chain.jacobian_base`; dividing the
    translational rows by the characteristic length L [m] makes every entry
    dimensionless.
    """
    j = jnp.asarray(j, dtype=jnp.float64)
    length = jnp.asarray(length, dtype=jnp.float64)
    return jnp.concatenate([j[..., :3, :] / length[..., None, None], j[..., 3:, :]], axis=-2)


def condition_number_frobenius(m):
    r"""Frobenius condition number :math:`k_F(M)` of (..., m, n) matrices (seed 000 eq. 89, 118).

    .. math:: k_F(M) = \frac{1}{p} \sqrt{\mathrm{tr}(G)\,\mathrm{tr}(G^{-1})}
              = \frac{1}{p} \sqrt{\textstyle\sum_i \sigma_i^2 \sum_i \sigma_i^{-2}}

    with :math:`p = \min(m, n)` and the non-singular Gram matrix :math:`G = M M^T`
    (m <= n) or :math:`M^T M` (m > n); for a square M both are the thesis's form.
    :math:`k_F \ge 1`, = 1 iff M is isotropic, +inf at a singularity.
    """
    s = jnp.linalg.svd(jnp.asarray(m, dtype=jnp.float64), compute_uv=False)
    p = s.shape[-1]
    return jnp.sqrt(jnp.sum(s**2, -1) * jnp.sum(1.0 / s**2, -1)) / p


def inverse_condition(m):
    """:math:`k_F(M)^{-1} \\in [0, 1]`, 0 at a singularity (seed 000 §5.2.1, Figure 26)."""
    s = jnp.linalg.svd(jnp.asarray(m, dtype=jnp.float64), compute_uv=False)
    p = s.shape[-1]
    prod = jnp.sum(s**2, -1) * jnp.sum(1.0 / s**2, -1)  # inf when some σ = 0
    return jnp.where(jnp.isfinite(prod) & (prod > 0), p / jnp.sqrt(jnp.where(prod > 0, prod, 1.0)), 0.0)


_inverse_condition_jit = jax.jit(lambda j, length: inverse_condition(normalized_jacobian(j, length)))


def normalizing_length(robot: Robot, *, n_samples: int = 8192, seed: int = 0) -> float:
    r"""Characteristic length L [m]: the maximum reach of the robot (seed 000 eq. 119).

    The thesis defines :math:`L \equiv R / \bar R`, with :math:`\bar R` the maximum
    distance of the operation point from the first revolute axis
    (:math:`\max_\theta \|p_e - p_0\|`, θ1 locked at 0 since it does not change the
    distance) and R that reach of the actual arm; for a manipulator normalised by its
    own reach this is the reach in metres (the thesis quotes L = 0.8488 m for its
    UR5, R = 850 mm). Here R is computed: the distance of the TCP from joint 1's axis
    maximised over the joint limits (best of ``n_samples`` uniform configurations,
    refined by BFGS). L rescales k_F but does not move the zones (§3.2.1).
    """
    n = robot.n_joints
    lo, hi = np.asarray(robot.lower), np.asarray(robot.upper)
    rng = np.random.default_rng(seed)
    q = rng.uniform(lo, hi, size=(n_samples, n))
    q[:, 0] = 0.0
    c, h = 0.5 * (hi + lo), 0.5 * (hi - lo)
    best = _reach_search(robot, jnp.asarray(q), jnp.asarray(c), jnp.asarray(h))
    return float(best)


@jax.jit
def _reach_search(robot: Robot, q, c, h):
    def dist2(qq):
        frames, tcp = _joint_frames_single(robot, qq)
        z = frames[0, :3, :3] @ robot.axes[0]
        r = tcp[:3, 3] - frames[0, :3, 3]
        r = r - jnp.dot(r, z) * z
        return jnp.dot(r, r)

    d2 = jax.vmap(dist2)(q)
    top = jnp.argsort(-d2)[:4]

    def refine(q_start):
        u0 = jnp.arcsin(jnp.clip((q_start[1:] - c[1:]) / h[1:], -1 + 1e-9, 1 - 1e-9))

        def neg(u, _):
            qq = jnp.concatenate([jnp.zeros(1), c[1:] + h[1:] * jnp.sin(u)])
            return -dist2(qq)

        sol = optx.minimise(neg, optx.BFGS(rtol=1e-10, atol=1e-12), u0, max_steps=200, throw=False)
        return -neg(sol.value, None)

    refined = jax.vmap(refine)(q[top])
    return jnp.sqrt(jnp.maximum(jnp.max(refined), jnp.max(d2)))


# --------------------------------------------------------------------------- maps
class DexterityMap(NamedTuple):
    """A dexterity map over two joints (joint coordinates q, rad).

    Attributes
    ----------
    joint_pair : (i, j) 0-based joint indices scanned (axis 0, axis 1)
    values_a : (na,) grid of joint i [rad]
    values_b : (nb,) grid of joint j [rad]
    inverse_condition : (na, nb) :math:`k_F(J_N)^{-1}` at (values_a[k], values_b[l])
    fixed_q : (n,) the configuration of the other joints [rad]
    length : the normalising length L [m]
    robot_name : str
    """

    joint_pair: tuple
    values_a: np.ndarray
    values_b: np.ndarray
    inverse_condition: np.ndarray
    fixed_q: np.ndarray
    length: float
    robot_name: str


class DexterityZone(NamedTuple):
    """One connected region of a dexterity map above a threshold.

    ``range_a``/``range_b`` are (min, max) [rad] of the scanned joints over the
    region (its bounding box), ``fraction`` its share of the map's cells, ``peak``
    the largest :math:`k_F^{-1}` in it, reached at ``peak_q`` = (q_i, q_j) [rad].
    """

    label: int
    range_a: tuple
    range_b: tuple
    fraction: float
    n_cells: int
    mean: float
    peak: float
    peak_q: tuple


def default_fixed_q(robot: Robot) -> np.ndarray:
    """The thesis's fixed joints: q1 = 0, q4..qn = 45° (seed 000 §5.2.1), clipped into the limits."""
    q = np.zeros(robot.n_joints)
    q[3:] = np.deg2rad(45.0)
    return np.clip(q, np.asarray(robot.lower), np.asarray(robot.upper))


def _default_range(robot: Robot, i: int):
    lo, hi = float(robot.lower[i]), float(robot.upper[i])
    mid = 0.5 * (lo + hi)
    return max(lo, mid - np.pi), min(hi, mid + np.pi)


def dexterity_map(robot: Robot, joint_pair=(1, 2), fixed_q=None, n=121, *, ranges=None,
                  length=None) -> DexterityMap:
    r"""Map of :math:`k_F(J_N)^{-1}` over two joints with the others fixed (seed 000 §5.2.1, Figure 26).

    Parameters
    ----------
    robot : Robot
    joint_pair : (i, j), 0-based joint indices; (1, 2) = joints 2 and 3 as in the thesis
    fixed_q : (n,) values of the other joints [rad]; default :func:`default_fixed_q`
        (θ1 = 0, θ4 = θ5 = θ6 = 45°)
    n : grid points per axis (int, or (na, nb))
    ranges : ((lo_i, hi_i), (lo_j, hi_j)) [rad]; default: each joint's limits,
        at most one turn around their midpoint
    length : normalising length L [m]; default :func:`normalizing_length`

    Returns
    -------
    DexterityMap
    """
    nj = robot.n_joints
    try:
        i, j = (int(k) for k in joint_pair)
    except (TypeError, ValueError):
        raise ConfigurationError(f"argument 'joint_pair': expected two joint indices, got {joint_pair!r}") from None
    if not (0 <= i < nj and 0 <= j < nj) or i == j:
        raise ConfigurationError(
            f"argument 'joint_pair': two different 0-based joint indices in 0..{nj - 1} expected, got {joint_pair!r}"
        )
    fixed = default_fixed_q(robot) if fixed_q is None else np.array(_check_q(robot, fixed_q, "fixed_q"))
    if fixed.shape != (nj,):
        raise ConfigurationError(f"argument 'fixed_q': expected shape ({nj},), got {fixed.shape}")
    na, nb = (n, n) if np.ndim(n) == 0 else tuple(n)
    if int(na) < 2 or int(nb) < 2:
        raise ConfigurationError(f"argument 'n': need at least 2 grid points per axis, got {n!r}")
    if ranges is None:
        ranges = (_default_range(robot, i), _default_range(robot, j))
    try:
        (la, ha), (lb, hb) = ((float(x) for x in r) for r in ranges)
    except (TypeError, ValueError):
        raise ConfigurationError(f"argument 'ranges': expected ((lo, hi), (lo, hi)), got {ranges!r}") from None
    if not all(np.isfinite([la, ha, lb, hb])) or la >= ha or lb >= hb:
        raise ConfigurationError(f"argument 'ranges': need finite lo < hi for both joints, got {ranges!r}")
    if length is None:
        length = normalizing_length(robot)
    if not (np.isfinite(length) and length > 0):
        raise ConfigurationError(f"argument 'length': must be a positive length in m, got {length!r}")
    va = np.linspace(la, ha, int(na))
    vb = np.linspace(lb, hb, int(nb))
    q = np.broadcast_to(fixed, (int(na), int(nb), nj)).copy()
    q[..., i] = va[:, None]
    q[..., j] = vb[None, :]
    jac = jacobian_base(robot, q)
    inv = np.asarray(_inverse_condition_jit(jac, float(length)))
    return DexterityMap((i, j), va, vb, inv, fixed, float(length), robot.name)


def high_dexterity_zones(dmap: DexterityMap, threshold: float, *, min_cells: int = 1) -> tuple:
    """Connected regions of the map with :math:`k_F^{-1} \\ge` ``threshold`` (4-connectivity).

    Returns a tuple of :class:`DexterityZone`, largest first. The grid is not
    treated as periodic: a zone crossing the border of the scanned range appears
    once per side.
    """
    from scipy import ndimage

    if not np.isfinite(threshold):
        raise ConfigurationError(f"argument 'threshold': must be finite, got {threshold!r}")
    values = np.asarray(dmap.inverse_condition)
    labels, count = ndimage.label(values >= threshold)
    zones = []
    for lab in range(1, count + 1):
        ia, ib = np.nonzero(labels == lab)
        if ia.size < min_cells:
            continue
        vals = values[ia, ib]
        k = int(np.argmax(vals))
        zones.append(
            DexterityZone(
                label=lab,
                range_a=(float(dmap.values_a[ia.min()]), float(dmap.values_a[ia.max()])),
                range_b=(float(dmap.values_b[ib.min()]), float(dmap.values_b[ib.max()])),
                fraction=float(ia.size / values.size),
                n_cells=int(ia.size),
                mean=float(vals.mean()),
                peak=float(vals[k]),
                peak_q=(float(dmap.values_a[ia[k]]), float(dmap.values_b[ib[k]])),
            )
        )
    zones.sort(key=lambda z: -z.n_cells)
    return tuple(zones)


def plot_dexterity_map(dmap: DexterityMap, path=None, *, zones=(), title=None) -> bytes:
    """Contour figure of :math:`k_F(J_N)^{-1}` in degrees (as seed 000 Figure 26), PNG bytes.

    With ``path`` the PNG is also written atomically (temporary file, then rename).
    ``zones`` (from :func:`high_dexterity_zones`) are drawn as rectangles.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    fig = Figure(figsize=(6.4, 5.2), dpi=100)
    ax = fig.add_subplot()
    a, b = np.rad2deg(dmap.values_a), np.rad2deg(dmap.values_b)
    cs = ax.contourf(a, b, np.asarray(dmap.inverse_condition).T, levels=20, cmap="viridis")
    fig.colorbar(cs, ax=ax, label=r"$k_F(J_N)^{-1}$")
    for z in zones:
        (a0, a1), (b0, b1) = np.rad2deg(z.range_a), np.rad2deg(z.range_b)
        ax.add_patch(Rectangle((a0, b0), a1 - a0, b1 - b0, fill=False, ec="red", lw=1.2))
    i, j = dmap.joint_pair
    ax.set_xlabel(f"q{i + 1} [deg]")
    ax.set_ylabel(f"q{j + 1} [deg]")
    ax.set_title(title or f"{dmap.robot_name}: inverse condition number, L = {dmap.length:.4g} m")
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    data = buf.getvalue()
    if path is not None:
        atomic_write_bytes(path, data)
    return data



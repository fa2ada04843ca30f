"""Forward kinematics and geometric Jacobians of a serial chain.

Every function is pure and batched over the leading dimensions of ``q``: ``q`` of
shape (..., n) gives results of shape (..., 4, 4), (..., 6, n) and so on. They can be
jitted, vmapped and differentiated (forward and reverse mode); the public entries are
jitted internally (one compilation per robot structure and batch shape). Frames are in
the names (DESIGN §3). Internally the batched FK/Jacobian put the configurations on the
last axis and use elementwise arithmetic only (see "fast batched core" below); results
agree with the per-configuration 3x3 formulation to ~1e-15.

The public entries check what can be checked on any input -- the last dimension of
``q`` must be ``robot.n_joints`` (shapes are static, so this also holds under
``jit``) -- and, for concrete (non-traced) input, that every value is finite; both
raise :class:`~stiffbayes.errors.ConfigurationError`. Inverse kinematics and the
damped inverses of a Jacobian are :mod:`stiffbayes.kinematics.inverse`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from stiffbayes._buckets import bucket, pad_rows
from stiffbayes._traces import traced
from stiffbayes.errors import ConfigurationError
from stiffbayes.kinematics import _native
from stiffbayes.kinematics.robot import Robot
from stiffbayes.kinematics.transforms import skew

__all__ = [
    "fk",
    "joint_frames",
    "jacobian_base",
    "jacobian_tool",
]


# --------------------------------------------------------------------------- checks
def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _check_q(robot: Robot, q, name: str = "q"):
    """Shape check (always) and finiteness check (concrete input only) of a joint array."""
    if not isinstance(robot, Robot):
        raise ConfigurationError(f"argument 'robot': expected a Robot, got {type(robot).__name__}")
    if _is_traced(q):
        arr = q
    else:
        try:
            arr = np.asarray(q, dtype=np.float64)
        except (TypeError, ValueError):
            raise ConfigurationError(f"argument {name!r}: not a numeric array") from None
    n = robot.n_joints
    if arr.ndim == 0 or arr.shape[-1] != n:
        got = "a scalar" if arr.ndim == 0 else f"shape {tuple(arr.shape)}"
        raise ConfigurationError(
            f"argument {name!r}: robot {robot.name!r} has {n} joints, so the last dimension must be {n}; got {got}"
        )
    if _is_traced(arr):
        return jnp.asarray(arr, dtype=jnp.float64)
    # any NaN/inf makes the sum non-finite (the converse can fail by overflow: recheck)
    with np.errstate(over="ignore", invalid="ignore"):
        total = arr.sum()
    if not np.isfinite(total) and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0].tolist()
        raise ConfigurationError(f"argument {name!r}: non-finite value at index {bad}")
    return jax.device_put(arr)  # (cheaper than jnp.asarray for a large host array)


# --------------------------------------------------------------------------- per-configuration core
# (used by inverse.ik and dexterity inside their own vmaps; the public batched functions use
# the structure-of-arrays core further down)
def _chain_single(robot: Robot, q):
    r"""Rotations (n, 3, 3) and origins (n, 3) of the joint frames, and the TCP's (R, p).

    Rotation and translation are propagated separately with 3x3 products
    (:math:`p \leftarrow p + R\,t_P`, :math:`R \leftarrow R R_P`, then
    :math:`R \leftarrow R\,R(a, \theta)` with Rodrigues' formula
    :math:`R(a, \theta) = \cos\theta\, I + \sin\theta\, [a]_\times + (1 - \cos\theta)\, a a^T`),
    which is cheaper than 4x4 products and keeps the rotation exact to rounding.
    """
    theta = q + robot.offsets
    c, s = jnp.cos(theta), jnp.sin(theta)
    rot = robot.base[:3, :3]
    pos = robot.base[:3, 3]
    rots, poss = [], []
    eye = jnp.eye(3)
    for i in range(robot.n_joints):
        pl = robot.placements[i]
        pos = pos + rot @ pl[:3, 3]
        rot = rot @ pl[:3, :3]
        a = robot.axes[i]
        r_joint = c[i] * eye + s[i] * skew(a) + (1.0 - c[i]) * jnp.outer(a, a)
        rot = rot @ r_joint
        rots.append(rot)
        poss.append(pos)
    tool = robot.tool
    return jnp.stack(rots), jnp.stack(poss), (rot @ tool[:3, :3], pos + rot @ tool[:3, 3])


def _homogeneous(rot, pos):
    top = jnp.concatenate([rot, pos[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0]), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def _joint_frames_single(robot: Robot, q):
    """(n, 4, 4) base-frame poses of the joint frames (after each rotation) and the TCP (4, 4)."""
    rots, poss, (rt, pt) = _chain_single(robot, q)
    return _homogeneous(rots, poss), _homogeneous(rt, pt)


def _fk_single(robot: Robot, q):
    _, _, (rt, pt) = _chain_single(robot, q)
    return _homogeneous(rt, pt)


def _shared(robot: Robot) -> Robot:
    """The robot without its descriptive static fields, so that every robot with the
    same number of joints shares one compiled function (name/source are static in the
    pytree and would otherwise force a recompilation per robot)."""
    if robot.name == "" and robot.source == "":
        return robot
    return robot.replace(name="", source="")


# --------------------------------------------------------------------------- fast batched core
# The public batched functions below do not use the per-configuration 3x3 code above
# (kept for inverse.ik and dexterity): XLA on CPU runs small per-configuration matrix products
# under vmap poorly. Instead the configurations are the LAST (contiguous) axis of
# every array ("structure of arrays"), every quantity is a (K,) row, and all the
# arithmetic is elementwise, so XLA vectorises it over the batch.
#
# * Every joint is rotated into a frame whose axis is z: with U_i a rotation taking e_z
#   to the axis a_i, R(a_i, θ) = U_i R_z(θ) U_i^T, so G_i = F_i U_i obeys
#   G_i = G_{i-1} (U_{i-1}^T P_i U_i) R_z(θ_i) (U_0^T := B), the TCP is
#   G_n (U_n^T T_tool), the joint axis is z_i = F_i a_i = G_i e_z and the origin is
#   unchanged. For Denavit-Hartenberg robots U_i = I exactly.
# * The rotation of G_i is carried as a unit quaternion (4 rows instead of 9), the
#   origin as 3 rows; a joint step is Q <- Q ⊗ ã_i ⊗ (cos θ/2, 0, 0, sin θ/2),
#   p <- p + R(Q) t̃_i, i.e. constant-coefficient multiply-adds of (K,) rows.
# * The chain runs as a lax.scan over the joints plus one step for the tool (angle 0),
#   so the TCP position is a loop output (not recomputed in every Jacobian entry).
# * sin/cos: a vectorisable Cody-Waite / fdlibm-kernel evaluation (XLA's sin and cos
#   are scalar calls on CPU, 10x slower); exact to ~1 ulp for |θ| < 4e8 rad.
# * Large batches are processed in blocks of _CHUNK configurations (lax.fori_loop),
#   which keeps the working set in the L2 cache; each block writes its slice of the
#   (..., 6, n) result with dynamic_update_slice (the last block is shifted back to
#   end at B, recomputing a few configurations rather than padding).

# π/2 split into 24-bit pieces (k * piece exact for |k| < 2^29), 2/π
_PIO2 = (1.570796251296997, 7.549789415861596e-08, 5.390302529957765e-15, 3.2820035428735005e-22)
_TWO_OVER_PI = 0.6366197723675814
# fdlibm __kernel_sin / __kernel_cos coefficients on [-π/4, π/4]
_SIN = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
        2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_COS = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
        -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)

_CHUNK = 2048  # configurations per block of the batched core


@jax.custom_jvp
def _sincos(x):
    r"""(sin x, cos x) with elementwise, vectorisable arithmetic.

    x = k π/2 + r with |r| <= π/4 (Cody-Waite reduction with a 4-piece π/2, exact for
    |k| < 2^29), sin r and cos r by the fdlibm minimax polynomials, then the quadrant
    k mod 4 swaps and negates them. Agrees with libm to ~1 ulp (|x| < 4e8 rad).
    """
    k = jnp.round(x * _TWO_OVER_PI)
    r = x - k * _PIO2[0]
    r = r - k * _PIO2[1]
    r = r - k * _PIO2[2]
    r = r - k * _PIO2[3]
    z = r * r
    s1, s2, s3, s4, s5, s6 = _SIN
    c1, c2, c3, c4, c5, c6 = _COS
    sin_r = r + r * z * (s1 + z * (s2 + z * (s3 + z * (s4 + z * (s5 + z * s6)))))
    cos_r = 1.0 - 0.5 * z + z * z * (c1 + z * (c2 + z * (c3 + z * (c4 + z * (c5 + z * c6)))))
    m = k - 4.0 * jnp.floor(k * 0.25)  # quadrant 0..3
    swap = (m == 1.0) | (m == 3.0)
    s = jnp.where(swap, cos_r, sin_r)
    c = jnp.where(swap, sin_r, cos_r)
    s = jnp.where(m >= 2.0, -s, s)
    c = jnp.where((m == 1.0) | (m == 2.0), -c, c)
    return s, c


@_sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = _sincos(x)
    return (s, c), (c * dx, -s * dx)


def _axis_frames(axes):
    """Rotations U (n, 3, 3) with U e_z = a for unit axes a (n, 3), branch-free.

    For b = ±a with b_z >= 0, W(b) is the rotation about e_z x b taking e_z to b;
    U = W(b) diag(1, ±1, ±1). U = I exactly for a = e_z.
    """
    sg = jnp.where(axes[:, 2] >= 0.0, 1.0, -1.0)
    bx, by, bz = sg * axes[:, 0], sg * axes[:, 1], sg * axes[:, 2]
    h = 1.0 / (1.0 + bz)
    w = jnp.stack([
        jnp.stack([1.0 - bx * bx * h, -bx * by * h, bx], -1),
        jnp.stack([-bx * by * h, 1.0 - by * by * h, by], -1),
        jnp.stack([-bx, -by, bz], -1),
    ], -2)
    return w * jnp.stack([jnp.ones_like(sg), sg, sg], -1)[:, None, :]


def _quat_from_rotation(r):
    """Unit quaternions [w, x, y, z] (..., 4) of rotations (..., 3, 3) (largest-pivot branch)."""
    m00, m01, m02 = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    m10, m11, m12 = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    m20, m21, m22 = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    tr = m00 + m11 + m22
    cands = []
    for k, d in enumerate([1.0 + tr, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22]):
        root = jnp.sqrt(jnp.maximum(d, 1e-30))
        f = 0.5 / root
        h = 0.5 * root
        v = [
            [h, (m21 - m12) * f, (m02 - m20) * f, (m10 - m01) * f],
            [(m21 - m12) * f, h, (m01 + m10) * f, (m02 + m20) * f],
            [(m02 - m20) * f, (m01 + m10) * f, h, (m12 + m21) * f],
            [(m10 - m01) * f, (m02 + m20) * f, (m12 + m21) * f, h],
        ][k]
        cands.append(jnp.stack(v, -1))
    cands = jnp.stack(cands, -2)  # (..., 4 candidates, 4)
    best = jnp.argmax(jnp.stack([tr, m00, m11, m22], -1), -1)
    quat = jnp.take_along_axis(cands, best[..., None, None], -2)[..., 0, :]
    return quat / jnp.linalg.norm(quat, axis=-1, keepdims=True)


class _ChainConstants(NamedTuple):
    a: jnp.ndarray  # (n+1, 4) quaternion of U_{i-1}^T P_i U_i (row n: U_n^T T_tool)
    a_rz: jnp.ndarray  # (n+1, 4) a ⊗ k (k = [0, 0, 0, 1]), the sin(θ/2) coefficient
    t: jnp.ndarray  # (n+1, 3) translations U_{i-1}^T t_i (base folded into row 0)
    u: jnp.ndarray  # (n, 3, 3) axis frames U_i


def _chain_constants(robot: Robot) -> _ChainConstants:
    u = _axis_frames(robot.axes)
    ut = jnp.swapaxes(u, -1, -2)
    left = jnp.concatenate([robot.base[None, :3, :3], ut], 0)  # (n+1, 3, 3): B, U_1^T .. U_n^T
    rot = jnp.concatenate([robot.placements[:, :3, :3] @ u, robot.tool[None, :3, :3]], 0)
    trans = jnp.concatenate([robot.placements[:, :3, 3], robot.tool[None, :3, 3]], 0)
    rot = left @ rot
    t = jnp.einsum("kij,kj->ki", left, trans).at[0].add(robot.base[:3, 3])
    a = _quat_from_rotation(rot)
    a_rz = jnp.stack([-a[:, 3], a[:, 2], -a[:, 1], a[:, 0]], -1)
    return _ChainConstants(a, a_rz, t, u)


def _qrot(quat, v):
    r"""R(quat) v for a unit quaternion (w, u) given as 4 rows and a constant 3-vector.

    .. math:: R v = v + 2 (w\, c + u \times c), \quad c = u \times v
    """
    w, x, y, z = quat
    cx, cy, cz = y * v[2] - z * v[1], z * v[0] - x * v[2], x * v[1] - y * v[0]
    return [v[0] + 2.0 * (w * cx + y * cz - z * cy),
            v[1] + 2.0 * (w * cy + z * cx - x * cz),
            v[2] + 2.0 * (w * cz + x * cy - y * cx)]


def _qmul_const(quat, a):
    """quat ⊗ a for a quaternion of rows and a constant quaternion a (4,)."""
    w, x, y, z = quat
    return [w * a[0] - x * a[1] - y * a[2] - z * a[3],
            w * a[1] + x * a[0] + y * a[3] - z * a[2],
            w * a[2] - x * a[3] + y * a[0] + z * a[1],
            w * a[3] + x * a[2] - y * a[1] + z * a[0]]


def _qmatrix(quat):
    """Rotation matrix entries [[r00, r01, r02], ...] of a unit quaternion of rows."""
    w, x, y, z = quat
    return [[1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)]]


def _qaxis(quat):
    """Third column R(quat) e_z (the joint axis in the base frame), 3 rows."""
    w, x, y, z = quat
    return [2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)]


def _chain_t(cst: _ChainConstants, offsets, q_t, emit):
    r"""Run the chain on batch-last joint angles ``q_t`` (n, K).

    ``cst`` are the chain constants of the robot (:func:`_chain_constants`), ``offsets``
    its joint offsets (n,). ``emit(quat, p)`` gives the per-joint rows to collect (quat:
    the 4 rows of the quaternion of G_i, p: the 3 rows of the origin p_i). Returns
    (quat_tcp, p_tcp, emitted), where ``emitted`` is a tuple of (n, K) arrays and the TCP
    rotation is R(quat_tcp) (eq. 7 of seed 000; eq. 49-50 for the Jacobian columns).
    The compiled kernel ``_kinematics_cpu.cc`` repeats this arithmetic in C++.
    """
    n, k = q_t.shape
    half = jnp.concatenate([(q_t + offsets[:, None]) * 0.5, jnp.zeros((1, k), q_t.dtype)], 0)
    sh, ch = _sincos(half)  # (n+1, K); the tool step has angle 0 (sin 0 = 0, cos 0 = 1 exactly)
    one = jnp.ones((k,), q_t.dtype)
    zero = jnp.zeros((k,), q_t.dtype)

    def step(state, xs):
        a, a_rz, t, c, s = xs
        quat, p = list(state[:4]), list(state[4:])
        p = [pj + dj for pj, dj in zip(p, _qrot(quat, t))]
        u, v = _qmul_const(quat, a), _qmul_const(quat, a_rz)
        quat = [u[m] * c + v[m] * s for m in range(4)]
        return tuple(quat) + tuple(p), tuple(emit(quat, p))

    state, ys = jax.lax.scan(step, (one, zero, zero, zero, zero, zero, zero), (cst.a, cst.a_rz, cst.t, ch, sh))
    return list(state[:4]), list(state[4:]), tuple(y[:n] for y in ys)


def _jacobian_rows_t(cst, offsets, q_t):
    """Rows of the base-frame Jacobian: (v rows (3 × (n, K)), ω rows (3 × (n, K)), quat_tcp)."""
    quat_tcp, p_tcp, ys = _chain_t(cst, offsets, q_t, lambda quat, p: _qaxis(quat) + p)
    z, p = ys[:3], ys[3:]
    d = [p_tcp[j][None, :] - p[j] for j in range(3)]
    v = [z[1] * d[2] - z[2] * d[1], z[2] * d[0] - z[0] * d[2], z[0] * d[1] - z[1] * d[0]]
    return v, list(z), quat_tcp


def _jacobian_t(cst, offsets, q_t):
    v, w, _ = _jacobian_rows_t(cst, offsets, q_t)
    return jnp.transpose(jnp.stack(v + w), (2, 0, 1))  # (K, 6, n)


def _jacobian_tool_t(cst, offsets, q_t):
    v, w, quat_tcp = _jacobian_rows_t(cst, offsets, q_t)
    r = _qmatrix(quat_tcp)  # J_tool = diag(R^T, R^T) J_base
    rt = lambda x: [r[0][j][None] * x[0] + r[1][j][None] * x[1] + r[2][j][None] * x[2] for j in range(3)]
    return jnp.transpose(jnp.stack(rt(v) + rt(w)), (2, 0, 1))


def _homogeneous_t(rows, p):
    """(..., 4, 4) from rotation entries rows[i][j] and origin rows p[i], batch last."""
    zero = jnp.zeros_like(p[0])
    one = jnp.ones_like(p[0])
    return jnp.stack([jnp.stack(rows[i] + [p[i]]) for i in range(3)] + [jnp.stack([zero, zero, zero, one])])


def _fk_t(cst, offsets, q_t):
    quat, p, _ = _chain_t(cst, offsets, q_t, lambda quat, p: ())
    return jnp.transpose(_homogeneous_t(_qmatrix(quat), p), (2, 0, 1))  # (K, 4, 4)


def _joint_frames_t(cst, offsets, q_t):
    _, _, ys = _chain_t(cst, offsets, q_t, lambda quat, p: list(quat) + list(p))
    g = _qmatrix(ys[:4])  # rotation of G_i, entries (n, K)
    u = cst.u
    # F_i = G_i U_i^T
    rows = [[g[i][0] * u[:, j, 0, None] + g[i][1] * u[:, j, 1, None] + g[i][2] * u[:, j, 2, None] for j in range(3)]
            for i in range(3)]
    return jnp.transpose(_homogeneous_t(rows, list(ys[4:])), (3, 2, 0, 1))  # (K, n, 4, 4)


def _blocked(core, cst, offsets, flat):
    """``core(cst, offsets, q_t (n, K)) -> (K, ...)`` over the rows of ``flat`` (B, n).

    Batches of more than _CHUNK configurations run in blocks (lax.fori_loop, each block
    written into the result with dynamic_update_slice; the last block is shifted back
    to end at B, recomputing a few configurations rather than padding).
    """
    b, n = flat.shape
    if b <= _CHUNK:
        return core(cst, offsets, flat.T)
    n_blocks = -(-b // _CHUNK)
    out_shape = jax.eval_shape(lambda qq: core(cst, offsets, qq.T), jax.ShapeDtypeStruct((_CHUNK, n), flat.dtype))

    def body(i, out):
        start = jnp.minimum(i * _CHUNK, b - _CHUNK)
        block = jax.lax.dynamic_slice_in_dim(flat, start, _CHUNK, 0)
        return jax.lax.dynamic_update_slice_in_dim(out, core(cst, offsets, block.T), start, 0)

    return jax.lax.fori_loop(0, n_blocks, body, jnp.zeros((b,) + out_shape.shape[1:], out_shape.dtype))


def _batched(core, *, native=None):
    """Jitted map of a batch-last core over the leading dimensions of q.

    The chain constants are computed once per call (outside the block loop).
    ``native(robot, cst, flat)``, when given and it returns an array rather than None,
    replaces the JAX core (the compiled Jacobian kernel).
    """

    @jax.jit
    def run_flat(robot: Robot, flat):
        cst = _chain_constants(robot)
        if native is not None:
            out = native(robot, cst, flat)
            if out is not None:
                return out
        return _blocked(core, cst, robot.offsets, flat)

    program = traced(f"kinematics-{core.__name__}", run_flat.__wrapped__, custom_calls=(_native.TARGET,), prepare=_native.available)

    def run(robot: Robot, q):
        batch = q.shape[:-1]
        flat = q.reshape((-1, q.shape[-1]))
        b = flat.shape[0]
        if b == 0 or _is_traced(flat) or any(_is_traced(x) for x in jax.tree_util.tree_leaves(robot)):
            out = run_flat(_shared(robot), flat)
        else:
            # a concrete batch: padded to a bucket (few compiled shapes, the persistent
            # cache keeps them; rows are independent, so the real rows' results do not
            # depend on the padding) and run through the traced program (no re-tracing
            # in a warm process, stiffbayes._traces)
            out = program(_shared(robot), pad_rows(flat, bucket(b) if b > 1 else 1))
            if out.shape[0] != b:  # sliced on the host: an eager slice compiles a program per shape
                out = jax.device_put(np.asarray(out)[:b])
        return out.reshape(batch + out.shape[1:])

    return run


# The compiled kernel (``_native``) for the Jacobian's value on the CPU: a custom_vmap
# sends vmapped robots (batched chain constants) to the JAX core and folds a vmapped q
# into the kernel's batch; a custom_jvp takes every derivative from the JAX core; and
# platform_dependent keeps other backends on the JAX core.
def _jacobian_jax(flat, offsets, a, a_rz, t):
    return _blocked(_jacobian_t, _ChainConstants(a, a_rz, t, None), offsets, flat)


@jax.custom_batching.custom_vmap
def _jacobian_kernel(flat, offsets, a, a_rz, t):
    return _native.jacobian_base_call(flat, offsets, a, a_rz, t)


@_jacobian_kernel.def_vmap
def _jacobian_kernel_vmap(axis_size, in_batched, flat, offsets, a, a_rz, t):
    if any(in_batched[1:]):  # one robot per batch element: the JAX core
        in_axes = tuple(0 if b else None for b in in_batched)
        return jax.vmap(_jacobian_any_jax, in_axes=in_axes, axis_size=axis_size)(flat, offsets, a, a_rz, t), True
    return _jacobian_kernel(flat, offsets, a, a_rz, t), True  # q's batch axis is leading: more rows


def _jacobian_any_jax(flat, offsets, a, a_rz, t):
    shape = flat.shape
    out = _jacobian_jax(flat.reshape((-1, shape[-1])), offsets, a, a_rz, t)
    return out.reshape(shape[:-1] + out.shape[1:])


@jax.custom_jvp
def _jacobian_fast(flat, offsets, a, a_rz, t):
    return jax.lax.platform_dependent(flat, offsets, a, a_rz, t, cpu=_jacobian_kernel, default=_jacobian_any_jax)


@_jacobian_fast.defjvp
def _jacobian_fast_jvp(primals, tangents):
    _, tangent = jax.jvp(_jacobian_any_jax, primals, tangents)
    return _jacobian_fast(*primals), tangent


def _jacobian_native(robot: Robot, cst: _ChainConstants, flat):
    if robot.n_joints > _native.MAX_JOINTS or not _native.available():
        return None
    return _jacobian_fast(flat, robot.offsets, cst.a, cst.a_rz, cst.t)


_joint_frames_b = _batched(_joint_frames_t)
_fk_b = _batched(_fk_t)
_jacobian_b = _batched(_jacobian_t, native=_jacobian_native)
_jacobian_tool_b = _batched(_jacobian_tool_t)


# --------------------------------------------------------------------------- public FK / J
def joint_frames(robot: Robot, q):
    r"""Base-frame poses of every joint frame, shape (..., n, 4, 4).

    Frame i is :math:`B P_1 R_1 \cdots P_i R_i`: its origin lies on joint i's axis and
    the axis is :math:`R a_i` in the base frame (seed 000 eq. 7 for the DH case).
    """
    return _joint_frames_b(robot, _check_q(robot, q))


def fk(robot: Robot, q):
    r"""TCP pose in the base frame, shape (..., 4, 4).

    .. math:: T(q) = B \prod_i P_i R(a_i, q_i + o_i) \; T_{tool}

    (seed 000 eq. 7; seed 001 Figure 2.6 for the IRB1400).
    """
    return _fk_b(robot, _check_q(robot, q))


def jacobian_base(robot: Robot, q):
    r"""Geometric Jacobian of the TCP in the base frame, shape (..., 6, n), rows [v; ω].

    Column i of a revolute joint (seed 000 eq. 49-50):

    .. math:: J_i = \begin{bmatrix} z_i \times (p_{tcp} - p_i) \\ z_i \end{bmatrix}

    with z_i the joint axis and p_i a point on it, both in the base frame.
    """
    return _jacobian_b(robot, _check_q(robot, q))


def jacobian_tool(robot: Robot, q):
    r"""Geometric Jacobian of the TCP expressed in the tool (TCP) frame, shape (..., 6, n).

    .. math:: J^{tool} = \mathrm{diag}(R^T, R^T) \, J^{base}

    where R is the TCP orientation; the reference point stays the TCP.
    """
    return _jacobian_tool_b(robot, _check_q(robot, q))

"""Kinematics against oracles: seed 001 Figure 2.6, pinocchio, autodiff, finite differences, SVD.

Tolerances: 1e-12 (SI) against pinocchio and the closed form; 1e-7 for central finite
differences (step 1e-6, truncation ~h^2); 1e-12 for the DLS / pseudo-inverse identities.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from pin_oracle import pin_fk, pin_jacobian_base, pin_joint_frames, pinocchio_model

import stiffbayes as sb
from stiffbayes.kinematics import chain as kin
from stiffbayes.kinematics import inverse as inv
from stiffbayes.kinematics.transforms import log_so3, rot_axis, skew

N_PIN = 1000


def irb1400_figure_2_6(q, d=0.0):
    """T_6^0 of seed 001 Figure 2.6, typed from the seed (lengths in m).

    The figure's T_2^1 = [[-s2, -c2, 0, a1], [0, 0, -1, 0], [c2, -s2, 0, 0]] is Craig's
    link matrix (2.7) with α1 = 90° and θ2 = q2 + 90° (cos θ2 = -s2, sin θ2 = c2), so
    the s2, c2 (and s23, c23) of the figure are of the joint variables q, not of θ.
    """
    d1, a1, a2, a3, d4, d6 = 0.475, 0.150, 0.600, 0.120, 0.720, 0.085 + d
    q1, q2, q3, q4, q5, q6 = q
    s1, c1, s2, c2 = np.sin(q1), np.cos(q1), np.sin(q2), np.cos(q2)
    s4, c4, s5, c5, s6, c6 = np.sin(q4), np.cos(q4), np.sin(q5), np.cos(q5), np.sin(q6), np.cos(q6)
    s23, c23 = np.sin(q2 + q3), np.cos(q2 + q3)
    r11 = ((s1 * s4 - c1 * s23 * c4) * c5 - c1 * c23 * s5) * c6 + (c1 * s23 * s4 + s1 * c4) * s6
    r12 = ((-s1 * s4 + c1 * s23 * c4) * c5 + c1 * c23 * s5) * s6 + (c1 * s23 * s4 + s1 * c4) * c6
    r13 = (-c1 * s23 * c4 + s1 * s4) * s5 + c1 * c23 * c5
    r21 = ((-s1 * s23 * c4 - c1 * s4) * c5 - s1 * c23 * s5) * c6 + (s1 * s23 * s4 - c1 * c4) * s6
    r22 = ((s1 * s23 * c4 + c1 * s4) * c5 + s1 * c23 * s5) * s6 + (s1 * s23 * s4 - c1 * c4) * c6
    r23 = (-s1 * s23 * c4 - c1 * s4) * s5 + s1 * c23 * c5
    r31 = (c23 * c4 * c5 - s23 * s5) * c6 - c23 * s4 * s6
    r32 = (-c23 * c4 * c5 + s23 * s5) * s6 - c23 * s4 * c6
    r33 = c23 * c4 * s5 + s23 * c5
    px = ((-c1 * s23 * c4 + s1 * s4) * s5 + c1 * c23 * c5) * d6 + d4 * c1 * c23 - a3 * c1 * s23 - a2 * c1 * s2 + a1 * c1
    py = ((-s1 * s23 * c4 - c1 * s4) * s5 + s1 * c23 * c5) * d6 + d4 * s1 * c23 - a3 * s1 * s23 - a2 * s1 * s2 + a1 * s1
    pz = d6 * (c23 * c4 * s5 + s23 * c5) + d4 * s23 + a3 * c23 + a2 * c2 + d1
    return np.array([[r11, r12, r13, px], [r21, r22, r23, py], [r31, r32, r33, pz], [0, 0, 0, 1.0]])


@pytest.mark.parametrize("tool_length", [0.0, 0.1])
def test_irb1400_closed_form_figure_2_6(tool_length):
    robot = sb.load_robot("irb1400", tool_length=tool_length)
    rng = np.random.default_rng(26)
    q = rng.uniform(robot.lower, robot.upper, (200, 6))
    t = np.asarray(sb.fk(robot, q))
    expect = np.stack([irb1400_figure_2_6(qq, tool_length) for qq in q])
    assert np.abs(t - expect).max() <= 1e-12


def test_irb1400_zero_pose_tcp():
    # seed 001 Figure 2.22 / DESIGN §4: TCP at (955, 0, 1195) mm, q = 0
    t = np.asarray(sb.fk(sb.load_robot("irb1400"), np.zeros(6)))
    np.testing.assert_allclose(t[:3, 3], [0.955, 0.0, 1.195], atol=1e-12)


@pytest.fixture(scope="module", params=sb.list_robots())
def robot_and_pin(request):
    name = request.param
    robot = sb.load_robot(name)
    model = pinocchio_model(name)
    return name, robot, model, model.createData()


def test_equals_pinocchio_on_1000_configurations(robot_and_pin):
    name, robot, model, data = robot_and_pin
    rng = np.random.default_rng(hash(name) % 2**32)
    q = rng.uniform(robot.lower, robot.upper, (N_PIN, robot.n_joints))
    t = np.asarray(sb.fk(robot, q))
    j = np.asarray(sb.jacobian_base(robot, q))
    jt = np.asarray(sb.jacobian_tool(robot, q))
    frames = np.asarray(sb.joint_frames(robot, q[:100]))
    t_pin = np.stack([pin_fk(model, data, qq) for qq in q])
    j_pin = np.stack([pin_jacobian_base(model, data, qq) for qq in q])
    assert np.abs(t - t_pin).max() <= 1e-12, name
    assert np.abs(j - j_pin).max() <= 1e-12, name
    # tool frame: diag(R^T, R^T) J_base (pinocchio LOCAL = same, expressed in the TCP frame)
    rt = np.swapaxes(t_pin[:, :3, :3], 1, 2)
    jt_pin = np.concatenate([rt @ j_pin[:, :3], rt @ j_pin[:, 3:]], axis=1)
    assert np.abs(jt - jt_pin).max() <= 1e-12, name
    f_pin = np.stack([pin_joint_frames(model, data, qq) for qq in q[:100]])
    assert np.abs(frames - f_pin).max() <= 1e-12, name


@pytest.mark.parametrize("name", ["ur5", "panda"])
def test_linear_rows_equal_jacfwd_and_angular_rows_finite_differences(name):
    robot = sb.load_robot(name)
    n = robot.n_joints
    rng = np.random.default_rng(7)
    q = rng.uniform(-np.pi, np.pi, (8, n)).clip(robot.lower, robot.upper)
    j = np.asarray(sb.jacobian_base(robot, q))
    pos = lambda qq: kin._fk_single(robot, qq)[:3, 3]
    jv = np.asarray(jax.jit(jax.vmap(jax.jacfwd(pos)))(jnp.asarray(q)))
    assert np.abs(j[:, :3] - jv).max() <= 1e-12
    # angular rows: ω_k with R(q + h e_k) R(q - h e_k)^T = exp([2 h ω_k]x) (central FD)
    h = 1e-6
    eye = np.eye(n)
    rpm = np.asarray(sb.fk(robot, q[:, None, None, :] + np.array([h, -h])[:, None, None] * eye))[..., :3, :3]
    w = np.asarray(jax.jit(log_so3)(rpm[:, 0] @ np.swapaxes(rpm[:, 1], -1, -2))) / (2 * h)  # (8, n, 3)
    assert np.abs(j[:, 3:] - np.swapaxes(w, 1, 2)).max() <= 1e-7


def test_batched_and_jit_grad():
    robot = sb.load_robot("ur5")
    q = np.random.default_rng(3).uniform(-3, 3, (2, 3, 6))
    single = np.stack([np.asarray(sb.jacobian_base(robot, qq)) for qq in q.reshape(-1, 6)]).reshape(2, 3, 6, 6)
    np.testing.assert_allclose(np.asarray(sb.jacobian_base(robot, q)), single, atol=1e-15)
    # usable under jit and grad (q traced)
    g = jax.jit(jax.grad(lambda qq: sb.fk(robot, qq)[0, 3]))(jnp.asarray(q[0, 0]))
    np.testing.assert_allclose(np.asarray(g), single[0, 0, 0], atol=1e-12)


def test_dls_equals_pinv_away_from_singularities_and_is_bounded_at_them():
    robot = sb.load_robot("ur5")
    rng = np.random.default_rng(11)
    q = rng.uniform(-3, 3, (64, 6))
    j = np.asarray(sb.jacobian_base(robot, q))
    s = np.asarray(inv.singular_values(j))
    keep = s[:, -1] > 1e-2
    assert keep.sum() > 30
    pinv = np.linalg.pinv(j[keep])
    np.testing.assert_allclose(np.asarray(inv.dls_inverse(j[keep], 0.0)), pinv, atol=1e-10)
    # the closed form J^T (J J^T + ξ² I)^-1 of eq. 2.76 for ξ > 0
    xi = 0.05
    closed = np.swapaxes(j, 1, 2) @ np.linalg.inv(j @ np.swapaxes(j, 1, 2) + xi**2 * np.eye(6))
    np.testing.assert_allclose(np.asarray(inv.dls_inverse(j, xi)), closed, atol=1e-10)
    # at a singularity (UR5 q5 = 0: wrist) and next to it the pseudo-inverse explodes, DLS stays bounded
    q_sing = np.array([[0.3, -1.0, 0.5, -0.5, 0.0, 0.2], [0.3, -1.0, 0.5, -0.5, 1e-6, 0.2]])
    js = np.asarray(sb.jacobian_base(robot, q_sing))
    assert np.asarray(inv.singular_values(js))[0, -1] < 1e-12
    d = np.asarray(inv.dls_inverse(js, xi))
    assert np.all(np.isfinite(d))
    assert np.linalg.norm(d, ord=2, axis=(1, 2)).max() <= 1.0 / (2 * xi) + 1e-12
    assert np.linalg.norm(np.linalg.pinv(js[1]), 2) > 1e6
    # batched damping
    assert inv.dls_inverse(j[:4], np.array([0.0, 0.1, 0.2, 0.3])).shape == (4, 6, 6)


def test_variable_damping_law_2_83():
    eps, xmax = 0.1, 0.2
    sig = np.array([0.0, 0.05, 0.1, 0.5])
    xi = np.asarray(inv.variable_damping(sig, epsilon=eps, damping_max=xmax, eta=1.0))
    np.testing.assert_allclose(xi**2, [xmax**2, (1 - 0.25) * xmax**2, 0.0, 0.0], atol=1e-15)
    xi2 = np.asarray(inv.variable_damping(0.05, epsilon=eps, damping_max=xmax, eta=2.0)) ** 2
    np.testing.assert_allclose(xi2, (1 - 0.5**4) * xmax**2, rtol=1e-14)
    robot = sb.load_robot("ur5")
    j = np.asarray(sb.jacobian_base(robot, np.array([0.3, -1.0, 1.0, -0.5, 1.0, 0.2])))
    assert np.asarray(inv.singular_values(j))[-1] > eps
    np.testing.assert_allclose(np.asarray(inv.dls_inverse_variable(j, epsilon=eps, damping_max=xmax)), np.linalg.inv(j), atol=1e-9)


def test_singular_values_and_manipulability():
    robot = sb.load_robot("panda")
    q = np.random.default_rng(5).uniform(robot.lower, robot.upper, (16, 7))
    j = np.asarray(sb.jacobian_base(robot, q))
    np.testing.assert_allclose(np.asarray(inv.singular_values(j)), np.linalg.svd(j, compute_uv=False), atol=1e-12)
    w = np.sqrt(np.linalg.det(j @ np.swapaxes(j, 1, 2)))
    np.testing.assert_allclose(np.asarray(inv.manipulability(j)), w, rtol=1e-10)
    # the Panda zero pose is singular (joints 1, 3, 5, 7 aligned)
    assert float(inv.manipulability(sb.jacobian_base(robot, np.zeros(7)))) < 1e-12


def test_log_so3_accurate_and_differentiable_everywhere():
    rng = np.random.default_rng(9)
    ang = np.concatenate([rng.uniform(0, np.pi, 200), 10 ** rng.uniform(-12, -1, 50), np.pi - 10 ** rng.uniform(-12, -1, 50)])
    ax = rng.normal(size=(ang.size, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    w = ax * ang[:, None]
    r = np.asarray(jax.jit(rot_axis)(jnp.asarray(ax), jnp.asarray(ang)))
    assert np.abs(np.asarray(jax.jit(log_so3)(r)) - w).max() <= 1e-12
    # d log(exp([v]x)) / dv = I at v = 0 (exp to 2nd order suffices for the derivative); it was NaN
    f = lambda v: log_so3(jnp.eye(3) + skew(v) + skew(v) @ skew(v) / 2)
    np.testing.assert_allclose(np.asarray(jax.jit(jax.jacfwd(f))(jnp.zeros(3))), np.eye(3), atol=1e-15)
    g = jax.jit(jax.vmap(jax.jacfwd(log_so3)))(jnp.asarray(r[:: 10]))
    assert np.all(np.isfinite(np.asarray(g)))


def test_bad_q_raises_naming_the_argument():
    robot = sb.load_robot("ur5")
    with pytest.raises(sb.StiffbayesError, match=r"argument 'q'.*6 joints.*shape \(5,\)"):
        sb.fk(robot, np.zeros(5))
    with pytest.raises(sb.StiffbayesError, match=r"argument 'q'.*shape \(2, 7\)"):
        sb.jacobian_base(robot, np.zeros((2, 7)))
    with pytest.raises(sb.StiffbayesError, match=r"argument 'q'.*non-finite value at index \[1\]"):
        sb.jacobian_tool(robot, [0, np.nan, 0, 0, 0, 0])
    with pytest.raises(sb.StiffbayesError, match=r"argument 'q'.*non-finite"):
        sb.joint_frames(robot, [0, np.inf, 0, 0, 0, 0])
    with pytest.raises(sb.StiffbayesError, match=r"argument 'q': not a numeric array"):
        sb.fk(robot, ["a"] * 6)
    with pytest.raises(sb.StiffbayesError, match="scalar"):
        sb.fk(robot, 0.0)
    # traced q: the shape check still applies under jit
    with pytest.raises(sb.StiffbayesError, match="last dimension must be 6"):
        jax.jit(lambda qq: sb.fk(robot, qq))(jnp.zeros(4))


def test_large_batches_take_the_blocked_path_unchanged():
    """Batches over one block (2048) run blocked; results equal the per-configuration chain."""
    robot = sb.load_robot("ur5")
    q = np.random.default_rng(7).uniform(-np.pi, np.pi, (2049 + 1000, 6))
    j_all = np.asarray(sb.jacobian_base(robot, q))
    t_all = np.asarray(sb.fk(robot, q))
    idx = [0, 2047, 2048, 2049, 3048]
    for i in idx:
        np.testing.assert_allclose(j_all[i], np.asarray(sb.jacobian_base(robot, q[i])), atol=1e-13)
        np.testing.assert_allclose(t_all[i], np.asarray(sb.fk(robot, q[i])), atol=1e-13)

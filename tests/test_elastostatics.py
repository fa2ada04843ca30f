"""Elastostatics: eq. 64-92 of seed 000 against finite differences, pinocchio and closed forms."""

import numpy as np
import pytest
from pin_oracle import pin_gravity, pinocchio_model

import stiffbayes as sb
from stiffbayes.mechanics.elastostatics import (
    complementary_stiffness,
    compliance_cartesian,
    deflection_differential_linear,
    deflection_exact,
    deflection_linear,
    gravity_torques,
    joint_torques,
    kc_influence,
    load_torques,
    principal_compliance,
    stiffness_cartesian,
    tcp_deflection_linear,
)
from stiffbayes.mechanics.loads import THESIS_LOAD, ForcePull, HangingMass, wrench_base

K_UR5 = np.array([1.0e5, 1.0e5, 5.0e4, 1.0e4, 1.0e4, 1.0e4])


@pytest.fixture(scope="module")
def ur5():
    robot = sb.load_robot("ur5")
    q = np.random.default_rng(11).uniform(-2.5, 2.5, (4, 6))
    return robot, q


def _fd(fn, q, h=1e-6):
    """Central differences of fn (n,) -> (m,) at q: (m, n)."""
    cols = []
    for j in range(q.size):
        e = np.zeros_like(q)
        e[j] = h
        cols.append((np.asarray(fn(q + e)) - np.asarray(fn(q - e))) / (2 * h))
    return np.stack(cols, -1)


def test_joint_torques_are_virtual_work_of_the_load(ur5):
    """τ = Jᵀ w (64) equals ∂(f · s(q))/∂q for a world-fixed force f at the tool point s."""
    robot, q = ur5
    load = HangingMass(3.0, [0.2, -0.1, 0.3])
    f = 3.0 * np.asarray(robot.gravity)
    tau = np.asarray(joint_torques(robot, q, wrench_base(robot, load, q)))

    def work(qq):
        t = np.asarray(sb.fk(robot, qq))
        return np.array([f @ (t[:3, 3] + t[:3, :3] @ np.array([0.2, -0.1, 0.3]))])

    for e in range(2):
        np.testing.assert_allclose(tau[e], _fd(work, q[e])[0], rtol=1e-7, atol=1e-7)


def test_complementary_stiffness_equals_central_differences(ur5):
    robot, q = ur5
    w = np.asarray(wrench_base(robot, THESIS_LOAD, q))
    kc = np.asarray(complementary_stiffness(robot, q, w))
    assert kc.shape == (4, 6, 6)
    for e in range(2):
        fd = _fd(lambda qq: np.asarray(sb.jacobian_base(robot, qq)).T @ w[e], q[e])
        np.testing.assert_allclose(kc[e], fd, rtol=1e-6, atol=1e-7)


def test_compliance_and_cartesian_stiffness(ur5):
    robot, q = ur5
    w = np.asarray(wrench_base(robot, THESIS_LOAD, q))
    c = np.asarray(compliance_cartesian(robot, q, K_UR5))
    np.testing.assert_allclose(c, np.swapaxes(c, -1, -2), rtol=1e-12, atol=1e-20)  # symmetric (§3.1.2)
    np.testing.assert_allclose(
        np.einsum("eij,ej->ei", c, w), np.asarray(tcp_deflection_linear(robot, q, w, K_UR5)), rtol=1e-10, atol=1e-18
    )  # δd = C w (69)
    kx0 = np.asarray(stiffness_cartesian(robot, q, K_UR5))  # (90)
    np.testing.assert_allclose(kx0 @ c, np.broadcast_to(np.eye(6), (4, 6, 6)), atol=1e-6)
    kx = np.asarray(stiffness_cartesian(robot, q, K_UR5, w))  # (88)
    jac = np.asarray(sb.jacobian_base(robot, q))
    kc = np.asarray(complementary_stiffness(robot, q, w))
    for e in range(4):
        ji = np.linalg.inv(jac[e])
        np.testing.assert_allclose(kx[e], ji.T @ (np.diag(K_UR5) - kc[e]) @ ji, rtol=1e-8, atol=1e-6 * np.abs(kx[e]).max())


def test_kc_influence_indices_scale_with_the_load(ur5):
    """K_C ∝ w, so v_p (91) and v_r (92) grow linearly with the load."""
    robot, q = ur5
    w = np.asarray(wrench_base(robot, THESIS_LOAD, q))
    vp1, vr1 = (np.asarray(x) for x in kc_influence(robot, q, w, K_UR5))
    vp2, vr2 = (np.asarray(x) for x in kc_influence(robot, q, 2 * w, K_UR5))
    assert np.all(vp1 > 0) and np.all(vp1 < 1e-2)
    np.testing.assert_allclose(vp2 / vp1, 2.0, rtol=1e-2)
    np.testing.assert_allclose(vr2 / vr1, 4.0, rtol=2e-2)  # a second-order rotation difference


@pytest.mark.parametrize("name", ["ur5", "panda"])
def test_gravity_torques_equal_minus_pinocchio(name):
    robot = sb.load_robot(name)
    model = pinocchio_model(name)
    data = model.createData()
    q = np.random.default_rng(2).uniform(np.asarray(robot.lower), np.asarray(robot.upper), (4, robot.n_joints))
    ours = np.asarray(gravity_torques(robot, q))
    ref = np.stack([pin_gravity(model, data, qq) for qq in q])
    assert np.abs(ref).max() > 1.0
    np.testing.assert_allclose(ours, -ref, atol=1e-10)  # τ_g = −g(q) (module docstring)


def test_linear_and_exact_agree_to_second_order_without_gravity(ur5):
    robot, q = ur5
    diffs = []
    for s in (1.0, 0.5, 0.25):
        load = HangingMass(4 * 1.904 * s, [0.5, 0.0, 0.0])
        lin = np.asarray(deflection_linear(robot, q, wrench_base(robot, load, q), K_UR5))
        ex = np.asarray(deflection_exact(robot, q, load, K_UR5, gravity=False))
        diffs.append(np.abs(ex - lin).max())
        assert diffs[-1] < 1e-2 * np.abs(lin).max()
    assert 3.6 < diffs[0] / diffs[1] < 4.4 and 3.6 < diffs[1] / diffs[2] < 4.4, diffs


def test_differential_with_gravity_agrees_to_second_order(ur5):
    """With gravity, loaded − unloaded tends to the tangent model at the sagged pose."""
    robot, q = ur5
    unloaded = np.asarray(deflection_exact(robot, q, None, K_UR5))
    sag = np.abs(unloaded).max()
    assert sag > 1e-4  # gravity alone deflects the UR5 noticeably at these stiffnesses
    diffs = []
    for s in (1.0, 0.5, 0.25):
        load = ForcePull(40.0 * s, [0.6, 0.0, -0.8], [0.3, 0.0, 0.1])
        diff = np.asarray(deflection_exact(robot, q, load, K_UR5)) - unloaded
        tangent = np.asarray(deflection_differential_linear(robot, q, load, K_UR5))
        plain = np.asarray(deflection_linear(robot, q, wrench_base(robot, load, q), K_UR5))
        diffs.append(np.abs(diff - tangent).max())
        # the plain linear model (the thesis's) is off by a small first-order amount
        assert np.abs(diff - plain).max() < 2e-2 * np.abs(plain).max()
    assert 3.6 < diffs[0] / diffs[1] < 4.4 and 3.6 < diffs[1] / diffs[2] < 4.4, diffs


def test_exact_solution_satisfies_the_equilibrium(ur5):
    robot, q = ur5
    dq, info = deflection_exact(robot, q, THESIS_LOAD, K_UR5, return_info=True)
    assert bool(np.all(info["converged"]))
    resid = K_UR5 * np.asarray(dq) - np.asarray(load_torques(robot, q + np.asarray(dq), THESIS_LOAD))
    assert np.abs(resid).max() < 1e-9  # Nm, against torques of ~10-100 Nm


def test_principal_compliance_two_link_planar_eq_71_77():
    l1, l2, k1, k2 = 0.7, 0.4, 2.0e4, 8.0e3
    arm = sb.Robot.from_dh([0.0, 0.0], [l1, l2], [0.0, 0.0], name="planar2")
    q = np.array([[0.4, 1.1], [-0.3, 2.0]])
    pc = principal_compliance(arm, q, [k1, k2])
    c = np.asarray(compliance_cartesian(arm, q, [k1, k2]))
    for e, (t1, t2) in enumerate(q):
        s1, c1, s12, c12 = np.sin(t1), np.cos(t1), np.sin(t1 + t2), np.cos(t1 + t2)
        a = l1 * s1 + l2 * s12
        b = l1 * c1 + l2 * c12
        eq71 = np.array(
            [[a**2 / k1 + l2**2 * s12**2 / k2, -b * a / k1 - l2**2 * c12 * s12 / k2], [0, b**2 / k1 + l2**2 * c12**2 / k2]]
        )
        eq71[1, 0] = eq71[0, 1]
        np.testing.assert_allclose(c[e, :2, :2], eq71, rtol=1e-12)
        c2 = eq71 @ eq71  # eq. 77-78: eigenvalues of C², deflections are their square roots (79)
        a1, a2, a3 = c2[0, 0], c2[1, 1], c2[0, 1]
        lam = 0.5 * (a1 + a2 + np.array([1, -1]) * np.sqrt((a1 - a2) ** 2 + 4 * a3**2))
        np.testing.assert_allclose(np.asarray(pc.values[e, :2]), np.sqrt(lam), rtol=1e-10)
        d = np.asarray(pc.directions[e])
        np.testing.assert_allclose(d.T @ d, np.eye(3), atol=1e-12)  # orthonormal principal axes (80)
        np.testing.assert_allclose(d.T @ c[e, :3, :3] @ d, np.diag(np.asarray(pc.values[e])), atol=1e-15)  # (81)
    assert np.asarray(pc.semi_axes).shape == (2, 3, 3)


def test_bad_arguments_name_the_argument(ur5):
    robot, q = ur5
    w = np.zeros(6)
    with pytest.raises(sb.ConfigurationError, match="'k'"):
        deflection_linear(robot, q, w, -K_UR5)
    with pytest.raises(sb.ConfigurationError, match="'k'"):
        compliance_cartesian(robot, q, K_UR5[:5])
    with pytest.raises(sb.ConfigurationError, match="'q'"):
        joint_torques(robot, np.zeros(7), w)
    with pytest.raises(sb.ConfigurationError, match="'wrench'"):
        joint_torques(robot, q, np.array([0, 0, np.nan, 0, 0, 0]))
    with pytest.raises(sb.ConfigurationError, match="'load'"):
        deflection_exact(robot, q, 1.904, K_UR5)
    with pytest.raises(sb.ConfigurationError, match="'block'"):
        principal_compliance(robot, q, K_UR5, block="shear")
    with pytest.raises(sb.ConfigurationError, match="'robot'"):
        stiffness_cartesian(sb.Robot.from_dh([0.0, 0.0], [1.0, 1.0], [0.0, 0.0]), np.zeros(2), [1.0, 1.0])

"""Link compliance: Euler–Bernoulli tubes and their transport to the TCP (VJM)."""

import numpy as np
import pytest

import stiffbayes as sb
from stiffbayes.kinematics.chain import fk, joint_frames
from stiffbayes.mechanics.links import (
    UR5_TUBES,
    Tube,
    link_points,
    link_tcp_compliance,
    link_tcp_displacement,
    rotate_compliance,
    tcp_compliance,
    tube_compliance,
)
from stiffbayes.mechanics.sensors import matrix_from_rotvec

TUBE = Tube(0.09, 0.082, 0.425, 70e9, 0.33)
Q = np.array([0.3, -1.2, 1.5, -0.5, 1.2, 0.4])


def test_tube_compliance_is_the_cantilever_formulas():
    c = np.asarray(tube_compliance(TUBE))
    E, L = 70e9, 0.425
    I = np.pi / 64 * (0.09**4 - 0.082**4)
    A = np.pi / 4 * (0.09**2 - 0.082**2)
    G = E / (2 * 1.33)
    np.testing.assert_allclose(c[1, 1], L**3 / (3 * E * I), rtol=1e-12)  # F L^3 / 3EI
    np.testing.assert_allclose(c[1, 5], L**2 / (2 * E * I), rtol=1e-12)  # M L^2 / 2EI
    np.testing.assert_allclose(c[5, 5], L / (E * I), rtol=1e-12)
    np.testing.assert_allclose(c[2, 4], -L**2 / (2 * E * I), rtol=1e-12)
    np.testing.assert_allclose(c[0, 0], L / (E * A), rtol=1e-12)
    np.testing.assert_allclose(c[3, 3], L / (G * 2 * I), rtol=1e-12)
    np.testing.assert_allclose(c, c.T, atol=0)
    assert np.all(np.linalg.eigvalsh(c) > 0)
    # the assumed UR5 upper arm: ~36 um under a 100 N tip force
    assert 30e-6 < 100 * c[1, 1] < 40e-6


def test_a_beam_flexible_over_part_of_its_length():
    """A cantilever of which [0, L] bends and [L, L + a] is rigid: δ = F ((L + a)^3 − a^3) / (3EI)."""
    c = np.asarray(tube_compliance(TUBE))
    a, F = 0.3, 50.0
    ct = np.asarray(tcp_compliance(c[None], np.array([[0.425, 0.0, 0.0]]), np.array([0.425 + a, 0.0, 0.0])))
    EI = 70e9 * np.pi / 64 * (0.09**4 - 0.082**4)
    d = ct @ np.array([0, F, 0, 0, 0, 0.0])
    np.testing.assert_allclose(d[1], F * ((0.425 + a) ** 3 - a**3) / (3 * EI), rtol=1e-12)
    d = ct @ np.array([0, 0, F, 0, 0, 0.0])
    np.testing.assert_allclose(d[2], F * ((0.425 + a) ** 3 - a**3) / (3 * EI), rtol=1e-12)
    np.testing.assert_allclose(ct, ct.T, atol=1e-20)


def test_rotation_of_a_tube_keeps_its_axis():
    c = np.asarray(tube_compliance(TUBE))
    rot = np.asarray(matrix_from_rotvec(np.array([0.3, -0.2, 1.1])))
    cb = np.asarray(rotate_compliance(c, rot))
    axis = rot[:, 0]
    f = 10.0 * axis
    np.testing.assert_allclose(cb[:3, :3] @ f, c[0, 0] * f, rtol=1e-10)


def test_ur5_links_against_a_finite_rigid_motion():
    """The TCP twist equals moving the distal chain rigidly by each link end's own twist."""
    robot = sb.load_robot("ur5")
    w = np.array([30.0, -20.0, -40.0, 2.0, 1.0, -3.0])
    links = dict(UR5_TUBES)
    d = np.asarray(link_tcp_displacement(robot, Q, w, links))
    p_tcp = np.asarray(fk(robot, Q))[:3, 3]
    total, first = np.zeros(6), np.zeros(6)
    for j, tube in links.items():
        root, end = (np.asarray(x) for x in link_points(robot, Q, j))
        x = (end - root) / np.linalg.norm(end - root)
        y = np.cross([0.0, 0.0, 1.0], x)
        y /= np.linalg.norm(y)
        rot = np.stack([x, y, np.cross(x, y)], -1)
        r = p_tcp - end
        wl = rot.T @ w[:3], rot.T @ (w[3:] + np.cross(r, w[:3]))  # the wrench at the link end, local frame
        tw = np.asarray(tube_compliance(tube)) @ np.concatenate(wl)
        dp, dth = rot @ tw[:3], rot @ tw[3:]
        # rigid motion of the TCP point about the end by a small rotation (finite, then first order)
        moved = end + dp + np.asarray(matrix_from_rotvec(dth)) @ r
        total += np.concatenate([moved - p_tcp, dth])
        first += np.concatenate([dp + np.cross(dth, r), dth])
    np.testing.assert_allclose(d, first, rtol=1e-10, atol=1e-16)
    # the finite rigid motion differs only at second order, |δθ|² |r|
    np.testing.assert_allclose(d, total, rtol=0, atol=np.linalg.norm(d[3:]) ** 2 * 2.0)
    c = np.asarray(link_tcp_compliance(robot, Q, links))
    np.testing.assert_allclose(c, c.T, atol=1e-18)
    assert np.min(np.linalg.eigvalsh(c)) > -1e-18
    # linear in the wrench; tens of micrometres under 50 N
    np.testing.assert_allclose(np.asarray(link_tcp_displacement(robot, Q, 2 * w, links)), 2 * d, rtol=1e-12)
    assert 1e-6 < np.linalg.norm(d[:3]) < 1e-3


def test_a_6x6_compliance_is_taken_in_the_joint_frame():
    """A tube's local compliance turned into joint 3's frame and given as a 6x6 there is the same link."""
    robot = sb.load_robot("ur5")
    root, end = (np.asarray(x) for x in link_points(robot, Q, 3))
    rot_j = np.asarray(joint_frames(robot, Q))[2, :3, :3]
    x = (end - root) / np.linalg.norm(end - root)
    y = np.cross([0.0, 0.0, 1.0], x)
    y /= np.linalg.norm(y)
    rot_l = np.stack([x, y, np.cross(x, y)], -1)
    c_joint = np.asarray(rotate_compliance(np.asarray(tube_compliance(UR5_TUBES[3])), rot_j.T @ rot_l))
    a = np.asarray(link_tcp_compliance(robot, Q, {3: c_joint}))
    b = np.asarray(link_tcp_compliance(robot, Q, {3: UR5_TUBES[3]}))
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-20)
    assert np.allclose(np.asarray(link_tcp_compliance(robot, Q, {})), 0)


@pytest.mark.parametrize("args, words", [((0.09, 0.1, 0.4), "'inner_d'"), ((0.0, 0.0, 0.4), "'outer_d'"), ((0.09, 0.08, -1), "'length'")])
def test_bad_tubes_are_refused(args, words):
    with pytest.raises(sb.ConfigurationError, match=words):
        Tube(*args)

"""Dexterity (seed 000 §3.2.1, §5.2.1): k_F (eq. 89), J_N (eq. 119), maps, zones, figure."""

import numpy as np
import pytest

import stiffbayes as sb
from stiffbayes.kinematics import dexterity as dx

L_THESIS = 0.8488  # m, seed 000 §5.2.1 ("L = 0,8488 meter" for the UR5)


def kf_eq89(m):
    """Eq. (89) typed literally: (1/m) sqrt(tr(M^T M) tr[(M^T M)^-1]) for a square M."""
    g = m.T @ m
    return np.sqrt(np.trace(g) * np.trace(np.linalg.inv(g))) / m.shape[0]


def test_frobenius_condition_number_eq_89():
    rng = np.random.default_rng(89)
    ms = rng.normal(size=(20, 6, 6))
    expect = np.array([kf_eq89(m) for m in ms])
    np.testing.assert_allclose(np.asarray(dx.condition_number_frobenius(ms)), expect, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(dx.inverse_condition(ms)), 1.0 / expect, rtol=1e-10)
    # 6 x 7 (redundant arm): the non-singular Gram matrix M M^T
    m7 = rng.normal(size=(6, 7))
    g = m7 @ m7.T
    np.testing.assert_allclose(float(dx.condition_number_frobenius(m7)),
                               np.sqrt(np.trace(g) * np.trace(np.linalg.inv(g))) / 6, rtol=1e-10)
    # isotropic -> 1; singular -> inverse 0 (k_F = inf)
    q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    np.testing.assert_allclose(float(dx.condition_number_frobenius(3.0 * q)), 1.0, rtol=1e-12)
    sing = ms[0].copy()
    sing[:, 5] = sing[:, 4]
    assert float(dx.inverse_condition(sing)) < 1e-12


def test_normalized_jacobian_divides_translational_rows():
    j = np.arange(36.0).reshape(6, 6)
    jn = np.asarray(dx.normalized_jacobian(j, 2.0))
    np.testing.assert_array_equal(jn[:3], j[:3] / 2.0)
    np.testing.assert_array_equal(jn[3:], j[3:])


def test_normalizing_length_is_the_reach():
    # planar 2R arm, links 0.4 and 0.3 m: reach from axis 1 is 0.7 m (q2 = 0)
    arm = sb.Robot.from_dh([0.0, 0.0], [0.4, 0.3], [0.0, 0.0], lower=[-3, -3], upper=[3, 3], name="2r")
    assert abs(dx.normalizing_length(arm) - 0.7) <= 1e-9


def _ur5_map(n=46):
    robot = sb.load_robot("ur5")
    return robot, dx.dexterity_map(robot, joint_pair=(1, 2), n=n, length=L_THESIS,
                                   ranges=(np.deg2rad([-270.0, 90.0]), np.deg2rad([0.0, 180.0])))


def test_dexterity_map_values_and_thesis_zone():
    robot, m = _ur5_map(n=91)  # 4 deg grid
    assert m.inverse_condition.shape == (91, 91)
    np.testing.assert_allclose(m.fixed_q, np.deg2rad([0, 0, 0, 45, 45, 45]))  # θ1 = 0, θ4..6 = 45° (thesis)
    # pointwise: the map is k_F(J_N)^-1 of the Jacobian at the grid point
    for ia, ib in [(0, 0), (17, 50), (90, 33)]:
        q = m.fixed_q.copy()
        q[1], q[2] = m.values_a[ia], m.values_b[ib]
        jn = np.array(sb.jacobian_base(robot, q))
        jn[:3] /= L_THESIS
        s = np.linalg.svd(jn, compute_uv=False)
        np.testing.assert_allclose(m.inverse_condition[ia, ib], 6 / np.sqrt((s**2).sum() * (s**-2).sum()), rtol=1e-10, atol=1e-12)
    assert 0.0 <= m.inverse_condition.min() and m.inverse_condition.max() <= 1.0
    # q3 = 0 (elbow stretched) is singular
    assert m.inverse_condition[:, 0].max() < 1e-8
    # seed 000 §5.2.1: zone Z2c spans θ2 = -89..23 deg (θ3 = 100..172 deg). The zone of
    # this map through (θ2, θ3) = (-40, 100) deg spans θ2 within 15 deg of the thesis;
    # its θ3 range (about 64..120 deg here) is lower than the thesis's, so it is not asserted.
    zones = dx.high_dexterity_zones(m, 0.35)
    ia = int(np.argmin(np.abs(m.values_a - np.deg2rad(-40))))
    ib = int(np.argmin(np.abs(m.values_b - np.deg2rad(100))))
    hit = [z for z in zones if z.range_a[0] <= m.values_a[ia] <= z.range_a[1] and z.range_b[0] <= m.values_b[ib] <= z.range_b[1]]
    assert len(hit) == 1
    np.testing.assert_allclose(np.rad2deg(hit[0].range_a), [-89.0, 23.0], atol=15.0)


def test_zones_of_a_synthetic_map():
    va, vb = np.linspace(0, 1, 11), np.linspace(0, 2, 21)
    vals = np.zeros((11, 21))
    vals[1:4, 2:6] = 0.9   # zone A: 12 cells
    vals[6:10, 15:20] = 0.7  # zone B: 20 cells
    vals[7, 17] = 0.95
    m = dx.DexterityMap((1, 2), va, vb, vals, np.zeros(6), 1.0, "synthetic")
    zones = dx.high_dexterity_zones(m, 0.5)
    assert len(zones) == 2
    big, small = zones
    assert big.n_cells == 20 and small.n_cells == 12
    np.testing.assert_allclose(big.range_a, (0.6, 0.9))
    np.testing.assert_allclose(big.range_b, (1.5, 1.9))
    np.testing.assert_allclose(big.peak_q, (0.7, 1.7))
    assert big.peak == 0.95
    np.testing.assert_allclose(small.range_a, (0.1, 0.3))
    np.testing.assert_allclose(small.range_b, (0.2, 0.5))
    assert [z.n_cells for z in dx.high_dexterity_zones(m, 0.8)] == [12, 1]


def test_plot_writes_png_atomically(tmp_path):
    _, m = _ur5_map(n=46)
    out = tmp_path / "map.png"
    png = dx.plot_dexterity_map(m, out, zones=dx.high_dexterity_zones(m, 0.3))
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and out.read_bytes() == png
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.png"]  # no temp file left
    with pytest.raises(sb.StiffbayesError, match="cannot write"):
        dx.plot_dexterity_map(m, tmp_path / "missing_dir" / "map.png")


def test_bad_inputs():
    robot = sb.load_robot("ur5")
    with pytest.raises(sb.StiffbayesError, match="joint_pair"):
        dx.dexterity_map(robot, joint_pair=(1, 1), length=1.0)
    with pytest.raises(sb.StiffbayesError, match="joint_pair"):
        dx.dexterity_map(robot, joint_pair=(1, 6), length=1.0)
    with pytest.raises(sb.StiffbayesError, match="argument 'fixed_q'.*last dimension must be 6"):
        dx.dexterity_map(robot, fixed_q=np.zeros(5), length=1.0)
    with pytest.raises(sb.StiffbayesError, match="argument 'length'"):
        dx.dexterity_map(robot, length=-1.0)
    with pytest.raises(sb.StiffbayesError, match="argument 'ranges'"):
        dx.dexterity_map(robot, length=1.0, ranges=((1.0, 0.0), (0.0, 1.0)))

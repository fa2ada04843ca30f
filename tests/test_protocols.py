"""Experiment protocols: random poses inside the limits, the thesis's protocol (seed 000 §5)."""

from __future__ import annotations

import numpy as np
import pytest

import stiffbayes as sb
from stiffbayes.design import protocols
from stiffbayes.errors import ConfigurationError
from stiffbayes.mechanics.loads import THESIS_LOAD
from stiffbayes.mechanics.sensors import WirePotentiometer


@pytest.fixture(scope="module")
def robot():
    return sb.load_robot("ur5")


def _kf_inverse_eq_89(robot, q, length=0.8488):
    """Independent oracle: 1/k_F with k_F = (1/6) sqrt(tr(JᵀJ) tr((JᵀJ)^-1)) of J_N (eq. 89, 118-119)."""
    jac = np.array(sb.jacobian_base(robot, q))
    jac[..., :3, :] /= length
    jtj = np.swapaxes(jac, -1, -2) @ jac
    kf = np.sqrt(np.trace(jtj, axis1=-2, axis2=-1) * np.trace(np.linalg.inv(jtj), axis1=-2, axis2=-1)) / 6.0
    return 1.0 / kf


def test_random_design(robot):
    q = protocols.random_design(robot, 50, seed=3)
    assert q.shape == (50, 6)
    assert np.all(q >= np.asarray(robot.lower)) and np.all(q <= np.asarray(robot.upper))
    np.testing.assert_array_equal(q, protocols.random_design(robot, 50, seed=3))
    assert not np.array_equal(q, protocols.random_design(robot, 50, seed=4))
    # uniform: the mean of each joint is near the middle of its range (sd of the mean ~ 0.5 rad)
    assert np.all(np.abs(q.mean(axis=0)) < 2.0)
    masked = protocols.random_design(robot, 20, seed=3, envelope=lambda qq: qq[:, 1] < -1.0)
    assert masked.shape == (20, 6) and np.all(masked[:, 1] < -1.0)
    with pytest.raises(ConfigurationError, match="only 0 of"):
        protocols.random_design(robot, 1, seed=0, envelope=lambda qq: np.zeros(len(qq), bool), batch=16, max_batches=2)
    with pytest.raises(ConfigurationError, match="argument 'n'"):
        protocols.random_design(robot, 0, seed=0)
    with pytest.raises(ConfigurationError, match="bool array"):
        protocols.random_design(robot, 2, seed=0, envelope=lambda qq: np.ones(3))


@pytest.mark.parametrize("zone", ["inside", "outside"])
def test_thesis_design(robot, zone):
    d = protocols.thesis_design(robot, 12, zone=zone, seed=1)
    q = d.q
    assert q.shape == (12, 6) and d.zone == zone
    # θ1 = 0, θ4 = θ5 = 45° (seed 000 §5.2.1)
    np.testing.assert_array_equal(q[:, 0], 0.0)
    np.testing.assert_allclose(q[:, 3:5], np.deg2rad(45.0), atol=0)
    # the 1.904 kg mass on the 0.5 m cantilever along tool x, kept parallel to the ground
    assert d.load is THESIS_LOAD
    assert float(d.load.mass) == 1.904 and np.allclose(d.load.offset_tool, [0.5, 0.0, 0.0])
    tcp = np.asarray(sb.fk(robot, q))
    np.testing.assert_allclose(tcp[:, 2, 0], 0.0, atol=1e-12)  # tool x horizontal
    tip = tcp[:, :3, 3] + 0.5 * tcp[:, :3, 0]
    frames = np.asarray(sb.joint_frames(robot, q))
    assert np.all(frames[:, :, 2, 3] >= 0.05) and np.all(tip[:, 2] >= 0.05)
    # the wire potentiometer to the flange centre, anchored on the table
    assert isinstance(d.sensor, WirePotentiometer) and float(d.sensor.anchor_base[2]) == 0.0
    ikf = _kf_inverse_eq_89(robot, q)
    np.testing.assert_allclose(d.inverse_condition, ikf, rtol=1e-9)
    t2, t3 = np.rad2deg(q[:, 1]), np.rad2deg(q[:, 2])
    z1 = (t2 >= -237) & (t2 <= -152) & (t3 >= 100) & (t3 <= 172)
    z2 = (t2 >= -89) & (t2 <= 23) & (t3 >= 100) & (t3 <= 172)
    if zone == "inside":
        assert np.all(z1 | z2) and np.all(ikf >= 0.3)
        assert set(d.zone_name) <= {"Z1c", "Z2c"}
    else:
        assert not np.any(z1 | z2) and np.all(ikf <= 0.12) and np.all(ikf >= 0.03)
        assert set(d.zone_name) == {""}


def test_thesis_design_similar_blocks(robot):
    d = protocols.thesis_design(robot, 12, zone="inside", seed=2, similar=6)
    deg = np.rad2deg(d.q[:, 1:3]).reshape(2, 6, 2)
    within = np.max(np.ptp(deg, axis=1))  # largest (θ2, θ3) range inside a block [deg]
    assert within < 30.0 and len({tuple(r) for r in d.q.round(12)}) == 12
    independent = protocols.thesis_design(robot, 12, zone="inside", seed=2)
    assert np.max(np.ptp(np.rad2deg(independent.q[:, 1:3]), axis=0)) > 2 * within
    with pytest.raises(ConfigurationError, match="argument 'similar'"):
        protocols.thesis_design(robot, 10, similar=6)


def test_thesis_design_refuses_bad_arguments(robot):
    with pytest.raises(ConfigurationError, match="argument 'zone'"):
        protocols.thesis_design(robot, 6, zone="middle")
    with pytest.raises(ConfigurationError, match="6-joint"):
        protocols.thesis_design(sb.load_robot("panda"), 6)

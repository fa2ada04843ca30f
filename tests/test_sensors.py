"""Sensor models: exact vs linear predictions, the design matrix, blind joints, I/O."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stiffbayes as sb
from stiffbayes.mechanics.elastostatics import deflection_linear
from stiffbayes.mechanics.loads import THESIS_LOAD, ForcePull, HangingMass, wrench_base
from stiffbayes.mechanics.sensors import (
    DialGauge,
    JointEncoders,
    PointTracker,
    PoseTracker,
    WirePotentiometer,
    blind_joints,
    design_matrix,
    differential,
    matrix_from_rotvec,
    potentiometer_metres_to_volts,
    potentiometer_volts_to_metres,
    predict_exact,
    predict_linear,
    reading,
    rotvec_from_matrix,
    sensor_from_dict,
    sensor_jacobian,
    sensor_to_dict,
)

OFFSET = [0.08, -0.03, 0.12]


def all_sensors(n):
    return [
        PoseTracker(OFFSET, 1e-5),
        PointTracker(OFFSET, 2e-5),
        WirePotentiometer([0.6, -0.4, 0.2], OFFSET, 1e-5),
        DialGauge([0.3, -0.5, 0.8], OFFSET, None),
        JointEncoders(n, 1e-6),
    ]


@pytest.fixture(scope="module", params=["ur5", "panda"])
def case(request):
    robot = sb.load_robot(request.param)
    rng = np.random.default_rng(7)
    lo, hi = np.asarray(robot.lower), np.asarray(robot.upper)
    q = rng.uniform(np.maximum(lo, -2.5), np.minimum(hi, 2.5), (4, robot.n_joints))
    dq = rng.standard_normal((4, robot.n_joints)) * 1e-3
    return robot, q, dq


def test_kinds_and_components():
    kinds = [s.kind for s in all_sensors(6)]
    assert kinds == ["pose_tracker", "point_tracker", "wire_potentiometer", "dial_gauge", "joint_encoders"]
    assert [s.n_components for s in all_sensors(7)] == [6, 3, 1, 1, 7]


def test_linearisation_is_first_order(case):
    """exact - linear shrinks like |dq|^2: halving dq divides the error by ~4."""
    robot, q, dq = case
    for s in all_sensors(robot.n_joints):
        assert reading(robot, s, q).shape == (4, s.n_components)
        assert sensor_jacobian(robot, s, q).shape == (4, s.n_components, robot.n_joints)
        errs = []
        for h in (1.0, 0.5, 0.25):
            e = predict_exact(robot, s, q, q + h * dq) - predict_linear(robot, s, q, h * dq)
            errs.append(float(jnp.max(jnp.abs(e))))
        if isinstance(s, JointEncoders):
            assert errs[0] < 1e-15  # exactly linear
            continue
        lin = float(jnp.max(jnp.abs(predict_linear(robot, s, q, dq))))
        assert errs[0] < 1e-2 * lin, s.kind
        assert 3.5 < errs[0] / errs[1] < 4.5 and 3.5 < errs[1] / errs[2] < 4.5, (s.kind, errs)


def test_sensor_jacobian_is_derivative_of_exact(case):
    """S(q) equals jax.jacfwd of the exact differential in the loaded pose, at q."""
    robot, q, _ = case
    if robot.n_joints != 6:
        return  # the Panda's S is checked to first order in test_linearisation_is_first_order
    for s in all_sensors(robot.n_joints)[:4]:
        # derivative of predict_exact(q, q + dq) in dq at dq = 0
        auto = jax.jit(jax.vmap(lambda qq, s=s: jax.jacfwd(lambda d: predict_exact(robot, s, qq, qq + d))(jnp.zeros_like(qq))))(q)
        np.testing.assert_allclose(np.asarray(sensor_jacobian(robot, s, q)), np.asarray(auto), atol=1e-12)


def test_design_matrix_times_compliance_is_linear_prediction(case):
    robot, q, _ = case
    k = np.asarray(robot.nominal_stiffness)
    w = wrench_base(robot, THESIS_LOAD, q)
    dq_lin = deflection_linear(robot, q, w, k)
    for s in all_sensors(robot.n_joints):
        h = design_matrix(robot, s, q, w)
        np.testing.assert_allclose(
            np.asarray(h @ (1.0 / k)), np.asarray(predict_linear(robot, s, q, dq_lin)), rtol=1e-12, atol=1e-18
        )


def test_design_matrix_is_thesis_eq_98_for_a_pose_sensor_at_the_tcp():
    robot = sb.load_robot("ur5")
    q = np.random.default_rng(1).uniform(-2.5, 2.5, (4, 6))
    w = np.array([13.20, 13.20, 0.0, 0.0, 0.0, 9.336])  # seed 000 eq. 120
    h = np.asarray(design_matrix(robot, PoseTracker(), q, np.broadcast_to(w, (4, 6))))
    for e in range(4):
        jac = np.asarray(sb.jacobian_base(robot, q))[e]
        a = np.empty((6, 6))
        for i in range(6):
            for j in range(6):
                a[i, j] = jac[i, j] * sum(jac[l, j] * w[l] for l in range(6))  # eq. 98
        np.testing.assert_allclose(h[e], a, rtol=1e-13, atol=1e-15)


def test_ur5_joint1_blind_under_hanging_masses_only():
    """A weight has no moment about a vertical axis: k_1 needs a horizontal pull."""
    robot = sb.load_robot("ur5")
    rng = np.random.default_rng(3)
    q = rng.uniform(-2.5, 2.5, (4, 6))
    sensors = [PoseTracker(OFFSET), PointTracker(OFFSET), WirePotentiometer([0.5, 0.5, 0.0], OFFSET)]
    w_masses = np.array(wrench_base(robot, THESIS_LOAD, q))
    w_masses[2:] = np.asarray(wrench_base(robot, HangingMass(5.0, [0.0, 0.2, 0.1]), q))[2:]
    blind = blind_joints(robot, sensors, q, w_masses)
    assert blind.tolist() == [True, False, False, False, False, False]
    # one horizontal pull among the experiments makes joint 1 visible
    w_pull = w_masses.copy()
    w_pull[0] = np.asarray(wrench_base(robot, ForcePull(20.0, [1.0, 0.0, 0.0], [0.0, 0.0, 0.1]), q[0]))
    assert not blind_joints(robot, sensors, q, w_pull).any()


def test_point_on_joint6_axis_is_blind_to_joint6():
    robot = sb.load_robot("ur5")  # UR5 TCP z is joint 6's axis
    q = np.random.default_rng(5).uniform(-2.5, 2.5, (4, 6))
    w = np.asarray(wrench_base(robot, ForcePull(20.0, [1.0, 0.3, 0.0], [0.1, 0.0, 0.0]), q))
    on_axis = PointTracker([0.0, 0.0, 0.15])
    assert blind_joints(robot, on_axis, q, w).tolist() == [False] * 5 + [True]
    assert not blind_joints(robot, PointTracker([0.05, 0.0, 0.15]), q, w).any()
    assert not blind_joints(robot, PoseTracker([0.0, 0.0, 0.15]), q, w).any()  # sees the rotation


def test_rotvec_round_trip_including_near_pi():
    rng = np.random.default_rng(0)
    axes = rng.standard_normal((6, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.array([0.0, 1e-9, 0.3, 2.0, np.pi - 1e-7, np.pi])
    w = axes * angles[:, None]
    r = matrix_from_rotvec(w)
    np.testing.assert_allclose(np.asarray(matrix_from_rotvec(rotvec_from_matrix(r))), np.asarray(r), atol=1e-12)
    np.testing.assert_allclose(np.asarray(rotvec_from_matrix(r))[:5], w[:5], atol=1e-9)


def test_pose_differential_from_absolute_readings(case):
    robot, q, dq = case
    s = PoseTracker(OFFSET)
    d = differential(s, reading(robot, s, q), reading(robot, s, q + dq))
    np.testing.assert_allclose(np.asarray(d), np.asarray(predict_exact(robot, s, q, q + dq)), atol=1e-13)


def test_potentiometer_eq_110_113():
    # eq. 112: x = (L / Vs) Vo; a 1.25 m stroke at 10 V gives 0.125 m per volt
    np.testing.assert_allclose(potentiometer_volts_to_metres([0.0, 2.0, 10.0], 10.0, 1.25), [0.0, 0.25, 1.25])
    x = np.array([0.01, 0.4])
    np.testing.assert_allclose(potentiometer_volts_to_metres(potentiometer_metres_to_volts(x, 5.0, 1.0), 5.0, 1.0), x)
    assert potentiometer_metres_to_volts(1.0, 5.0, 2.0) == pytest.approx(2.5)  # eq. 113: Vo/x = Vs/L
    with pytest.raises(sb.ConfigurationError, match="v_supply"):
        potentiometer_volts_to_metres(1.0, 0.0, 1.0)
    with pytest.raises(sb.ConfigurationError, match="length"):
        potentiometer_volts_to_metres(1.0, 5.0, -1.0)
    with pytest.raises(sb.ConfigurationError, match="v_out"):
        potentiometer_volts_to_metres([1.0, np.nan], 5.0, 1.0)


def test_dict_round_trip():
    for s in all_sensors(6):
        d = sensor_to_dict(s)
        back = sensor_from_dict(d, n_joints=6)
        assert type(back) is type(s) and sensor_to_dict(back) == d
    assert sensor_to_dict(DialGauge([0, 0, 2.0]))["axis"] == [0.0, 0.0, 1.0]
    assert sensor_from_dict({"type": "joint_encoders"}, n_joints=7).n == 7
    assert sensor_from_dict({"type": "point_tracker", "sigma": "infer"}).sigma is None
    # a wire potentiometer's measuring range travels with it (and only when declared)
    wire = sensor_from_dict({"type": "wire_potentiometer", "anchor": [0.5, 0.3, 0.0], "range": [0.1, 1.4], "sigma": 1e-5})
    assert wire.range_m == (0.1, 1.4) and sensor_to_dict(wire)["range"] == [0.1, 1.4]
    assert sensor_from_dict(sensor_to_dict(wire)).range_m == (0.1, 1.4)
    assert "range" not in sensor_to_dict(WirePotentiometer([0.5, 0.3, 0.0]))


@pytest.mark.parametrize(
    "d, key",
    [
        ({"type": "laser"}, "type"),
        ({"offset": [0, 0, 0]}, "type"),
        ({"type": "point_tracker", "offset": [0, 0]}, "offset"),
        ({"type": "point_tracker", "sigma": -1e-5}, "sigma"),
        ({"type": "point_tracker", "sigma": "guess"}, "sigma"),
        ({"type": "point_tracker", "colour": 1}, "colour"),
        ({"type": "wire_potentiometer", "offset": [0, 0, 0]}, "anchor"),
        ({"type": "wire_potentiometer", "anchor": [1, 0, 0], "range": [1.0, 0.5]}, "'range'"),
        ({"type": "wire_potentiometer", "anchor": [1, 0, 0], "range": [0.5]}, "'range'"),
        ({"type": "wire_potentiometer", "anchor": [1, 0, 0], "range": "1 m"}, "'range'"),
        ({"type": "dial_gauge", "axis": [0, 0, 0]}, "axis"),
        ({"type": "dial_gauge", "axis": ["x", 0, 0]}, "axis"),
        ({"type": "joint_encoders"}, "'n'"),
        ({"type": "joint_encoders", "n": 2.5}, "'n'"),
    ],
)
def test_bad_sidecar_tables_name_the_key(d, key):
    with pytest.raises(sb.DataError, match=key):
        sensor_from_dict(d, where="data.toml [sensors.s]")


def test_bad_constructor_and_call_arguments():
    robot = sb.load_robot("ur5")
    with pytest.raises(sb.ConfigurationError, match="sigma"):
        PointTracker([0, 0, 0], -1.0)
    with pytest.raises(sb.ConfigurationError, match="offset_tool"):
        PoseTracker([0, 0, np.nan])
    with pytest.raises(sb.ConfigurationError, match="axis_base"):
        DialGauge([0, 0, 0])
    with pytest.raises(sb.ConfigurationError, match="anchor_base"):
        WirePotentiometer([1, 2])
    with pytest.raises(sb.ConfigurationError, match="'n'"):
        JointEncoders(0)
    with pytest.raises(sb.ConfigurationError, match="JointEncoders"):
        reading(robot, JointEncoders(7), np.zeros(6))
    with pytest.raises(sb.ConfigurationError, match="'q'"):
        reading(robot, PointTracker(), np.zeros(5))
    with pytest.raises(sb.ConfigurationError, match="'wrench'"):
        design_matrix(robot, PointTracker(), np.zeros(6), np.zeros(3))
    with pytest.raises(sb.ConfigurationError, match="'sensor'"):
        sensor_jacobian(robot, "tracker", np.zeros(6))

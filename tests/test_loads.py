"""Load cases: hand-computed wrenches, batching, validation, sidecar tables."""

import jax
import numpy as np
import pytest

import stiffbayes as sb
from stiffbayes.kinematics.robot import GRAVITY
from stiffbayes.mechanics.loads import (
    THESIS_LOAD,
    ForcePull,
    HangingMass,
    load_from_dict,
    load_to_dict,
    wrench_base,
)


@pytest.fixture(scope="module")
def turntable():
    """One vertical revolute joint, TCP 0.3 m up the axis: R(q) = Rz(q), p = (0, 0, 0.3)."""
    tool = np.eye(4)
    tool[2, 3] = 0.3
    return sb.Robot.from_chain(np.eye(4)[None], [[0.0, 0.0, 1.0]], tool=tool, name="turntable")


@pytest.fixture(scope="module")
def ur5():
    return sb.load_robot("ur5")


def test_hanging_mass_hand_computed(turntable):
    # q = pi/2: the tool x axis points along base y, so r_base = (0, 0.5, 0);
    # f = (0, 0, -m g); m = r x f = (0.5 * (-m g), 0, 0)
    m = 2.0
    w = np.asarray(wrench_base(turntable, HangingMass(m, [0.5, 0.0, 0.0]), np.array([np.pi / 2])))
    np.testing.assert_allclose(w, [0, 0, -m * GRAVITY, -0.5 * m * GRAVITY, 0, 0], atol=1e-12)


def test_force_pull_hand_computed(turntable):
    # q = 0, pull 10 N along (1, 1, 0)/sqrt2 applied 0.2 m along tool z (= base z):
    # m = (0, 0, 0.2) x f = (-0.2 f_y, 0.2 f_x, 0)
    f = 10.0 / np.sqrt(2.0)
    pull = ForcePull(10.0, [1.0, 1.0, 0.0], [0.0, 0.0, 0.2])
    w = np.asarray(wrench_base(turntable, pull, np.array([0.0])))
    np.testing.assert_allclose(w, [f, f, 0, -0.2 * f, 0.2 * f, 0], atol=1e-12)
    assert float(pull.payload_kg) == 0.0
    assert float(ForcePull(5.0, [0, 0, 1], payload=0.3).payload_kg) == 0.3


def test_thesis_load_matches_eq_120(ur5):
    # seed 000 eq. 120: |f| = m g = 18.67 N on a 0.5 m lever gives a 9.336 Nm moment
    assert float(THESIS_LOAD.payload_kg) == 1.904
    q = np.array([[0.0, -1.0, 1.5, -0.5, 1.57, 0.0], [0.5, -2.0, 2.0, 0.3, -1.0, 0.7]])
    w = np.asarray(wrench_base(ur5, THESIS_LOAD, q))
    assert w.shape == (2, 6)
    np.testing.assert_allclose(np.linalg.norm(w[:, :3], axis=1), 18.6718, atol=1e-4)
    # the lever is perpendicular to f exactly when the cantilever is horizontal
    r_base = np.asarray(sb.fk(ur5, q))[:, :3, :3] @ np.array([0.5, 0.0, 0.0])
    expected = np.cross(r_base, [0.0, 0.0, -1.904 * GRAVITY])
    np.testing.assert_allclose(w[:, 3:], expected, atol=1e-12)
    # the moment is always perpendicular to gravity
    np.testing.assert_allclose(w[:, 5], 0.0, atol=1e-12)


def test_batched_and_traceable(ur5):
    q = np.zeros((2, 3, 6))
    assert wrench_base(ur5, THESIS_LOAD, q).shape == (2, 3, 6)
    assert wrench_base(ur5, None, q).shape == (2, 3, 6)
    # a load can be built from traced values (e.g. an uncertain mass inside a model)
    ws = jax.vmap(lambda m: wrench_base(ur5, HangingMass(m, [0.0, 0.0, 0.1]), np.zeros(6)))(np.array([1.0, 2.0]))
    np.testing.assert_allclose(np.asarray(ws[1]), 2.0 * np.asarray(ws[0]), rtol=1e-14)


def test_gravity_comes_from_the_robot(turntable):
    tilted = turntable.replace(gravity=np.array([0.0, -GRAVITY, 0.0]))
    w = np.asarray(wrench_base(tilted, HangingMass(1.0), np.array([0.0])))
    np.testing.assert_allclose(w[:3], [0, -GRAVITY, 0], atol=1e-12)


@pytest.mark.parametrize(
    "make, arg",
    [
        (lambda: HangingMass(-1.0, [0, 0, 0]), "mass"),
        (lambda: HangingMass(float("nan"), [0, 0, 0]), "mass"),
        (lambda: HangingMass(1.0, [0, 0]), "offset_tool"),
        (lambda: HangingMass(1.0, [0, np.inf, 0]), "offset_tool"),
        (lambda: ForcePull(10.0, [0, 0, 0]), "direction_base"),
        (lambda: ForcePull(-1.0, [1, 0, 0]), "force"),
        (lambda: ForcePull(1.0, [1, 0, 0], payload=-2), "payload"),
        (lambda: ForcePull("ten", [1, 0, 0]), "force"),
    ],
)
def test_bad_arguments_name_the_argument(make, arg):
    with pytest.raises(sb.ConfigurationError, match=arg):
        make()


def test_bad_q_and_load(ur5):
    with pytest.raises(sb.ConfigurationError, match="'q'"):
        wrench_base(ur5, THESIS_LOAD, np.zeros(5))
    with pytest.raises(sb.ConfigurationError, match="'q'"):
        wrench_base(ur5, THESIS_LOAD, np.full(6, np.nan))
    with pytest.raises(sb.ConfigurationError, match="'load'"):
        wrench_base(ur5, "1 kg", np.zeros(6))


def test_dict_round_trip_and_errors():
    for load in (THESIS_LOAD, ForcePull(12.5, [0.0, 1.0, 0.0], [0.1, 0.0, 0.0], payload=0.2, label="cable")):
        back = load_from_dict(load_to_dict(load))
        assert type(back) is type(load) and back.label == load.label
        for a, b in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(load)):
            assert np.array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(sb.DataError, match="'type'"):
        load_from_dict({"type": "anvil"})
    with pytest.raises(sb.DataError, match="'mass'"):
        load_from_dict({"type": "hanging_mass", "offset": [0, 0, 0]})
    with pytest.raises(sb.DataError, match="loads.a.*'mass'"):
        load_from_dict({"type": "hanging_mass", "mass": -1.0}, where="loads.a")
    with pytest.raises(sb.DataError, match="'direction'"):
        load_from_dict({"type": "force_pull", "force": 1.0, "direction": [0, 0, 0]})
    with pytest.raises(sb.DataError, match="'colour'"):
        load_from_dict({"type": "hanging_mass", "mass": 1.0, "colour": "red"})

"""Foundation smoke tests: loading, shapes, the seed-001 Figure 2.22 oracle."""

import numpy as np
import pytest

import stiffbayes as sb

# seed 001, Figure 2.22: IRB1400 Jacobian at q = 0, lengths in mm (DESIGN §4)
FIG_2_22 = np.array(
    [
        [0, -720, -120, 0, 0, 0],
        [955, 0, 0, 0, 0, 0],
        [0, 805, 805, 0, 85, 0],
        [0, 0, 0, 1, 0, 1],
        [0, -1, -1, 0, -1, 0],
        [1, 0, 0, 0, 0, 0],
    ],
    dtype=float,
)


def test_irb1400_figure_2_22():
    robot = sb.load_robot("irb1400")
    j = np.array(sb.jacobian_base(robot, np.zeros(6)))
    j[:3] *= 1000.0  # m -> mm, as in the book
    np.testing.assert_allclose(j, FIG_2_22, atol=1e-9)


@pytest.mark.parametrize("name", sb.list_robots())
def test_batched_shapes(name):
    robot = sb.load_robot(name)
    n = robot.n_joints
    q = np.zeros((2, 3, n))
    assert sb.fk(robot, q).shape == (2, 3, 4, 4)
    assert sb.jacobian_base(robot, q).shape == (2, 3, 6, n)
    assert sb.joint_frames(robot, q).shape == (2, 3, n, 4, 4)


def test_unknown_robot_names_the_choices():
    with pytest.raises(sb.StiffbayesError, match="unknown robot 'ur6'.*ur5"):
        sb.load_robot("ur6")

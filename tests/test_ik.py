"""Inverse kinematics: round trips from random reachable poses, unreachable targets, limits.

One ``ik`` call per robot (one compilation each): reachable and unreachable targets
are solved in the same batch. Tolerance: the pose is reached to 1e-10 m / rad,
checked independently with ``fk``.
"""

import numpy as np
import pytest

import stiffbayes as sb
from stiffbayes.kinematics.inverse import ik
from stiffbayes.kinematics.transforms import log_so3

N_REACH = 12


def _targets(robot, rng):
    """N_REACH reachable poses (fk of random q inside the limits) + 4 unreachable ones."""
    lo, hi = np.asarray(robot.lower), np.asarray(robot.upper)
    q_true = rng.uniform(lo, hi, (N_REACH, robot.n_joints))
    t = np.asarray(sb.fk(robot, q_true))
    far = t[:4].copy()
    far[:, :3, 3] = far[:, :3, 3] / np.linalg.norm(far[:, :3, 3], axis=1, keepdims=True) * 5.0  # 5 m away
    q0 = np.clip(q_true + rng.normal(0.0, 0.3, q_true.shape), lo, hi)
    return q_true, np.concatenate([t, far]), np.concatenate([q0, q0[:4]])


def _pose_residual(t, target):
    dp = np.linalg.norm(target[..., :3, 3] - t[..., :3, 3], axis=-1)
    dr = np.linalg.norm(np.asarray(log_so3(target[..., :3, :3] @ np.swapaxes(t[..., :3, :3], -1, -2))), axis=-1)
    return np.maximum(dp, dr)


@pytest.mark.parametrize("name", ["ur5", "panda"])
def test_round_trip_and_unreachable(name):
    robot = sb.load_robot(name)
    rng = np.random.default_rng(2024)
    q_true, targets, q0 = _targets(robot, rng)
    res = ik(robot, targets, q0, n_starts=4, seed=1)
    assert res.q.shape == (N_REACH + 4, robot.n_joints)
    assert res.residual.shape == res.converged.shape == (N_REACH + 4,)
    q = np.asarray(res.q)
    # answers always inside the limits (sin reparametrisation)
    assert np.all(q >= np.asarray(robot.lower)) and np.all(q <= np.asarray(robot.upper))
    conv = np.asarray(res.converged)
    assert conv[:N_REACH].all(), np.asarray(res.residual)[:N_REACH]
    # independent check of the claim: fk of the answer reaches the target
    achieved = _pose_residual(np.asarray(sb.fk(robot, q)), targets)
    assert achieved[:N_REACH].max() <= 1e-10
    np.testing.assert_allclose(np.asarray(res.residual), achieved, atol=1e-13)
    # 5 m away is beyond every arm here: reported as not converged, with a large residual
    assert not conv[N_REACH:].any()
    assert np.asarray(res.residual)[N_REACH:].min() > 1.0


def test_raise_on_failure_and_bad_inputs():
    robot = sb.load_robot("ur5")
    _, targets, q0 = _targets(robot, np.random.default_rng(2024))  # same shapes: no new compilation
    with pytest.raises(sb.UnreachableError, match=rf"not reached \(target index \[{N_REACH}\]\)"):
        ik(robot, targets, q0, n_starts=4, seed=1, raise_on_failure=True)
    t = np.asarray(sb.fk(robot, np.zeros(6)))
    with pytest.raises(sb.StiffbayesError, match=r"argument 'q0'.*last dimension must be 6"):
        ik(robot, t, np.zeros(5))
    with pytest.raises(sb.StiffbayesError, match=r"argument 'target_pose'.*\(\.\.\., 4, 4\)"):
        ik(robot, t[:3], np.zeros(6))
    bad = t.copy()
    bad[0, 0] = np.nan
    with pytest.raises(sb.StiffbayesError, match=r"argument 'target_pose'.*non-finite"):
        ik(robot, bad, np.zeros(6))
    skewed = t.copy()
    skewed[:3, :3] *= 1.1
    with pytest.raises(sb.StiffbayesError, match="not a proper rotation"):
        ik(robot, skewed, np.zeros(6))
    with pytest.raises(sb.StiffbayesError, match="n_starts"):
        ik(robot, t, np.zeros(6), n_starts=0)

"""Batch routes (design/route.py): nearest neighbour + 2-opt in moveJ time, legs through check_motion."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from stiffbayes.design.cost import cost_from_dict
from stiffbayes.design.route import check_route, nearest_neighbour, route_order, route_time, safe_route, time_matrix, two_opt


def _cost(speed=0.5, acc=1.0):
    return cost_from_dict({}, load_names=("a",), speed=speed, acc=acc)


def _brute(t):
    nodes = range(1, t.shape[0])
    return min(route_time(t, p) for p in itertools.permutations(nodes))


def test_two_opt_improves_nn_and_is_near_the_optimum():
    rng = np.random.default_rng(7)
    cost = _cost()
    ratios = []
    for _ in range(30):
        q0, poses = rng.uniform(-2, 2, 6), rng.uniform(-2, 2, (7, 6))
        t = time_matrix(cost, q0, poses)
        nn = nearest_neighbour(t)
        opt = two_opt(t, nn)
        assert sorted(opt) == list(range(1, 8))  # a permutation of the poses
        assert route_time(t, opt) <= route_time(t, nn) + 1e-12
        # 2-opt leaves no improving reversal
        path = [0] + opt
        for i in range(1, len(path) - 1):
            for j in range(i + 1, len(path)):
                cand = path[:i] + path[i:j + 1][::-1] + path[j + 1:]
                assert route_time(t, cand[1:]) >= route_time(t, opt) - 1e-9
        best = _brute(t)
        assert route_time(t, opt) >= best - 1e-9
        ratios.append(route_time(t, opt) / best)
    assert np.median(ratios) <= 1.02 and max(ratios) <= 1.15, ratios  # measured: median 1.00, max ~1.1


def test_time_matrix_is_the_movej_time_and_order_is_zero_based():
    cost = _cost()
    q0 = np.zeros(6)
    poses = np.array([[2.0, 0, 0, 0, 0, 0], [0.1, 0, 0, 0, 0, 0], [1.0, 0, 0, 0, 0, 0]])
    t = time_matrix(cost, q0, poses)
    assert t[0, 1] == pytest.approx(2.0 / 0.5 + 0.5)  # cruising: D/v + v/a
    assert t[0, 2] == pytest.approx(2 * np.sqrt(0.1))  # ramp only (D < v²/a): 2 sqrt(D/a)
    np.testing.assert_array_equal(route_order(cost, q0, poses), [1, 2, 0])  # 0.1, 1.0, 2.0 rad along joint 1


def test_every_leg_of_a_safe_route_passes_check_motion():
    from stiffbayes.campaign.config import demo_config
    from stiffbayes.campaign.routes import candidate_pool, home_pose
    from stiffbayes.hardware.safety import check_motion

    rig = demo_config(0).rig
    env = rig.envelope
    home = home_pose(rig.robot, env, None)
    pool = candidate_pool(rig.robot, env, home, 256, seed=3)
    rng = np.random.default_rng(1)
    for _ in range(3):
        poses = pool[rng.choice(len(pool), 6, replace=False)]
        order, bad = safe_route(rig.cost, rig.robot, env, home, poses, payloads=(0.0, 4.5))
        assert sorted(order.tolist()) == list(range(6))
        if bad:  # a leg that no order could avoid is reported, never hidden
            assert check_route(rig.robot, env, home, poses[order], (0.0, 4.5))
            continue
        pts = [home] + list(poses[order])
        for a, b in zip(pts[:-1], pts[1:]):
            for kg in (0.0, 4.5):
                check_motion(rig.robot, env, a, b, env.speed_cap, env.acc_cap, kg)  # raises if refused

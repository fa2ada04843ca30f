r"""The order in which a batch visits its poses: a short tour in moveJ time.

The distance between two poses is the moveJ time of UR's profile at the rig's caps
(:func:`stiffbayes.design.cost.move_time`), not a joint-space norm: the leading joint
sets the time. A batch starts at the arm's pose q_0 and visits r_1 … r_B (an open
path, :func:`stiffbayes.design.cost.batch_time` pays every leg twice, out unloaded and
back loaded). The path is built nearest-neighbour from q_0 and improved by 2-opt
(reversing a segment r_i … r_j when T(r_{i-1}, r_j) + T(r_i, r_{j+1}) is shorter than
T(r_{i-1}, r_i) + T(r_j, r_{j+1}); the open end has no closing leg) until no reversal
helps. B is small (≤ 16 or so): the O(B²) sweep over a precomputed time matrix is
a few microseconds, so no routing library is used (OR-Tools would add a 30 MB
dependency for 8 points).

Safety: :func:`check_route` runs :func:`stiffbayes.hardware.safety.check_motion` on every
leg, unloaded and with the load's payload; :func:`safe_route` orders the poses so that
every leg passes, giving a failing leg an infinite time and re-running the tour
(legs that still fail are reported: the campaign's :func:`plan_route` then goes via home).
"""

from __future__ import annotations

import numpy as np

from stiffbayes.design.cost import CostModel, move_time
from stiffbayes.errors import SafetyError

__all__ = ["time_matrix", "nearest_neighbour", "two_opt", "route_order", "route_time", "check_route", "safe_route"]


def time_matrix(cost: CostModel, q_start, poses) -> np.ndarray:
    """(B+1, B+1) moveJ times [s] between q_start (index 0) and the poses (1 … B)."""
    pts = np.concatenate([np.asarray(q_start, dtype=np.float64)[None], np.asarray(poses, dtype=np.float64)])
    return np.asarray(move_time(cost, pts[:, None, :], pts[None, :, :]), dtype=np.float64)


def route_time(t: np.ndarray, order) -> float:
    """Length of the open path 0 → order[0] → … → order[-1] (indices into ``t``, 1-based poses)."""
    path = [0] + [int(i) for i in order]
    return float(sum(t[a, b] for a, b in zip(path[:-1], path[1:])))


def nearest_neighbour(t: np.ndarray) -> list[int]:
    """Open path from node 0 through every other node, always to the nearest unvisited one."""
    left = set(range(1, t.shape[0]))
    path, cur = [], 0
    while left:
        nxt = min(left, key=lambda j: (t[cur, j], j))
        path.append(nxt)
        left.remove(nxt)
        cur = nxt
    return path


def two_opt(t: np.ndarray, order, max_sweeps: int = 100) -> list[int]:
    """2-opt of an open path from node 0 (segment reversals while one shortens the path)."""
    path = [0] + [int(i) for i in order]
    n = len(path)
    for _ in range(max_sweeps):
        improved = False
        for i in range(1, n - 1):
            for j in range(i + 1, n):
                a, b = path[i - 1], path[i]
                c = path[j]
                d = path[j + 1] if j + 1 < n else None
                old = t[a, b] + (t[c, d] if d is not None else 0.0)
                new = t[a, c] + (t[b, d] if d is not None else 0.0)
                if new < old - 1e-12:
                    path[i:j + 1] = path[i:j + 1][::-1]
                    improved = True
        if not improved:
            break
    return path[1:]


def route_order(cost: CostModel, q_start, poses) -> np.ndarray:
    """Visiting order (0-based indices into ``poses``): nearest neighbour, then 2-opt."""
    t = time_matrix(cost, q_start, poses)
    return np.asarray(two_opt(t, nearest_neighbour(t)), dtype=int) - 1


def check_route(robot, envelope, q_start, route, payloads=(0.0,)) -> list[tuple[int, SafetyError]]:
    """check_motion on every leg q_start → r_1 → … → r_B, for each payload [kg].

    Returns the failing legs as (index of the leg's end in ``route``, error); [] if all pass.
    The loaded pass runs the same legs backwards: check_motion's path is the same segment.
    """
    from stiffbayes.hardware.safety import check_motion

    pts = [np.asarray(q_start, dtype=np.float64)] + [np.asarray(r, dtype=np.float64) for r in route]
    bad = []
    for i in range(1, len(pts)):
        for kg in payloads:
            try:
                check_motion(robot, envelope, pts[i - 1], pts[i], float(envelope.speed_cap), float(envelope.acc_cap), float(kg))
            except SafetyError as err:
                bad.append((i - 1, err))
                break
    return bad


def safe_route(cost: CostModel, robot, envelope, q_start, poses, payloads=(0.0,), max_tries: int = 4):
    """A short order whose every leg passes check_motion, if one is found.

    Returns (order, failing legs of that order). A failing leg's time is set to inf and
    the tour recomputed, at most ``max_tries`` times.
    """
    poses = np.asarray(poses, dtype=np.float64)
    t = time_matrix(cost, q_start, poses)
    order = np.asarray(two_opt(t, nearest_neighbour(t)), dtype=int) - 1
    for _ in range(max_tries):
        bad = check_route(robot, envelope, q_start, poses[order], payloads)
        if not bad:
            return order, []
        path = [0] + [int(i) + 1 for i in order]
        for k, _err in bad:
            a, b = path[k], path[k + 1]
            t[a, b] = t[b, a] = np.inf
        order = np.asarray(two_opt(t, nearest_neighbour(t)), dtype=int) - 1
    return order, check_route(robot, envelope, q_start, poses[order], payloads)

r"""A simulated clock for simulated rigs: the campaign's wall time from the cost model.

A simulated robot moves at once; a real rig spends seconds per motion and a minute per
load change. :func:`clocked` wraps a campaign's :class:`~stiffbayes.hardware.bundle.Backends`
so that every step advances ``clock_s`` by the rig's cost model
(:mod:`stiffbayes.design.cost`), without waiting:

- ``move_joints(q)``: the moveJ time T(q_now, q) at the caps, plus ``settle_s`` (a
  motion of zero length costs nothing);
- ``apply_load(load)``: the change from the unloaded arm to that load, plus ``settle_s``;
  ``remove_load()``: the change back (times per pair when the rig's ``[cost.load_change]``
  gives them);
- the sensors' ``read()``: one reading per state of the arm (all sensors are read
  together): ``unloaded_s`` unloaded, ``dwell_s + overhead_s`` loaded (one loaded
  reading per experiment, so the overhead is per experiment).

So one per-experiment cycle of :mod:`stiffbayes.campaign.loop` advances the clock by
exactly :func:`stiffbayes.design.cost.experiment_time`, and a load batch
(:mod:`stiffbayes.campaign.batch_plan`) by :func:`stiffbayes.design.cost.batch_time`.
``loaded_at_s`` keeps the clock at every loaded reading: the k-th measured experiment
was done at ``loaded_at_s[k - 1]`` (what the design benchmark reports as the time to
target). The wrapped robot is otherwise the backend itself (every other attribute is
forwarded; ``hardware.sim`` is not changed).
"""

from __future__ import annotations

import dataclasses
import threading

import numpy as np

from stiffbayes.design.cost import CostModel, change_time, move_time

__all__ = ["ClockedRobot", "ClockedSensor", "clocked"]


class ClockedRobot:
    """A robot backend whose motions and load changes advance ``clock_s`` (module docstring)."""

    def __init__(self, backend, cost: CostModel, loads=()):
        self.backend = backend
        self.cost = cost
        self.loads = tuple(loads)
        self.clock_s = 0.0
        self.state = cost.unloaded_index  # the load on the arm (index L: none)
        self.loaded_at_s: list[float] = []
        self._version = 0  # changes with every motion and load change
        self._charged = -1  # the version whose reading was charged
        self._lock = threading.Lock()  # sensors may be read from threads at once

    def _index(self, load) -> int:
        for i, l in enumerate(self.loads):
            if l is load:
                return i
        label = getattr(load, "label", None)
        for i, l in enumerate(self.loads):
            if label is not None and getattr(l, "label", None) == label:
                return i
        return -1

    def move_joints(self, q, speed=None, acceleration=None):
        q = np.asarray(q, dtype=np.float64)
        t = float(move_time(self.cost, np.asarray(self.backend.actual_q(), dtype=np.float64), q))
        kw = {k: v for k, v in (("speed", speed), ("acceleration", acceleration)) if v is not None}
        out = self.backend.move_joints(q, **kw)
        if t > 0:
            self.clock_s += t + self.cost.settle_s
            self._version += 1
        return out

    def apply_load(self, load):
        out = self.backend.apply_load(load)
        i = self._index(load)
        self.clock_s += (float(change_time(self.cost, self.state, i)) if i >= 0 else self.cost.load_change_s) + self.cost.settle_s
        self.state = i if i >= 0 else self.state
        self._version += 1
        return out

    def remove_load(self):
        out = self.backend.remove_load()
        u = self.cost.unloaded_index
        self.clock_s += float(change_time(self.cost, self.state, u))
        self.state = u
        self._version += 1
        return out

    def charge_reading(self) -> None:
        """One reading of the arm's current state (the first sensor read of it pays)."""
        with self._lock:
            if self._charged == self._version:
                return
            self._charged = self._version
            if self.state == self.cost.unloaded_index:
                self.clock_s += self.cost.unloaded_s
            else:
                self.clock_s += self.cost.dwell_s + self.cost.overhead_s
                self.loaded_at_s.append(self.clock_s)

    def __getattr__(self, name):
        if name in ("backend", "cost", "_lock"):
            raise AttributeError(name)
        return getattr(self.backend, name)


class ClockedSensor:
    """A sensor backend whose ``read()`` charges the robot's clock once per arm state."""

    def __init__(self, backend, robot: ClockedRobot):
        self.backend, self.robot = backend, robot

    def read(self):
        self.robot.charge_reading()
        return self.backend.read()

    def __getattr__(self, name):
        if name in ("backend", "robot"):
            raise AttributeError(name)
        return getattr(self.backend, name)


def clocked(backends, rig, cost: CostModel | None = None):
    """``backends`` with a :class:`ClockedRobot` and clocked sensors (the rig's cost model
    unless ``cost`` is given). Returns a new Backends; ``.robot.clock_s`` is the clock."""
    robot = ClockedRobot(backends.robot, rig.cost if cost is None else cost, rig.loads)
    inner = backends.sensors

    def sensors(idx):
        return {nm: ClockedSensor(b, robot) for nm, b in inner(idx).items()}

    return dataclasses.replace(backends, robot=robot, sensors=sensors)

r"""What the fake arm does: moveJ / stopJ profiles and the *plant* (TCP pose and force).

Joints move on UR's moveJ profile: every joint reaches the target at the same time,
the leading joint on a trapezoid (or triangle) with the commanded speed v [rad/s]
and acceleration a [rad/s²]:

    T = D/v + v/a  if D >= v²/a,  else  T = 2 sqrt(D/a),   D = max_j |q_target,j - q_start,j|

``stopJ(a)`` decelerates the current velocity at a.

The plant computes the TCP pose (4x4, base frame) and wrench (force [N], torque
[N m] at the TCP, base frame) of a joint configuration: :class:`FkPlant` (the rigid
``stiffbayes.fk``), :class:`SimPlant` (:class:`stiffbayes.hardware.sim.SimulatedRobot`,
the exact elastostatic solve), or any object with ``move_joints(q)``, ``tcp_pose()``
and optionally ``tcp_wrench()``. It runs in its own process (:class:`PlantLink`): a
slow plant (the elastostatic solve, a JIT compilation) never holds the controller's
stream, dashboard or script port; the controller streams the latest pose the plant
has answered, timestamped by the controller clock, as a real controller streams the
latest measured pose.
"""

from __future__ import annotations

import importlib
import math
import multiprocessing
import os
import signal
import threading
import time
import traceback
from collections import deque

import numpy as np

__all__ = ["FkPlant", "SimPlant", "make_plant", "PlantLink", "PlantError"]


# ------------------------------------------------------------------------ plants
class FkPlant:
    """The rigid robot: TCP pose ``fk(robot, q)`` (base frame), a constant TCP wrench.

    Parameters
    ----------
    robot : str or Robot, default ``"ur5"`` (``stiffbayes.load_robot``)
    wrench : (6,) array, optional
        Force [N] and torque [N m] at the TCP, base frame, reported by the F/T
        sensor (default zero); :meth:`set_wrench` changes it at run time.
    tool_length : float, passed to ``load_robot``.
    latency_s : float, default 0
        Seconds each pose takes on top of the FK, busy on the CPU (a stand-in for an
        expensive plant, to test that the controller never waits for it).
    """

    def __init__(self, robot="ur5", wrench=None, tool_length: float = 0.0, latency_s: float = 0.0):
        import stiffbayes

        self.robot = stiffbayes.load_robot(robot, tool_length=tool_length) if isinstance(robot, str) else robot
        self._fk = stiffbayes.fk
        self.wrench = np.zeros(6) if wrench is None else np.asarray(wrench, dtype=np.float64).reshape(6)
        self.q = np.zeros(self.robot.n_joints)
        self.latency_s = float(latency_s)

    def move_joints(self, q):
        self.q = np.asarray(q, dtype=np.float64).copy()

    def tcp_pose(self):
        end = time.perf_counter() + self.latency_s
        while time.perf_counter() < end:  # busy, as a solver holding the CPU (and its GIL) is
            pass
        return np.asarray(self._fk(self.robot, self.q), dtype=np.float64)

    def tcp_wrench(self):
        return self.wrench.copy()

    def set_wrench(self, wrench):
        self.wrench = np.asarray(wrench, dtype=np.float64).reshape(6)


class SimPlant:
    """:class:`stiffbayes.hardware.sim.SimulatedRobot` as the plant (spec ``"stiffbayes.testing.fake_ur:SimPlant"``).

    Parameters
    ----------
    robot : str, ``load_robot`` name (default ``"ur5"``); tool_length : float
    k_true : (n,) true joint stiffness [Nm/rad], default the robot's nominal
    **sim_kwargs : passed to ``SimulatedRobot`` (seed, gravity, q_noise, ...)

    The TCP pose streamed is the deflected one; loads are applied from the control
    port with ``plant_call("apply_load", {"type": "hanging_mass", "mass": m,
    "offset": [...]})`` (a table of :func:`stiffbayes.mechanics.loads.load_from_dict`) and
    ``plant_call("remove_load")``.
    """

    def __init__(self, robot="ur5", k_true=None, *, tool_length: float = 0.0, **sim_kwargs):
        import stiffbayes
        from stiffbayes.hardware.sim import SimulatedRobot

        rob = stiffbayes.load_robot(robot, tool_length=tool_length)
        k = np.asarray(rob.nominal_stiffness if k_true is None else k_true, dtype=np.float64)
        self.sim = SimulatedRobot(rob, k, **sim_kwargs)

    def move_joints(self, q):
        self.sim.move_joints(q)

    def tcp_pose(self):
        return self.sim.tcp_pose()

    def tcp_wrench(self):
        return self.sim.tcp_wrench()

    def apply_load(self, load: dict):
        from stiffbayes.mechanics.loads import load_from_dict

        self.sim.apply_load(load_from_dict(dict(load)))

    def remove_load(self):
        self.sim.remove_load()


def _resolve(spec):
    if isinstance(spec, str):
        mod, _, attr = spec.partition(":")
        if not attr:
            raise ValueError(f"plant spec {spec!r}: expected 'module:callable'")
        obj = importlib.import_module(mod)
        for part in attr.split("."):
            obj = getattr(obj, part)
        return obj
    return spec


def make_plant(spec=None, kwargs=None):
    """Build the plant from its picklable spec (None: :class:`FkPlant`; ``"module:callable"``; a callable)."""
    kwargs = dict(kwargs or {})
    if spec is None:
        return FkPlant(**kwargs)
    obj = _resolve(spec)
    if hasattr(obj, "move_joints") and hasattr(obj, "tcp_pose") and not isinstance(obj, type):
        return obj
    return obj(**kwargs)


# ---------------------------------------------------------------- the process
class PlantError(RuntimeError):
    """A plant method raised in the plant process (the message names the original type)."""


def _plant_main(conn, spec, kwargs) -> None:
    """The plant process: build the plant, then answer ``pose`` and ``call`` requests in order."""
    os.dup2(2, 1)  # stdout is the controller process's READY line: keep the plant's prints off it
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C stops the controller, which stops the plant
    try:
        plant = make_plant(spec, kwargs)
    except BaseException:  # noqa: BLE001 - reported to the controller, which reports it to its starter
        conn.send(("error", traceback.format_exc()))
        return
    conn.send(("ready", type(plant).__name__))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the controller process is gone
            return
        if msg[0] == "stop":
            return
        try:
            if msg[0] == "pose":
                plant.move_joints(np.asarray(msg[1], dtype=np.float64))
                pose = np.asarray(plant.tcp_pose(), dtype=np.float64).reshape(4, 4)
                w = plant.tcp_wrench() if hasattr(plant, "tcp_wrench") else np.zeros(6)
                reply = ("ok", (pose, np.asarray(w, dtype=np.float64).reshape(6)))
            else:
                _, method, args, kw = msg
                reply = ("ok", getattr(plant, method)(*args, **kw))
        except Exception as exc:  # a broken plant must not kill the controller
            reply = ("err", f"{type(exc).__name__}: {exc}", traceback.format_exc())
        try:
            conn.send(reply)
        except Exception as exc:  # noqa: BLE001 - an unpicklable result
            conn.send(("err", f"{type(exc).__name__}: {exc}", traceback.format_exc()))


class PlantLink:
    """The plant in its own process, and the thread of the controller process that feeds it.

    The controller calls :meth:`want` every cycle (cheap: it records the latest joint
    angles); the link thread sends the latest wanted configuration to the plant (at
    most ``plant_hz`` times a second while the arm moves, at once when it stops) and
    hands each answer to ``publish(q, t, moving, pose, wrench)`` (pose and wrench
    None when the plant raised). Plant method calls (:meth:`call`) go first and are
    followed by a fresh pose. Nothing here ever holds the controller's lock while the
    plant computes.
    """

    def __init__(self, spec, kwargs, plant_hz: float, log, publish):
        if not plant_hz > 0:
            raise ValueError(f"plant_hz must be > 0, got {plant_hz!r}")
        ctx = multiprocessing.get_context("spawn")  # the controller process runs threads (and JAX)
        self._conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_plant_main, args=(child, spec, dict(kwargs or {})), daemon=True,
                                   name="fake-ur-plant")
        self.process.start()
        child.close()
        self.period = 1.0 / float(plant_hz)
        self.log, self.publish = log, publish
        self.cond = threading.Condition()
        self.target = None  # (q, controller time, moving)
        self.target_v = 0  # bumped when the wanted q changes
        self.done_v = 0  # the latest version whose answer is published
        self.calls: deque = deque()
        self.stopping = False
        self.dead = None  # why the plant process is gone
        self.error_logged = False
        self.n_answers = 0
        self.thread = threading.Thread(target=self._run, daemon=True, name="plant-link")

    # ------------------------------------------------------------ controller side
    def start(self, timeout: float | None = None) -> str:
        """Wait for the plant to be built; returns its class name (RuntimeError with its traceback)."""
        if not self._conn.poll(timeout):
            raise RuntimeError(f"the plant process did not start within {timeout} s")
        try:
            kind, info = self._conn.recv()
        except (EOFError, OSError):
            raise RuntimeError(f"the plant process exited ({self.process.exitcode}) before it was ready") from None
        if kind != "ready":
            raise RuntimeError(f"the plant failed to start:\n{info}")
        self.thread.start()
        return info

    def want(self, q, t: float, moving: bool) -> None:
        """The arm is at ``q`` at controller time ``t`` (called every control cycle)."""
        with self.cond:
            if self.target is not None and np.array_equal(q, self.target[0]):
                if self.target[2] and not moving:
                    self.target = (self.target[0], self.target[1], False)
                    self.cond.notify_all()
                return
            self.target = (np.array(q, dtype=np.float64), float(t), bool(moving))
            self.target_v += 1
            self.cond.notify_all()

    def current(self) -> bool:
        """The plant has answered for the latest wanted q (and no call is pending)."""
        with self.cond:
            return self.done_v >= self.target_v and not self.calls

    def settle(self, timeout: float) -> bool:
        """Wait until the plant has answered for the q wanted now; False on time-out."""
        with self.cond:
            v = self.target_v
            return self.cond.wait_for(lambda: self.done_v >= v or self.stopping, timeout)

    def call(self, method: str, args=(), kwargs=None, timeout: float = 120.0):
        """Call a plant method in the plant process (then a fresh pose is published); its result.

        Raises PlantError (what the plant raised) or TimeoutError.
        """
        job = {"method": str(method), "args": list(args), "kwargs": dict(kwargs or {}), "done": threading.Event()}
        with self.cond:
            if self.dead:
                raise PlantError(self.dead)
            self.calls.append(job)
            self.cond.notify_all()
        if not job["done"].wait(timeout):
            raise TimeoutError(f"plant call {method!r}: no answer within {timeout:g} s")
        if job["reply"][0] != "ok":
            raise PlantError(job["reply"][1])
        return job["reply"][1]

    def close(self) -> None:
        with self.cond:
            self.stopping = True
            self.cond.notify_all()
        self.process.join(timeout=0.0)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout=2.0)
        if self.process.is_alive():  # pragma: no cover - a plant ignoring SIGTERM
            self.process.kill()
            self.process.join(timeout=2.0)
        if self.thread.is_alive():
            self.thread.join(timeout=2.0)
        self._conn.close()

    # ------------------------------------------------------------ the thread
    def _ask(self, msg):
        if self.dead:
            return ("err", self.dead, "")
        try:
            self._conn.send(msg)
            return self._conn.recv()
        except (EOFError, OSError, BrokenPipeError):
            if not self.stopping:
                self.dead = f"the plant process exited ({self.process.exitcode})"
                self.log.write("plant_error", error=self.dead)
            return ("err", self.dead or "stopping", "")

    def _run(self):
        last = -math.inf
        while True:
            with self.cond:
                while True:
                    if self.stopping:
                        return
                    if self.calls:
                        job = ("call", self.calls.popleft())
                        break
                    if self.done_v < self.target_v:
                        q, t, moving = self.target
                        wait = last + self.period - time.monotonic() if moving else 0.0
                        if wait <= 0.0:
                            job = ("pose", (self.target_v, q, t, moving))
                            break
                        self.cond.wait(wait)
                    else:
                        self.cond.wait()
            if job[0] == "call":
                j = job[1]
                j["reply"] = self._ask(("call", j["method"], j["args"], j["kwargs"]))
                with self.cond:  # the plant's state changed: a fresh pose where the arm is now
                    v, target = self.target_v, self.target
                if target is not None:
                    self._pose(v, *target)
                j["done"].set()
            else:
                last = time.monotonic()
                self._pose(*job[1])

    def _pose(self, v, q, t, moving):
        reply = self._ask(("pose", q.tolist()))
        if reply[0] == "ok":
            pose, wrench = reply[1]
        else:
            pose = wrench = None
            if not self.error_logged and not self.stopping:
                self.log.write("plant_error", error=reply[1], traceback=reply[2])
                self.error_logged = True
        try:
            self.publish(q, t, moving, pose, wrench)
        except Exception:  # noqa: BLE001 - the link thread must go on
            self.log.write("controller_error", traceback=traceback.format_exc())
        with self.cond:
            self.n_answers += 1
            self.done_v = max(self.done_v, v)
            self.cond.notify_all()


# ---------------------------------------------------------------------- motions
class MoveJ:
    """UR moveJ profile: leading joint trapezoid (v, a), others scaled to arrive together."""

    def __init__(self, q0, q1, v, a, t0):
        self.q0 = np.asarray(q0, dtype=np.float64).copy()
        self.final = np.asarray(q1, dtype=np.float64).copy()
        d = self.final - self.q0
        self.D = float(np.max(np.abs(d))) if d.size else 0.0
        self.t0, self.a = t0, a
        if self.D <= 0.0 or not (v > 0.0 and a > 0.0):
            self.T, self.ta, self.vp, self.u = 0.0, 0.0, 0.0, np.zeros_like(d)
            return
        self.u = d / self.D
        if self.D >= v * v / a:
            self.ta, self.vp = v / a, v
            self.T = self.D / v + v / a
        else:
            self.ta = math.sqrt(self.D / a)
            self.vp = a * self.ta
            self.T = 2.0 * self.ta

    def done(self, t):
        return t - self.t0 >= self.T - 1e-12

    def state(self, t):
        tau = min(max(t - self.t0, 0.0), self.T)
        if self.done(t):
            z = np.zeros_like(self.final)
            return self.final.copy(), z, z
        a, ta, vp, T, D = self.a, self.ta, self.vp, self.T, self.D
        if tau < ta:
            s, sd, sdd = 0.5 * a * tau * tau, a * tau, a
        elif tau <= T - ta:
            s, sd, sdd = 0.5 * a * ta * ta + vp * (tau - ta), vp, 0.0
        else:
            r = T - tau
            s, sd, sdd = D - 0.5 * a * r * r, a * r, -a
        return self.q0 + self.u * s, self.u * sd, self.u * sdd


class Decel:
    """stopJ(a): the current joint velocity ramps down at a (leading joint)."""

    def __init__(self, q0, qd0, a, t0):
        self.q0 = np.asarray(q0, dtype=np.float64).copy()
        qd0 = np.asarray(qd0, dtype=np.float64)
        vmax = float(np.max(np.abs(qd0))) if qd0.size else 0.0
        self.t0 = t0
        a = max(float(a), 1e-9)
        self.a = a
        if vmax <= 0.0:
            self.T, self.u, self.v0 = 0.0, np.zeros_like(qd0), 0.0
        else:
            self.u, self.v0 = qd0 / vmax, vmax
            self.T = vmax / a
        self.final = self.q0 + self.u * (0.5 * self.v0 * self.T)

    def done(self, t):
        return t - self.t0 >= self.T - 1e-12

    def state(self, t):
        if self.done(t):
            z = np.zeros_like(self.q0)
            return self.final.copy(), z, z
        tau = max(t - self.t0, 0.0)
        s = self.v0 * tau - 0.5 * self.a * tau * tau
        return self.q0 + self.u * s, self.u * (self.v0 - self.a * tau), -self.u * self.a

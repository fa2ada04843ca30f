"""A fake Universal Robots controller that the real ur_rtde client accepts.

It runs in its own process (ur_rtde's constructors hold the GIL while they wait on
the network, so a server in the same process would dead-lock) and serves, on one
loopback address (``127.0.0.x``, one address per fake: ur_rtde's ports are fixed):

- **RTDE** on 30004: protocol version negotiation (v1/v2), controller version,
  output recipes (unknown names -> ``NOT_FOUND``), input recipes (an input field
  owned by another connection -> ``IN_USE``, as on a real controller), start /
  pause, data packages streamed at the requested frequency (<= the control rate),
  input data packages written into the controller's registers;
- the **dashboard server** on 29999 (the PolyScope 5 text commands ur_rtde uses:
  ``PolyscopeVersion``, ``get serial number``, ``is in remote control``, ``stop``,
  ``play``, ``pause``, ``load``, ``running``, ``robotmode``, ``safetystatus``,
  ``unlock protective stop``, ``close popup`` ...);
- the **script port** 30003: it receives the programs ur_rtde uploads and, for
  ur_rtde's control script (``def rtde_control(): ...``), emulates what that
  script does on a real controller (its ``rtde_cmd()`` / ``process_cmd()`` main
  loop): input_int_register_0 carries the command id, the arguments sit in the
  input int/double registers, output_int_register_0 = 1 signals *ready*, 2 *done
  with command*, output_int_register_1 is the ``isSteady`` answer,
  output_int_register_2 the async-progress word (op id, change count, running).
  Commands emulated: moveJ (1, sync and async), zeroFtSensor (8), setPayload (17),
  triggerProtectiveStop (31), stopL/stopJ (33/34), isSteady (47), stopScript (255);
  any other command is logged as unsupported and answered *done*.
- a **control port** (default 30098, JSON lines) for tests: state queries,
  ``reset``, plant calls and injected faults (connection drop, protective /
  emergency stop, stale stream "freeze" (same package repeated) or "silence" (no
  packages, connections refused), hung control script), optionally armed to fire
  a given time after the next motion starts (:meth:`FakeURController.arm`).

Joints move on UR's moveJ profile: every joint reaches the target at the same time,
the leading joint on a trapezoid (or triangle) with the commanded speed v [rad/s]
and acceleration a [rad/s^2]: T = D/v + v/a if D >= v²/a else 2 sqrt(D/a), with
D = max |q_target - q_start|. ``stopJ(a)`` decelerates the current velocity at a.
``time_scale = s`` (default 1) plays every motion s times faster than real time, for
tests: the profile of moveJ(v, a) is run with v·s and a·s² (same path, duration T/s;
the streamed joint speeds are s times the real ones), except that a sped-up motion
still lasts ``min_scaled_motion_s`` (0.02 s, a few control cycles) when its real
duration allows; the command log keeps the commanded v and a. ``finish_delay_s``
(default 0) delays the async-progress word's "finished" after an async move ends
(the arm is at rest meanwhile): on a loaded test machine a client's two RTDE
streams can lag each other by more than a sped-up motion lasts.

Start it with :class:`FakeURController` (a context manager; ``.host`` is its
address) or from a shell: ``python -m stiffbayes.testing.fake_ur --host 127.0.0.2
--log fake.jsonl``.

The TCP pose and force come from a *plant*: by default :class:`FkPlant` (the rigid
``stiffbayes.load_robot("ur5")``, pose = ``stiffbayes.fk`` in the base frame,
a constant wrench, zero by default). Any object with ``move_joints(q)``,
``tcp_pose() -> (4,4)`` and optionally ``tcp_wrench() -> (6,)`` (force, torque at
the TCP, base frame) can be plugged in through a picklable spec (a
``"module:callable"`` string or a picklable callable, called in the controller
process with ``plant_kwargs``), e.g. :class:`SimPlant` around
``stiffbayes.hardware.sim.SimulatedRobot`` (``plant="stiffbayes.testing.fake_ur:SimPlant"``).
Poses are streamed in UR's format [x, y, z, rx, ry, rz] (rotation vector).
:class:`PlantForceRig` is a declared automatic force rig for
:mod:`stiffbayes.campaign.hardware_session` tests: it hangs loads on such a plant through the control
port (:func:`control_request`); :meth:`FakeURController.tcp_pose` returns the
streamed TCP pose as a 4x4 transform (e.g. for a simulated wire potentiometer,
:class:`stiffbayes.testing.fake_serial.PoseWire`).

Every message received is appended to a JSON-lines log (one object per line,
flushed per line): ``kind`` is ``connect`` / ``disconnect`` / ``rtde`` (setup,
start, pause, ...) / ``rtde_input`` (every input data package, decoded) /
``command`` (each command the emulated control script executes, with its decoded
arguments, e.g. ``{"name": "moveJ", "q": [...], "speed": v, "acceleration": a,
"async": 1}``) / ``dashboard`` / ``script`` / ``motion`` / ``fault`` / ``safety``.

Deviations from a real controller, on purpose: no primary/secondary client
streams on 30001-30003; the robot model is the plant's (no dynamics, no
following error: actual_q = target_q); a protective stop halts at once; killing a
motion by a new moveJ restarts the profile from rest. Timestamps are the
controller time since start, quantised to the control period.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import random
import re
import signal
import socket
import struct
import sys
import threading
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from stiffbayes.hardware import rtde as rp

__all__ = [
    "FakeURController",
    "FakeURConfig",
    "FkPlant",
    "SimPlant",
    "make_plant",
    "PlantForceRig",
    "control_request",
    "serve",
    "main",
    "RTDE_PORT",
    "DASHBOARD_PORT",
    "SCRIPT_PORT",
    "CONTROL_PORT",
    "HOME_Q",
]

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
SCRIPT_PORT = 30003
CONTROL_PORT = 30098

#: UR's usual "home" configuration [rad] (arm up, wrist down).
HOME_Q = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)

# robot_mode, safety_mode, runtime_state codes (RTDE guide)
ROBOT_MODE = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
              4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}
SAFETY_MODE = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
               6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT"}
RUNTIME_STATE = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
STOPPED, PLAYING, PAUSED = 1, 2, 4
# safety_status_bits
BIT_NORMAL, BIT_PROTECTIVE, BIT_ROBOT_ESTOP, BIT_ESTOP, BIT_STOPPED_BY_SAFETY = 0, 2, 6, 7, 10

# command ids of ur_rtde's control script (RTDE::RobotCommand::Type)
CMD_NAMES = {
    0: "noCmd", 1: "moveJ", 2: "moveJ_IK", 3: "moveL", 4: "moveL_FK", 6: "forceMode", 7: "forceModeStop",
    8: "zeroFtSensor", 9: "speedJ", 10: "speedL", 11: "servoJ", 12: "servoC", 15: "speedStop", 16: "servoStop",
    17: "setPayload", 18: "teachMode", 19: "endTeachMode", 29: "setTcp", 31: "triggerProtectiveStop",
    33: "stopL", 34: "stopJ", 35: "setWatchdog", 47: "isSteady", 65: "setTargetPayload", 255: "stopScript",
}
REALTIME_CMDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}
RDY_FOR_CMD, DONE_WITH_CMD = 1, 2


def _now_wall() -> float:
    return round(time.time(), 6)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, bytes):
        return o.decode(errors="replace")
    return repr(o)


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
    """

    def __init__(self, robot="ur5", wrench=None, tool_length: float = 0.0):
        import stiffbayes

        self.robot = stiffbayes.load_robot(robot, tool_length=tool_length) if isinstance(robot, str) else robot
        self._fk = stiffbayes.fk
        self.wrench = np.zeros(6) if wrench is None else np.asarray(wrench, dtype=np.float64).reshape(6)
        self.q = np.zeros(self.robot.n_joints)

    def move_joints(self, q):
        self.q = np.asarray(q, dtype=np.float64).copy()

    def tcp_pose(self):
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
    """Build the plant in the controller process from its picklable spec."""
    kwargs = dict(kwargs or {})
    if spec is None:
        return FkPlant(**kwargs)
    obj = _resolve(spec)
    if hasattr(obj, "move_joints") and hasattr(obj, "tcp_pose") and not isinstance(obj, type):
        return obj
    return obj(**kwargs)


# ---------------------------------------------------------------------- motions
def _rotvec(r: np.ndarray) -> np.ndarray:
    from stiffbayes.hardware.ur_pose import matrix_to_ur_pose

    t = np.eye(4)
    t[:3, :3] = r
    return matrix_to_ur_pose(t)[3:]


class _MoveJ:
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


class _Decel:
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


# -------------------------------------------------------------------- config/log
@dataclass
class FakeURConfig:
    """Settings of one fake controller (picklable; sent to the controller process)."""

    host: str = "127.0.0.2"
    log_path: str = "fake_ur.jsonl"
    version: tuple = (5, 15, 0, 120394)
    control_hz: float | None = None  # default: 500 (e-Series) / 125 (CB3)
    initial_q: tuple = HOME_Q
    plant: object = None
    plant_kwargs: dict = field(default_factory=dict)
    plant_hz: float = 125.0
    rtde_port: int = RTDE_PORT
    dashboard_port: int = DASHBOARD_PORT
    script_port: int = SCRIPT_PORT
    control_port: int = CONTROL_PORT
    serial_number: str = "20215500123"
    robot_model: str = "UR5"
    steady_delay: float = 0.1  # s at rest before is_steady() is true
    time_scale: float = 1.0  # motions run this many times faster than real time (tests)
    min_scaled_motion_s: float = 0.02  # ... but a sped-up motion lasts at least this long
    finish_delay_s: float = 0.0  # an ended async moveJ reports "finished" this much later

    @property
    def max_frequency(self) -> float:
        return 500.0 if self.version[0] >= 5 else 125.0

    @property
    def rate(self) -> float:
        return float(self.control_hz or self.max_frequency)


class _Log:
    def __init__(self, path):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._f = open(path, "a", buffering=1, encoding="utf-8")
        self._lock = threading.Lock()

    def write(self, kind, **fields):
        rec = {"t": _now_wall(), "kind": kind, **fields}
        line = json.dumps(rec, default=_json_default)
        with self._lock:
            if not self._f.closed:
                self._f.write(line + "\n")
                self._f.flush()

    def close(self):
        with self._lock:
            self._f.close()


# ----------------------------------------------------------------- the "script"
class _ControlScript:
    """What ur_rtde's control script does on a controller, cycle by cycle."""

    def __init__(self, ctrl: "_Controller", name: str, reg_offset: int):
        self.c, self.name, self.off = ctrl, name, reg_offset
        self.executing = False
        self.pending = None  # a synchronous command waiting for its motion to end
        self.keep_running = True
        self.hung = False
        self.async_wr = 0
        self.async_op = 0
        self.async_active = False
        self.write_async(-1)  # reset_async_progress()
        self.c.out_int[self.off] = RDY_FOR_CMD  # signal_ready()

    # output_int_register_2: | op id (24-30) | change count (16-23) | running (15) | progress |
    def write_async(self, value: int):
        self.async_wr += 1
        if self.async_wr > 127:
            self.async_wr = 0
        if value == 0:
            self.async_op += 1
            if self.async_op > 127:
                self.async_op = 0
        reg = self.async_wr * 65536 + self.async_op * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self.c.out_int[self.off + 2] = reg
        self.async_active = value >= 0

    def async_finished(self):
        if self.async_active:
            self.write_async(-1)

    def stop_async_move(self):
        if self.c.motion is not None and self.c.motion_kind == "async":
            self.c.motion = None
            self.c.motion_kind = None
            self.async_finished()

    def step(self):
        c, off = self.c, self.off
        if self.hung:
            return
        if self.pending is not None:
            if c.motion is None:
                self.pending = None
                c.out_int[off] = DONE_WITH_CMD
                self.executing = True
            return
        cmd = int(c.in_int[off])
        if cmd in REALTIME_CMDS:
            self.process(cmd)
            c.out_int[off] = RDY_FOR_CMD
        elif cmd == 0:
            self.executing = False
            c.out_int[off] = RDY_FOR_CMD
        elif not self.executing:
            self.process(cmd)
            if not self.keep_running:
                c.end_program("stopScript received")
                return
            if self.pending is None:
                c.out_int[off] = DONE_WITH_CMD
            self.executing = True

    def process(self, cmd: int):
        c, off = self.c, self.off
        name = CMD_NAMES.get(cmd, f"cmd{cmd}")
        di = [float(x) for x in c.in_double[off : off + 12]]
        ii = [int(x) for x in c.in_int[off : off + 8]]
        if cmd == 1:
            q, v, a, asyn = di[:6], di[6], di[7], ii[1]
            c.log.write("command", name=name, cmd=cmd, q=q, speed=v, acceleration=a, **{"async": asyn},
                        q_from=c.q.tolist(), controller_time=c.now)
            self.stop_async_move()
            s = c.scale_for(_MoveJ(c.q, q, v, a, c.now).T)
            if asyn == 1:
                self.write_async(0)  # move_thread: signal_async_operation_started()
                c.start_motion(_MoveJ(c.q, q, v * s, a * s * s, c.now), "async", name)
            else:
                c.start_motion(_MoveJ(c.q, q, v * s, a * s * s, c.now), "sync", name)
                if c.motion is not None:
                    self.pending = name
        elif cmd in (33, 34):
            a, asyn = di[0], ii[1]
            c.log.write("command", name=name, cmd=cmd, deceleration=a, **{"async": asyn}, controller_time=c.now)
            moving = c.motion is not None
            self.stop_async_move()
            if moving and float(np.max(np.abs(c.qd))) > 0.0:
                if asyn == 1:
                    self.write_async(0)  # stop_thread: signal_async_operation_started()
                s = c.cfg.time_scale
                c.start_motion(_Decel(c.q, c.qd, a * s * s, c.now), "sync" if asyn != 1 else "stop", name)
                if asyn != 1 and c.motion is not None:
                    self.pending = name
            else:
                c.qd[:] = 0.0
        elif cmd == 8:
            c.log.write("command", name=name, cmd=cmd, controller_time=c.now)
            c.zero_ft()
        elif cmd == 17:
            mass, cog = di[0], di[1:4]
            c.log.write("command", name=name, cmd=cmd, mass=mass, cog=cog, controller_time=c.now)
            if all(x == 0.0 for x in cog):  # PolyScope 5 script keeps the current cog
                cog = list(c.payload_cog)
            c.payload, c.payload_cog = mass, tuple(cog)
        elif cmd == 47:
            steady = c.is_steady()
            c.out_int[off + 1] = 1 if steady else 0
            c.log.write("command", name=name, cmd=cmd, result=steady, controller_time=c.now)
        elif cmd == 31:
            c.log.write("command", name=name, cmd=cmd, controller_time=c.now)
            c.protective_stop("triggerProtectiveStop() from the client")
        elif cmd == 255:
            c.log.write("command", name=name, cmd=cmd, controller_time=c.now)
            self.keep_running = False
        else:
            c.log.write("command", name=name, cmd=cmd, supported=False, int_registers=ii, double_registers=di,
                        controller_time=c.now)


# ------------------------------------------------------------------ controller
class _Controller:
    """The controller state, advanced by one thread at the control rate."""

    def __init__(self, cfg: FakeURConfig, log: _Log, plant):
        self.cfg, self.log, self.plant = cfg, log, plant
        self.lock = threading.RLock()
        self.cond = threading.Condition(self.lock)
        self.dt = 1.0 / cfg.rate
        self.t0 = time.monotonic()
        self.ticks = 0
        self.now = 0.0
        self.seq = 0
        n = len(cfg.initial_q)
        self.q = np.asarray(cfg.initial_q, dtype=np.float64).copy()
        self.qd = np.zeros(n)
        self.qdd = np.zeros(n)
        self.motion = None
        self.motion_kind = None
        self.motion_name = None
        self.last_motion_end = -1e9
        self.finish_at = None  # controller time at which an ended async move reports "finished"
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.in_bits = [0, 0]
        self.external_ft = (0.0,) * 6
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.out_bits = [0, 0]
        self.robot_mode = 7
        self.safety_mode = 1
        self.safety_bits = 1 << BIT_NORMAL
        self.runtime = STOPPED
        self.program: _ControlScript | None = None
        self.program_name = "<unnamed>"
        self.last_program: tuple | None = None
        self.payload = 0.0
        self.payload_cog = (0.0, 0.0, 0.0)
        self.payload_inertia = (0.0,) * 6
        self.ft_offset = np.zeros(6)
        self.stream_mode = "normal"
        self.frozen = None
        self.armed: list[dict] = []
        self.input_owner: dict[str, int] = {}
        self.servers = None  # set by _FakeUR
        self.plant_q = None
        self.plant_t = -1e9
        self.pose_vec = np.zeros(6)
        self.tcp_speed = np.zeros(6)
        self.raw_wrench = np.zeros(6)
        self._prev_pose = None
        self.plant_error_logged = False
        self._update_plant(force=True)
        self.snapshot = self._build_snapshot()

    # ----------------------------------------------------------- plant
    def _update_plant(self, force=False):
        if self.plant_q is not None and np.array_equal(self.q, self.plant_q):
            if self.motion is None:
                self.tcp_speed = np.zeros(6)
            return
        if not force and self.motion is not None and self.now - self.plant_t < 1.0 / self.cfg.plant_hz:
            return
        try:
            self.plant.move_joints(self.q.copy())
            pose = np.asarray(self.plant.tcp_pose(), dtype=np.float64).reshape(4, 4)
            w = self.plant.tcp_wrench() if hasattr(self.plant, "tcp_wrench") else np.zeros(6)
            w = np.asarray(w, dtype=np.float64).reshape(6)
        except Exception as exc:  # a broken plant must not kill the controller
            if not self.plant_error_logged:
                self.log.write("plant_error", error=repr(exc), traceback=traceback.format_exc())
                self.plant_error_logged = True
            return
        from stiffbayes.hardware.ur_pose import matrix_to_ur_pose

        vec = matrix_to_ur_pose(pose)
        if self._prev_pose is not None and self.motion is not None and self.now > self.plant_t:
            h = self.now - self.plant_t
            p_prev = self._prev_pose
            self.tcp_speed = np.concatenate([(pose[:3, 3] - p_prev[:3, 3]) / h,
                                             _rotvec(pose[:3, :3] @ p_prev[:3, :3].T) / h])
        else:
            self.tcp_speed = np.zeros(6)
        self._prev_pose = pose
        self.pose_vec, self.raw_wrench = vec, w
        self.plant_q, self.plant_t = self.q.copy(), self.now

    # ----------------------------------------------------------- motion
    def start_motion(self, motion, kind, name):
        self.finish_at = None  # the new motion's own progress word is already written
        self.motion, self.motion_kind, self.motion_name = motion, kind, name
        self.log.write("motion", event="start", name=name, mode=kind, q_from=self.q.tolist(),
                       q_to=motion.final.tolist(), duration=motion.T, controller_time=self.now)
        for f in self.armed:
            if f.get("start") is None:
                f["start"] = self.now
        if motion.done(self.now):
            self._end_motion()

    def _end_motion(self):
        m = self.motion
        self.q = m.final.copy()
        self.qd[:] = 0.0
        self.qdd[:] = 0.0
        kind = self.motion_kind
        self.motion = None
        self.motion_kind = None
        self.last_motion_end = self.now
        self.log.write("motion", event="end", name=self.motion_name, q=self.q.tolist(), controller_time=self.now)
        if kind in ("async", "stop") and self.program is not None:
            if self.cfg.finish_delay_s > 0:
                self.finish_at = self.now + self.cfg.finish_delay_s
            else:
                self.program.async_finished()

    def _report_finished(self, force=False):
        if self.finish_at is not None and (force or self.now >= self.finish_at):
            self.finish_at = None
            if self.program is not None:
                self.program.async_finished()

    def halt(self, reason):
        self._report_finished(force=True)
        if self.motion is not None:
            kind = self.motion_kind
            self.motion = None
            self.motion_kind = None
            self.log.write("motion", event="halt", reason=reason, q=self.q.tolist(), controller_time=self.now)
            if kind in ("async", "stop") and self.program is not None:
                self.program.async_finished()
        self.qd[:] = 0.0
        self.qdd[:] = 0.0
        self.last_motion_end = self.now
        if self.program is not None and self.program.pending is not None:
            self.program.pending = None
            self.program.executing = True

    def scale_for(self, duration: float) -> float:
        """The time scale of a motion that takes ``duration`` s in real time: ``time_scale``,
        but never below ``min_scaled_motion_s`` (a sped-up motion still spans several
        control cycles, so that a client sees it run) nor above real time."""
        s = float(self.cfg.time_scale)
        if s <= 1.0 or duration <= 0.0:
            return s
        return max(1.0, min(s, duration / max(self.cfg.min_scaled_motion_s, 1e-9)))

    def is_steady(self):
        return self.motion is None and self.now - self.last_motion_end >= self.cfg.steady_delay

    def zero_ft(self):
        self.ft_offset = self.raw_wrench.copy()

    # ----------------------------------------------------------- programs
    def start_program(self, name, reg_offset, meta):
        if self.program is not None or self.runtime != STOPPED:
            self.end_program("replaced by a new program")
        if self.safety_mode != 1:
            self.log.write("script", event="refused", program=name, reason=f"safety mode {SAFETY_MODE[self.safety_mode]}")
            return
        self.program = _ControlScript(self, name, reg_offset)
        self.program_name = name
        self.last_program = (name, reg_offset, meta)
        self.runtime = PLAYING
        self.log.write("script", event="started", program=name, reg_offset=reg_offset, **meta)

    def end_program(self, reason):
        self.halt(f"program stopped: {reason}")
        if self.program is not None:
            self.log.write("script", event="stopped", program=self.program_name, reason=reason)
        self.program = None
        self.runtime = STOPPED

    def play(self):
        if self.safety_mode != 1:
            return False
        if self.runtime == PAUSED and self.program is not None:
            self.runtime = PLAYING
            self.log.write("script", event="resumed", program=self.program_name)
            return True
        if self.runtime == STOPPED and self.last_program is not None:
            name, off, meta = self.last_program
            self.start_program(name, off, meta)
            return True
        return self.runtime == PLAYING

    def pause(self):
        if self.runtime == PLAYING:
            self.halt("program paused")
            self.runtime = PAUSED
            return True
        return False

    # ----------------------------------------------------------- safety
    def protective_stop(self, reason):
        self.halt(f"protective stop: {reason}")
        self.safety_mode = 3
        self.safety_bits = (1 << BIT_PROTECTIVE) | (1 << BIT_STOPPED_BY_SAFETY)
        if self.runtime == PLAYING:
            self.runtime = PAUSED
        self.log.write("safety", event="protective_stop", reason=reason, q=self.q.tolist())

    def emergency_stop(self, reason):
        self.halt(f"emergency stop: {reason}")
        self.safety_mode = 7
        self.safety_bits = (1 << BIT_ROBOT_ESTOP) | (1 << BIT_ESTOP) | (1 << BIT_STOPPED_BY_SAFETY)
        self.robot_mode = 5
        if self.program is not None:
            self.end_program("emergency stop")
        self.runtime = STOPPED
        self.log.write("safety", event="emergency_stop", reason=reason, q=self.q.tolist())

    def clear_safety(self, reason="operator"):
        was = SAFETY_MODE.get(self.safety_mode, "?")
        self.safety_mode = 1
        self.safety_bits = 1 << BIT_NORMAL
        self.robot_mode = 7
        self.log.write("safety", event="cleared", was=was, reason=reason)

    # ----------------------------------------------------------- inputs
    def apply_inputs(self, names, values):
        for n, v in zip(names, values):
            if n.startswith("input_int_register_"):
                self.in_int[int(n[19:])] = int(v)
            elif n.startswith("input_double_register_"):
                self.in_double[int(n[22:])] = float(v)
            elif n == "external_force_torque":
                self.external_ft = tuple(v)
            elif n == "input_bit_registers0_to_31":
                self.in_bits[0] = int(v)
            elif n == "input_bit_registers32_to_63":
                self.in_bits[1] = int(v)
            # digital/analog outputs and the speed slider are accepted and ignored

    # ----------------------------------------------------------- the cycle
    def due(self) -> bool:
        """Whether a new control cycle has begun (controller time never runs ahead of the wall clock)."""
        return int((time.monotonic() - self.t0) * self.cfg.rate) > self.ticks

    def next_cycle_at(self) -> float:
        return self.t0 + (self.ticks + 1) / self.cfg.rate

    def tick(self):
        # a late cycle jumps to the current one (the missed cycles are skipped, as an
        # overloaded controller skips output packages)
        ticks = max(self.ticks + 1, int((time.monotonic() - self.t0) * self.cfg.rate))
        self.ticks = ticks
        self.now = ticks / self.cfg.rate
        try:
            if self.motion is not None:
                q, qd, qdd = self.motion.state(self.now)
                self.q, self.qd, self.qdd = q, qd, qdd
                if self.motion.done(self.now):
                    self._end_motion()
            self._report_finished()
            self._fire_armed()
            if self.program is not None and self.runtime == PLAYING:
                self.program.step()
            self._update_plant()
        finally:  # the stream goes on whatever happened above
            self.snapshot = self._build_snapshot()
            self.seq += 1
            self.cond.notify_all()

    def _fire_armed(self):
        due = [f for f in self.armed if f.get("start") is not None and self.now >= f["start"] + f["after_s"]]
        for f in due:
            self.armed.remove(f)
            params = {k: v for k, v in f.items() if k not in ("start", "after_s", "fault")}
            self.inject(f["fault"], **params)

    def inject(self, fault, **params):
        self.log.write("fault", fault=fault, q=self.q.tolist(), moving=self.motion is not None, **params)
        if fault == "drop":
            self.servers.drop(float(params.get("refuse_s", 1.0)))
            if params.get("stop_program"):
                self.end_program("controller restart")
        elif fault == "protective_stop":
            self.protective_stop(params.get("reason", "injected fault"))
        elif fault == "emergency_stop":
            self.emergency_stop(params.get("reason", "injected fault"))
        elif fault == "stale":
            mode = params.get("mode", "freeze")
            if mode not in ("freeze", "silence"):
                raise ValueError(f"unknown stale mode {mode!r}")
            self.stream_mode = mode
            self.frozen = self.snapshot
            if mode == "silence":
                self.servers.refuse(True)
        elif fault == "resume_stream":
            self.stream_mode = "normal"
            self.frozen = None
            self.servers.refuse(False)
        elif fault == "hang_script":
            if self.program is not None:
                self.program.hung = True
        elif fault == "resume_script":
            if self.program is not None:
                self.program.hung = False
        else:
            raise ValueError(f"unknown fault {fault!r}")

    def _build_snapshot(self):
        q = self.q.tolist()
        qd = self.qd.tolist()
        qdd = self.qdd.tolist()
        zeros6 = [0.0] * 6
        force = (self.raw_wrench - self.ft_offset).tolist()
        pose = self.pose_vec.tolist()
        power = self.robot_mode in (4, 5, 6, 7)
        status = (1 if power else 0) | (2 if self.runtime == PLAYING else 0)
        snap = {
            "timestamp": self.now,
            "target_q": q, "target_qd": qd, "target_qdd": qdd,
            "target_current": zeros6, "target_moment": zeros6,
            "actual_q": q, "actual_qd": qd, "actual_qdd": qdd,
            "actual_current": zeros6, "actual_current_as_torque": zeros6, "actual_moment": zeros6,
            "joint_control_output": zeros6,
            "actual_TCP_pose": pose, "actual_TCP_speed": self.tcp_speed.tolist(), "actual_TCP_force": force,
            "target_TCP_pose": pose, "target_TCP_speed": self.tcp_speed.tolist(),
            "actual_digital_input_bits": 0,
            "joint_temperatures": [31.5] * 6,
            "actual_execution_time": 0.25,
            "robot_mode": self.robot_mode,
            "joint_mode": [253 if power else 239] * 6,
            "safety_mode": self.safety_mode,
            "safety_status": self.safety_mode,
            "actual_tool_accelerometer": [0.0, 0.0, 9.80665],
            "speed_scaling": 1.0, "target_speed_fraction": 1.0,
            "actual_momentum": 0.0,
            "actual_main_voltage": 48.0, "actual_robot_voltage": 48.0, "actual_robot_current": 0.6,
            "actual_joint_voltage": [47.8] * 6,
            "actual_digital_output_bits": 0,
            "runtime_state": self.runtime,
            "elbow_position": [0.0, 0.0, 0.0], "elbow_velocity": [0.0, 0.0, 0.0],
            "robot_status_bits": status,
            "safety_status_bits": self.safety_bits,
            "analog_io_types": 0,
            "standard_analog_input0": 0.0, "standard_analog_input1": 0.0,
            "standard_analog_output0": 0.0, "standard_analog_output1": 0.0,
            "io_current": 0.0, "tool_mode": 0, "tool_analog_input_types": 0,
            "tool_analog_input0": 0.0, "tool_analog_input1": 0.0,
            "tool_output_voltage": 0, "tool_output_current": 0.0, "tool_temperature": 30.0,
            "tcp_force_scalar": float(np.linalg.norm(force[:3])),
            "output_bit_registers0_to_31": self.out_bits[0], "output_bit_registers32_to_63": self.out_bits[1],
            "input_bit_registers0_to_31": self.in_bits[0], "input_bit_registers32_to_63": self.in_bits[1],
            "ft_raw_wrench": self.raw_wrench.tolist(),
            "payload": self.payload, "payload_cog": list(self.payload_cog),
            "payload_inertia": list(self.payload_inertia),
            "script_control_line": 0,
        }
        snap.update(zip(_OUT_INT, self.out_int))
        snap.update(zip(_OUT_DOUBLE, self.out_double))
        snap.update(zip(_IN_INT, self.in_int))
        snap.update(zip(_IN_DOUBLE, self.in_double))
        return snap

    def state(self):
        """A JSON-able summary for the control port."""
        return {
            "controller_time": self.now,
            "q": self.q.tolist(), "qd": self.qd.tolist(),
            "moving": self.motion is not None, "motion_kind": self.motion_kind,
            "tcp_pose": self.pose_vec.tolist(), "tcp_force": (self.raw_wrench - self.ft_offset).tolist(),
            "robot_mode": self.robot_mode, "safety_mode": self.safety_mode, "safety_status_bits": self.safety_bits,
            "runtime_state": self.runtime, "program": self.program_name if self.program else None,
            "payload": self.payload, "payload_cog": list(self.payload_cog),
            "out_int": self.out_int[:4], "in_int": self.in_int[:4],
            "stream_mode": self.stream_mode, "armed": [dict(f) for f in self.armed],
            "connections": self.servers.counts() if self.servers else {},
        }


_OUT_INT = [f"output_int_register_{i}" for i in range(48)]
_OUT_DOUBLE = [f"output_double_register_{i}" for i in range(48)]
_IN_INT = [f"input_int_register_{i}" for i in range(48)]
_IN_DOUBLE = [f"input_double_register_{i}" for i in range(48)]


# ----------------------------------------------------------------- connections
class _Conn:
    """One accepted client socket of a service."""

    _ids = iter(range(1, 1 << 30))
    _ids_lock = threading.Lock()

    def __init__(self, fake: "_FakeUR", service: str, sock: socket.socket, peer):
        with _Conn._ids_lock:
            self.id = next(_Conn._ids)
        self.fake, self.service, self.sock, self.peer = fake, service, sock, peer
        self.closed = False
        self.send_lock = threading.Lock()

    def close(self):
        if self.closed:
            return
        self.closed = True
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        try:
            self.sock.close()
        except OSError:
            pass
        self.fake.servers.forget(self)
        self.fake.log.write("disconnect", service=self.service, conn=self.id)
        self.on_close()

    def on_close(self):
        pass

    def send(self, data: bytes):
        with self.send_lock:
            self.sock.sendall(data)


class _RTDEConn(_Conn):
    def __init__(self, *a):
        super().__init__(*a)
        self.protocol = 1
        self.out_names: list[str] | None = None
        self.out_types: list[str] | None = None
        self.out_struct = None
        self.frequency = None
        self.inputs: dict[int, tuple] = {}
        self.next_input_id = 1
        self.started = False
        self.sender = None

    def run(self):
        c = self.fake.ctrl
        try:
            while not self.closed:
                cmd, payload = rp.read_message(self.sock)
                self.handle(cmd, payload, c)
        except (rp.ProtocolError, OSError):
            pass
        finally:
            self.close()

    def reply(self, cmd, payload=b""):
        self.send(rp.pack_message(cmd, payload))

    def handle(self, cmd, payload, c):
        log = self.fake.log
        if cmd == rp.REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", payload[:2])
            ok = version in (1, 2)
            if ok:
                self.protocol = version
            log.write("rtde", conn=self.id, request="protocol_version", version=version, accepted=ok)
            self.reply(cmd, bytes([1 if ok else 0]))
        elif cmd == rp.GET_URCONTROL_VERSION:
            log.write("rtde", conn=self.id, request="controller_version")
            self.reply(cmd, struct.pack(">IIII", *self.fake.cfg.version))
        elif cmd == rp.SETUP_OUTPUTS:
            if self.protocol >= 2:
                (freq,) = struct.unpack(">d", payload[:8])
                text = payload[8:].decode(errors="replace")
            else:
                freq, text = self.fake.cfg.rate, payload.decode(errors="replace")
            names = [n for n in text.split(",") if n]
            types = [rp.OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            ok = bool(names) and "NOT_FOUND" not in types and 0.0 < freq <= self.fake.cfg.max_frequency
            if ok:
                self.out_names, self.out_types, self.frequency = names, types, freq
                self.out_struct = rp.recipe_struct(types)
            log.write("rtde", conn=self.id, request="setup_outputs", frequency=freq, variables=names,
                      types=types, accepted=ok)
            self.reply(cmd, bytes([1 if ok else 0]) + ",".join(types).encode())
        elif cmd == rp.SETUP_INPUTS:
            names = [n for n in payload.decode(errors="replace").split(",") if n]
            with c.lock:
                types = []
                for n in names:
                    t = rp.INPUT_TYPES.get(n, "NOT_FOUND")
                    owner = c.input_owner.get(n)
                    if t != "NOT_FOUND" and owner is not None and owner != self.id:
                        t = "IN_USE"
                    types.append(t)
                ok = bool(names) and all(t not in ("NOT_FOUND", "IN_USE") for t in types)
                rid = 0
                if ok:
                    rid = self.next_input_id
                    self.next_input_id += 1
                    self.inputs[rid] = (names, types, rp.recipe_struct(types))
                    for n in names:
                        c.input_owner[n] = self.id
            log.write("rtde", conn=self.id, request="setup_inputs", recipe=rid, variables=names, types=types)
            self.reply(cmd, bytes([rid]) + ",".join(types).encode())
        elif cmd == rp.START:
            ok = self.out_names is not None or bool(self.inputs)
            log.write("rtde", conn=self.id, request="start", accepted=ok)
            self.reply(cmd, bytes([1 if ok else 0]))
            if ok and not self.started:
                self.started = True
                if self.out_names is not None:
                    self.sender = threading.Thread(target=self._stream, daemon=True, name=f"rtde-send-{self.id}")
                    self.sender.start()
        elif cmd == rp.PAUSE:
            self.started = False
            log.write("rtde", conn=self.id, request="pause")
            self.reply(cmd, bytes([1]))
        elif cmd == rp.DATA_PACKAGE:
            rid = payload[0] if payload else -1
            recipe = self.inputs.get(rid)
            if recipe is None:
                log.write("rtde_input", conn=self.id, recipe=rid, error="unknown input recipe")
                self.reply(rp.TEXT_MESSAGE, rp.encode_text_message(f"unknown input recipe {rid}", level=1))
                return
            names, types, st = recipe
            try:
                values = rp.decode_values(types, payload[1:], st)
            except rp.ProtocolError as exc:
                log.write("rtde_input", conn=self.id, recipe=rid, error=str(exc))
                return
            with c.lock:
                c.apply_inputs(names, values)
            log.write("rtde_input", conn=self.id, recipe=rid, values=dict(zip(names, values)))
        elif cmd == rp.TEXT_MESSAGE:
            text, source, level = rp.decode_text_message(payload)
            log.write("rtde", conn=self.id, request="text_message", text=text, source=source, level=level)
        else:
            log.write("rtde", conn=self.id, request="unknown", command=cmd, length=len(payload))

    def _stream(self):
        c = self.fake.ctrl
        every = max(1, int(round(c.cfg.rate / min(self.frequency, c.cfg.rate))))
        with c.lock:
            last = c.seq  # the first package comes from a cycle after the start
        try:
            while self.started and not self.closed:
                with c.cond:
                    c.cond.wait_for(lambda: c.seq != last or self.closed or not self.started, timeout=0.5)
                    seq = c.seq
                    if seq == last:
                        continue
                    last = seq
                    if seq % every:
                        continue
                    mode = c.stream_mode
                    snap = c.frozen if mode == "freeze" else c.snapshot
                if mode == "silence" or snap is None or not self.started:
                    continue
                values = [snap[n] for n in self.out_names]
                data = bytes([1]) + rp.encode_values(self.out_types, values, self.out_struct)
                self.send(rp.pack_message(rp.DATA_PACKAGE, data))
        except OSError:
            self.close()

    def on_close(self):
        self.started = False
        c = self.fake.ctrl
        with c.lock:
            for n, owner in list(c.input_owner.items()):
                if owner == self.id:
                    del c.input_owner[n]


class _DashboardConn(_Conn):
    def run(self):
        try:
            self.send(b"Connected: Universal Robots Dashboard Server\n")
            f = self.sock.makefile("rb")
            for raw in f:
                line = raw.decode(errors="replace").strip()
                reply, close_after = self.answer(line)
                self.fake.log.write("dashboard", conn=self.id, request=line, reply=reply)
                self.send((reply + "\n").encode())
                if close_after:
                    break
        except OSError:
            pass
        finally:
            self.close()

    def answer(self, line: str) -> tuple[str, bool]:
        cfg, c = self.fake.cfg, self.fake.ctrl
        low = line.lower()
        v = cfg.version
        with c.lock:
            if low == "polyscopeversion":
                return f"URSoftware {v[0]}.{v[1]}.{v[2]}.{v[3]} (Dec 12 2023)", False
            if low == "version":
                return f"{v[0]}.{v[1]}.{v[2]}.{v[3]}", False
            if low == "get serial number":
                return cfg.serial_number, False
            if low == "get robot model":
                return cfg.robot_model, False
            if low == "is in remote control":
                return "true", False
            if low == "robotmode":
                return f"Robotmode: {ROBOT_MODE.get(c.robot_mode, 'UNKNOWN')}", False
            if low == "safetymode":
                return f"Safetymode: {SAFETY_MODE.get(c.safety_mode, 'UNKNOWN')}", False
            if low == "safetystatus":
                return f"Safetystatus: {SAFETY_MODE.get(c.safety_mode, 'UNKNOWN')}", False
            if low == "running":
                return f"Program running: {'true' if c.runtime == PLAYING else 'false'}", False
            if low == "programstate":
                return f"{RUNTIME_STATE.get(c.runtime, 'STOPPED')} {c.program_name}", False
            if low == "get loaded program":
                return (f"Loaded program: {c.program_name}" if c.last_program else "No program loaded"), False
            if low == "isprogramsaved":
                return f"true {c.program_name}", False
            if low == "stop":
                c.end_program("dashboard stop")
                return "Stopped", False
            if low == "play":
                return ("Starting program" if c.play() else "Failed to execute: play"), False
            if low == "pause":
                return ("Pausing program" if c.pause() else "Failed to execute: pause"), False
            if low.startswith("load "):
                return f"Loading program: {line[5:].strip()}", False
            if low == "unlock protective stop":
                if c.safety_mode == 3:
                    c.clear_safety("dashboard: unlock protective stop")
                return "Protective stop releasing", False
            if low == "close popup":
                return "closing popup", False
            if low.startswith("popup "):
                return "showing popup", False
            if low == "close safety popup":
                return "closing safety popup", False
            if low == "power on":
                c.robot_mode = 5
                return "Powering on", False
            if low == "power off":
                c.end_program("power off")
                c.robot_mode = 3
                return "Powering off", False
            if low == "brake release":
                if c.robot_mode in (4, 5):
                    c.robot_mode = 7
                return "Brake releasing", False
            if low == "restart safety":
                c.clear_safety("dashboard: restart safety")
                c.robot_mode = 3
                return "Restarting safety", False
            if low.startswith("addtolog "):
                return "Added log message", False
            if low.startswith("setuserrole "):
                return "Setting user role: " + line[12:].strip(), False
            if low == "quit":
                return "Disconnected", True
            if low == "shutdown":
                return "Shutting down", False
        return f"could not understand: '{line}'", False


_DEF_RE = re.compile(r"^[ \t]*(def|sec)[ \t]+(\w+)[ \t]*\(\)[ \t]*:", re.M)
_END_RE = re.compile(r"^end[ \t]*\r?$", re.M)
_OFFSET_RE = re.compile(r"global reg_offset_int\s*=\s*(\d+)")


class _ScriptConn(_Conn):
    def run(self):
        buf = ""
        try:
            while not self.closed:
                chunk = self.sock.recv(65536)
                if not chunk:
                    break
                buf += chunk.decode(errors="replace")
                buf = self._consume(buf)
        except OSError:
            pass
        finally:
            self.close()

    def _consume(self, buf: str) -> str:
        import hashlib

        while True:
            stripped = buf.lstrip()
            if not stripped:
                return ""
            m = _DEF_RE.match(stripped)
            if m is None:
                if "\n" not in stripped:
                    return stripped
                line, _, rest = stripped.partition("\n")
                self.fake.log.write("script", conn=self.id, event="line", text=line[:500])
                buf = rest
                continue
            e = _END_RE.search(stripped, m.end())
            if e is None:
                return stripped
            prog = stripped[: e.end()]
            buf = stripped[e.end():]
            name = m.group(2)
            off_m = _OFFSET_RE.search(prog)
            is_rtde = name == "rtde_control" and "signal_ready" in prog and "rtde_cmd" in prog
            meta = {"conn": self.id, "bytes": len(prog), "sha256": hashlib.sha256(prog.encode()).hexdigest(),
                    "ur_rtde_control_script": is_rtde}
            c = self.fake.ctrl
            with c.lock:
                if is_rtde:
                    c.start_program(name, int(off_m.group(1)) if off_m else 0, meta)
                else:
                    # a program we cannot run: it replaces the running one and ends at once
                    c.end_program(f"replaced by program {name!r}")
                    self.fake.log.write("script", event="unsupported_program", program=name, **meta)


class _ControlConn(_Conn):
    def run(self):
        try:
            f = self.sock.makefile("rb")
            for raw in f:
                try:
                    req = json.loads(raw)
                    reply = {"ok": True, "result": self.fake.control(req)}
                except Exception as exc:
                    reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
                self.send((json.dumps(reply, default=_json_default) + "\n").encode())
        except OSError:
            pass
        finally:
            self.closed = True
            try:
                self.sock.close()
            except OSError:
                pass
            self.fake.servers.forget(self)


class _Servers:
    """The listening sockets and accepted connections of one fake controller."""

    SERVICES = {"rtde": _RTDEConn, "dashboard": _DashboardConn, "script": _ScriptConn, "control": _ControlConn}

    def __init__(self, fake: "_FakeUR"):
        self.fake = fake
        cfg = fake.cfg
        self.ports = {"rtde": cfg.rtde_port, "dashboard": cfg.dashboard_port, "script": cfg.script_port,
                      "control": cfg.control_port}
        self.listeners: dict[str, socket.socket | None] = {}
        self.conns: set[_Conn] = set()
        self.lock = threading.Lock()
        self.refusing = False
        self.reopen_timer: threading.Timer | None = None
        self.closed = False

    def open(self, services=None):
        for s in services or self.SERVICES:
            if self.listeners.get(s) is not None:
                continue
            ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            ls.bind((self.fake.cfg.host, self.ports[s]))
            ls.listen(16)
            ls.settimeout(0.1)
            self.listeners[s] = ls
            threading.Thread(target=self._accept, args=(s, ls), daemon=True, name=f"accept-{s}").start()

    def _accept(self, service, ls):
        while not self.closed and self.listeners.get(service) is ls:
            try:
                sock, peer = ls.accept()
            except socket.timeout:
                continue
            except OSError:
                break
            sock.settimeout(None)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn = self.SERVICES[service](self.fake, service, sock, peer)
            with self.lock:
                self.conns.add(conn)
            if service != "control":
                self.fake.log.write("connect", service=service, conn=conn.id, peer=list(peer))
            threading.Thread(target=conn.run, daemon=True, name=f"{service}-{conn.id}").start()

    def close_listeners(self, services):
        for s in services:
            ls = self.listeners.pop(s, None)
            if ls is not None:
                try:  # leaves LISTEN at once (a poll() in the accept thread would keep it alive)
                    ls.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                ls.close()

    def robot_services(self):
        return ("rtde", "dashboard", "script")

    def drop(self, refuse_s: float):
        """Close every client socket; refuse new connections for ``refuse_s`` seconds.

        With ``refuse_s > 0`` the listeners close first, so that no client can
        reconnect between the two steps.
        """
        if refuse_s > 0:
            self.close_listeners(self.robot_services())
        with self.lock:
            victims = [c for c in self.conns if c.service != "control"]
        for c in victims:
            c.close()
        if refuse_s > 0:
            if self.reopen_timer is not None:
                self.reopen_timer.cancel()
            self.reopen_timer = threading.Timer(refuse_s, self._reopen)
            self.reopen_timer.daemon = True
            self.reopen_timer.start()

    def _reopen(self):
        if not self.closed and not self.refusing:
            self.open(self.robot_services())

    def refuse(self, on: bool):
        self.refusing = on
        if on:
            self.close_listeners(self.robot_services())
        elif not self.closed:
            self.open(self.robot_services())

    def forget(self, conn):
        with self.lock:
            self.conns.discard(conn)

    def counts(self):
        with self.lock:
            out = {}
            for c in self.conns:
                out[c.service] = out.get(c.service, 0) + 1
            return out

    def close(self):
        self.closed = True
        if self.reopen_timer is not None:
            self.reopen_timer.cancel()
        self.close_listeners(list(self.listeners))
        with self.lock:
            conns = list(self.conns)
        for c in conns:
            c.close() if c.service != "control" else c.sock.close()


# ---------------------------------------------------------------- the process
class _FakeUR:
    def __init__(self, cfg: FakeURConfig):
        self.cfg = cfg
        self.log = _Log(cfg.log_path)
        self.log.write("start", config={k: v for k, v in asdict(cfg).items() if k != "plant"},
                       plant=repr(cfg.plant), pid=os.getpid())
        plant = make_plant(cfg.plant, cfg.plant_kwargs)
        self.ctrl = _Controller(cfg, self.log, plant)
        self.servers = _Servers(self)
        self.ctrl.servers = self.servers
        self.stopping = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True, name="controller")

    def start(self):
        self.servers.open()
        self.thread.start()

    def _run(self):
        c = self.ctrl
        while not self.stopping.is_set():
            delay = c.next_cycle_at() - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if not c.due():
                continue
            with self.ctrl.cond:
                try:
                    self.ctrl.tick()
                except Exception:
                    self.log.write("controller_error", traceback=traceback.format_exc())

    def control(self, req: dict):
        op = req.get("op")
        c = self.ctrl
        with c.lock:
            if op == "ping":
                return "pong"
            if op == "state":
                return c.state()
            if op == "arm":
                f = {"fault": req["fault"], "after_s": float(req.get("after_s", 0.0)), "start": None}
                f.update({k: v for k, v in req.items() if k not in ("op", "fault", "after_s")})
                c.armed.append(f)
                return {"armed": len(c.armed)}
            if op == "disarm":
                c.armed.clear()
                return None
            if op == "reset":
                # back to a known state between tests: no faults, normal safety, arm at q
                c.armed.clear()
                c.stream_mode, c.frozen = "normal", None
                self.servers.refusing = False
                self.servers.open(self.servers.robot_services())
                if c.program is not None:
                    c.program.hung = False
                if c.safety_mode != 1 or c.robot_mode != 7:
                    c.clear_safety("reset")
                if c.runtime == PAUSED:
                    c.play()
                c.halt("reset")
                if "q" in req:
                    c.q = np.asarray(req["q"], dtype=np.float64).reshape(len(c.q))
                c.ft_offset = np.zeros(6)
                c._update_plant(force=True)
                c.last_motion_end = c.now - 10.0
                return c.state()
            if op == "clear_safety":
                c.clear_safety(req.get("reason", "operator (control port)"))
                return None
            if op == "set_q":
                c.halt("set_q")
                c.q = np.asarray(req["q"], dtype=np.float64).reshape(len(c.q))
                c._update_plant(force=True)
                return c.q.tolist()
            if op == "plant_call":
                out = getattr(c.plant, req["method"])(*req.get("args", []), **req.get("kwargs", {}))
                c.plant_q = None
                c._update_plant(force=True)
                return out
            if op == "fault":
                params = {k: v for k, v in req.items() if k not in ("op", "fault")}
                c.inject(req["fault"], **params)
                return None
        raise ValueError(f"unknown control op {op!r}")

    def shutdown(self):
        self.stopping.set()
        self.servers.close()
        self.thread.join(timeout=2.0)
        self.log.write("stop")
        self.log.close()


def serve(cfg: FakeURConfig, ready=None, stop_event=None):
    """Run a fake controller in this process until ``stop_event`` is set (or a signal)."""
    fake = _FakeUR(cfg)
    fake.start()
    if ready is not None:
        ready(fake)
    try:
        if stop_event is None:
            stop_event = threading.Event()
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, lambda *_: stop_event.set())
        stop_event.wait()
    finally:
        fake.shutdown()


def _child_main() -> None:
    """Entry of the controller process started by :class:`FakeURController`.

    Reads one line (base64 pickle of the config) from stdin, answers ``READY <pid>``
    or ``ERROR <json traceback>`` on stdout, then serves until stdin closes (the
    parent stopped it, or died).
    """
    import base64
    import pickle

    line = sys.stdin.buffer.readline()
    try:
        cfg = pickle.loads(base64.b64decode(line))
        fake = _FakeUR(cfg)
        fake.start()
    except BaseException:
        sys.stdout.write("ERROR " + json.dumps(traceback.format_exc()) + "\n")
        sys.stdout.flush()
        return
    sys.stdout.write(f"READY {os.getpid()}\n")
    sys.stdout.flush()
    try:
        while sys.stdin.buffer.readline():
            pass
    except (OSError, ValueError):
        pass
    fake.shutdown()


# ------------------------------------------------------------------ the handle
def _random_loopback() -> str:
    return f"127.{random.randint(1, 254)}.{random.randint(0, 255)}.{random.randint(1, 254)}"


def _ports_free(host, ports) -> bool:
    socks = []
    try:
        for p in ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            socks.append(s)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, p))
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


class FakeURController:
    """Start and drive a fake UR controller in its own process (``python -m stiffbayes.testing.fake_ur``).

    Parameters
    ----------
    host : str, optional
        Loopback address to listen on (``127.x.y.z``). Default: a random free one
        (ur_rtde's ports are fixed, so each fake needs its own address).
    log_path : path
        JSON-lines command log (appended, flushed per line).
    plant, plant_kwargs : the plant spec (see the module docstring).
    version : (major, minor, bugfix, build), default PolyScope 5.15 (e-Series).
    control_hz : control cycle [Hz]; default 500 (e-Series) / 125 (CB3).
    initial_q : (6,) joint angles at start [rad].
    start_timeout : seconds to wait for the process to listen.
    **config : other :class:`FakeURConfig` fields, e.g. ``time_scale`` (motions run that
        many times faster than real time), ``plant_hz``, ``steady_delay``.

    Use as a context manager; :meth:`stop` terminates the process and closes every
    socket. Fault injection: :meth:`drop`, :meth:`protective_stop`,
    :meth:`emergency_stop`, :meth:`stale`, :meth:`hang_script`, :meth:`arm`.
    """

    def __init__(self, host: str | None = None, *, log_path, plant=None, plant_kwargs=None,
                 version=(5, 15, 0, 120394), control_hz=None, initial_q=HOME_Q, start_timeout: float = 60.0,
                 **config):
        self._host_given = host
        self.log_path = str(log_path)
        self.start_timeout = start_timeout
        self._cfg_kw = dict(log_path=self.log_path, plant=plant, plant_kwargs=dict(plant_kwargs or {}),
                            version=tuple(version), control_hz=control_hz, initial_q=tuple(float(x) for x in initial_q),
                            **config)
        self.cfg: FakeURConfig | None = None
        self.process = None

    @property
    def host(self) -> str:
        return self.cfg.host

    def start(self) -> "FakeURController":
        import base64
        import pickle
        import select
        import subprocess

        last = None
        for _ in range(8):
            host = self._host_given or _random_loopback()
            cfg = FakeURConfig(host=host, **self._cfg_kw)
            ports = (cfg.rtde_port, cfg.dashboard_port, cfg.script_port, cfg.control_port)
            if not _ports_free(host, ports):
                last = f"ports {ports} busy on {host}"
                if self._host_given:
                    break
                continue
            env = dict(os.environ)
            env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
            err = open(self.log_path + ".stderr", "ab")
            proc = subprocess.Popen([sys.executable, "-m", "stiffbayes.testing.fake_ur", "--child"],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, env=env,
                                    close_fds=True)
            err.close()
            proc.stdin.write(base64.b64encode(pickle.dumps(cfg)) + b"\n")
            proc.stdin.flush()
            ready, _, _ = select.select([proc.stdout], [], [], self.start_timeout)
            line = proc.stdout.readline().decode(errors="replace").strip() if ready else ""
            if line.startswith("READY"):
                self.cfg, self.process = cfg, proc
                return self
            self._kill(proc)
            last = json.loads(line[6:]) if line.startswith("ERROR ") else (
                f"no answer within {self.start_timeout} s" if not ready else f"exited ({proc.returncode})")
            if self._host_given or "Address already in use" not in str(last):
                break
        raise RuntimeError(f"fake UR controller failed to start: {last}")

    @staticmethod
    def _kill(proc):
        for step in ("close", "terminate", "kill"):
            if proc.poll() is not None:
                break
            if step == "close":
                try:
                    proc.stdin.close()
                except OSError:
                    pass
            else:
                getattr(proc, step)()
            try:
                proc.wait(5 if step == "close" else 2)
            except Exception:  # noqa: BLE001 - subprocess.TimeoutExpired
                pass
        for f in (proc.stdin, proc.stdout):
            try:
                f.close()
            except OSError:
                pass

    def stop(self):
        """Stop the controller process (closing every socket); idempotent."""
        if self.process is None:
            return
        self._kill(self.process)
        self.process = None

    @property
    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def __enter__(self):
        return self.start() if self.process is None else self

    def __exit__(self, *exc):
        self.stop()

    # ------------------------------------------------------------ control port
    def request(self, op: str, timeout: float = 5.0, **kw):
        """Send one control request; returns its result (raises RuntimeError on failure)."""
        return control_request(self.cfg.host, self.cfg.control_port, op, timeout=timeout, **kw)

    def state(self) -> dict:
        return self.request("state")

    def fault(self, fault: str, **params):
        return self.request("fault", fault=fault, **params)

    def drop(self, refuse_s: float = 1.0, stop_program: bool = False):
        """Close every client socket now; refuse connections for ``refuse_s`` s (as a restarting controller).

        Keep ``refuse_s > 0``: when the controller accepts again at once, ur_rtde
        1.6.5's RTDEControlInterface reconnects by itself inside its receive thread,
        which then runs twice over one socket and can crash the client process
        (SIGSEGV, reproduced with the bare client). The motion in progress goes on
        unless ``stop_program``.
        """
        return self.fault("drop", refuse_s=refuse_s, stop_program=stop_program)

    def protective_stop(self, reason: str = "injected fault"):
        return self.fault("protective_stop", reason=reason)

    def emergency_stop(self, reason: str = "injected fault"):
        return self.fault("emergency_stop", reason=reason)

    def clear_safety(self):
        """What the operator does on the pendant: back to NORMAL (programs stay stopped/paused)."""
        return self.request("clear_safety")

    def stale(self, mode: str = "freeze"):
        """``"freeze"``: keep streaming the same packet; ``"silence"``: stop streaming and refuse new connections."""
        return self.fault("stale", mode=mode)

    def resume_stream(self):
        return self.fault("resume_stream")

    def hang_script(self):
        """The control script stops answering commands (as a hung URScript)."""
        return self.fault("hang_script")

    def resume_script(self):
        return self.fault("resume_script")

    def arm(self, fault: str, after_s: float = 0.0, **params):
        """Fire ``fault`` ``after_s`` seconds after the next motion starts."""
        return self.request("arm", fault=fault, after_s=after_s, **params)

    def disarm(self):
        return self.request("disarm")

    def reset(self, q=None) -> dict:
        """Clear faults and safety stops, resume a paused program, put the arm at ``q`` (default: where it is)."""
        kw = {} if q is None else {"q": [float(x) for x in q]}
        return self.request("reset", **kw)

    def set_q(self, q):
        return self.request("set_q", q=[float(x) for x in q])

    def plant_call(self, method: str, *args, **kwargs):
        return self.request("plant_call", method=method, args=list(args), kwargs=kwargs)

    def tcp_pose(self) -> np.ndarray:
        """The TCP pose the controller streams now (the plant's, base frame), as a 4x4 transform."""
        from stiffbayes.hardware.ur_pose import ur_pose_to_matrix

        return ur_pose_to_matrix(self.state()["tcp_pose"])

    # ------------------------------------------------------------ the log
    def read_log(self) -> list[dict]:
        with open(self.log_path, encoding="utf-8") as f:
            return [json.loads(line) for line in f if line.strip()]

    def commands(self, name: str | None = None) -> list[dict]:
        """The commands the emulated control script executed (optionally of one name)."""
        return [r for r in self.read_log() if r["kind"] == "command" and (name is None or r["name"] == name)]


def control_request(host: str, port: int, op: str, *, timeout: float = 5.0, **kw):
    """One JSON-lines request to a fake controller's control port; returns its result.

    Raises RuntimeError when the request fails (the fake's error message).
    """
    with socket.create_connection((host, port), timeout=timeout) as s:
        s.sendall((json.dumps({"op": op, **kw}, default=_json_default) + "\n").encode())
        f = s.makefile("rb")
        line = f.readline()
    if not line:
        raise RuntimeError(f"fake UR control port closed during {op!r}")
    reply = json.loads(line)
    if not reply.get("ok"):
        raise RuntimeError(reply.get("error"))
    return reply.get("result")


class PlantForceRig:
    """A declared automatic force rig for tests: applies loads to a fake controller's plant.

    ``[hardware.force_rig] driver = "stiffbayes.testing.fake_ur:PlantForceRig"`` with
    ``host`` (the fake's address) and optionally ``control_port``; the plant must
    have ``apply_load(table)`` / ``remove_load()`` (:class:`SimPlant`). ``apply(load)``
    takes a load object of :mod:`stiffbayes.mechanics.loads` (or its table) and hangs it on the
    simulated arm; ``remove()`` takes it off. Errors are
    :class:`~stiffbayes.errors.HardwareError` (what a real rig driver would raise).
    """

    def __init__(self, host: str, control_port: int = CONTROL_PORT, timeout: float = 5.0):
        self.host, self.control_port, self.timeout = str(host), int(control_port), float(timeout)

    def _call(self, method, *args):
        from stiffbayes.errors import HardwareError

        try:
            return control_request(self.host, self.control_port, "plant_call", timeout=self.timeout, method=method,
                                   args=list(args), kwargs={})
        except (OSError, RuntimeError) as exc:
            raise HardwareError(f"force rig (fake UR plant at {self.host}): {method} failed: {exc}") from None

    def apply(self, load) -> None:
        from stiffbayes.mechanics.loads import load_to_dict

        self._call("apply_load", load if isinstance(load, dict) else load_to_dict(load))

    def remove(self) -> None:
        self._call("remove_load")

    def close(self) -> None:
        pass


# ------------------------------------------------------------------------ CLI
def main(argv=None):
    """``python -m stiffbayes.testing.fake_ur --host 127.0.0.2 --log fake.jsonl``."""
    p = argparse.ArgumentParser(prog="python -m stiffbayes.testing.fake_ur", description=__doc__.split("\n")[0])
    p.add_argument("--host", default="127.0.0.2")
    p.add_argument("--log", default="fake_ur.jsonl")
    p.add_argument("--plant", default=None, help="module:callable building the plant (default FkPlant ur5)")
    p.add_argument("--plant-kwargs", default="{}", help="JSON object of keyword arguments")
    p.add_argument("--version", default="5.15.0.120394")
    p.add_argument("--control-hz", type=float, default=None)
    p.add_argument("--control-port", type=int, default=CONTROL_PORT)
    p.add_argument("--time-scale", type=float, default=1.0, help="play motions this many times faster")
    a = p.parse_args(argv)
    cfg = FakeURConfig(host=a.host, log_path=a.log, plant=a.plant, plant_kwargs=json.loads(a.plant_kwargs),
                       version=tuple(int(x) for x in a.version.split(".")), control_hz=a.control_hz,
                       control_port=a.control_port, time_scale=a.time_scale)
    serve(cfg, ready=lambda f: print(f"fake UR controller listening on {cfg.host}", flush=True))


if __name__ == "__main__":  # pragma: no cover
    if sys.argv[1:] == ["--child"]:
        _child_main()
    else:
        main(sys.argv[1:])

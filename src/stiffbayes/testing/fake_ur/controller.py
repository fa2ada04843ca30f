"""The fake controller's state: joints, motions, programs, safety, registers, the streamed package."""

from __future__ import annotations

import threading
import time

import numpy as np

from stiffbayes.hardware.ur_pose import matrix_to_ur_pose
from stiffbayes.testing.fake_ur.config import (
    BIT_ESTOP,
    BIT_NORMAL,
    BIT_PROTECTIVE,
    BIT_ROBOT_ESTOP,
    BIT_STOPPED_BY_SAFETY,
    PAUSED,
    PLAYING,
    SAFETY_MODE,
    STOPPED,
    FakeURConfig,
    Log,
)
from stiffbayes.testing.fake_ur.script import ControlScript

__all__ = ["Controller"]


def _rotvec(r: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = r
    return matrix_to_ur_pose(t)[3:]


class Controller:
    """The controller state, advanced by one thread at the control rate.

    The plant (``link``, a :class:`~stiffbayes.testing.fake_ur.plants.PlantLink`) answers
    from its own process: every cycle the controller tells it where the joints are
    (:meth:`PlantLink.want`, which never waits) and streams the latest pose it has
    answered (:meth:`plant_result`). Nothing here waits for the plant.
    """

    def __init__(self, cfg: FakeURConfig, log: Log, link):
        self.cfg, self.log, self.link = cfg, log, link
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
        self.program: ControlScript | None = None
        self.program_name = "<unnamed>"
        self.last_program: tuple | None = None
        self.payload = 0.0
        self.payload_cog = (0.0, 0.0, 0.0)
        self.payload_inertia = (0.0,) * 6
        self.ft_offset = np.zeros(6)
        sf, sm = (float(x) for x in cfg.ft_noise)
        self.ft_sigma = np.array([sf] * 3 + [sm] * 3)
        self.ft_rng = np.random.default_rng(cfg.ft_seed)
        self.stream_mode = "normal"
        self.frozen = None
        self.armed: list[dict] = []
        self.input_owner: dict[str, int] = {}
        self.servers = None  # set by the server
        self.plant_q = None  # the joint angles of the latest plant answer
        self.plant_t = -1e9  # ... and the controller time they were sent at
        self.pose_vec = np.zeros(6)
        self.tcp_speed = np.zeros(6)
        self.raw_wrench = np.zeros(6)
        self._prev_pose = None
        self.late_cycles = 0  # control cycles skipped because the controller thread was late
        self.max_late_cycles = 0
        link.publish = self.plant_result
        link.want(self.q, self.now, False)
        self.snapshot = self._build_snapshot()

    # ----------------------------------------------------------- plant
    def plant_result(self, q, t, moving, pose, wrench):
        """The plant answered for joint angles ``q`` sent at controller time ``t`` (pose None: it raised)."""
        with self.lock:
            if pose is not None:
                p_prev = self._prev_pose
                if moving and p_prev is not None and t > self.plant_t:
                    h = t - self.plant_t
                    self.tcp_speed = np.concatenate([(pose[:3, 3] - p_prev[:3, 3]) / h,
                                                     _rotvec(pose[:3, :3] @ p_prev[:3, :3].T) / h])
                else:
                    self.tcp_speed = np.zeros(6)
                self._prev_pose = pose
                self.pose_vec, self.raw_wrench = matrix_to_ur_pose(pose), wrench
            self.plant_q, self.plant_t = np.array(q, dtype=np.float64), float(t)

    def plant_settled(self) -> bool:
        """The plant has answered for where the joints are now (the arm is physically there)."""
        return self.plant_q is not None and np.array_equal(self.plant_q, self.q) and self.link.current()

    # ----------------------------------------------------------- motion
    def start_motion(self, motion, kind, name):
        self.finish_at = None  # the new motion's own progress word is already written
        self.motion, self.motion_kind, self.motion_name = motion, kind, name
        self.log.write("motion", event="start", name=name, mode=kind, q_from=self.q.tolist(),
                       q_to=motion.final.tolist(), duration=motion.T, controller_time=self.now)
        for f in self.armed:
            if f.get("start") is None and f.get("on", "motion") == "motion":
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
            # reported once the plant has answered for the final q (and finish_delay_s later)
            self.finish_at = self.now + self.cfg.finish_delay_s

    def _report_finished(self, force=False):
        if self.finish_at is not None and (force or (self.now >= self.finish_at and self.plant_settled())):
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
        return (self.motion is None and self.now - self.last_motion_end >= self.cfg.steady_delay
                and self.plant_settled())

    def zero_ft(self):
        self.ft_offset = self.raw_wrench.copy()
        for f in self.armed:  # faults armed to fire after the next zeroFtSensor (a measured load's zero)
            if f.get("start") is None and f.get("on") == "zeroFtSensor":
                f["start"] = self.now

    # ----------------------------------------------------------- programs
    def start_program(self, name, reg_offset, meta):
        if self.program is not None or self.runtime != STOPPED:
            self.end_program("replaced by a new program")
        if self.safety_mode != 1:
            self.log.write("script", event="refused", program=name, reason=f"safety mode {SAFETY_MODE[self.safety_mode]}")
            return
        self.program = ControlScript(self, name, reg_offset)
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
        if ticks > self.ticks + 1:
            missed = ticks - self.ticks - 1
            self.late_cycles += missed
            self.max_late_cycles = max(self.max_late_cycles, missed)
            if missed >= 0.05 * self.cfg.rate:  # the controller thread got no CPU for 50 ms or more
                self.log.write("late", cycles=missed, controller_time=ticks / self.cfg.rate)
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
            self.link.want(self.q, self.now, self.motion is not None)  # never waits for the plant
        finally:  # the stream goes on whatever happened above
            self.snapshot = self._build_snapshot()
            self.seq += 1
            self.cond.notify_all()

    def _fire_armed(self):
        due = [f for f in self.armed if f.get("start") is not None and self.now >= f["start"] + f["after_s"]]
        for f in due:
            self.armed.remove(f)
            params = {k: v for k, v in f.items() if k not in ("start", "after_s", "fault", "on")}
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
        force = self.raw_wrench - self.ft_offset  # zeroFtSensor: the offset is the wrench at the zero
        if np.any(self.ft_sigma > 0):  # the F/T sensor's noise, a fresh draw per package
            force = force + self.ft_sigma * self.ft_rng.standard_normal(6)
        force = force.tolist()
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
            "plant_settled": self.plant_settled(), "late_cycles": self.late_cycles,
            "max_late_cycles": self.max_late_cycles,
        }


_OUT_INT = [f"output_int_register_{i}" for i in range(48)]
_OUT_DOUBLE = [f"output_double_register_{i}" for i in range(48)]
_IN_INT = [f"input_int_register_{i}" for i in range(48)]
_IN_DOUBLE = [f"input_double_register_{i}" for i in range(48)]

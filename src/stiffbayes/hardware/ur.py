r"""A Universal Robots arm through ur_rtde (``RTDEControlInterface`` / ``RTDEReceiveInterface``).

:class:`URRobot` implements the robot backend interface of docs/internals.md
(``move_joints``, ``actual_q``, ``tcp_pose``, ``tcp_wrench``, ``is_steady``,
``stop``, ``close``, ``apply_load`` / ``remove_load``) plus ``zero_ft_sensor`` and
``set_payload``. It decides nothing about safety (that is :mod:`stiffbayes.hardware.safety`);
it sends exactly the motions it is asked for, never faster than its own
``speed_cap`` / ``acc_cap``, and it refuses to act on a link it cannot trust: every
call goes through the checks of its base class :class:`stiffbayes.hardware.ur_link.URLink`
(both interfaces connected and the controller timestamp advancing, every command
bounded by ``command_timeout``, a plain-socket probe before ur_rtde connects, a lost
link rebuilt with backoff, a one-line :class:`~stiffbayes.errors.HardwareError` on a
protective / emergency stop), so that the campaign can stop safely and tell the operator.

moveJ is sent asynchronously and its completion watched from the stream (the
async-progress register of ur_rtde's control script and ``actual_q``), so that
the wait is bounded by this class (T·1.25 + ``command_timeout``, T the moveJ
profile time of :func:`~stiffbayes.hardware.ur_pose.movej_duration`) and can be
interrupted by :meth:`stop`. UR poses ([x, y, z, rx, ry, rz], rotation vector) and
their conversions to 4x4 transforms are :mod:`stiffbayes.hardware.ur_pose`.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from stiffbayes.errors import ConfigurationError, HardwareError, SafetyError
from stiffbayes.hardware.ur_link import _PLAYING, _ROBOT_MODES, _RUNTIME, URLink, describe_safety_bits
from stiffbayes.hardware.ur_pose import movej_duration, ur_pose_to_matrix

__all__ = ["URRobot"]

_UR_JOINT_VELOCITY_MAX = 3.14  # rad/s, ur_rtde's moveJ bound
_UR_JOINT_ACCELERATION_MAX = 40.0  # rad/s^2


class URRobot(URLink):
    """A UR arm driven through ur_rtde, with bounded commands and link checks.

    Parameters
    ----------
    host : str, the controller's address.
    frequency : float, RTDE stream rate for both interfaces [Hz] (125 is enough for
        static measurements; e-Series allow up to 500).
    speed_cap, acc_cap : joint speed [rad/s] and acceleration [rad/s²] of every
        moveJ (defaults of :meth:`move_joints`; a request above them is refused).
    command_timeout : seconds any single ur_rtde command may take.
    connect_timeout : seconds for the pre-connection probe.
    reconnect_attempts : connection tries before giving up (>= 1).
    backoff : seconds before the first reconnection try; doubled on each further one.
    stale_after : the stream is stale when its timestamp does not advance for this
        long [s] (default max(0.25, 20 / frequency)).
    stop_deceleration : joint deceleration of :meth:`stop` [rad/s²] (stopJ).
    q_tolerance : |actual_q - target| [rad] accepted as "arrived".
    tool_mass, tool_cog : the mounted tool's payload [kg] and centre of gravity in
        the flange frame [m]; :meth:`apply_load` adds the hung mass to them.
    tcp_flange : (4,4), the TCP in the flange frame (to place a hung load's CoG).
    operator : callable(message: str) -> None, asks the operator to hang / remove a
        load and returns when done (raise to abort); needed by ``apply_load``.
    connect : bool, connect now (default) or on the first call.

    Raises
    ------
    ConfigurationError
        bad arguments.
    HardwareError
        the controller cannot be reached (after ``reconnect_attempts`` tries).
    """

    n_joints = 6

    def __init__(self, host: str, *, frequency: float = 125.0, speed_cap: float = 0.5, acc_cap: float = 1.0,
                 command_timeout: float = 5.0, connect_timeout: float = 5.0, reconnect_attempts: int = 3,
                 backoff: float = 0.5, stale_after: float | None = None, stop_deceleration: float = 2.0,
                 q_tolerance: float = 1e-3, tool_mass: float = 0.0, tool_cog=(0.0, 0.0, 0.0), tcp_flange=None,
                 operator=None, poll_interval: float = 0.01, connect: bool = True):
        if not isinstance(host, str) or not host:
            raise ConfigurationError(f"argument 'host': expected a host name or address, got {host!r}")
        self.host = host
        self.frequency = _positive(frequency, "frequency", upper=500.0)
        self.speed_cap = _positive(speed_cap, "speed_cap", upper=_UR_JOINT_VELOCITY_MAX)
        self.acc_cap = _positive(acc_cap, "acc_cap", upper=_UR_JOINT_ACCELERATION_MAX)
        self.command_timeout = _positive(command_timeout, "command_timeout")
        self.connect_timeout = _positive(connect_timeout, "connect_timeout")
        if not isinstance(reconnect_attempts, int) or reconnect_attempts < 1:
            raise ConfigurationError(f"argument 'reconnect_attempts' must be an integer >= 1, got {reconnect_attempts!r}")
        self.reconnect_attempts = reconnect_attempts
        self.backoff = _nonnegative(backoff, "backoff")
        self.stale_after = (max(0.25, 20.0 / self.frequency) if stale_after is None
                            else _positive(stale_after, "stale_after"))
        self.stop_deceleration = _positive(stop_deceleration, "stop_deceleration", upper=_UR_JOINT_ACCELERATION_MAX)
        self.q_tolerance = _positive(q_tolerance, "q_tolerance")
        self.poll_interval = _positive(poll_interval, "poll_interval")
        self.tool_mass = _nonnegative(tool_mass, "tool_mass")
        self.tool_cog = _vector(tool_cog, "tool_cog", 3)
        self.tcp_flange = np.eye(4) if tcp_flange is None else _matrix4(tcp_flange, "tcp_flange")
        if operator is not None and not callable(operator):
            raise ConfigurationError("argument 'operator': expected a callable(message) or None")
        self.operator = operator
        self.load = None
        self.connect_count = 0
        self._rtde_c = None
        self._rtde_r = None
        self._lock = threading.RLock()  # one public operation at a time
        self._cmd_lock = threading.Lock()  # one control-interface command at a time
        self._stop_requested = threading.Event()
        self._needs_reconnect = True
        self._pending: list[tuple] = []
        self._closed = False
        self._ts = None  # (last timestamp seen, monotonic time it was first seen)
        if connect:
            with self._lock:
                self._reconnect("connect", first=True)

    # ================================================================ public API
    def move_joints(self, q, *, speed: float | None = None, acceleration: float | None = None) -> None:
        """moveJ to ``q`` [rad] at ``speed`` / ``acceleration`` (default the caps) and wait for arrival.

        Raises SafetyError for a speed or acceleration over the caps (nothing is sent),
        HardwareError when the motion cannot be completed (lost link, stale stream,
        protective/emergency stop, time-out, stopped before the target).
        """
        target = _vector(q, "q", self.n_joints)
        v = self.speed_cap if speed is None else _positive(speed, "speed")
        a = self.acc_cap if acceleration is None else _positive(acceleration, "acceleration")
        if v > self.speed_cap:
            raise SafetyError(f"URRobot.move_joints: argument 'speed' {v:.4g} rad/s is over speed_cap {self.speed_cap:.4g} rad/s")
        if a > self.acc_cap:
            raise SafetyError(f"URRobot.move_joints: argument 'acceleration' {a:.4g} rad/s^2 is over acc_cap "
                              f"{self.acc_cap:.4g} rad/s^2")
        with self._lock:
            self._ensure_ready("moveJ")
            r, c = self._rtde_r, self._rtde_c
            q0 = np.asarray(r.getActualQ(), dtype=np.float64)
            duration = movej_duration(q0, target, v, a)
            op0 = c.getAsyncOperationProgressEx().operationId()
            self._stop_requested.clear()
            ok = self._command("moveJ", lambda c: c.moveJ(target.tolist(), v, a, True))
            if not ok:
                self._explain_failure("moveJ")
            self._wait_motion(target, duration, op0)

    def actual_q(self) -> np.ndarray:
        """Measured joint angles (n,) [rad], from a live, advancing stream."""
        with self._lock:
            self._ensure_stream("actual_q")
            return np.asarray(self._rtde_r.getActualQ(), dtype=np.float64)

    def tcp_pose(self) -> np.ndarray:
        """Measured TCP pose in the base frame (4,4), from UR's actual_TCP_pose."""
        with self._lock:
            self._ensure_stream("tcp_pose")
            return ur_pose_to_matrix(self._rtde_r.getActualTCPPose())

    def tcp_wrench(self) -> np.ndarray:
        """Force [N] and torque [N m] at the TCP (6,), base frame (e-Series F/T sensor, actual_TCP_force)."""
        with self._lock:
            self._ensure_stream("tcp_wrench")
            return np.asarray(self._rtde_r.getActualTCPForce(), dtype=np.float64)

    def is_steady(self) -> bool:
        """The controller's is_steady() (robot fully at rest), and the streamed joint speeds ~ 0."""
        with self._lock:
            self._ensure_ready("isSteady")
            steady = bool(self._command("isSteady", lambda c: c.isSteady()))
            if not steady:
                self._check_link("isSteady")
                self._check_safety("isSteady")
            qd = np.asarray(self._rtde_r.getActualQd(), dtype=np.float64)
            return steady and float(np.max(np.abs(qd))) < 1e-4

    def zero_ft_sensor(self) -> None:
        """Zero the tool force/torque sensor (zeroFtSensor)."""
        with self._lock:
            self._ensure_ready("zeroFtSensor")
            if not self._command("zeroFtSensor", lambda c: c.zeroFtSensor()):
                self._explain_failure("zeroFtSensor")

    def set_payload(self, mass: float, cog=(0.0, 0.0, 0.0)) -> None:
        """Tell the controller the payload: ``mass`` [kg] at ``cog`` [m] in the flange frame (setPayload).

        Note: on PolyScope 5 ur_rtde's control script keeps the current CoG when
        ``cog`` is exactly (0, 0, 0).
        """
        m = _nonnegative(mass, "mass")
        g = _vector(cog, "cog", 3)
        with self._lock:
            self._ensure_ready("setPayload")
            if not self._command("setPayload", lambda c: c.setPayload(m, g.tolist())):
                self._explain_failure("setPayload")

    def stop(self) -> None:
        """Decelerate the arm now (stopJ at ``stop_deceleration``); interrupts a running move_joints.

        Raises HardwareError when the controller cannot be told (no link): the arm
        may then still be moving.
        """
        self._stop_requested.set()
        c = self._rtde_c
        if c is None or self._closed:
            raise HardwareError(f"UR controller {self.host}: cannot send stopJ, not connected")
        if not c.isConnected():
            raise HardwareError(f"UR controller {self.host}: cannot send stopJ, connection lost")
        self._command("stopJ", lambda c: c.stopJ(self.stop_deceleration, False), control=c)  # void in ur_rtde

    def apply_load(self, load) -> None:
        """Ask the operator to hang ``load``, then set the payload (tool + load) on the controller."""
        if self.operator is None:
            raise ConfigurationError("URRobot.apply_load: no operator prompt (argument 'operator') to ask for the load")
        kg = float(getattr(load, "payload_kg", 0.0))
        label = getattr(load, "label", "") or repr(load)
        self.operator(f"Hang the load '{label}' ({kg:.4g} kg) on the robot, then confirm.")
        offset = np.asarray(getattr(load, "offset_tool", np.zeros(3)), dtype=np.float64).reshape(3)
        cog_load = self.tcp_flange[:3, :3] @ offset + self.tcp_flange[:3, 3]
        mass = self.tool_mass + kg
        cog = (self.tool_mass * self.tool_cog + kg * cog_load) / mass if mass > 0 else self.tool_cog
        self.set_payload(mass, cog)
        self.load = load

    def remove_load(self) -> None:
        """Ask the operator to remove the hung load, then set the payload back to the tool's."""
        if self.operator is None:
            raise ConfigurationError("URRobot.remove_load: no operator prompt (argument 'operator') to ask for it")
        label = getattr(self.load, "label", "") if self.load is not None else ""
        self.operator(f"Remove the load '{label}' from the robot, then confirm.")
        self.set_payload(self.tool_mass, self.tool_cog)
        self.load = None

    def reconnect(self) -> None:
        """Drop both interfaces and connect again (with the configured attempts and backoff)."""
        with self._lock:
            self._check_open()
            self._reconnect("reconnect requested")

    def close(self) -> None:
        """Stop the control script and disconnect; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            c, r = self._rtde_c, self._rtde_r
            try:
                if c is not None and r is not None and c.isConnected() and r.isConnected() \
                        and r.getRuntimeState() == _PLAYING and not self._pending_busy():
                    self._command("stopScript", lambda c: c.stopScript(), control=c)
            except HardwareError:
                pass
            self._teardown()

    def status(self) -> dict:
        """The controller's state as last streamed (no freshness check): for messages to the operator.

        Keys: ``connected``, ``timestamp`` [s], ``robot_mode``, ``safety_mode``,
        ``safety_status_bits`` (and ``safety`` in words), ``runtime_state``.
        """
        r = self._rtde_r
        if r is None:
            return {"connected": False}
        bits = int(r.getSafetyStatusBits())
        mode = int(r.getRobotMode())
        state = int(r.getRuntimeState())
        return {"connected": self.connected, "timestamp": float(r.getTimestamp()),
                "robot_mode": _ROBOT_MODES.get(mode, str(mode)), "safety_mode": int(r.getSafetyMode()),
                "safety_status_bits": bits, "safety": describe_safety_bits(bits),
                "runtime_state": _RUNTIME.get(state, str(state))}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self):
        return f"URRobot({self.host!r}, connected={self.connected})"

    # ================================================================ internals
    def _explain_failure(self, what):
        self._check_link(what)
        self._check_safety(what)
        state = self._rtde_r.getRuntimeState()
        if state != _PLAYING:
            raise HardwareError(f"UR controller {self.host}: {what} refused, the control script is not running "
                                f"(runtime state {_RUNTIME.get(state, state)})")
        raise HardwareError(f"UR controller {self.host}: {what} refused by the controller")

    def _wait_motion(self, target, duration, op0):
        r, c = self._rtde_r, self._rtde_c
        deadline = time.monotonic() + duration * 1.25 + self.command_timeout
        seen_running = False
        ts_last, ts_seen = None, time.monotonic()
        try:
            while True:
                self._check_link("moveJ")
                ts = float(r.getTimestamp())
                now = time.monotonic()
                if ts != ts_last:
                    ts_last, ts_seen = ts, now
                elif now - ts_seen > self.stale_after:
                    self._needs_reconnect = True
                    self._stop_quietly()
                    raise HardwareError(f"UR controller {self.host}: stale RTDE stream during moveJ (timestamp stuck "
                                        f"at {ts:.3f} s); the arm's state is unknown")
                self._check_safety("moveJ")
                status = c.getAsyncOperationProgressEx()
                running = bool(status.isAsyncOperationRunning())
                seen_running |= running
                finished = not running and (seen_running or status.operationId() != op0)
                qa = np.asarray(r.getActualQ(), dtype=np.float64)
                err = float(np.max(np.abs(qa - target)))
                if finished:
                    self._observe(ts)
                    if err <= self.q_tolerance:
                        return
                    qd = np.asarray(r.getActualQd(), dtype=np.float64)
                    if float(np.max(np.abs(qd))) > 1e-4 and now <= deadline:  # still decelerating
                        time.sleep(self.poll_interval)
                        continue
                    why = "stopped by stop()" if self._stop_requested.is_set() else "ended before the target"
                    raise HardwareError(f"UR controller {self.host}: moveJ {why} at q = "
                                        f"{np.array2string(qa, precision=4)} rad ({err:.3g} rad from the target)")
                if now > deadline:
                    self._stop_quietly()
                    raise HardwareError(f"UR controller {self.host}: moveJ did not arrive within "
                                        f"{duration * 1.25 + self.command_timeout:.3g} s ({err:.3g} rad from the target)")
                time.sleep(self.poll_interval)
        except HardwareError:
            raise
        except BaseException:  # KeyboardInterrupt and the like: stop the arm first
            self._stop_quietly()
            raise

    def _stop_quietly(self):
        """Best-effort stopJ when a move is abandoned (the arm may still be moving)."""
        c = self._rtde_c
        try:
            if c is not None and c.isConnected():
                self._command("stopJ", lambda c: c.stopJ(self.stop_deceleration, False), control=c,
                              timeout=min(self.command_timeout, 1.0))
        except HardwareError:
            pass


# ------------------------------------------------------------------ checks
def _positive(x, name, upper=None):
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ConfigurationError(f"argument {name!r}: expected a number, got {x!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ConfigurationError(f"argument {name!r} must be finite and > 0, got {x!r}")
    if upper is not None and v > upper:
        raise ConfigurationError(f"argument {name!r} must be <= {upper:g}, got {v:g}")
    return v


def _nonnegative(x, name):
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ConfigurationError(f"argument {name!r}: expected a number, got {x!r}") from None
    if not math.isfinite(v) or v < 0:
        raise ConfigurationError(f"argument {name!r} must be finite and >= 0, got {x!r}")
    return v


def _vector(x, name, n):
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigurationError(f"argument {name!r}: not a numeric array") from None
    if a.shape != (n,):
        raise ConfigurationError(f"argument {name!r}: expected shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigurationError(f"argument {name!r}: non-finite value at index {int(np.argmax(~np.isfinite(a)))}")
    return a


def _matrix4(x, name):
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigurationError(f"argument {name!r}: not a numeric array") from None
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise ConfigurationError(f"argument {name!r}: expected a finite (4, 4) transform, got shape {a.shape}")
    return a

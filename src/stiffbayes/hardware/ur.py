r"""A Universal Robots arm through ur_rtde (``RTDEControlInterface`` / ``RTDEReceiveInterface``).

:class:`URRobot` implements the robot backend interface of docs/internals.md
(``move_joints``, ``actual_q``, ``tcp_pose``, ``tcp_wrench``, ``is_steady``,
``stop``, ``close``, ``apply_load`` / ``remove_load``) plus ``zero_ft_sensor`` and
``set_payload``. It decides nothing about safety (that is :mod:`stiffbayes.hardware.safety`);
it sends exactly the motions it is asked for, never faster than its own
``speed_cap`` / ``acc_cap``, and it refuses to act on a link it cannot trust:

- ur_rtde keeps returning the last values after a controller dies: before every
  call both interfaces must report ``isConnected()`` and the controller
  ``timestamp`` must be seen advancing (within ``stale_after`` seconds);
- a ur_rtde command can block for minutes (its own time-out is 300 s): every
  command runs in a worker thread and is abandoned after ``command_timeout``
  seconds with :class:`~stiffbayes.errors.HardwareError`;
- ur_rtde's constructors block without a time-out while holding the GIL: a
  controller is first probed with a plain-socket RTDE handshake that must deliver
  advancing timestamps within ``connect_timeout`` (and the dashboard server must
  answer) before they are called;
- a lost link is rebuilt on the next call (new interfaces; ``reconnect_attempts``
  tries, waiting ``backoff``·2^i seconds before try i); when that fails, or on a
  protective / emergency stop (``safety_status_bits``), the call raises
  :class:`~stiffbayes.errors.HardwareError` with a one-line reason so that the
  campaign can stop safely and tell the operator.

moveJ is sent asynchronously and its completion watched from the stream (the
async-progress register of ur_rtde's control script and ``actual_q``), so that
the wait is bounded by this class (T·1.25 + ``command_timeout``, T the moveJ
profile time of :func:`movej_duration`) and can be interrupted by :meth:`stop`.

UR poses are [x, y, z, rx, ry, rz] in the base frame (metres, rotation vector
r = θ·axis, θ in [0, π]); :func:`ur_pose_to_matrix` / :func:`matrix_to_ur_pose`
convert to and from 4x4 homogeneous transforms (Rodrigues' formula,
R = I + sin θ [k]× + (1 - cos θ) [k]×²).
"""

from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np

from stiffbayes.errors import ConfigurationError, HardwareError, SafetyError

__all__ = [
    "URRobot",
    "ur_pose_to_matrix",
    "matrix_to_ur_pose",
    "movej_duration",
    "describe_safety_bits",
    "SAFETY_STATUS_BITS",
]

#: safety_status_bits (RTDE guide): bit -> meaning.
SAFETY_STATUS_BITS = {
    0: "normal mode",
    1: "reduced mode",
    2: "protective stop",
    3: "recovery mode",
    4: "safeguard stop",
    5: "system emergency stop",
    6: "robot emergency stop",
    7: "emergency stop",
    8: "safety violation",
    9: "safety fault",
    10: "stopped due to safety",
}
_STOP_BITS = (2, 4, 5, 6, 7, 8, 9, 10)
_ESTOP_BITS = (5, 6, 7)
_ROBOT_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
                4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}
_RUNTIME = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
_PLAYING = 2
_RUNNING = 7
_RECEIVE_VARIABLES = [
    "timestamp", "actual_q", "actual_qd", "target_q", "actual_TCP_pose", "actual_TCP_force",
    "robot_mode", "safety_mode", "safety_status_bits", "runtime_state", "robot_status_bits",
]
_UR_JOINT_VELOCITY_MAX = 3.14  # rad/s, ur_rtde's moveJ bound
_UR_JOINT_ACCELERATION_MAX = 40.0  # rad/s^2


# ------------------------------------------------------------------ conversions
def ur_pose_to_matrix(pose) -> np.ndarray:
    """4x4 transform of a UR pose [x, y, z, rx, ry, rz] (rotation vector, Rodrigues)."""
    p = np.asarray(pose, dtype=np.float64).reshape(6)
    w = p[3:]
    th = float(np.linalg.norm(w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-9:
        r = np.eye(3) + k + 0.5 * k @ k
    else:
        r = np.eye(3) + (math.sin(th) / th) * k + ((1.0 - math.cos(th)) / th**2) * (k @ k)
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = r, p[:3]
    return t


def matrix_to_ur_pose(t) -> np.ndarray:
    """UR pose [x, y, z, rx, ry, rz] of a 4x4 transform; the rotation angle is in [0, π].

    Through the unit quaternion (largest-diagonal branch), accurate near 0 and π.
    """
    t = np.asarray(t, dtype=np.float64).reshape(4, 4)
    r = t[:3, :3]
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    cand = [tr, r[0, 0], r[1, 1], r[2, 2]]
    i = int(np.argmax(cand))
    if i == 0:
        s = 2.0 * math.sqrt(max(1.0 + tr, 1e-300))
        qw, qx, qy, qz = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif i == 1:
        s = 2.0 * math.sqrt(max(1.0 + r[0, 0] - r[1, 1] - r[2, 2], 1e-300))
        qw, qx, qy, qz = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif i == 2:
        s = 2.0 * math.sqrt(max(1.0 - r[0, 0] + r[1, 1] - r[2, 2], 1e-300))
        qw, qx, qy, qz = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 - r[0, 0] - r[1, 1] + r[2, 2], 1e-300))
        qw, qx, qy, qz = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
    if qw < 0:
        qw, qx, qy, qz = -qw, -qx, -qy, -qz
    v = np.array([qx, qy, qz])
    vn = float(np.linalg.norm(v))
    rv = (2.0 / qw) * v if vn < 1e-12 else (2.0 * math.atan2(vn, qw) / vn) * v
    return np.concatenate([t[:3, 3], rv])


def movej_duration(q_from, q_to, speed: float, acceleration: float) -> float:
    """Time of UR's moveJ profile [s]: T = D/v + v/a if D >= v²/a, else 2·sqrt(D/a).

    D = max_i |q_to,i - q_from,i| (the leading joint; the others are scaled to arrive
    at the same time), v the joint speed [rad/s], a the joint acceleration [rad/s²].
    """
    d = float(np.max(np.abs(np.asarray(q_to, dtype=np.float64) - np.asarray(q_from, dtype=np.float64))))
    if d <= 0.0:
        return 0.0
    if speed <= 0 or acceleration <= 0:
        return math.inf
    if d >= speed * speed / acceleration:
        return d / speed + speed / acceleration
    return 2.0 * math.sqrt(d / acceleration)


def describe_safety_bits(bits: int) -> str:
    """The set bits of ``safety_status_bits`` in words, e.g. ``'protective stop, stopped due to safety'``."""
    names = [SAFETY_STATUS_BITS[b] for b in sorted(SAFETY_STATUS_BITS) if bits & (1 << b)]
    return ", ".join(names) if names else "none"


# ------------------------------------------------------------------------ probes
def _probe(host: str, timeout: float, frequency: float, advance_timeout: float) -> None:
    from stiffbayes.hardware.rtde import ProtocolError, probe_stream

    try:
        probe_stream(host, 30004, timeout=timeout, frequency=frequency, advance_timeout=advance_timeout)
    except (OSError, ProtocolError) as exc:
        raise HardwareError(f"UR controller {host}: RTDE (port 30004) not streaming: {exc}") from None
    try:
        with socket.create_connection((host, 29999), timeout=timeout) as s:
            s.settimeout(timeout)
            if not s.recv(256):
                raise OSError("closed without a greeting")
    except OSError as exc:
        raise HardwareError(f"UR controller {host}: dashboard server (port 29999) not answering: {exc}") from None


class URRobot:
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

    @property
    def connected(self) -> bool:
        """Both interfaces report a live connection (says nothing about staleness)."""
        c, r = self._rtde_c, self._rtde_r
        return c is not None and r is not None and bool(c.isConnected()) and bool(r.isConnected())

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self):
        return f"URRobot({self.host!r}, connected={self.connected})"

    # ================================================================ internals
    def _check_open(self):
        if self._closed:
            raise HardwareError(f"UR controller {self.host}: this URRobot is closed")

    def _pending_busy(self) -> bool:
        self._pending = [p for p in self._pending if not p[1].is_set()]
        return bool(self._pending)

    def _command(self, what, fn, *, control=None, timeout=None):
        """Run ``fn(control_interface)`` in a worker thread; give up after ``command_timeout``."""
        c = control if control is not None else self._rtde_c
        lock = self._cmd_lock  # one per connection: a stuck command cannot block the next link
        timeout = self.command_timeout if timeout is None else timeout
        box: dict = {}
        done = threading.Event()

        def run():
            try:
                with lock:
                    box["value"] = fn(c)
            except BaseException as exc:  # noqa: BLE001 - reported to the caller
                box["error"] = exc
            finally:
                done.set()

        th = threading.Thread(target=run, daemon=True, name=f"ur-{what}")
        th.start()
        if not done.wait(timeout):
            self._pending.append((th, done, c, what))
            self._needs_reconnect = True
            raise HardwareError(f"UR controller {self.host}: {what} did not complete within {timeout:g} s "
                                "(command_timeout); the controller or its control script is not answering")
        if "error" in box:
            self._needs_reconnect = True
            raise HardwareError(f"UR controller {self.host}: {what} failed: {box['error']}")
        return box["value"]

    def _explain_failure(self, what):
        self._check_link(what)
        self._check_safety(what)
        state = self._rtde_r.getRuntimeState()
        if state != _PLAYING:
            raise HardwareError(f"UR controller {self.host}: {what} refused, the control script is not running "
                                f"(runtime state {_RUNTIME.get(state, state)})")
        raise HardwareError(f"UR controller {self.host}: {what} refused by the controller")

    def _check_link(self, what):
        c, r = self._rtde_c, self._rtde_r
        if c is None or r is None or not r.isConnected() or not c.isConnected():
            self._needs_reconnect = True
            raise HardwareError(f"UR controller {self.host}: connection lost during {what}")

    def _check_safety(self, what):
        r = self._rtde_r
        bits = int(r.getSafetyStatusBits())
        if bits & sum(1 << b for b in _STOP_BITS):
            kind = "emergency stop" if bits & sum(1 << b for b in _ESTOP_BITS) else (
                "protective stop" if bits & (1 << 2) else "safety stop")
            q = np.asarray(r.getActualQ())
            raise HardwareError(f"UR controller {self.host}: {kind} during {what} (safety_status_bits 0x{bits:x}: "
                                f"{describe_safety_bits(bits)}) at q = {np.array2string(q, precision=4)} rad; "
                                "clear it on the teach pendant before continuing")
        mode = int(r.getRobotMode())
        if mode != _RUNNING:
            raise HardwareError(f"UR controller {self.host}: robot mode {_ROBOT_MODES.get(mode, mode)} during {what} "
                                "(not RUNNING): power on and release the brakes")

    def _observe(self, ts: float) -> None:
        if self._ts is None or ts != self._ts[0]:
            self._ts = (ts, time.monotonic())

    def _check_fresh(self, what) -> None:
        """The controller timestamp must advance within ``stale_after``; raises _Stale / HardwareError."""
        r = self._rtde_r
        start = time.monotonic()
        ts = float(r.getTimestamp())
        if self._ts is not None and ts != self._ts[0] and start - self._ts[1] < self.stale_after:
            self._observe(ts)
            return
        self._observe(ts)
        while True:
            if not r.isConnected():
                self._needs_reconnect = True
                raise HardwareError(f"UR controller {self.host}: connection lost during {what}")
            now = float(r.getTimestamp())
            if now != ts:
                self._observe(now)
                return
            if time.monotonic() - self._ts[1] > self.stale_after:
                raise _Stale(f"UR controller {self.host}: stale RTDE stream during {what} (timestamp stuck at "
                             f"{ts:.3f} s for more than {self.stale_after:g} s)")
            time.sleep(min(self.poll_interval, 0.2 / self.frequency + 1e-3))

    def _ensure_stream(self, what):
        """A live receive interface with an advancing timestamp (reconnect once if needed)."""
        self._check_open()
        r = self._rtde_r
        if r is None or not r.isConnected() or (self._needs_reconnect and not self._pending_resolved()):
            self._reconnect(f"{what}: link down")
        try:
            self._check_fresh(what)
        except _Stale as exc:
            self._reconnect(str(exc))
            try:
                self._check_fresh(what)
            except _Stale as exc2:
                self._needs_reconnect = True
                raise HardwareError(str(exc2)) from None

    def _pending_resolved(self) -> bool:
        """True when every timed-out command has since returned and the link is up (no rebuild needed).

        A command still pending gets up to ``command_timeout`` more seconds to return.
        """
        end = time.monotonic() + self.command_timeout
        for p in list(self._pending):
            p[1].wait(max(0.0, end - time.monotonic()))
        if self._pending_busy():
            return False
        if self.connected:
            self._needs_reconnect = False
            return True
        return False

    def _ensure_ready(self, what):
        """Link up, stream fresh, no safety stop, control script running."""
        self._ensure_stream(what)
        c = self._rtde_c
        if c is None or not c.isConnected():
            self._reconnect(f"{what}: control link down")
            self._check_fresh(what)
        self._check_safety(what)
        r = self._rtde_r
        if int(r.getRuntimeState()) != _PLAYING:
            self._command("reuploadScript", lambda c: c.reuploadScript())
            deadline = time.monotonic() + self.command_timeout
            while int(r.getRuntimeState()) != _PLAYING:
                if time.monotonic() > deadline:
                    state = int(r.getRuntimeState())
                    raise HardwareError(f"UR controller {self.host}: ur_rtde's control script does not run "
                                        f"(runtime state {_RUNTIME.get(state, state)}) for {what}")
                self._check_link(what)
                time.sleep(self.poll_interval)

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

    # ------------------------------------------------------------ connections
    def _reconnect(self, reason, first=False):
        self._teardown()
        last = reason
        for i in range(self.reconnect_attempts):
            if not (first and i == 0):
                time.sleep(self.backoff * (2**i))
            try:
                self._connect()
                return
            except _SafetyStop as exc:  # retrying does not help: the operator must act
                raise HardwareError(str(exc)) from None
            except HardwareError as exc:
                last = str(exc)
        raise HardwareError(f"UR controller {self.host}: cannot (re)connect after {self.reconnect_attempts} "
                            f"attempt(s): {last}")

    def _connect(self):
        _probe(self.host, self.connect_timeout, self.frequency, 2.0 * self.stale_after)
        try:
            import rtde_control
            import rtde_receive
        except ImportError as exc:  # pragma: no cover - ur_rtde is a dependency
            raise HardwareError(f"ur_rtde is not installed ({exc})") from None
        try:
            r = rtde_receive.RTDEReceiveInterface(self.host, self.frequency, list(_RECEIVE_VARIABLES))
        except Exception as exc:  # noqa: BLE001 - ur_rtde raises RuntimeError for everything
            raise HardwareError(f"UR controller {self.host}: RTDEReceiveInterface failed: {exc}") from None
        try:
            # RTDEControlInterface's constructor holds the GIL while it waits for its
            # control script to run (5 s) and, when a program is running, for ur_rtde's
            # stopScript (up to 300 s): refuse in a safety stop, and stop a running
            # program through the dashboard (bounded) before calling it.
            self._safety_gate(r)
            if int(r.getRuntimeState()) == _PLAYING:
                self._dashboard_stop(r)
            c = rtde_control.RTDEControlInterface(self.host, self.frequency)
        except _SafetyStop:
            _release([r], self.connect_timeout)
            raise
        except HardwareError:
            _release([r], self.connect_timeout)
            raise
        except Exception as exc:  # noqa: BLE001
            _release([r], self.connect_timeout)
            raise HardwareError(f"UR controller {self.host}: RTDEControlInterface failed: {exc}") from None
        if not (r.isConnected() and c.isConnected()):
            _release([c, r], self.connect_timeout)
            raise HardwareError(f"UR controller {self.host}: connection closed right after connecting")
        self._rtde_r, self._rtde_c = r, c
        self._cmd_lock = threading.Lock()
        self._needs_reconnect = False
        self._ts = None
        self.connect_count += 1

    def _safety_gate(self, r):
        bits = int(r.getSafetyStatusBits())
        mode = int(r.getRobotMode())
        if bits & sum(1 << b for b in _STOP_BITS) or mode != _RUNNING:
            kind = "emergency stop" if bits & sum(1 << b for b in _ESTOP_BITS) else (
                "protective stop" if bits & (1 << 2) else "safety stop" if bits & sum(1 << b for b in _STOP_BITS)
                else f"robot mode {_ROBOT_MODES.get(mode, mode)}")
            raise _SafetyStop(f"UR controller {self.host}: {kind} (safety_status_bits 0x{bits:x}: "
                              f"{describe_safety_bits(bits)}); clear it on the teach pendant before connecting")

    def _dashboard_stop(self, r):
        """Stop the running program with the dashboard's ``stop`` (bounded), and wait for it."""
        try:
            with socket.create_connection((self.host, 29999), timeout=self.connect_timeout) as s:
                f = s.makefile("rwb")
                f.readline()
                f.write(b"stop\n")
                f.flush()
                reply = f.readline().decode(errors="replace").strip()
        except OSError as exc:
            raise HardwareError(f"UR controller {self.host}: dashboard 'stop' failed: {exc}") from None
        deadline = time.monotonic() + self.connect_timeout
        while int(r.getRuntimeState()) == _PLAYING:
            if time.monotonic() > deadline:
                raise HardwareError(f"UR controller {self.host}: the running program does not stop (dashboard: {reply!r})")
            time.sleep(self.poll_interval)

    def _teardown(self):
        c, r = self._rtde_c, self._rtde_r
        self._rtde_c = self._rtde_r = None
        self._needs_reconnect = True
        self._ts = None
        objs = [o for o in (c, r) if o is not None]
        del c, r
        if objs:
            _release(objs, self.connect_timeout)


_LEAK_MAX = 64
_leaked = 0


def _release(objs, timeout):
    """Disconnect ur_rtde interfaces in parallel, bounded by ``timeout``, then let them go.

    ur_rtde's destructors call ``disconnect()`` again, which always sleeps 0.5 s
    while pybind11 holds the GIL (and blocks the whole process if the disconnect
    hangs). So an interface that was disconnected here, or whose disconnect did not
    return in time, is kept alive on purpose (an extra C-level reference, a few
    hundred kB each; at most ``_LEAK_MAX`` disconnected ones, the hung ones always).
    """
    import ctypes

    global _leaked
    threads = []
    for o in objs:
        t = threading.Thread(target=_disconnect_quietly, args=(o,), daemon=True, name="ur-disconnect")
        t.start()
        threads.append((t, o))
    end = time.monotonic() + timeout
    for t, o in threads:
        t.join(max(0.0, end - time.monotonic()))
        if t.is_alive() or _leaked < _LEAK_MAX:
            ctypes.pythonapi.Py_IncRef(ctypes.py_object(o))
            _leaked += 1


def _disconnect_quietly(obj):
    try:
        obj.disconnect()
    except Exception:  # noqa: BLE001
        pass


class _Stale(Exception):
    pass


class _SafetyStop(HardwareError):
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

"""The link to a UR controller through ur_rtde: checked before every call, rebuilt when lost.

:class:`URLink` is the part of :class:`stiffbayes.hardware.ur.URRobot` that keeps the
link; it is a base class without state of its own (``URRobot.__init__`` sets the
settings it reads: ``host``, ``frequency``, ``command_timeout``, ``connect_timeout``,
``reconnect_attempts``, ``backoff``, ``stale_after``, ``poll_interval``, and the link
state). It refuses to act on a link it cannot trust:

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

The controller's status registers are decoded here as well: :data:`SAFETY_STATUS_BITS`
and :func:`describe_safety_bits`, the robot modes and runtime states.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

from stiffbayes.errors import HardwareError

__all__ = ["URLink", "describe_safety_bits", "SAFETY_STATUS_BITS"]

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


class URLink:
    """The link-keeping half of :class:`stiffbayes.hardware.ur.URRobot` (module docstring).

    Reads the settings ``host``, ``frequency``, ``command_timeout``, ``connect_timeout``,
    ``reconnect_attempts``, ``backoff``, ``stale_after``, ``poll_interval`` and keeps the
    link state ``_rtde_c``, ``_rtde_r`` (the ur_rtde interfaces), ``_cmd_lock``,
    ``_pending`` (timed-out commands), ``_needs_reconnect``, ``_ts`` (last timestamp
    seen), ``_closed`` and ``connect_count``, all set by ``URRobot.__init__``.
    """

    @property
    def connected(self) -> bool:
        """Both interfaces report a live connection (says nothing about staleness)."""
        c, r = self._rtde_c, self._rtde_r
        return c is not None and r is not None and bool(c.isConnected()) and bool(r.isConnected())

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


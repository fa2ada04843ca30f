"""The robot under the safety layer on a real rig, and each experiment's view of a sensor.

:class:`GuardedRobot` refuses every motion until the operator confirmed the armed
campaign, and turns the UR backend's failures into :class:`~stiffbayes.hardware.config.LinkLost`
(drop, stale stream, command time-out) and :class:`~stiffbayes.hardware.config.SafetyStopped`
(protective / emergency stop). :class:`ExperimentSensor` checks before and after every
read that the link stayed up and no stop happened since the experiment's pose was
reached (else :class:`~stiffbayes.hardware.config.MeasurementInterrupted`), so a reading
taken across a fault never reaches the store.
"""

from __future__ import annotations

import time

import numpy as np

from stiffbayes.errors import HardwareError
from stiffbayes.hardware.config import LinkLost, MeasurementInterrupted, SafetyStopped, _recoverable
from stiffbayes.hardware.prompts import _interactive_confirm, _not_armed

__all__ = ["GuardedRobot", "ExperimentSensor"]

_STOP_MASK = sum(1 << b for b in (2, 4, 5, 6, 7, 8, 9, 10))
_SAFETY_WORDS = ("protective stop", "emergency stop", "safety stop", "robot mode")


class GuardedRobot:
    """The UR backend seen by the campaign: arming gate, fault classification, fault epoch.

    Sits *under* :class:`stiffbayes.hardware.safe_robot.SafeRobot` (which checks every motion).

    Parameters
    ----------
    backend : :class:`stiffbayes.hardware.ur.URRobot` (or any backend with
        ``connect_count`` and ``status()``)
    armed : bool, False refuses every motion
    confirmed : bool, whether the operator already confirmed the armed run
    confirm : callable(message) -> bool asked on the first motion when not confirmed
        (default: a typed "yes" on a terminal)
    host : for messages

    Failures of the backend are re-raised as :class:`LinkLost` or
    :class:`SafetyStopped` (by the controller's streamed state: safety_status_bits,
    link up), others as they are. :meth:`epoch` changes with every fault and every
    (silent) reconnection of the backend.
    """

    def __init__(self, backend, *, armed: bool, confirmed: bool = False, confirm=None, host: str = "",
                 prompt_timeout_s: float = 600.0):
        self.backend = backend
        self.armed, self.confirmed = bool(armed), bool(confirmed)
        self._confirm = confirm
        self.host = host or getattr(backend, "host", "")
        self.prompt_timeout_s = float(prompt_timeout_s)
        self.n_joints = int(getattr(backend, "n_joints", 6))
        self.n_faults = 0
        self.faults: list[tuple[float, str, str]] = []  # (time, kind, message)
        self._closed = False

    # ------------------------------------------------------------ faults
    def epoch(self) -> tuple:
        """(faults seen, connections made): any change means the link was interrupted."""
        return self.n_faults, int(getattr(self.backend, "connect_count", 0))

    def _status(self) -> dict:
        try:
            return dict(self.backend.status())
        except Exception:  # noqa: BLE001 - a dead link: nothing streamed
            return {"connected": False}

    def _translate(self, err: HardwareError, what: str) -> HardwareError:
        if _recoverable(err):
            return err
        msg = str(err)
        st = self._status()
        bits = int(st.get("safety_status_bits", 0) or 0)
        if bits & _STOP_MASK or any(w in msg for w in _SAFETY_WORDS):
            new = SafetyStopped(msg)
        elif (not st.get("connected", False) or "connection lost" in msg or "stale" in msg or "not streaming" in msg
              or "did not complete within" in msg or "(re)connect" in msg):
            new = LinkLost(msg)
        else:
            return err
        self.n_faults += 1
        self.faults.append((time.time(), type(new).__name__, msg))
        return new

    def _call(self, what: str, fn):
        try:
            return fn()
        except HardwareError as err:
            raise self._translate(err, what) from None

    def check_live(self, what: str) -> None:
        """A fresh stream on a live link and no safety stop, now (LinkLost / SafetyStopped)."""
        self._call(what, self.backend.actual_q)
        bits = int(self._status().get("safety_status_bits", 0) or 0)
        if bits & _STOP_MASK:
            from stiffbayes.hardware.ur_link import describe_safety_bits

            err = SafetyStopped(f"UR controller {self.host}: {describe_safety_bits(bits)} during {what} "
                                f"(safety_status_bits 0x{bits:x}); clear it on the teach pendant")
            self.n_faults += 1
            self.faults.append((time.time(), "SafetyStopped", str(err)))
            raise err

    # ------------------------------------------------------------ interface
    def move_joints(self, q, speed: float | None = None, acceleration: float | None = None) -> None:
        """moveJ to ``q`` through the backend, only when armed and confirmed."""
        if not self.armed:
            raise _not_armed(f"robot at {self.host} not armed: pass --armed (and confirm) to move a real robot")
        if not self.confirmed:
            msg = (f"ARMED: the UR robot at {self.host} is about to move to q = "
                   f"{np.array2string(np.asarray(q, dtype=float), precision=4)} rad. Keep clear of the workspace.")
            ok = self._confirm(msg) if self._confirm is not None else _interactive_confirm(msg, self.prompt_timeout_s)
            if not ok:
                raise _not_armed(f"the operator did not confirm the armed run of the robot at {self.host}; nothing moved")
            self.confirmed = True
        return self._call("moveJ", lambda: self.backend.move_joints(q, speed=speed, acceleration=acceleration))

    def actual_q(self) -> np.ndarray:
        return self._call("actual_q", self.backend.actual_q)

    def tcp_pose(self) -> np.ndarray:
        return self._call("tcp_pose", self.backend.tcp_pose)

    def tcp_wrench(self) -> np.ndarray:
        return self._call("tcp_wrench", self.backend.tcp_wrench)

    def is_steady(self) -> bool:
        return self._call("isSteady", self.backend.is_steady)

    def apply_load(self, load) -> None:
        return self._call("setPayload", lambda: self.backend.apply_load(load))

    def remove_load(self) -> None:
        return self._call("setPayload", self.backend.remove_load)

    def stop(self) -> None:
        return self._call("stopJ", self.backend.stop)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.backend.close()

    def __getattr__(self, name):
        if name == "backend":
            raise AttributeError(name)
        return getattr(self.backend, name)


class ExperimentSensor:
    """One experiment's view of a serial sensor: every read checks that no fault happened
    since the experiment's pose was reached (else MeasurementInterrupted)."""

    def __init__(self, serial, guard: GuardedRobot, name: str, experiment: int):
        self.serial, self.guard, self.name, self.experiment = serial, guard, name, int(experiment)
        self.epoch = guard.epoch()
        self.n_components = int(getattr(serial, "n_components", 1))
        self.n_reads = 0

    def _interrupted(self, what: str, cause: BaseException | None = None) -> MeasurementInterrupted:
        why = f" ({cause})" if cause is not None else ""
        return MeasurementInterrupted(
            f"experiment {self.experiment}: the robot link was interrupted {what} of sensor {self.name!r}{why}; "
            "the readings of this experiment are discarded and it is redone")

    def read(self) -> np.ndarray:
        which = "before the unloaded reading" if self.n_reads == 0 else "between the readings"
        try:
            self.guard.check_live(f"sensor read of experiment {self.experiment}")
        except LinkLost as err:
            raise self._interrupted(which, err) from None
        if self.guard.epoch() != self.epoch:
            raise self._interrupted(which)
        x = np.asarray(self.serial.read(), dtype=np.float64)
        try:
            self.guard.check_live(f"sensor read of experiment {self.experiment}")
        except LinkLost as err:
            raise self._interrupted("during a reading", err) from None
        if self.guard.epoch() != self.epoch:
            raise self._interrupted("during a reading")
        self.n_reads += 1
        return x


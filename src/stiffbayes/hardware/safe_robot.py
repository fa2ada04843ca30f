"""The robot behind the safety layer: :class:`SafeRobot` checks every motion before it is sent.

It wraps a robot backend (docs/internals.md): a moveJ is forwarded only after
:func:`stiffbayes.hardware.safety.check_motion` has accepted it against the
:class:`~stiffbayes.hardware.envelope.Envelope`, a load only within the payload
rating, and a real robot moves only when the campaign was armed. ``stop()`` is never
refused.
"""

from __future__ import annotations

import inspect
import math
from typing import Callable

import numpy as np

from stiffbayes.errors import SafetyError
from stiffbayes.hardware.envelope import Envelope
from stiffbayes.hardware.safety import _refuse, check_motion
from stiffbayes.kinematics.robot import Robot

__all__ = ["SafeRobot"]


class SafeRobot:
    """A robot backend behind the safety layer: every motion passes :func:`check_motion`.

    Parameters
    ----------
    backend : robot backend (``move_joints``, ``actual_q``, ... docs/internals.md)
    robot : Robot, the model used for the checks (its tool = the mounted tool)
    envelope : Envelope
    armed : bool, whether the operator armed the campaign (``--armed``)
    is_real : bool, True for hardware: then nothing moves unless ``armed``
    on_refusal : callable(reason: str), called with the one-line message of every
        refusal before SafetyError is raised (the campaign logs it in the store)
    speed, acc : default moveJ speed [rad/s] and acceleration [rad/s^2]; default the
        envelope's caps
    tool_payload_kg : mass of the mounted tool (cantilever) counted in every motion

    Notes
    -----
    ``move_joints(q, speed=None, acc=None)`` reads ``backend.actual_q()``, checks,
    and only then calls ``backend.move_joints(q, speed=..., acceleration=...)`` (or
    ``acc=...``, whichever the backend's signature names; ``backend.move_joints(q)``
    when it takes neither, in which case its own speed must be within the caps).
    ``apply_load(load)`` checks the load's ``payload_kg`` against the rating first.
    ``stop()`` is always forwarded. Other attributes are the backend's.
    """

    def __init__(
        self,
        backend,
        robot: Robot,
        envelope: Envelope,
        *,
        armed: bool,
        is_real: bool,
        on_refusal: Callable[[str], None] | None = None,
        speed: float | None = None,
        acc: float | None = None,
        tool_payload_kg: float = 0.0,
    ):
        self.backend = backend
        self.robot = robot
        self.envelope = envelope
        self.armed = bool(armed)
        self.is_real = bool(is_real)
        self.on_refusal = on_refusal
        self.speed = float(envelope.speed_cap if speed is None else speed)
        self.acc = float(envelope.acc_cap if acc is None else acc)
        self.tool_payload_kg = float(tool_payload_kg)
        self.load_payload_kg = 0.0
        self.refusals: list[tuple[str, str]] = []
        try:
            params = inspect.signature(backend.move_joints).parameters
        except (TypeError, ValueError):
            params = {}
        var_kw = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
        if "speed" in params and "acc" in params and "acceleration" not in params:
            self._speed_kw = ("speed", "acc")
        elif var_kw or ("speed" in params and "acceleration" in params):
            self._speed_kw = ("speed", "acceleration")
        else:
            self._speed_kw = None  # the backend moves at its own speed: it must respect the caps

    @property
    def payload_kg(self) -> float:
        """Mass currently carried: mounted tool plus the hung load [kg]."""
        return self.tool_payload_kg + self.load_payload_kg

    def _refused(self, err: SafetyError):
        self.refusals.append((getattr(err, "check", "safety"), str(err)))
        if self.on_refusal is not None:
            self.on_refusal(str(err))
        raise err

    def check(self, q, speed: float | None = None, acc: float | None = None) -> None:
        """Run every check of a move to ``q`` without moving (raises SafetyError)."""
        if self.is_real and not self.armed:
            self._refused(_refuse("not_armed", "robot not armed: pass --armed to move a real robot"))
        speed = self.speed if speed is None else speed
        acc = self.acc if acc is None else acc
        try:
            check_motion(self.robot, self.envelope, self.backend.actual_q(), q, speed, acc, self.payload_kg)
        except SafetyError as err:
            self._refused(err)

    def move_joints(self, q, speed: float | None = None, acc: float | None = None):
        """Check the moveJ to ``q`` and, if accepted, send it to the backend."""
        speed = self.speed if speed is None else speed
        acc = self.acc if acc is None else acc
        self.check(q, speed, acc)
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        if self._speed_kw is not None:
            return self.backend.move_joints(q, **{self._speed_kw[0]: float(speed), self._speed_kw[1]: float(acc)})
        return self.backend.move_joints(q)

    def apply_load(self, load):
        """Refuse a load over the payload rating, else forward it to the backend."""
        kg = float(getattr(load, "payload_kg", 0.0))
        total = self.tool_payload_kg + kg
        if not math.isfinite(total) or total > self.robot.payload_max:
            self._refused(
                _refuse(
                    "payload",
                    f"load {getattr(load, 'label', '')!r} brings the payload to {total:.4g} kg, over the robot's "
                    f"rating {self.robot.payload_max:.4g} kg",
                )
            )
        out = self.backend.apply_load(load)
        self.load_payload_kg = kg
        return out

    def remove_load(self):
        """Forward to the backend; the hung load no longer counts as payload."""
        out = self.backend.remove_load()
        self.load_payload_kg = 0.0
        return out

    def stop(self):
        """Always forwarded (stopping is never refused)."""
        return self.backend.stop()

    def __getattr__(self, name):
        if name == "backend":  # during construction / unpickling
            raise AttributeError(name)
        return getattr(self.backend, name)

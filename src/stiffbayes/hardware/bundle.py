"""What a campaign drives: the robot, the sensors and the load handler, as one bundle.

:class:`Backends` is handed to the campaign loop by whoever built it (the simulator,
:func:`stiffbayes.campaign.hardware_session.build_backends` for a real rig); the load
handlers apply and remove each load (automatically, or by asking the operator).
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Callable

import numpy as np

from stiffbayes.errors import HardwareError

__all__ = ["Backends", "AutomaticLoadHandler", "OperatorLoadHandler"]


# ================================================================ load handling
class AutomaticLoadHandler:
    """Applies and removes loads through the robot backend (simulation, automatic rigs)."""

    def apply(self, robot, load, name: str) -> None:
        robot.apply_load(load)

    def remove(self, robot, load, name: str) -> None:
        robot.remove_load()


class OperatorLoadHandler:
    """Asks the operator to hang / remove each load (a real rig).

    Parameters
    ----------
    prompt : callable(message) -> str, waits for the operator (default ``input``)
    out : callable(str), shows instructions (default print to stderr)

    The backend's ``apply_load``/``remove_load`` are still called (after the
    operator confirms) so that it can set the payload; the safety layer checks the
    payload rating first. An answer starting with "a" or "q" aborts the campaign.
    """

    def __init__(self, prompt: Callable[[str], str] | None = None, out: Callable[[str], None] | None = None):
        self.prompt = prompt or input
        self.out = out or (lambda s: print(s, file=sys.stderr))

    def _ask(self, msg: str) -> None:
        try:
            ans = self.prompt(msg)
        except EOFError:
            raise HardwareError("operator prompt: no answer (end of input); campaign stopped") from None
        if str(ans).strip().lower()[:1] in ("a", "q"):
            raise HardwareError("operator aborted the campaign at a load prompt")

    def apply(self, robot, load, name: str) -> None:
        self._ask(f"Hang load {name!r} ({getattr(load, 'label', '') or ''}), step away, then press Enter (a = abort): ")
        robot.apply_load(load)

    def remove(self, robot, load, name: str) -> None:
        self._ask(f"Remove load {name!r}, step away, then press Enter (a = abort): ")
        robot.remove_load()


# =================================================================== backends
@dataclasses.dataclass
class Backends:
    """The hardware (or simulated) side of a campaign.

    Attributes
    ----------
    robot : robot backend (docs/internals.md: move_joints, actual_q, is_steady, ...)
    sensors : callable(experiment index) -> dict name -> sensor backend with ``read()``
    load_handler : AutomaticLoadHandler, OperatorLoadHandler or anything with
        ``apply(robot, load, name)`` / ``remove(robot, load, name)``
    is_real : True for hardware (then nothing moves unless the campaign is armed)
    truth : (n,) true stiffness for a simulation (the ``oracle`` strategy), else None
    close : callable releasing everything
    force_meter : None (loads are taken at their nominal wrench), or an object that
        measures the applied load: ``zero()`` (called with the arm settled, unloaded,
        just before the load goes on) and ``read() -> (wrench (6,), sd (6,))`` ([f; m] at
        the TCP, base frame, N and N m, and the standard deviation of each component;
        called after the load is on and the arm settled). The loop stores both in the
        experiment's ``measured_wrench`` / ``wrench_sd`` (store schema 3).
    """

    robot: object
    sensors: Callable[[int], dict]
    load_handler: object
    is_real: bool
    truth: np.ndarray | None = None
    close: Callable[[], None] = lambda: None
    force_meter: object | None = None

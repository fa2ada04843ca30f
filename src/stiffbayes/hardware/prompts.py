"""The operator of a real rig: timed prompts, load handlers, the arming confirmation.

A campaign on hardware (:mod:`stiffbayes.campaign.hardware_session`) talks to a person for three
things: to hang or remove a load (:class:`PromptLoadHandler`, :func:`load_prompt`), to
confirm before a real robot is armed (:func:`confirm_armed`), and to clear a stop
during a pause. Every prompt has a time-out (:func:`timed_prompt`): an unanswered
prompt stops the campaign instead of leaving an armed robot waiting.
:class:`ForceRigLoadHandler` drives a declared automatic force rig instead.
:mod:`stiffbayes.campaign.hardware_session` re-exports these names.
"""

from __future__ import annotations

import select
import sys
import threading
from typing import TYPE_CHECKING, Callable

import numpy as np

from stiffbayes.errors import ConfigurationError, HardwareError, SafetyError

if TYPE_CHECKING:
    from stiffbayes.hardware.config import HardwareConfig

__all__ = ["timed_prompt", "load_prompt", "PromptLoadHandler", "ForceRigLoadHandler", "confirm_armed"]


# ==================================================================== prompts
def timed_prompt(message: str, timeout_s: float, prompt: Callable[[str], str] | None = None) -> str:
    """Ask the operator and wait at most ``timeout_s`` seconds for the answer.

    ``prompt`` (a callable(message) -> str, e.g. a test's scripted operator) runs in a
    worker thread; without it the message goes to stderr and a line is read from
    stdin (``select``, so the wait is bounded). No answer in time, or end of input,
    raises :class:`~stiffbayes.errors.HardwareError`; an exception of the prompt
    (KeyboardInterrupt included) is re-raised.
    """
    short = " ".join(message.split())[:80]
    if prompt is None:
        sys.stderr.write(message)
        sys.stderr.flush()
        stdin = sys.stdin
        if stdin is None or stdin.closed:
            raise HardwareError(f"operator prompt: no input to read the answer from ({short!r}); campaign stopped")
        try:
            ready, _, _ = select.select([stdin], [], [], timeout_s)
        except (OSError, ValueError):  # not a selectable stream (e.g. pytest's capture)
            raise HardwareError(f"operator prompt: standard input cannot be read ({short!r}); campaign stopped") from None
        if not ready:
            raise HardwareError(f"operator prompt: no answer within {timeout_s:g} s ({short!r}); campaign stopped")
        line = stdin.readline()
        if not line:
            raise HardwareError(f"operator prompt: no answer (end of input) ({short!r}); campaign stopped")
        return line
    box: dict = {}
    done = threading.Event()

    def run():
        try:
            box["value"] = prompt(message)
        except BaseException as exc:  # noqa: BLE001 - re-raised below
            box["error"] = exc
        finally:
            done.set()

    threading.Thread(target=run, daemon=True, name="operator-prompt").start()
    if not done.wait(timeout_s):
        raise HardwareError(f"operator prompt: no answer within {timeout_s:g} s ({short!r}); campaign stopped")
    if "error" in box:
        if isinstance(box["error"], EOFError):
            raise HardwareError(f"operator prompt: no answer (end of input) ({short!r}); campaign stopped") from None
        raise box["error"]
    return "" if box.get("value") is None else str(box["value"])


def _aborts(answer: str) -> bool:
    return str(answer).strip().lower()[:1] in ("a", "q", "n")


def _where_on_tool(offset) -> str:
    v = np.asarray(offset, dtype=np.float64).reshape(3)
    nz = np.flatnonzero(np.abs(v) > 1e-12)
    if nz.size == 0:
        return "at the flange (TCP)"
    if nz.size == 1:
        i = int(nz[0])
        return f"{abs(v[i]):.4g} m along tool {'+' if v[i] > 0 else '-'}{'xyz'[i]} (the cantilever end)"
    return f"at [{', '.join(f'{x:.4g}' for x in v)}] m in the tool frame"


def load_prompt(load, name: str, action: str) -> str:
    """The operator's instruction for ``action`` "hang" / "remove" of a load (one line).

    E.g. ``Hang the 1.904 kg mass 0.5 m along tool +x (the cantilever end) — load
    'mass_1904g' — step away, then press Enter (a = abort): ``
    """
    from stiffbayes.mechanics.loads import HangingMass

    label = getattr(load, "label", "") or ""
    tag = f"load {name!r}" + (f", {label}" if label else "")
    if isinstance(load, HangingMass):
        what = f"the {float(load.mass):.4g} kg mass {_where_on_tool(load.offset_tool)}"
        verb = "Hang" if action == "hang" else "Remove"
    else:
        d = ", ".join(f"{x:.3g}" for x in np.asarray(load.direction_base).reshape(3))
        what = f"the {float(load.force):.4g} N pull along base [{d}] at {_where_on_tool(load.offset_tool)}"
        verb = "Apply" if action == "hang" else "Release"
    return f"{verb} {what} ({tag}); step away, then press Enter (a = abort): "


class PromptLoadHandler:
    """Loads hung by the operator: a prompt (with a time-out) before each apply / remove.

    Parameters
    ----------
    prompt : callable(message) -> str, the operator (default: stdin, :func:`timed_prompt`)
    timeout_s : seconds the operator has to answer; no answer stops the campaign
    out : callable(str) for notes (default stderr)

    After the operator confirms, the robot's ``apply_load`` / ``remove_load`` run (the
    safety layer checks the payload rating, the UR backend sets the payload). An
    answer starting with "a", "q" or "n" aborts (HardwareError).
    """

    def __init__(self, prompt=None, timeout_s: float = 600.0, out=None):
        self.prompt, self.timeout_s = prompt, float(timeout_s)
        self.out = out or (lambda s: print(s, file=sys.stderr))

    def _ask(self, msg: str) -> None:
        if _aborts(timed_prompt(msg, self.timeout_s, self.prompt)):
            raise HardwareError(f"operator aborted the campaign at the prompt {' '.join(msg.split())[:60]!r}")

    def apply(self, robot, load, name: str) -> None:
        self._ask(load_prompt(load, name, "hang"))
        try:
            robot.apply_load(load)
        except HardwareError as err:  # the campaign stops with the mass hung: have it taken off first
            try:
                self._ask(f"The campaign is pausing ({' '.join(str(err).split())[:100]}): "
                          + load_prompt(load, name, "remove"))
            except HardwareError:
                pass
            raise

    def remove(self, robot, load, name: str) -> None:
        try:
            self._ask(load_prompt(load, name, "remove"))
        except HardwareError as err:
            raise HardwareError(f"{err} (the load {name!r} may still be on the robot: take it off before resuming)") from None
        robot.remove_load()


class ForceRigLoadHandler:
    """Loads applied by a declared automatic force rig (``[hardware.force_rig]``).

    ``driver.apply(load)`` / ``driver.remove()`` act on the rig; the robot's
    ``apply_load`` / ``remove_load`` keep the payload bookkeeping (safety layer,
    UR setPayload).
    """

    def __init__(self, driver):
        for m in ("apply", "remove"):
            if not callable(getattr(driver, m, None)):
                raise ConfigurationError(f"[hardware.force_rig]: the driver {type(driver).__name__} has no {m}() method")
        self.driver = driver

    def apply(self, robot, load, name: str) -> None:
        robot.apply_load(load)
        try:
            self.driver.apply(load)
        except BaseException:
            try:
                self.driver.remove()
            except Exception:  # noqa: BLE001 - the original error is the one to report
                pass
            raise

    def remove(self, robot, load, name: str) -> None:
        self.driver.remove()
        robot.remove_load()


def _interactive_confirm(message: str, timeout_s: float = 600.0) -> bool:
    if sys.stdin is None or not sys.stdin.isatty():
        sys.stderr.write(message + "\nno terminal to confirm on: not armed\n")
        return False
    ans = timed_prompt(message + "\nType 'yes' to arm: ", timeout_s)
    return ans.strip().lower() == "yes"


def _not_armed(message: str) -> SafetyError:
    err = SafetyError(f"safety (not_armed): {message}")
    err.check = "not_armed"
    return err


def confirm_armed(rig, hw: HardwareConfig, confirm: Callable[[str], bool] | None = None) -> None:
    """Ask the operator to confirm that the real robot may move; SafetyError (not_armed) if not.

    ``confirm(message) -> bool`` (tests); default: a typed "yes" on a terminal.
    """
    env = rig.envelope
    msg = (f"ARMED: the UR robot at {hw.host} (rig {rig.name!r}) will move: moveJ at <= {env.speed_cap:g} rad/s, "
           f"{env.acc_cap:g} rad/s^2, TCP inside [{', '.join(f'{x:g}' for x in env.box_lo)}]..[{', '.join(f'{x:g}' for x in env.box_hi)}] m, "
           f"every point above z = {env.table_z + env.clearance:g} m. Keep clear of the workspace and keep a hand on the "
           "emergency stop.")
    if hw.sensors:  # the devices it opens (a store's, on resume)
        def where(t):  # a serial port, or a network instrument's address, and its driver when not the serial one
            at = t.get("port") or t.get("server") or t.get("host") or "?"
            return f"{at} (driver {t['driver']!r})" if "driver" in t else str(at)

        msg += " Sensors: " + ", ".join(f"{nm} on {where(t)}" for nm, t in hw.sensors.items()) + "."
    if hw.force_rig is not None:  # what arming will also start, with the keys it is given (a store's, on resume)
        kw = ", ".join(f"{k}={v!r}" for k, v in hw.force_rig.items() if k != "driver")
        msg += f" Loads are applied by the force rig driver {hw.force_rig['driver']!r} ({kw or 'no keys'})."
    ok = confirm(msg) if confirm is not None else _interactive_confirm(msg, hw.prompt_timeout_s)
    if not ok:
        raise _not_armed(f"the operator did not confirm the armed run of the robot at {hw.host}; nothing moved")

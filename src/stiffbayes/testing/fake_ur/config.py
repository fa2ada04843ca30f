"""The fake controller's settings, protocol constants and JSON-lines log."""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["FakeURConfig", "RTDE_PORT", "DASHBOARD_PORT", "SCRIPT_PORT", "CONTROL_PORT", "HOME_Q"]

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


@dataclass
class FakeURConfig:
    """Settings of one fake controller (picklable; sent to the controller process).

    Every field is also an option of ``python -m stiffbayes.testing.fake_ur`` (same
    default; ``--help``).

    Attributes
    ----------
    host : loopback address to listen on (``127.x.y.z``).
    log_path : JSON-lines log of everything received (appended).
    version : (major, minor, bugfix, build) reported to clients (PolyScope 5.15).
    control_hz : control cycle [Hz]; None: 500 (e-Series, version >= 5) / 125 (CB3).
    initial_q : (6,) joint angles at start [rad].
    plant, plant_kwargs : the plant spec (``"module:callable"`` or a picklable callable)
        and its keyword arguments; None: :class:`~stiffbayes.testing.fake_ur.plants.FkPlant`.
    plant_hz : at most this many plant updates a second while the arm moves [Hz] (the
        plant runs in its own process; the stream never waits for it).
    rtde_port, dashboard_port, script_port, control_port : TCP ports.
    serial_number, robot_model : what the dashboard server reports.
    steady_delay : seconds at rest (and the plant settled) before ``isSteady`` is true.
    time_scale : motions run this many times faster than real time (tests).
    min_scaled_motion_s : ... but a sped-up motion lasts at least this long [s].
    finish_delay_s : an ended async moveJ reports "finished" this much later [s].
    ft_noise : (σ_force [N], σ_moment [N m]) of the white Gaussian noise added to each
        streamed ``actual_TCP_force`` package (a UR5e's wrist F/T: precision 3.5 N,
        0.2 N m); default (0, 0): the plant's wrench exactly. ``state()`` reports it
        without noise.
    ft_seed : seed of that noise.
    """

    host: str = "127.0.0.2"
    log_path: str = "fake_ur.jsonl"
    version: tuple = (5, 15, 0, 120394)
    control_hz: float | None = None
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
    steady_delay: float = 0.1
    time_scale: float = 1.0
    min_scaled_motion_s: float = 0.02
    finish_delay_s: float = 0.0
    ft_noise: tuple = (0.0, 0.0)
    ft_seed: int = 0

    @property
    def max_frequency(self) -> float:
        return 500.0 if self.version[0] >= 5 else 125.0

    @property
    def rate(self) -> float:
        return float(self.control_hz or self.max_frequency)


def now_wall() -> float:
    return round(time.time(), 6)


def json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, bytes):
        return o.decode(errors="replace")
    return repr(o)


class Log:
    """The JSON-lines log: one object per line (``t`` wall time, ``kind``, fields), flushed per line."""

    def __init__(self, path):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._f = open(path, "a", buffering=1, encoding="utf-8")
        self._lock = threading.Lock()

    def write(self, kind, **fields):
        rec = {"t": now_wall(), "kind": kind, **fields}
        line = json.dumps(rec, default=json_default)
        with self._lock:
            if not self._f.closed:
                self._f.write(line + "\n")
                self._f.flush()

    def close(self):
        with self._lock:
            self._f.close()

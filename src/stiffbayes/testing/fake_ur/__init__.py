"""A fake Universal Robots controller that the real ur_rtde client accepts.

It runs in its own process (ur_rtde's constructors hold the GIL while they wait on
the network, so a server in the same process would dead-lock) and serves, on one
loopback address (``127.0.0.x``, one address per fake: ur_rtde's ports are fixed),
RTDE on 30004, the dashboard server on 29999, the script port 30003 (where
ur_rtde's control script is emulated command by command) and a JSON-lines control
port (default 30098) for tests: state queries, ``reset``, plant calls and injected
faults (connection drop, protective / emergency stop, stale stream "freeze" (same
package repeated) or "silence" (no packages, connections refused), hung control
script), optionally armed to fire a given time after the next motion starts
(:meth:`FakeURController.arm`).

The package:

- :mod:`~stiffbayes.testing.fake_ur.plants`: what the arm does: UR's moveJ / stopJ
  profiles and the *plant* (TCP pose and force of a joint configuration), which
  runs in a process of its own;
- :mod:`~stiffbayes.testing.fake_ur.script` and
  :mod:`~stiffbayes.testing.fake_ur.controller`: the controller (ur_rtde's control
  script, motions, programs, safety, registers, the streamed package);
- :mod:`~stiffbayes.testing.fake_ur.server` and
  :mod:`~stiffbayes.testing.fake_ur.process`: the sockets and the controller process;
- :mod:`~stiffbayes.testing.fake_ur.client`: :class:`FakeURController` (start it,
  drive it), :func:`control_request`, :class:`PlantForceRig`;
- ``python -m stiffbayes.testing.fake_ur``: the command line (every
  :class:`FakeURConfig` field is an option, same default; ``--help``).

Timing. The controller advances at the control rate (``control_hz``; 500 Hz for
e-Series versions, 125 Hz for CB3) and streams, at the rate each client asks for,
the latest cycle's package timestamped by the controller clock (time since start,
quantised to the control period). The plant answers from its own process, at most
``plant_hz`` times a second while the arm moves: however slow it is (the simulated
elastostatic solve, a JIT compilation), the stream, the dashboard and the script
port keep their rate; the streamed pose is the latest one the plant has answered
(during a motion it lags the joints by the plant's latency). The arm counts as
arrived (a synchronous moveJ done, an async one "finished", ``isSteady``) once the
plant has answered for the final joint angles. A late control cycle jumps to the
current one (the missed cycles are skipped and counted: ``late_cycles`` in
:meth:`FakeURController.state` and in the log's ``stop`` record).

Motions: moveJ on UR's trapezoid (:mod:`~stiffbayes.testing.fake_ur.plants`).
``time_scale = s`` (default 1) plays every motion s times faster than real time,
for tests: the profile of moveJ(v, a) is run with v·s and a·s² (same path, duration
T/s; the streamed joint speeds are s times the real ones), except that a sped-up
motion still lasts ``min_scaled_motion_s`` (0.02 s, a few control cycles) when its
real duration allows; the command log keeps the commanded v and a.
``finish_delay_s`` (default 0) delays the async-progress word's "finished" after an
async move ends (the arm is at rest meanwhile): on a loaded test machine a client's
two RTDE streams can lag each other by more than a sped-up motion lasts.

Plants: by default :class:`FkPlant` (the rigid ``stiffbayes.load_robot("ur5")``,
pose = ``stiffbayes.fk`` in the base frame, a constant wrench, zero by default). Any
object with ``move_joints(q)``, ``tcp_pose() -> (4,4)`` and optionally
``tcp_wrench() -> (6,)`` (force, torque at the TCP, base frame) can be plugged in
through a picklable spec (a ``"module:callable"`` string or a picklable callable,
called in the plant process with ``plant_kwargs``), e.g. :class:`SimPlant` around
``stiffbayes.hardware.sim.SimulatedRobot`` (``plant="stiffbayes.testing.fake_ur:SimPlant"``).
Poses are streamed in UR's format [x, y, z, rx, ry, rz] (rotation vector).
:class:`PlantForceRig` is a declared automatic force rig for
:mod:`stiffbayes.campaign.hardware_session` tests: it hangs loads on such a plant
through the control port (:func:`control_request`); :meth:`FakeURController.tcp_pose`
returns the streamed TCP pose as a 4x4 transform (e.g. for a simulated wire
potentiometer, :class:`stiffbayes.testing.fake_serial.PoseWire`).

The log: every message received is appended to a JSON-lines log (one object per
line, flushed per line): ``kind`` is ``start`` / ``plant`` / ``connect`` /
``disconnect`` (for an RTDE output stream with ``packages`` sent and
``max_send_gap_s``, the longest wall-clock wait between two of them) / ``rtde``
(setup, start, pause, ...) / ``rtde_input`` (every input data package, decoded) /
``command`` (each command the emulated control script executes, with its decoded
arguments, e.g. ``{"name": "moveJ", "q": [...], "speed": v, "acceleration": a,
"async": 1}``) / ``dashboard`` / ``script`` / ``motion`` / ``fault`` / ``safety`` /
``plant_error`` / ``stop`` (with ``late_cycles``, ``max_late_cycles``).

Deviations from a real controller, on purpose: no primary/secondary client
streams on 30001-30003; the robot model is the plant's (no dynamics, no
following error: actual_q = target_q); a protective stop halts at once; killing a
motion by a new moveJ restarts the profile from rest.
"""

from __future__ import annotations

from stiffbayes.testing.fake_ur.client import (
    FakeURController,
    PlantForceRig,
    control_request,
)
from stiffbayes.testing.fake_ur.config import (
    CONTROL_PORT,
    DASHBOARD_PORT,
    HOME_Q,
    RTDE_PORT,
    SCRIPT_PORT,
    FakeURConfig,
)
from stiffbayes.testing.fake_ur.plants import FkPlant, SimPlant, make_plant
from stiffbayes.testing.fake_ur.process import serve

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


def main(argv=None) -> None:
    """The command line (``python -m stiffbayes.testing.fake_ur``); see its ``--help``."""
    from stiffbayes.testing.fake_ur.__main__ import main as _main

    _main(argv)

"""``python -m stiffbayes.testing.fake_ur``: run a fake UR controller until SIGINT / SIGTERM.

Every option is a field of :class:`~stiffbayes.testing.fake_ur.FakeURConfig` (the
Python API, :class:`~stiffbayes.testing.fake_ur.FakeURController`), with the same
default. ``--child`` is the entry the Python API starts its process with.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

from stiffbayes.testing.fake_ur.config import FakeURConfig
from stiffbayes.testing.fake_ur.process import child_main, serve

__all__ = ["main", "parser", "config_from_args"]

_D = FakeURConfig()


def _floats(text: str) -> tuple:
    try:
        return tuple(float(x) for x in text.replace(",", " ").split())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas, got {text!r}") from None


def _positive(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        x = math.nan
    if not x > 0 or math.isinf(x):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return x


def _nonnegative(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        x = math.nan
    if not x >= 0 or math.isinf(x):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return x


def _json_object(text: str) -> dict:
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON ({exc.msg}): {text!r}") from None
    if not isinstance(obj, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r}")
    return obj


def _version(text: str) -> tuple:
    try:
        v = tuple(int(x) for x in text.split("."))
    except ValueError:
        v = ()
    if len(v) != 4:
        raise argparse.ArgumentTypeError(f"expected major.minor.bugfix.build, got {text!r}")
    return v


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m stiffbayes.testing.fake_ur",
        description="A fake Universal Robots controller (RTDE, dashboard server, script port, a JSON-lines "
                    "control port) on one loopback address, for tests: the real ur_rtde client accepts it. "
                    "Runs until SIGINT / SIGTERM. Every option is a field of FakeURConfig, with the same default.")
    a = p.add_argument
    a("--host", default=_D.host, help="loopback address to listen on, 127.x.y.z, one per fake (default %(default)s)")
    a("--log", dest="log_path", default=_D.log_path, metavar="PATH",
      help="JSON-lines log of everything received, appended (default %(default)s)")
    a("--plant", default=_D.plant, metavar="MODULE:CALLABLE",
      help="builds the plant, e.g. stiffbayes.testing.fake_ur:SimPlant (the simulated elastostatic arm); "
           "default FkPlant, the rigid UR5")
    a("--plant-kwargs", type=_json_object, default=_D.plant_kwargs, metavar="JSON",
      help="the plant's keyword arguments, a JSON object, e.g. '{\"k_true\": [...], \"seed\": 0}' (default {})")
    a("--plant-hz", type=_positive, default=_D.plant_hz, metavar="HZ",
      help="at most this many plant updates a second while the arm moves; the plant runs in its own "
           "process, the stream never waits for it (default %(default)g)")
    a("--version", type=_version, default=_D.version, metavar="MAJOR.MINOR.BUGFIX.BUILD",
      help="controller version reported; 5.x: e-Series, 3.x: CB3 (default " + ".".join(map(str, _D.version)) + ")")
    a("--control-hz", type=_positive, default=_D.control_hz, metavar="HZ",
      help="control cycle (default 500 for e-Series versions, 125 for CB3)")
    a("--initial-q", type=_floats, default=_D.initial_q, metavar="Q1,...,Q6",
      help="joint angles at start [rad] (default UR's home 0,-pi/2,pi/2,-pi/2,-pi/2,0)")
    a("--rtde-port", type=int, default=_D.rtde_port, metavar="PORT", help="(default %(default)s)")
    a("--dashboard-port", type=int, default=_D.dashboard_port, metavar="PORT", help="(default %(default)s)")
    a("--script-port", type=int, default=_D.script_port, metavar="PORT", help="(default %(default)s)")
    a("--control-port", type=int, default=_D.control_port, metavar="PORT",
      help="the JSON-lines control port for tests (default %(default)s)")
    a("--serial-number", default=_D.serial_number, help="the dashboard's 'get serial number' (default %(default)s)")
    a("--robot-model", default=_D.robot_model, help="the dashboard's 'get robot model' (default %(default)s)")
    a("--steady-delay", type=_nonnegative, default=_D.steady_delay, metavar="S",
      help="seconds at rest, the plant settled, before isSteady() is true (default %(default)g)")
    a("--time-scale", type=_positive, default=_D.time_scale, metavar="X",
      help="play motions this many times faster than real time (default %(default)g)")
    a("--min-scaled-motion", dest="min_scaled_motion_s", type=_positive, default=_D.min_scaled_motion_s, metavar="S",
      help="... but a sped-up motion lasts at least this long (default %(default)g)")
    a("--finish-delay", dest="finish_delay_s", type=_nonnegative, default=_D.finish_delay_s, metavar="S",
      help="an ended async moveJ reports 'finished' this much later (default %(default)g)")
    a("--ft-noise", type=_floats, default=_D.ft_noise, metavar="SF,SM",
      help="sd [N, N m] of the noise on each streamed actual_TCP_force package (default 0,0)")
    a("--ft-seed", type=int, default=_D.ft_seed, metavar="SEED", help="seed of that noise (default %(default)s)")
    return p


def config_from_args(argv=None) -> FakeURConfig:
    """The :class:`FakeURConfig` the command line ``argv`` describes."""
    ns = vars(parser().parse_args(argv))
    return FakeURConfig(**ns)


def main(argv=None) -> None:
    """``python -m stiffbayes.testing.fake_ur --host 127.0.0.2 --log fake.jsonl [--plant M:F ...]``."""
    cfg = config_from_args(argv)
    serve(cfg, ready=lambda f: print(f"fake UR controller listening on {cfg.host} (control port {cfg.control_port}, "
                                     f"pid {os.getpid()})", flush=True))


if __name__ == "__main__":  # pragma: no cover
    if sys.argv[1:] == ["--child"]:
        child_main()
    else:
        main(sys.argv[1:])

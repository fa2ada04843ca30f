"""The fake controller process: its plant process, its control thread, its sockets, its control port.

:func:`serve` runs one in this process (``python -m stiffbayes.testing.fake_ur``);
:func:`child_main` is the entry of the process that
:class:`~stiffbayes.testing.fake_ur.FakeURController` starts. The plant runs in a
process of its own (:class:`~stiffbayes.testing.fake_ur.plants.PlantLink`, started
with multiprocessing's *spawn*: a script calling :func:`serve` needs the usual
``if __name__ == "__main__":`` guard).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
import traceback
from dataclasses import asdict

import numpy as np

from stiffbayes.testing.fake_ur.config import PAUSED, FakeURConfig, Log
from stiffbayes.testing.fake_ur.controller import Controller
from stiffbayes.testing.fake_ur.plants import PlantLink
from stiffbayes.testing.fake_ur.server import Servers

__all__ = ["FakeURProcess", "serve", "child_main"]


class FakeURProcess:
    """One fake controller, in this process: the plant process, the control thread, the sockets."""

    def __init__(self, cfg: FakeURConfig, plant_timeout: float | None = None):
        self.cfg = cfg
        self.log = Log(cfg.log_path)
        self.log.write("start", config={k: v for k, v in asdict(cfg).items() if k != "plant"},
                       plant=repr(cfg.plant), pid=os.getpid())
        self.link = PlantLink(cfg.plant, cfg.plant_kwargs, cfg.plant_hz, self.log, publish=None)
        try:
            plant = self.link.start(timeout=plant_timeout)
            self.ctrl = Controller(cfg, self.log, self.link)
            if not self.link.settle(plant_timeout if plant_timeout is not None else 3600.0):
                raise RuntimeError(f"the plant gave no pose within {plant_timeout} s")
        except BaseException:
            self.link.close()
            raise
        self.log.write("plant", event="ready", plant=plant, pid=self.link.process.pid)
        self.servers = Servers(self)
        self.ctrl.servers = self.servers
        self.stopping = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True, name="controller")

    def start(self):
        self.servers.open()
        self.ctrl.t0 = time.monotonic()  # the controller clock starts now (ticks = 0)
        self.thread.start()

    def _run(self):
        c = self.ctrl
        while not self.stopping.is_set():
            delay = c.next_cycle_at() - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if not c.due():
                continue
            with self.ctrl.cond:
                try:
                    self.ctrl.tick()
                except Exception:
                    self.log.write("controller_error", traceback=traceback.format_exc())

    def control(self, req: dict):
        """Answer one control-port request (see :class:`~stiffbayes.testing.fake_ur.FakeURController`)."""
        op = req.get("op")
        c = self.ctrl
        if op == "plant_call":  # the plant computes in its own process; the controller runs on meanwhile
            with c.lock:
                c.plant_q = None  # not settled until the plant has answered again
            return self.link.call(req["method"], req.get("args", []), req.get("kwargs", {}),
                                  timeout=float(req.get("timeout", 120.0)))
        result = self._control_locked(op, req)
        if op in ("reset", "set_q"):  # answer once the pose at the new q is streamed
            self.link.settle(float(req.get("timeout", 120.0)))
            with c.lock:
                return c.state() if op == "reset" else c.q.tolist()
        return result

    def _control_locked(self, op, req):
        c = self.ctrl
        with c.lock:
            if op == "ping":
                return "pong"
            if op == "state":
                return c.state()
            if op == "arm":
                f = {"fault": req["fault"], "after_s": float(req.get("after_s", 0.0)), "start": None}
                f.update({k: v for k, v in req.items() if k not in ("op", "fault", "after_s")})
                c.armed.append(f)
                return {"armed": len(c.armed)}
            if op == "disarm":
                c.armed.clear()
                return None
            if op == "reset":
                # back to a known state between tests: no faults, normal safety, arm at q
                c.armed.clear()
                c.stream_mode, c.frozen = "normal", None
                self.servers.refusing = False
                self.servers.open(self.servers.robot_services())
                if c.program is not None:
                    c.program.hung = False
                if c.safety_mode != 1 or c.robot_mode != 7:
                    c.clear_safety("reset")
                if c.runtime == PAUSED:
                    c.play()
                c.halt("reset")
                if "q" in req:
                    c.q = np.asarray(req["q"], dtype=np.float64).reshape(len(c.q))
                c.ft_offset = np.zeros(6)
                c.link.want(c.q, c.now, False)
                c.last_motion_end = c.now - 10.0
                return None
            if op == "clear_safety":
                c.clear_safety(req.get("reason", "operator (control port)"))
                return None
            if op == "set_q":
                c.halt("set_q")
                c.q = np.asarray(req["q"], dtype=np.float64).reshape(len(c.q))
                c.link.want(c.q, c.now, False)
                return None
            if op == "fault":
                params = {k: v for k, v in req.items() if k not in ("op", "fault")}
                c.inject(req["fault"], **params)
                return None
        raise ValueError(f"unknown control op {op!r}")

    def shutdown(self):
        self.stopping.set()
        self.servers.close()
        if self.thread.is_alive():
            self.thread.join(timeout=2.0)
        self.link.close()
        c = self.ctrl
        self.log.write("stop", controller_time=c.now, cycles=c.ticks, late_cycles=c.late_cycles,
                       max_late_cycles=c.max_late_cycles, plant_answers=self.link.n_answers)
        self.log.close()


def serve(cfg: FakeURConfig, ready=None, stop_event=None):
    """Run a fake controller in this process until ``stop_event`` is set (or a signal)."""
    fake = FakeURProcess(cfg)
    fake.start()
    if ready is not None:
        ready(fake)
    try:
        if stop_event is None:
            stop_event = threading.Event()
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, lambda *_: stop_event.set())
        stop_event.wait()
    finally:
        fake.shutdown()


def child_main() -> None:
    """Entry of the controller process started by :class:`FakeURController`.

    Reads one line (base64 pickle of the config) from stdin, answers ``READY <pid>``
    or ``ERROR <json traceback>`` on stdout, then serves until stdin closes (the
    parent stopped it, or died).
    """
    import base64
    import pickle

    line = sys.stdin.buffer.readline()
    try:
        cfg = pickle.loads(base64.b64decode(line))
        fake = FakeURProcess(cfg)
        fake.start()
    except BaseException:
        sys.stdout.write("ERROR " + json.dumps(traceback.format_exc()) + "\n")
        sys.stdout.flush()
        return
    sys.stdout.write(f"READY {os.getpid()}\n")
    sys.stdout.flush()
    try:
        while sys.stdin.buffer.readline():
            pass
    except (OSError, ValueError):
        pass
    fake.shutdown()

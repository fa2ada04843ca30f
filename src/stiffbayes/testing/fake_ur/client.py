"""The test side of the fake controller: start it in its own process, drive it through its control port."""

from __future__ import annotations

import json
import os
import random
import socket
import sys

import numpy as np

from stiffbayes.testing.fake_ur.config import (
    CONTROL_PORT,
    HOME_Q,
    FakeURConfig,
    json_default,
)

__all__ = ["FakeURController", "control_request", "PlantForceRig"]


def _random_loopback() -> str:
    return f"127.{random.randint(1, 254)}.{random.randint(0, 255)}.{random.randint(1, 254)}"


def _ports_free(host, ports) -> bool:
    socks = []
    try:
        for p in ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            socks.append(s)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, p))
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


class FakeURController:
    """Start and drive a fake UR controller in its own process (``python -m stiffbayes.testing.fake_ur``).

    Parameters
    ----------
    host : str, optional
        Loopback address to listen on (``127.x.y.z``). Default: a random free one
        (ur_rtde's ports are fixed, so each fake needs its own address).
    log_path : path
        JSON-lines command log (appended, flushed per line).
    plant, plant_kwargs : the plant spec (see the module docstring).
    version : (major, minor, bugfix, build), default PolyScope 5.15 (e-Series).
    control_hz : control cycle [Hz]; default 500 (e-Series) / 125 (CB3).
    initial_q : (6,) joint angles at start [rad].
    start_timeout : seconds to wait for the process to listen (its plant built and
        its first pose computed).
    **config : other :class:`FakeURConfig` fields, e.g. ``time_scale`` (motions run that
        many times faster than real time), ``plant_hz``, ``steady_delay``,
        ``finish_delay_s``.

    Use as a context manager; :meth:`stop` terminates the process and closes every
    socket. Fault injection: :meth:`drop`, :meth:`protective_stop`,
    :meth:`emergency_stop`, :meth:`stale`, :meth:`hang_script`, :meth:`arm`.
    """

    def __init__(self, host: str | None = None, *, log_path, plant=None, plant_kwargs=None,
                 version=(5, 15, 0, 120394), control_hz=None, initial_q=HOME_Q, start_timeout: float = 60.0,
                 **config):
        self._host_given = host
        self.log_path = str(log_path)
        self.start_timeout = start_timeout
        self._cfg_kw = dict(log_path=self.log_path, plant=plant, plant_kwargs=dict(plant_kwargs or {}),
                            version=tuple(version), control_hz=control_hz, initial_q=tuple(float(x) for x in initial_q),
                            **config)
        self.cfg: FakeURConfig | None = None
        self.process = None

    @property
    def host(self) -> str:
        return self.cfg.host

    def start(self) -> FakeURController:
        import base64
        import pickle
        import select
        import subprocess

        last = None
        for _ in range(8):
            host = self._host_given or _random_loopback()
            cfg = FakeURConfig(host=host, **self._cfg_kw)
            ports = (cfg.rtde_port, cfg.dashboard_port, cfg.script_port, cfg.control_port)
            if not _ports_free(host, ports):
                last = f"ports {ports} busy on {host}"
                if self._host_given:
                    break
                continue
            env = dict(os.environ)
            env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
            err = open(self.log_path + ".stderr", "ab")
            proc = subprocess.Popen([sys.executable, "-m", "stiffbayes.testing.fake_ur", "--child"],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, env=env,
                                    close_fds=True)
            err.close()
            proc.stdin.write(base64.b64encode(pickle.dumps(cfg)) + b"\n")
            proc.stdin.flush()
            ready, _, _ = select.select([proc.stdout], [], [], self.start_timeout)
            line = proc.stdout.readline().decode(errors="replace").strip() if ready else ""
            if line.startswith("READY"):
                self.cfg, self.process = cfg, proc
                return self
            self._kill(proc)
            last = json.loads(line[6:]) if line.startswith("ERROR ") else (
                f"no answer within {self.start_timeout} s" if not ready else f"exited ({proc.returncode})")
            if self._host_given or "Address already in use" not in str(last):
                break
        raise RuntimeError(f"fake UR controller failed to start: {last}")

    @staticmethod
    def _kill(proc):
        for step in ("close", "terminate", "kill"):
            if proc.poll() is not None:
                break
            if step == "close":
                try:
                    proc.stdin.close()
                except OSError:
                    pass
            else:
                getattr(proc, step)()
            try:
                proc.wait(5 if step == "close" else 2)
            except Exception:  # noqa: BLE001 - subprocess.TimeoutExpired
                pass
        for f in (proc.stdin, proc.stdout):
            try:
                f.close()
            except OSError:
                pass

    def stop(self):
        """Stop the controller process (closing every socket); idempotent."""
        if self.process is None:
            return
        self._kill(self.process)
        self.process = None

    @property
    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def __enter__(self):
        return self.start() if self.process is None else self

    def __exit__(self, *exc):
        self.stop()

    # ------------------------------------------------------------ control port
    def request(self, op: str, timeout: float = 5.0, **kw):
        """Send one control request; returns its result (raises RuntimeError on failure)."""
        return control_request(self.cfg.host, self.cfg.control_port, op, timeout=timeout, **kw)

    def state(self) -> dict:
        return self.request("state")

    def fault(self, fault: str, **params):
        return self.request("fault", fault=fault, **params)

    def drop(self, refuse_s: float = 1.0, stop_program: bool = False):
        """Close every client socket now; refuse connections for ``refuse_s`` s (as a restarting controller).

        Keep ``refuse_s > 0``: when the controller accepts again at once, ur_rtde
        1.6.5's RTDEControlInterface reconnects by itself inside its receive thread,
        which then runs twice over one socket and can crash the client process
        (SIGSEGV, reproduced with the bare client). The motion in progress goes on
        unless ``stop_program``.
        """
        return self.fault("drop", refuse_s=refuse_s, stop_program=stop_program)

    def protective_stop(self, reason: str = "injected fault"):
        return self.fault("protective_stop", reason=reason)

    def emergency_stop(self, reason: str = "injected fault"):
        return self.fault("emergency_stop", reason=reason)

    def clear_safety(self):
        """What the operator does on the pendant: back to NORMAL (programs stay stopped/paused)."""
        return self.request("clear_safety")

    def stale(self, mode: str = "freeze"):
        """``"freeze"``: keep streaming the same packet; ``"silence"``: stop streaming and refuse new connections."""
        return self.fault("stale", mode=mode)

    def resume_stream(self):
        return self.fault("resume_stream")

    def hang_script(self):
        """The control script stops answering commands (as a hung URScript)."""
        return self.fault("hang_script")

    def resume_script(self):
        return self.fault("resume_script")

    def arm(self, fault: str, after_s: float = 0.0, on: str = "motion", **params):
        """Fire ``fault`` ``after_s`` seconds after the next motion starts (``on="motion"``) or
        after the next ``zeroFtSensor`` (``on="zeroFtSensor"``: while a measured load is read)."""
        return self.request("arm", fault=fault, after_s=after_s, on=on, **params)

    def disarm(self):
        return self.request("disarm")

    def reset(self, q=None) -> dict:
        """Clear faults and safety stops, resume a paused program, put the arm at ``q`` (default: where it is)."""
        kw = {} if q is None else {"q": [float(x) for x in q]}
        return self.request("reset", **kw)

    def set_q(self, q):
        return self.request("set_q", q=[float(x) for x in q])

    def plant_call(self, method: str, *args, timeout: float = 30.0, **kwargs):
        """Call a method of the plant (in its process); returns once the pose it leads to is streamed."""
        return self.request("plant_call", timeout=timeout, method=method, args=list(args), kwargs=kwargs)

    def tcp_pose(self) -> np.ndarray:
        """The TCP pose the controller streams now (the plant's, base frame), as a 4x4 transform."""
        from stiffbayes.hardware.ur_pose import ur_pose_to_matrix

        return ur_pose_to_matrix(self.state()["tcp_pose"])

    # ------------------------------------------------------------ the log
    def read_log(self) -> list[dict]:
        with open(self.log_path, encoding="utf-8") as f:
            return [json.loads(line) for line in f if line.strip()]

    def commands(self, name: str | None = None) -> list[dict]:
        """The commands the emulated control script executed (optionally of one name)."""
        return [r for r in self.read_log() if r["kind"] == "command" and (name is None or r["name"] == name)]


def control_request(host: str, port: int, op: str, *, timeout: float = 5.0, **kw):
    """One JSON-lines request to a fake controller's control port; returns its result.

    Raises RuntimeError when the request fails (the fake's error message).
    """
    with socket.create_connection((host, port), timeout=timeout) as s:
        s.sendall((json.dumps({"op": op, **kw}, default=json_default) + "\n").encode())
        f = s.makefile("rb")
        line = f.readline()
    if not line:
        raise RuntimeError(f"fake UR control port closed during {op!r}")
    reply = json.loads(line)
    if not reply.get("ok"):
        raise RuntimeError(reply.get("error"))
    return reply.get("result")


class PlantForceRig:
    """A declared automatic force rig for tests: applies loads to a fake controller's plant.

    ``[hardware.force_rig] driver = "stiffbayes.testing.fake_ur:PlantForceRig"`` with
    ``host`` (the fake's address) and optionally ``control_port``; the plant must
    have ``apply_load(table)`` / ``remove_load()`` (:class:`SimPlant`). ``apply(load)``
    takes a load object of :mod:`stiffbayes.mechanics.loads` (or its table) and hangs it on the
    simulated arm; ``remove()`` takes it off. Errors are
    :class:`~stiffbayes.errors.HardwareError` (what a real rig driver would raise).
    """

    def __init__(self, host: str, control_port: int = CONTROL_PORT, timeout: float = 5.0):
        self.host, self.control_port, self.timeout = str(host), int(control_port), float(timeout)

    def _call(self, method, *args):
        from stiffbayes.errors import HardwareError

        try:
            return control_request(self.host, self.control_port, "plant_call", timeout=self.timeout, method=method,
                                   args=list(args), kwargs={})
        except (OSError, RuntimeError) as exc:
            raise HardwareError(f"force rig (fake UR plant at {self.host}): {method} failed: {exc}") from None

    def apply(self, load) -> None:
        from stiffbayes.mechanics.loads import load_to_dict

        self._call("apply_load", load if isinstance(load, dict) else load_to_dict(load))

    def remove(self) -> None:
        self._call("remove_load")

    def close(self) -> None:
        pass

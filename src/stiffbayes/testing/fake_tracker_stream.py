r"""A fake tracker adapter: the TCP line stream of :mod:`stiffbayes.hardware.stream_tracker`.

:class:`FakeTrackerStream` listens on a loopback address; to every client it writes the
header ``# stiffbayes-tracker-stream v1 length_unit=<unit> fields=t,x,y,z[,qw,qx,qy,qz]``
(unless ``header=False``) and then, ``rate_hz`` times a second, one sample line: the
instrument's clock (``clock_offset_s`` + ``clock_rate`` × host seconds since start, and
:meth:`clock_jump`) and the target's position (and orientation, ``fields="pose"``) in
the tracker's world frame, in ``length_unit``. The target is the simulated truth:
``pose_fn()`` (the TCP pose, 4x4, base frame; e.g. the fake UR controller's plant,
:meth:`stiffbayes.testing.fake_ur.FakeURController.tcp_pose`), called once per sample,
with the target at ``target_in_tool`` (4x4) and the world at ``world_from_base`` (4x4):
``world_from_base · T_tcp · target_in_tool``. Gaussian noise ``noise_m`` (per axis) and
``noise_rad``.

Faults: :meth:`stall` (connections stay open, nothing is written), :meth:`drop` (every
connection closed; new ones are accepted), :meth:`unplug` (closed and no longer
listening), ``garbage_rate`` (a line of junk instead of a sample), :meth:`stale`
(``"freeze"``: the last line again and again; ``"replay"``: the lines of the last 2 s
again), :meth:`backlog` (lines delivered that much later than taken), :meth:`inject`.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from stiffbayes.testing._timed_stream import TimedStream

__all__ = ["FakeTrackerStream"]

_GARBAGE = (b"\x00\xff\xfe", b"12.5 abc 3", b"ERR 17 beam broken", b"1.0 2.0", b"nan nan nan nan", b"#")


class FakeTrackerStream(TimedStream):
    """A tracker's line stream on ``host:port`` (module docstring). Context manager; starts at once."""

    def __init__(self, pose_fn: Callable[[], np.ndarray], *, host: str = "127.0.0.1", port: int = 0,
                 rate_hz: float = 100.0, fields: str = "point", length_unit: str = "mm", header: bool = True,
                 target_in_tool=None, world_from_base=None, noise_m: float = 0.0, noise_rad: float = 0.0,
                 latency_s: float = 0.002, clock_offset_s: float = 5e4, clock_rate: float = 1.0, seed: int = 0,
                 decimals: int = 6):
        from stiffbayes.hardware.tracker_samples import LENGTH_UNITS

        if fields not in ("point", "pose"):
            raise ValueError(f"fields must be 'point' or 'pose', got {fields!r}")
        self._init_stream(rate_hz, latency_s, clock_offset_s, clock_rate, seed)
        self.pose_fn, self.fields = pose_fn, fields
        self.length_unit, self._per_m = length_unit, 1.0 / LENGTH_UNITS[length_unit]
        self.header = header
        self.target_in_tool = np.eye(4) if target_in_tool is None else np.asarray(target_in_tool, dtype=np.float64)
        self.world_from_base = np.eye(4) if world_from_base is None else np.asarray(world_from_base, dtype=np.float64)
        self.noise_m, self.noise_rad, self.decimals = float(noise_m), float(noise_rad), int(decimals)
        self._clients: list[socket.socket] = []
        self._stalled = False
        self.n_lines = self.n_accepted = 0
        self._srv = socket.create_server((host, int(port)))
        self._srv.settimeout(0.05)
        self.host, self.port = self._srv.getsockname()[:2]
        self._threads = [threading.Thread(target=self._accept, name="fake-tracker accept", daemon=True),
                         threading.Thread(target=self._stream, name="fake-tracker stream", daemon=True)]
        for th in self._threads:
            th.start()

    # ----------------------------------------------------------------- control
    def stall(self, on: bool = True) -> None:
        with self._lock:
            self._stalled = bool(on)

    def drop(self) -> None:
        """Close every client connection (the adapter restarts its socket); new ones are accepted."""
        with self._lock:
            clients, self._clients = self._clients, []
            self._outbox.clear()
        for c in clients:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()

    def unplug(self) -> None:
        """Everything closed: no more connections."""
        self._stop.set()
        for th in self._threads:
            if th.is_alive() and th is not threading.current_thread():
                th.join(2.0)
        self._srv.close()
        self.drop()

    stop = close = unplug

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.unplug()

    @property
    def n_clients(self) -> int:
        return len(self._clients)

    # ----------------------------------------------------------------- lines
    def header_line(self) -> bytes:
        f = "t,x,y,z" if self.fields == "point" else "t,x,y,z,qw,qx,qy,qz"
        return f"# stiffbayes-tracker-stream v1 length_unit={self.length_unit} fields={f}\n".encode()

    def sample_line(self, t_exp: float) -> bytes:
        t = self.world_from_base @ np.asarray(self.pose_fn(), dtype=np.float64).reshape(4, 4) @ self.target_in_tool
        p = t[:3, 3].copy()
        if self.noise_m:
            p += self._rng.normal(0.0, self.noise_m, 3)
        d = self.decimals
        cols = [f"{self.instrument_time(t_exp):.6f}"] + [f"{x * self._per_m:.{d}f}" for x in p]
        if self.fields == "pose":
            r = t[:3, :3]
            if self.noise_rad:
                r = Rotation.from_rotvec(self._rng.normal(0.0, self.noise_rad, 3)).as_matrix() @ r
            x, y, z, w = Rotation.from_matrix(r).as_quat()
            cols += [f"{c:.9f}" for c in (w, x, y, z)]
        return (" ".join(cols) + "\n").encode()

    # ----------------------------------------------------------------- threads
    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                c, _ = self._srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            c.settimeout(1.0)
            try:
                if self.header:
                    c.sendall(self.header_line())
            except OSError:
                c.close()
                continue
            with self._lock:
                self._clients.append(c)
                self.n_accepted += 1

    def _send(self, data: bytes) -> None:
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            try:
                c.sendall(data)
            except OSError:
                with self._lock:
                    if c in self._clients:
                        self._clients.remove(c)
                c.close()

    # ------------------------------------------------ the stream engine's hooks
    def _quiet(self) -> bool:
        return self._stalled or not self._clients

    def _garbage(self) -> bytes:
        return _GARBAGE[int(self._rng.integers(len(_GARBAGE)))] + b"\n"

    def _sample(self, t_exp: float) -> bytes:
        return self.sample_line(t_exp)

    def _counted(self) -> None:
        self.n_lines += 1

    def _deliver(self, due: list) -> None:
        self._send(b"".join(due))

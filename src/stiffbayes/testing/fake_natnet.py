r"""A fake OptiTrack Motive NatNet server (unicast, protocol 4.0) on a loopback address.

It speaks what the ``natnet`` client package (PyPI ``natnet`` 0.3) parses, byte for
byte: every message is ``uint16 message id, uint16 size`` and a little-endian body.

- ``NAT_CONNECT`` (0) → ``NAT_SERVERINFO`` (1): application name (256 bytes, NUL padded),
  server version (``BBBB``, Motive 3.0.0.0), NatNet version (``BBBB``, 4.0.0.0), then
  the tail a Motive server sends (high-resolution clock frequency ``uint64``, data port
  ``uint16``, multicast ``uint8``, multicast address 4 bytes), which the client skips;
- ``NAT_REQUEST_MODELDEF`` (4) → ``NAT_MODELDEF`` (5): one marker set description
  (type 0: name, marker names) and one rigid body description (type 1: name, id, parent
  id, pivot offset, its markers' positions, active labels and names, NatNet ≥ 4.0);
- ``NAT_KEEPALIVE`` (10) keeps the client registered, ``NAT_REQUEST`` (2) gets
  ``NAT_RESPONSE`` (3) "OK", ``NAT_DISCONNECT`` (9) unregisters;
- ``NAT_FRAMEOFDATA`` (7), ``rate_hz`` times a second to every registered client (sent to
  the address its requests come from, as a unicast Motive answers): frame number;
  marker sets; unlabeled markers (none); rigid bodies (id, position, quaternion
  ``qx qy qz qw``, marker error, ``param`` bit 0 = tracking valid); skeletons (none);
  labeled markers (id = model id << 16 | marker id, position, size, param, residual);
  force plates, devices (none); the suffix: timecode, sub-frame, ``timestamp``
  (double, seconds of the server's clock), the high-resolution stamps of mid-exposure,
  data received and transmit (``uint64`` ticks at ``CLOCK_HZ``), ``param``.

What it streams is the simulated truth: ``pose_fn()`` (the TCP pose, 4x4, base frame;
e.g. :meth:`stiffbayes.testing.fake_ur.FakeURController.tcp_pose`, the fake controller's
plant — the same truth the serial fakes read), called once per frame at the frame's
exposure time; the rigid body's frame sits at ``body_in_tool`` (4x4, tool frame: its pivot
is the tracked point) and the tracker's world frame at ``world_from_base`` (4x4) from the
robot base, so the body's world pose is ``world_from_base · T_tcp · body_in_tool``. One
labeled marker (id 1 of the body's model) sits at the pivot.

Settings and faults (constructor, or at run time): Gaussian noise ``noise_m`` (per axis)
and ``noise_rad`` (a rotation vector, world frame); ``latency_s`` (exposure to send);
the server clock ``clock_offset_s`` + ``clock_rate`` × (host seconds since start), and
:meth:`clock_jump`; :meth:`silence` (no frames), :meth:`set` ``garbage_rate`` (random
bytes instead of a frame) and :meth:`inject`; :meth:`stale` ``"freeze"`` (the last frame
sent again and again, same number and timestamp) or ``"replay"`` (the frames of the last
seconds sent again, old numbers and stamps); :meth:`backlog` (from now on every frame is
delivered that much later: a stale buffer); :meth:`untrack` (tracking lost);
:meth:`unplug` (the socket closed: Motive quit).
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from stiffbayes.testing._timed_stream import TimedStream

__all__ = ["CLOCK_HZ", "FakeNatNetServer"]

CLOCK_HZ = 10_000_000  # the server's high-resolution clock (QueryPerformanceFrequency on Windows)
NAT_CONNECT, NAT_SERVERINFO, NAT_REQUEST, NAT_RESPONSE = 0, 1, 2, 3
NAT_REQUEST_MODELDEF, NAT_MODELDEF, NAT_REQUEST_FRAMEOFDATA, NAT_FRAMEOFDATA = 4, 5, 6, 7
NAT_DISCONNECT, NAT_KEEPALIVE = 9, 10


def _msg(mid: int, body: bytes) -> bytes:
    return struct.pack("<HH", mid, len(body)) + body


def _cstr(s: str) -> bytes:
    return s.encode() + b"\0"


def _quat_xyzw(r: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(r).as_quat()


class FakeNatNetServer(TimedStream):
    """Motive streaming one rigid body over NatNet unicast (module docstring).

    Parameters
    ----------
    pose_fn : callable () -> (4, 4) TCP pose [m], base frame (the simulated truth)
    host : loopback address to serve on; command_port : UDP port (0: any free one)
    rate_hz : frame rate; body_id, body_name : the rigid body
    body_in_tool, world_from_base : (4, 4) transforms (default identity)
    noise_m, noise_rad, latency_s, clock_offset_s, clock_rate, seed : see the module docstring
    markers_body : (k, 3) marker positions in the body frame (model definition)
    """

    #: run-time settings (:meth:`TimedStream.set`); the frame rate too
    SETTINGS = TimedStream.SETTINGS | {"rate_hz"}

    def __init__(self, pose_fn: Callable[[], np.ndarray], *, host: str = "127.0.0.1", command_port: int = 0,
                 rate_hz: float = 120.0, body_id: int = 1, body_name: str = "tool_body", body_in_tool=None,
                 world_from_base=None, noise_m: float = 0.0, noise_rad: float = 0.0, latency_s: float = 0.004,
                 clock_offset_s: float = 1234.5, clock_rate: float = 1.0, seed: int = 0, markers_body=None,
                 start: bool = True):
        self._init_stream(rate_hz, latency_s, clock_offset_s, clock_rate, seed)
        self.pose_fn = pose_fn
        self.host = host
        self.body_id, self.body_name = int(body_id), str(body_name)
        self.body_in_tool = np.eye(4) if body_in_tool is None else np.asarray(body_in_tool, dtype=np.float64)
        self.world_from_base = np.eye(4) if world_from_base is None else np.asarray(world_from_base, dtype=np.float64)
        self.noise_m, self.noise_rad = float(noise_m), float(noise_rad)
        self.markers_body = np.array([[0.03, 0, 0], [0, 0.03, 0], [0, 0, 0.03]]) if markers_body is None \
            else np.asarray(markers_body, dtype=np.float64)
        self.clients: dict = {}  # address -> last request (host monotonic)
        self._silent = self._untracked = False
        self.frame_number = 0
        self.n_frames = self.n_requests = 0
        self.unplugged = False
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, int(command_port)))
        self.sock.settimeout(0.05)
        self.command_port = self.sock.getsockname()[1]
        self._threads = [threading.Thread(target=self._serve_commands, name="fake-natnet commands", daemon=True),
                         threading.Thread(target=self._stream, name="fake-natnet frames", daemon=True)]
        if start:
            self.start()

    # ----------------------------------------------------------------- control
    def start(self) -> FakeNatNetServer:
        for th in self._threads:
            if not th.is_alive():
                th.start()
        return self

    def silence(self, on: bool = True) -> None:
        """Stop (or resume) streaming frames; requests are still answered."""
        with self._lock:
            self._silent = bool(on)

    def untrack(self, on: bool = True) -> None:
        """The rigid body is lost by the cameras (tracking-valid bit clear, no marker)."""
        with self._lock:
            self._untracked = bool(on)

    def unplug(self) -> None:
        """Motive quits: the socket is closed, nothing more is sent or answered."""
        self._stop.set()
        for th in self._threads:
            if th.is_alive() and th is not threading.current_thread():
                th.join(2.0)
        with self._lock:
            self.unplugged = True
            self.sock.close()

    stop = close = unplug

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.unplug()

    def server_time(self, t_host: float | None = None) -> float:
        """Motive's clock (:meth:`TimedStream.instrument_time`) [s]."""
        return self.instrument_time(t_host)

    def server_info(self) -> bytes:
        body = b"Motive".ljust(256, b"\0") + bytes([3, 0, 0, 0]) + bytes([4, 0, 0, 0])
        body += struct.pack("<QHB", CLOCK_HZ, 1511, 0) + bytes([239, 255, 42, 99])
        return _msg(NAT_SERVERINFO, body)

    def model_def(self) -> bytes:
        k = len(self.markers_body)
        names = [f"{self.body_name}_{i + 1}" for i in range(k)]
        ms = _cstr(self.body_name) + struct.pack("<I", k) + b"".join(_cstr(n) for n in names)
        rb = _cstr(self.body_name) + struct.pack("<Ii", self.body_id, -1) + struct.pack("<3f", 0, 0, 0)
        rb += struct.pack("<I", k) + b"".join(struct.pack("<3f", *m) for m in self.markers_body)
        rb += b"".join(struct.pack("<I", i + 1) for i in range(k)) + b"".join(_cstr(n) for n in names)
        body = struct.pack("<I", 2) + struct.pack("<I", 0) + ms + struct.pack("<I", 1) + rb
        return _msg(NAT_MODELDEF, body)

    def frame(self, t_exp: float) -> bytes:
        """The frame of data taken at host time ``t_exp`` (called with the lock held)."""
        self.frame_number += 1
        t_world = self.world_from_base @ np.asarray(self.pose_fn(), dtype=np.float64).reshape(4, 4) @ self.body_in_tool
        p, r = t_world[:3, 3].copy(), t_world[:3, :3]
        if self.noise_m:
            p += self._rng.normal(0.0, self.noise_m, 3)
        if self.noise_rad:
            r = Rotation.from_rotvec(self._rng.normal(0.0, self.noise_rad, 3)).as_matrix() @ r
        q = _quat_xyzw(r)
        valid = not self._untracked
        marks = (t_world[:3, :3] @ self.markers_body.T).T + t_world[:3, 3]
        b = struct.pack("<I", self.frame_number)
        b += struct.pack("<I", 1) + _cstr(self.body_name) + struct.pack("<I", len(marks))
        b += b"".join(struct.pack("<3f", *m) for m in marks)
        b += struct.pack("<I", 0)  # unlabeled markers
        b += struct.pack("<I", 1) + struct.pack("<I3f4ffH", self.body_id, *p, *q, 1.2e-4, 0x01 if valid else 0x00)
        b += struct.pack("<I", 0)  # skeletons
        if valid:  # the pivot marker, labeled (model id << 16 | marker id)
            b += struct.pack("<I", 1) + struct.pack("<I3ffHf", (self.body_id << 16) | 1, *p, 0.014, 0x04 | 0x08, 1e-4)
        else:
            b += struct.pack("<I", 0)
        b += struct.pack("<I", 0) + struct.pack("<I", 0)  # force plates, devices
        ts = self.server_time(t_exp)
        tick = int(round(ts * CLOCK_HZ))
        lat = int(round(self.latency_s * CLOCK_HZ))
        b += struct.pack("<IIdQQQH", 0, 0, ts, tick, tick + lat // 2, tick + lat, 0)
        return _msg(NAT_FRAMEOFDATA, b)

    # ----------------------------------------------------------------- threads
    def _send_all(self, data: bytes) -> None:
        for addr in list(self.clients):
            try:
                self.sock.sendto(data, addr)
            except OSError:
                pass

    def _serve_commands(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if len(data) < 4:
                continue
            mid = struct.unpack_from("<H", data)[0]
            with self._lock:
                self.n_requests += 1
                if mid == NAT_DISCONNECT:
                    self.clients.pop(addr, None)
                    continue
                self.clients[addr] = time.monotonic()
            reply = {NAT_CONNECT: self.server_info, NAT_REQUEST_MODELDEF: self.model_def,
                     NAT_REQUEST: lambda: _msg(NAT_RESPONSE, _cstr("OK"))}.get(mid)
            if reply is not None:
                try:
                    self.sock.sendto(reply(), addr)
                except OSError:
                    return

    # ------------------------------------------------ the stream engine's hooks
    def _quiet(self) -> bool:
        return self._silent or not self.clients

    def _garbage(self) -> bytes:
        return self._rng.bytes(int(self._rng.integers(3, 120)))

    def _sample(self, t_exp: float) -> bytes:
        return self.frame(t_exp)

    def _counted(self) -> None:
        self.n_frames += 1

    def _deliver(self, due: list) -> None:
        for d in due:  # one datagram each
            self._send_all(d)

"""A fake ATI Net F/T box speaking RDT over UDP on a loopback address (tests).

:class:`FakeNetFT` binds ``127.0.0.x:port`` (default the RDT port 49152), answers an
RDT request (``0x1234``, command 2, sample_count; :mod:`stiffbayes.hardware.netft`) by
streaming that many 36-byte records to the requester (0 = until command 0) at
``rate_hz``, each with an increasing rdt_sequence and ft_sequence, status 0 and the
sensor-frame wrench ``wrench()`` (a callable, e.g. from a plant; or :meth:`set`) plus
seeded Gaussian noise (``sigma_force`` [N], ``sigma_moment`` [N m]) in counts
(``counts_per_force``, ``counts_per_torque``). Faults (:meth:`fault`): ``"silence"``
(requests ignored), ``"garbage"`` (records of the wrong length), ``"status"`` (an
error status word), ``"replay"`` (the last record sent again, its old sequence
number), ``"normal"``. Counters: ``n_requests``, ``n_records``.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

from stiffbayes.hardware.netft import CMD_START, CMD_STOP, HEADER, RDT_PORT, RECORD, REQUEST

__all__ = ["FakeNetFT"]


class FakeNetFT:
    """A Net F/T box on ``host:port`` (module docstring); a context manager."""

    def __init__(self, host: str = "127.0.0.9", port: int = RDT_PORT, *, wrench=None, sigma_force: float = 0.0,
                 sigma_moment: float = 0.0, counts_per_force: float = 1e6, counts_per_torque: float = 1e6,
                 rate_hz: float = 2000.0, seed: int = 0):
        self.host, self.port = host, int(port)
        self._wrench = np.zeros(6) if wrench is None else wrench
        self.sigma = np.array([sigma_force] * 3 + [sigma_moment] * 3, dtype=np.float64)
        self.cpf = np.array([counts_per_force] * 3 + [counts_per_torque] * 3, dtype=np.float64)
        self.period = 1.0 / float(rate_hz)
        self.rng = np.random.default_rng(seed)
        self.mode = "normal"
        self.rdt = 0
        self.n_requests = self.n_records = 0
        self._last = None
        self._lock = threading.Lock()
        self._stream = None  # (addr, remaining or None)
        self._stop = threading.Event()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((self.host, self.port))
        self.sock.settimeout(0.01)
        self._thread = threading.Thread(target=self._run, daemon=True, name="fake-netft")
        self._thread.start()

    def set(self, wrench) -> None:
        """The true sensor-frame wrench [Fx, Fy, Fz, Tx, Ty, Tz] (N, N m) from now on."""
        self._wrench = np.asarray(wrench, dtype=np.float64).reshape(6)

    def fault(self, mode: str) -> None:
        if mode not in ("normal", "silence", "garbage", "status", "replay"):
            raise ValueError(f"unknown fault {mode!r}")
        self.mode = mode

    def _true(self) -> np.ndarray:
        w = self._wrench() if callable(self._wrench) else self._wrench
        return np.asarray(w, dtype=np.float64).reshape(6)

    def _record(self) -> bytes:
        if self.mode == "replay" and self._last is not None:
            return self._last
        self.rdt += 1
        w = self._true() + self.sigma * self.rng.standard_normal(6)
        counts = np.clip(np.round(w * self.cpf), -(2**31), 2**31 - 1).astype(np.int64)
        status = 0x80010000 if self.mode == "status" else 0
        rec = RECORD.pack(self.rdt, self.rdt, status, *(int(c) for c in counts))
        if self.mode == "normal":
            self._last = rec  # what a replay sends again
        return rec[:20] if self.mode == "garbage" else rec

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(1024)
            except (socket.timeout, OSError):
                data = None
            if data is not None and len(data) == REQUEST.size and self.mode != "silence":
                hdr, cmd, count = REQUEST.unpack(data)
                if hdr == HEADER:
                    self.n_requests += 1
                    with self._lock:
                        if cmd == CMD_START:
                            self._stream = (addr, count or None)
                        elif cmd == CMD_STOP:
                            self._stream = None
            with self._lock:
                st = self._stream
            while st is not None and time.monotonic() >= next_t and self.mode != "silence":
                addr, left = st
                try:
                    self.sock.sendto(self._record(), addr)
                    self.n_records += 1
                except OSError:
                    pass
                next_t += self.period
                with self._lock:
                    if left is not None:
                        left -= 1
                        self._stream = None if left <= 0 else (addr, left)
                    st = self._stream
            if st is None or time.monotonic() > next_t + 0.05:
                next_t = time.monotonic()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()

    def __enter__(self) -> "FakeNetFT":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

"""A simulated serial displacement sensor on a pty pair, for the real pyserial.

:class:`FakeSerialDevice` opens a pseudo-terminal (``os.openpty()``); pyserial opens
the slave side by its path (:attr:`FakeSerialDevice.port`, ``os.ttyname(slave)``),
exactly as it opens a USB-serial adapter, and a thread serves the master side:

- ``mode="stream"``: one line every ``1 / rate_hz`` seconds;
- ``mode="poll"``: one line in answer to each ``request`` line (others get ``ERR``).

Each line encodes ``value_fn()`` — the true absolute displacement [m], e.g. from a
simulated rig — with the inverse of the sensor's calibration: ``V=<(V_s / L) x>``
(seed 000 eq. 111) for ``protocol="volts"``, ``D=<1000 x> mm`` for ``"distance"``,
or any ``encode(x) -> bytes``.

Faults (constructor arguments, or changed at run time with :meth:`set`):
``noise_m`` (Gaussian, m), ``outlier_rate``/``outlier_m`` (a spike of ``outlier_m``),
``garbage_rate`` (a line of junk instead of a sample), ``partial_rate`` (a truncated
line without its terminator, glued to the next one), :meth:`silence` (stop sending:
the reader times out), :meth:`inject` (raw bytes sent next), :meth:`unplug` (close
the master: the reader sees an I/O error or EOF and the port path vanishes).

:class:`PoseWire` is a ``value_fn`` for a wire potentiometer on a simulated arm: the
wire length |T·s − a| from a fixed anchor a (base frame) to a tool point s, with the
TCP pose T taken from any ``pose_fn`` — e.g. ``FakeURController.tcp_pose`` (the fake
UR controller's plant, so that robot and sensor share one simulated truth).
"""

from __future__ import annotations

import errno
import os
import select
import threading
import time
import tty
from typing import Callable

import numpy as np

__all__ = ["FakeSerialDevice", "PoseWire"]

_GARBAGE = (b"\x00\xff\xfe\x80", b"V=abc", b"#@!?*", b"D==", b"\x1b[2J ERROR 17", b"1.2.3.4")


class PoseWire:
    r"""The length of a wire from a fixed anchor to a tool point, as a ``value_fn``.

    .. math:: x = \lVert R\,s_{tool} + p - a_{base} \rVert

    with (R, p) the TCP pose returned by ``pose_fn()`` (4x4, base frame), ``s_tool``
    the wire's attachment point in the tool frame and ``a_base`` the anchor (the
    reading model of :class:`stiffbayes.mechanics.sensors.WirePotentiometer`).

    Parameters
    ----------
    pose_fn : callable () -> (4, 4) TCP pose [m]
    anchor_base : (3,) anchor [m], base frame
    offset_tool : (3,) attachment point [m], tool frame
    """

    def __init__(self, pose_fn: Callable[[], np.ndarray], anchor_base, offset_tool=(0.0, 0.0, 0.0)):
        self.pose_fn = pose_fn
        self.anchor_base = np.asarray(anchor_base, dtype=np.float64).reshape(3)
        self.offset_tool = np.asarray(offset_tool, dtype=np.float64).reshape(3)

    def __call__(self) -> float:
        t = np.asarray(self.pose_fn(), dtype=np.float64).reshape(4, 4)
        return float(np.linalg.norm(t[:3, :3] @ self.offset_tool + t[:3, 3] - self.anchor_base))


class FakeSerialDevice:
    """A displacement sensor behind a pty (context manager; starts on construction).

    Parameters
    ----------
    value_fn : callable () -> float, the true absolute displacement [m] (default 0)
    protocol : ``"volts"`` or ``"distance"`` (ignored when ``encode`` is given)
    length_m, supply_volts : calibration of the simulated potentiometer (eq. 111)
    mode : ``"stream"`` or ``"poll"``
    request : the request line expected in poll mode
    rate_hz : stream rate
    decimals : digits after the point in the encoded value
    encode : optional callable (x [m]) -> bytes of one line (without terminator)
    terminator : line terminator (``b"\\n"`` or ``b"\\r\\n"``)
    noise_m, outlier_rate, outlier_m, garbage_rate, partial_rate : faults
    seed : seed of the fault/noise generator
    """

    def __init__(
        self,
        value_fn: Callable[[], float] | None = None,
        *,
        protocol: str = "volts",
        length_m: float = 1.0,
        supply_volts: float = 10.0,
        mode: str = "stream",
        request: bytes = b"R",
        rate_hz: float = 500.0,
        decimals: int = 6,
        encode: Callable[[float], bytes] | None = None,
        terminator: bytes = b"\n",
        noise_m: float = 0.0,
        outlier_rate: float = 0.0,
        outlier_m: float = 0.01,
        garbage_rate: float = 0.0,
        partial_rate: float = 0.0,
        seed: int = 0,
        start: bool = True,
    ):
        if mode not in ("stream", "poll"):
            raise ValueError(f"mode must be 'stream' or 'poll', got {mode!r}")
        if encode is None and protocol not in ("volts", "distance"):
            raise ValueError(f"protocol must be 'volts' or 'distance', got {protocol!r}")
        self.value_fn = value_fn if value_fn is not None else (lambda: 0.0)
        self.protocol = protocol
        self.length_m = float(length_m)
        self.supply_volts = float(supply_volts)
        self.mode = mode
        self.request = request.strip()
        self.rate_hz = float(rate_hz)
        self.decimals = int(decimals)
        self.encode = encode
        self.terminator = terminator
        self.noise_m = noise_m
        self.outlier_rate = outlier_rate
        self.outlier_m = outlier_m
        self.garbage_rate = garbage_rate
        self.partial_rate = partial_rate
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._silent = False
        self._pending = bytearray()
        self._stop = threading.Event()
        self.n_lines = 0  # sample lines sent
        self.n_garbage = 0
        self.n_partial = 0
        self.n_outliers = 0
        self.n_requests = 0
        self.n_dropped = 0  # lines lost because nobody read the port (buffer full)
        self.unplugged = False
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing before pyserial configures it
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)
        self._thread = threading.Thread(target=self._serve, name=f"fake-serial {self.port}", daemon=True)
        if start:
            self._thread.start()

    # ------------------------------------------------------------------ control
    def start(self) -> "FakeSerialDevice":
        if not self._thread.is_alive() and not self._stop.is_set():
            self._thread.start()
        return self

    def set(self, **faults) -> None:
        """Change fault settings at run time (``noise_m``, ``garbage_rate``, ...)."""
        allowed = {"noise_m", "outlier_rate", "outlier_m", "garbage_rate", "partial_rate", "value_fn", "rate_hz"}
        with self._lock:
            for key, value in faults.items():
                if key not in allowed:
                    raise ValueError(f"unknown fault {key!r} (known: {', '.join(sorted(allowed))})")
                setattr(self, key, value)

    def silence(self, on: bool = True) -> None:
        """Stop (or resume) sending anything: a reader times out."""
        with self._lock:
            self._silent = bool(on)

    def inject(self, raw: bytes) -> None:
        """Send these bytes verbatim before the next sample line."""
        with self._lock:
            self._pending.extend(raw)

    def unplug(self) -> None:
        """Simulate pulling the cable: close the pty master (and our slave fd)."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)
        with self._lock:
            if not self.unplugged:
                self.unplugged = True
                for fd in (self._master, self._slave):
                    try:
                        os.close(fd)
                    except OSError:
                        pass

    def stop(self) -> None:
        """Stop the device and release the pty (same as :meth:`unplug`)."""
        self.unplug()

    close = stop

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()

    # ------------------------------------------------------------------ the device
    def _line(self) -> bytes:
        """One sample line with the configured faults (called with the lock held)."""
        rng = self._rng
        if self.garbage_rate and rng.random() < self.garbage_rate:
            self.n_garbage += 1
            return _GARBAGE[int(rng.integers(len(_GARBAGE)))] + self.terminator
        x = float(self.value_fn())
        if self.noise_m:
            x += float(rng.normal(0.0, self.noise_m))
        if self.outlier_rate and rng.random() < self.outlier_rate:
            self.n_outliers += 1
            x += self.outlier_m * (1.0 if rng.random() < 0.5 else -1.0)
        if self.encode is not None:
            body = self.encode(x)
        elif self.protocol == "volts":
            body = f"V={x * self.supply_volts / self.length_m:.{self.decimals}f}".encode()
        else:
            body = f"D={x * 1e3:.{self.decimals}f} mm".encode()
        if self.partial_rate and rng.random() < self.partial_rate:
            self.n_partial += 1
            return body[: int(rng.integers(1, max(2, len(body))))]
        self.n_lines += 1
        return body + self.terminator

    def _write(self, data: bytes) -> None:
        try:
            os.write(self._master, data)
        except BlockingIOError:
            self.n_dropped += 1  # nobody reads: the UART buffer overflows, data is lost
        except OSError as exc:
            if exc.errno not in (errno.EIO, errno.EBADF):
                raise
            self._stop.set()

    def _emit(self) -> None:
        with self._lock:
            if self._silent or self._stop.is_set():
                return
            data = bytes(self._pending) + self._line()
            self._pending.clear()
        self._write(data)

    def _serve(self) -> None:
        rbuf = bytearray()
        next_t = time.monotonic()
        while not self._stop.is_set():
            if self.mode == "stream":
                next_t += 1.0 / self.rate_hz
                self._emit()
                delay = next_t - time.monotonic()
                if delay > 0:
                    self._stop.wait(delay)
                else:
                    next_t = time.monotonic()
                continue
            try:
                ready, _, _ = select.select([self._master], [], [], 0.02)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            try:
                chunk = os.read(self._master, 4096)
            except BlockingIOError:
                continue
            except OSError:
                return
            rbuf.extend(chunk)
            while True:
                idx = min((i for i in (rbuf.find(b"\n"), rbuf.find(b"\r")) if i >= 0), default=-1)
                if idx < 0:
                    break
                cmd = bytes(rbuf[:idx]).strip()
                del rbuf[: idx + 1]
                if not cmd:
                    continue
                with self._lock:
                    self.n_requests += 1
                    silent = self._silent
                if silent:
                    continue
                if cmd == self.request:
                    self._emit()
                else:
                    self._write(b"ERR unknown command" + self.terminator)

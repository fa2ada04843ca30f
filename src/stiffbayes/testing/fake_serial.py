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
:class:`PoseGauge` is the same for a dial gauge (e · s along a fixed axis).

Timestamps (``timestamps=True``): each line starts with the device's own clock,
``T=<t_dev> `` with t_dev = ``clock_rate`` · (host monotonic time) + ``clock_skew_s``;
:meth:`backlog` sends a burst of old samples (stamped ``age_s`` ago, an old value: a
device that dumps its buffer late), :meth:`freeze` a stuck one repeating its last line,
:meth:`send_now` bytes left in the reader's input buffer. :class:`FakeSerialBox` is a multi-channel box on
one pty: each line carries every channel, ``[t_dev] v1 v2 ... vN`` (mm).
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

__all__ = ["FakeSerialDevice", "FakeSerialBox", "PoseWire", "PoseGauge"]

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


class PoseGauge(PoseWire):
    r"""A dial gauge along a fixed unit axis e (base frame) on a tool point, as a ``value_fn``.

    .. math:: x = e^T (R\,s_{tool} + p) - x_0

    (the reading model of :class:`stiffbayes.mechanics.sensors.DialGauge`, less the
    gauge's zero ``zero_m``).
    """

    def __init__(self, pose_fn: Callable[[], np.ndarray], axis_base, offset_tool=(0.0, 0.0, 0.0), zero_m: float = 0.0):
        super().__init__(pose_fn, np.zeros(3), offset_tool)
        e = np.asarray(axis_base, dtype=np.float64).reshape(3)
        self.axis_base = e / np.linalg.norm(e)
        self.zero_m = float(zero_m)

    def __call__(self) -> float:
        t = np.asarray(self.pose_fn(), dtype=np.float64).reshape(4, 4)
        return float(self.axis_base @ (t[:3, :3] @ self.offset_tool + t[:3, 3]) - self.zero_m)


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
    timestamps : prefix every line with the device clock ``T=<t_dev> `` (s, 6 decimals)
    clock_skew_s, clock_rate : the device clock, t_dev = clock_rate · monotonic() + clock_skew_s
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
        timestamps: bool = False,
        clock_skew_s: float = 0.0,
        clock_rate: float = 1.0,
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
        self.timestamps = bool(timestamps)
        self.clock_skew_s = float(clock_skew_s)
        self.clock_rate = float(clock_rate)
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._silent = False
        self._frozen = None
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
        allowed = {"noise_m", "outlier_rate", "outlier_m", "garbage_rate", "partial_rate", "value_fn", "rate_hz",
                   "clock_skew_s", "clock_rate"}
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

    def send_now(self, raw: bytes) -> None:
        """Write these bytes to the port at once (they wait in the reader's input buffer)."""
        self._write(bytes(raw))

    def freeze(self, on: bool = True) -> None:
        """A stuck device: keep sending its current line (same value, same timestamp) over and over."""
        with self._lock:
            self._frozen = (self._body(self._sample(), self.device_time()) + self.terminator) if on else None

    def device_time(self, host_t: float | None = None) -> float:
        """The device clock [s] at host monotonic time ``host_t`` (default now)."""
        return self.clock_rate * (time.monotonic() if host_t is None else host_t) + self.clock_skew_s

    def backlog(self, value, n: int, age_s: float, period_s: float = 0.002) -> None:
        """Send, before the next sample, ``n`` old samples of ``value`` (m; the box: one per
        channel), the newest stamped ``age_s`` ago and the others ``period_s`` apart."""
        now = time.monotonic() - float(age_s)
        lines = [self._body(value, self.device_time(now - (n - 1 - i) * period_s)) + self.terminator for i in range(int(n))]
        self.inject(b"".join(lines))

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
        if self._frozen is not None:
            return self._frozen
        if self.garbage_rate and rng.random() < self.garbage_rate:
            self.n_garbage += 1
            return _GARBAGE[int(rng.integers(len(_GARBAGE)))] + self.terminator
        x = self._sample()
        if self.noise_m:
            x = x + rng.normal(0.0, self.noise_m, np.shape(x) or None)
        if self.outlier_rate and rng.random() < self.outlier_rate:
            self.n_outliers += 1
            x = x + self.outlier_m * (1.0 if rng.random() < 0.5 else -1.0)
        body = self._body(x, self.device_time())
        if self.partial_rate and rng.random() < self.partial_rate:
            self.n_partial += 1
            return body[: int(rng.integers(1, max(2, len(body))))]
        self.n_lines += 1
        return body + self.terminator

    def _sample(self):
        return float(self.value_fn())

    def _body(self, x, t_dev: float) -> bytes:
        """One line (no terminator) encoding ``x`` [m], stamped ``t_dev`` when ``timestamps``."""
        if self.encode is not None:
            body = self.encode(x)
        elif self.protocol == "volts":
            body = f"V={x * self.supply_volts / self.length_m:.{self.decimals}f}".encode()
        else:
            body = f"D={x * 1e3:.{self.decimals}f} mm".encode()
        return f"T={t_dev:.6f} ".encode() + body if self.timestamps else body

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
                self._answer(cmd)

    def _answer(self, cmd: bytes) -> None:
        if cmd == self.request:
            self._emit()
        else:
            self._write(b"ERR unknown command" + self.terminator)


class FakeSerialBox(FakeSerialDevice):
    """A multi-channel gauge box on one pty: each line carries all channels.

    A line is ``[t_dev] v1 v2 ... vN`` (values in mm with ``decimals`` digits,
    separated by ``separator``; the device time first when ``timestamps``), streamed
    or sent in answer to ``request`` (``addressed``: ``<request><i>`` is answered by channel i's
    value alone, ``[t_dev] v_i``). ``value_fns[i]()`` is channel i+1's true value [m].
    The other arguments and faults are :class:`FakeSerialDevice`'s (noise is drawn per
    channel; an outlier or garbage line spoils the whole line).
    """

    def __init__(self, value_fns, *, separator: str = " ", addressed: bool = False, **kw):
        kw.setdefault("protocol", "distance")
        self.value_fns = list(value_fns)
        self.separator = separator
        self.addressed = bool(addressed)  # poll mode: "<request><i>" answered by channel i alone, "[t_dev] v_i"
        self._channel = None
        super().__init__(None, **kw)

    def _answer(self, cmd: bytes) -> None:
        tail = cmd[len(self.request):]
        if self.addressed and cmd.startswith(self.request) and tail.isdigit() and 1 <= int(tail) <= len(self.value_fns):
            self._channel = int(tail)
            try:
                self._emit()
            finally:
                self._channel = None
        elif self.addressed:
            self._write(b"ERR unknown channel" + self.terminator)
        else:
            super()._answer(cmd)

    def set_channel(self, i: int, fn) -> None:
        """Channel ``i`` (1-based) reads ``fn()`` from now on."""
        with self._lock:
            self.value_fns[int(i) - 1] = fn

    def _sample(self):
        if self._channel is not None:
            return float(self.value_fns[self._channel - 1]())
        return np.array([float(f()) for f in self.value_fns])

    def _body(self, x, t_dev: float) -> bytes:
        n = 1 if self._channel is not None else len(self.value_fns)
        fields = [f"{v * 1e3:.{self.decimals}f}" for v in np.broadcast_to(np.asarray(x, dtype=np.float64), (n,))]
        if self.timestamps:
            fields.insert(0, f"{t_dev:.6f}")
        return self.separator.join(fields).encode()

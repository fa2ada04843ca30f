"""The timing and fault engine the fake network trackers share (fake_natnet, fake_tracker_stream).

A :class:`TimedStream` takes one sample at ``rate_hz`` and delivers it ``latency_s``
(+ a backlog) later, through a heap of (send time, seq, data); its faults are the same
for every instrument: ``stale("freeze"|"replay")`` (the last sample repeated, the last
2 s resent), ``backlog(delay_s)``, ``clock_jump(dt_s)``, ``inject(raw)``, a
``garbage_rate`` and run-time ``set(...)``. A fake instrument supplies what differs:
its sample bytes (``_sample``), its garbage (``_garbage``), when it sends nothing
(``_quiet``), how it counts samples (``_counted``) and how due data leave (``_deliver``).
"""

from __future__ import annotations

import abc
import collections
import heapq
import threading
import time

import numpy as np


class TimedStream(abc.ABC):
    """Base of a fake instrument's sample stream (module docstring)."""

    #: the attributes :meth:`set` may change at run time
    SETTINGS = frozenset({"noise_m", "noise_rad", "latency_s", "garbage_rate", "pose_fn"})

    def _init_stream(self, rate_hz: float, latency_s: float, clock_offset_s: float, clock_rate: float, seed: int) -> None:
        self.rate_hz, self.latency_s = float(rate_hz), float(latency_s)
        self.clock_offset_s, self.clock_rate = float(clock_offset_s), float(clock_rate)
        self.garbage_rate = 0.0
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._stale: str | None = None
        self._backlog_s = 0.0
        self._jump = 0.0
        self._pending: list[bytes] = []
        self._history: collections.deque = collections.deque(maxlen=int(2 * self.rate_hz) + 1)
        self._outbox: list = []  # heap of (send time, seq, data)
        self._seq = 0
        self.n_garbage = 0
        self._t0 = time.monotonic()
        self._stop = threading.Event()

    # ----------------------------------------------------------------- control
    def set(self, **kw) -> None:
        """Change any of :attr:`SETTINGS` at run time."""
        with self._lock:
            for k, v in kw.items():
                if k not in self.SETTINGS:
                    raise ValueError(f"unknown setting {k!r} (known: {', '.join(sorted(self.SETTINGS))})")
                setattr(self, k, v)

    def stale(self, mode: str | None = "freeze") -> None:
        """``"freeze"``: repeat the last sample; ``"replay"``: resend the last 2 s of samples; None: live again."""
        if mode not in (None, "freeze", "replay"):
            raise ValueError(f"mode must be 'freeze', 'replay' or None, got {mode!r}")
        with self._lock:
            self._stale, self._replay, self._replay_i = mode, list(self._history), 0

    def backlog(self, delay_s: float) -> None:
        """From now on deliver every sample ``delay_s`` later than it was taken (0: on time)."""
        with self._lock:
            self._backlog_s = float(delay_s)

    def clock_jump(self, dt_s: float) -> None:
        """The instrument's clock jumps by ``dt_s`` (negative: back)."""
        with self._lock:
            self._jump += float(dt_s)

    def inject(self, raw: bytes) -> None:
        """Send these bytes to every client before the next sample."""
        with self._lock:
            self._pending.append(bytes(raw))

    def instrument_time(self, t_host: float | None = None) -> float:
        """The instrument's clock at host monotonic time ``t_host`` (default now) [s]."""
        t = time.monotonic() if t_host is None else t_host
        return self.clock_offset_s + self.clock_rate * (t - self._t0) + self._jump

    # ----------------------------------------------------------- the instrument's part
    @abc.abstractmethod
    def _quiet(self) -> bool:  # each fake's own
        ...

    @abc.abstractmethod
    def _garbage(self) -> bytes:  # each fake's own
        ...

    @abc.abstractmethod
    def _sample(self, t_exp: float) -> bytes:  # each fake's own
        ...

    @abc.abstractmethod
    def _counted(self) -> None:  # each fake's own
        ...

    @abc.abstractmethod
    def _deliver(self, due: list) -> None:  # each fake's own
        ...

    # ----------------------------------------------------------------- thread
    def _stream(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_t:
                next_t += 1.0 / self.rate_hz
                if next_t < now:
                    next_t = now + 1.0 / self.rate_hz
                self._tick(now)
            with self._lock:
                due = []
                while self._outbox and self._outbox[0][0] <= time.monotonic():
                    due.append(heapq.heappop(self._outbox)[2])
                wake = min(next_t, self._outbox[0][0]) if self._outbox else next_t
            if due:
                self._deliver(due)
            self._stop.wait(max(0.0, wake - time.monotonic()))

    def _tick(self, t_exp: float) -> None:
        with self._lock:
            pending, self._pending = self._pending, []
            if self._quiet():
                data = None
            elif self._stale == "freeze" and self._history:
                data = self._history[-1]
            elif self._stale == "replay" and self._replay:
                data = self._replay[self._replay_i % len(self._replay)]
                self._replay_i += 1
            elif self.garbage_rate and self._rng.random() < self.garbage_rate:
                self.n_garbage += 1
                data = self._garbage()
            else:
                try:
                    data = self._sample(t_exp)
                except Exception:  # noqa: BLE001 - the truth is unavailable (the fake controller stopped)
                    data = None
                if data is not None:
                    self._history.append(data)
                    self._counted()
            for raw in pending:
                self._seq += 1
                heapq.heappush(self._outbox, (time.monotonic(), self._seq, raw))
            if data is not None:
                self._seq += 1
                heapq.heappush(self._outbox, (t_exp + self.latency_s + self._backlog_s, self._seq, data))

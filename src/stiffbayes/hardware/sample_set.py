r"""Readings of several instruments that share one timestamp, and fresh samples only.

:func:`read_together` reads every sensor of an experiment at once (one thread each,
released together by a barrier) after the arm settled, and returns the readings with
the one host time at which they were all started: every sample of every sensor was
taken after it (each reader discards what it buffered before its ``read()`` was
called). The campaign loop reads its unloaded, loaded and bracketing readings
through it (:mod:`stiffbayes.campaign.loop`).

:class:`DeviceClock` estimates the offset of an instrument's own clock from the host's,
so that a streaming reader whose lines carry the device's timestamp can drop the
samples taken before the read began even when the device sends a backlog late
(:class:`stiffbayes.hardware.serial_sensor.SerialSensor`, ``timestamp = true``).
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Mapping

import numpy as np

__all__ = ["DeviceClock", "read_together"]


def read_together(sensors: Mapping[str, object]) -> tuple[dict[str, np.ndarray], float]:
    """Read all ``sensors`` concurrently; returns ``({name: reading (m,)}, t)``.

    Parameters
    ----------
    sensors : name -> an object with ``read() -> (m,)`` (a sensor backend; each read is
        bounded by its own time-out)

    Returns
    -------
    values : the readings, float64, in the order of ``sensors``
    t : the host wall-clock time (``time.time()``, s) at which the reads were started;
        every sample of every reading was taken after it

    Raises
    ------
    The first error (in the order of ``sensors``) any read raised, as it was raised
    (a :class:`~stiffbayes.errors.HardwareError` keeps its type and one-line message),
    after every read has ended: no reader is left running on a port.
    """
    names = list(sensors)
    t = time.time()
    if len(names) <= 1:  # nothing to synchronise
        return {nm: np.asarray(sensors[nm].read(), dtype=np.float64) for nm in names}, t
    barrier = threading.Barrier(len(names))
    values: dict = {}
    errors: dict = {}

    def work(nm):
        try:
            barrier.wait(timeout=5.0)  # released together: the reads begin within a scheduler tick
        except threading.BrokenBarrierError:
            pass
        try:
            values[nm] = np.asarray(sensors[nm].read(), dtype=np.float64)
        except BaseException as err:  # noqa: BLE001 - handed to the caller's thread below
            errors[nm] = err

    threads = [threading.Thread(target=work, args=(nm,), name=f"read {nm}", daemon=True) for nm in names]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    for nm in names:
        if nm in errors:
            raise errors[nm]
    return {nm: values[nm] for nm in names}, t


class DeviceClock:
    r"""The offset of an instrument's clock from the host's, from the lines it timestamps.

    .. math:: \hat o = \min_i \,(t^{rx}_i - t^{dev}_i) = o + \min_i \delta_i \;\ge\; o

    over the lines received in the last ``window_s`` seconds of host time (t^rx: when
    the line was read, host monotonic clock; δ_i ≥ 0 its transmission and buffering
    delay). A sample is fresh when t^dev + ô ≥ t_call (the host time of the read's
    call). ô overestimates the offset by the smallest delay seen, so a sample buffered
    longer than that looks older, never younger, than it is; only a sample taken less
    than the smallest delay before the call can pass. A constant latency cannot be told
    from a clock offset (one-way timestamps): a device that delays every line alike is
    judged by when its lines arrive. The estimate is trusted once the lines span
    ``min_span_s`` of host time (a backlog arriving in one burst alone is not enough).
    A device clock that jumps forward lowers ô at once; one that goes back (a reboot)
    makes every new sample look stale until the reader refuses the reading and calls
    :meth:`reset` (an old line stamped earlier than the last one is a backlog, not a reset).
    """

    def __init__(self, window_s: float = 30.0, min_span_s: float = 0.25):
        self.window_s = float(window_s)
        self.min_span_s = float(min_span_s)
        self.reset()

    def reset(self) -> None:
        """Forget every line (a reopened port may be another device)."""
        self._q: collections.deque = collections.deque()  # (t_rx, d), d increasing: the minimum first
        self._since = None

    def add(self, t_rx: float, t_dev: float) -> None:
        """One line: received at host time ``t_rx``, stamped ``t_dev`` by the device [s]."""
        # a sliding-window minimum (monotone deque): O(1) per line
        if self._since is None:
            self._since = t_rx
        d = t_rx - t_dev
        while self._q and self._q[-1][1] >= d:
            self._q.pop()
        self._q.append((t_rx, d))
        while self._q and t_rx - self._q[0][0] > self.window_s:
            self._q.popleft()

    def offset(self) -> tuple[float | None, float]:
        """``(ô, span_s)``: the estimate and the host time it covers; ``(None, 0.0)`` before any line."""
        if not self._q:
            return None, 0.0
        t_last = self._q[-1][0]
        return self._q[0][1], t_last - max(self._since, t_last - self.window_s)

    @property
    def trusted(self) -> bool:
        """True once the lines span ``min_span_s`` of host time."""
        return self.offset()[1] >= self.min_span_s

    def fresh(self, t_dev: float, t_call: float) -> bool:
        """Whether a sample stamped ``t_dev`` was taken at or after host time ``t_call``."""
        o, _ = self.offset()
        return o is not None and t_dev + o >= t_call

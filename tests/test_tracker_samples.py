"""TrackerSamples: the time-out of a read that waits for a reconnected stream's clock.

A read that reconnects (NatNet, a tracker's line stream) sees its first frame only after
the connection is made, and trusts the clock ``clock_warmup_s`` after that frame. The
time-out must count from that trust, or a slow reconnection fails a read whose samples
come in time (seen in CI on a loaded machine: all frames refused as "late").
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from stiffbayes.errors import HardwareError
from stiffbayes.hardware.tracker_samples import InstrumentClock, TrackerSamples

RATE_HZ = 120.0
OFFSET_S = 1234.5  # host minus instrument


def _stream(samples: TrackerSamples, start_at: float, stop: threading.Event) -> None:
    """Frames at RATE_HZ from host time ``start_at``, each stamped when it was taken."""
    while time.monotonic() < start_at and not stop.is_set():
        time.sleep(0.001)
    frame = 0
    while not stop.is_set():
        t = time.monotonic()
        frame += 1
        samples.push(t + 0.002, t - OFFSET_S, frame, np.array([float(frame), 0.0, 0.0]))
        time.sleep(1.0 / RATE_HZ)


def _run(delay_s: float, timeout_s: float):
    samples = TrackerSamples(InstrumentClock(latency_s=0.0, warmup_s=0.25))
    t_call = time.monotonic()
    counts0 = samples.counts()
    stop = threading.Event()
    th = threading.Thread(target=_stream, args=(samples, t_call + delay_s, stop), daemon=True)
    th.start()
    try:
        x = samples.take(10, t_call, timeout_s, who="tracker", max_bad=10, counts0=counts0)
        return x, time.monotonic() - t_call
    finally:
        stop.set()
        th.join()


def test_a_slow_reconnection_does_not_count_against_the_time_out():
    # first frame 0.4 s after the call, trusted 0.25 s later: 0.65 s > the 0.5 s time-out
    x, waited = _run(delay_s=0.4, timeout_s=0.5)
    assert x.shape == (10, 3)
    assert waited >= 0.65 - 0.02  # it waited for the clock's trust, not a shortcut
    assert np.all(np.diff(x[:, 0]) > 0)  # fresh frames in order


def test_a_silent_instrument_still_fails_at_the_time_out():
    t0 = time.monotonic()
    with pytest.raises(HardwareError, match="no sample arrived"):
        _run(delay_s=10.0, timeout_s=0.3)
    assert time.monotonic() - t0 < 1.5  # the time-out is not stretched when nothing arrives

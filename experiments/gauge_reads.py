"""Several gauges at once and fresh samples only: timings and a stale-data trial (real pyserial on ptys).

    .venv/bin/python experiments/gauge_reads.py        # ~30 s; writes experiments/results/gauge_reads.json

1. Three gauges on three ports (poll, 10 samples each; stream at 200 Hz, 10 samples):
   one after the other vs ``read_together``; and the three on one box (one acquisition).
2. A timestamped stream at 120 Hz, 5 samples: time from the call of ``read()`` to its
   return, first read (the device clock's offset needs 0.25 s of lines) and later ones.
3. Stale data: 200 trials, each with a random device-clock skew (±1e4 s) and drift
   (±200 ppm); the arm "moves" (the value changes by 10 mm) and, once the read began,
   the device sends a backlog of 50-400 samples of the old pose stamped 5-500 ms before
   the call. Counted: readings correct (within 1 um of the new pose), refused, wrong.
   (Changing the skew of a running device is a clock jump: a line stamped by the old clock
   that arrives after the reset makes the new one look stale, and the reader refuses the
   reading until its estimate is reset; the trial waits 50 ms before it resets.)
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np

from stiffbayes.errors import HardwareError
from stiffbayes.hardware.sample_set import read_together
from stiffbayes.hardware.serial_box import SerialBoxChannel
from stiffbayes.hardware.serial_sensor import SerialSensor
from stiffbayes.testing.fake_serial import FakeSerialBox, FakeSerialDevice

OUT = Path(__file__).parent / "results" / "gauge_reads.json"
TIMED = {"preset": "distance", "timestamp": True}


def timed(fn, k=5):
    ts = []
    for _ in range(k):
        t0 = time.monotonic()
        fn()
        ts.append(time.monotonic() - t0)
    return float(np.median(ts))


def three_ports(mode):
    kw = dict(mode="poll", request=b"R") if mode == "poll" else dict(rate_hz=200.0)
    devs = [FakeSerialDevice(lambda v=v: v, protocol="distance", **kw) for v in (0.01, 0.02, 0.03)]
    sensors = {f"g{i}": SerialSensor(d.port, protocol="distance", request="R" if mode == "poll" else None, n_average=10)
               for i, d in enumerate(devs)}
    try:
        seq = timed(lambda: [s.read() for s in sensors.values()])
        tog = timed(lambda: read_together(sensors))
    finally:
        for s in sensors.values():
            s.close()
        for d in devs:
            d.stop()
    return {"sequential_s": seq, "together_s": tog}


def box():
    with FakeSerialBox([lambda: 0.01, lambda: 0.02, lambda: 0.03], rate_hz=200.0) as b:
        chans = {f"g{i}": SerialBoxChannel.from_config({"port": b.port, "channels": 3, "channel": i, "n_average": 10})
                 for i in (1, 2, 3)}
        try:
            return {"together_s": timed(lambda: read_together(chans))}
        finally:
            for c in chans.values():
                c.close()


def latency_120hz():
    with FakeSerialDevice(lambda: 0.01, protocol="distance", timestamps=True, clock_skew_s=500.0, rate_hz=120.0) as dev:
        with SerialSensor(dev.port, protocol=TIMED, n_average=5, timeout=0.5) as s:
            t0 = time.monotonic()
            s.read()
            first = time.monotonic() - t0
            later = [timed(s.read, 1) for _ in range(20)]
    return {"first_read_s": first, "later_median_s": float(np.median(later)), "later_max_s": float(np.max(later))}


def stale_trials(n=200, seed=0):
    rng = np.random.default_rng(seed)
    pose = {"x": 0.0}
    counts = {"correct": 0, "refused": 0, "wrong": 0}
    stale_seen, refusals = [], []
    with FakeSerialDevice(lambda: pose["x"], protocol="distance", timestamps=True, rate_hz=500.0, decimals=6) as dev:
        s = SerialSensor(dev.port, protocol=TIMED, n_average=5, timeout=1.0)
        for _ in range(n):
            dev.set(clock_skew_s=float(rng.uniform(-1e4, 1e4)), clock_rate=float(1 + rng.uniform(-2e-4, 2e-4)))
            time.sleep(0.05)  # the lines stamped by the old clock reach the input buffer (the read flushes them)
            s.clock.reset()  # a new clock: estimated afresh
            pose["x"] = 0.01
            s.read()
            pose["x"] = 0.02
            dev.silence()
            dev.backlog(0.01, int(rng.integers(50, 400)), age_s=float(rng.uniform(0.005, 0.5)))
            timer = threading.Timer(0.03, dev.silence, (False,))
            timer.start()
            try:
                r = s.read()[0]
                counts["correct" if abs(r - 0.02) < 1e-6 else "wrong"] += 1
                stale_seen.append(s.last_stats["n_stale"])
            except HardwareError as err:
                counts["refused"] += 1
                refusals.append(str(err))
            timer.join()  # the device speaks again before the next trial
        s.close()
    return {**counts, "trials": n, "median_stale_dropped": float(np.median(stale_seen)) if stale_seen else None,
            "refusals": refusals[:5]}


def main():
    res = {"three_ports_poll": three_ports("poll"), "three_ports_stream_200hz": three_ports("stream"), "box_stream_200hz": box(),
           "timestamped_120hz_n5": latency_120hz(), "stale_backlog_trials": stale_trials()}
    OUT.parent.mkdir(exist_ok=True)
    OUT.write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()

"""What every measured experiment does, whichever cycle measures it: settle, read, store.

The loop's per-experiment cycle (:func:`stiffbayes.campaign.loop._measure`) and the load
batches (:class:`stiffbayes.campaign.batch_plan.BatchRunner`) share these, so that a batch's
experiment is settled, read and stored exactly as a single one.
"""

from __future__ import annotations

import time

import numpy as np

from stiffbayes.errors import HardwareError

__all__ = ["settle", "read_all", "record_differential"]


def settle(robot, settings) -> None:
    """Wait until the robot reports steady (``settle_timeout_s`` at most), then ``dwell_s``."""
    t0 = time.monotonic()
    while not robot.is_steady():
        if time.monotonic() - t0 > settings.settle_timeout_s:
            raise HardwareError(f"robot not steady after {settings.settle_timeout_s:g} s; campaign stopped")
        time.sleep(0.05)
    if settings.dwell_s > 0:
        time.sleep(settings.dwell_s)


def read_all(sensors) -> dict:
    """Every sensor of the experiment read at once, after the settle (:func:`stiffbayes.hardware.sample_set.read_together`)."""
    from stiffbayes.hardware.sample_set import read_together

    values, _t = read_together(sensors)
    return values


def record_differential(store, rig, idx: int, unloaded: dict, loaded: dict) -> None:
    """Store each sensor's reading of experiment ``idx`` (one committed transaction each).

    Stored as read (unloaded, loaded) where the readings difference linearly, else (pose
    tracker rotations) as (0, differential): the value column is the differential reading
    of :func:`stiffbayes.mechanics.sensors.differential` either way.
    """
    from stiffbayes.mechanics.sensors import differential

    for nm, lo in loaded.items():
        sensor, un = rig.sensors[nm], unloaded[nm]
        d = np.asarray(differential(sensor, un, lo), dtype=np.float64)
        if np.allclose(lo - un, d, rtol=0, atol=1e-15):
            store.record_reading(idx, nm, un, lo, sigma=sensor.sigma)
        else:
            store.record_reading(idx, nm, np.zeros_like(d), d, sigma=sensor.sigma)

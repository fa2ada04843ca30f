r"""Measured loads in a campaign: the force meter zeroed before each load, read under it, stored.

When the backends have a force meter (:attr:`stiffbayes.hardware.bundle.Backends.force_meter`),
every experiment of :func:`stiffbayes.campaign.loop._measure` does::

    settle unloaded -> read the sensors -> zero(meter) -> apply the load -> settle
      -> read the sensors -> read(meter) -> remove the load
      -> store the readings, then the measured wrench and its sd on the experiment row

(:func:`zero`, :func:`read`, :func:`record`). The nominal ``wrench`` (the load's
:func:`~stiffbayes.mechanics.loads.wrench_base` at the actual pose) is kept beside the
measurement; the measurement table (:meth:`stiffbayes.campaign.store.CampaignStore.readings_table`)
carries the measured one in ``fx_N .. mz_Nm`` and its sd in ``sd_fx_N .. sd_mz_Nm``.

A meter comes from

- a real rig's ``[hardware.force_meter]`` table (``driver`` = an installed entry point:
  ``ur-wrist-ft``, ``ati-netft``, ``modbus-loadcell``; :func:`check_force_meter` validates
  its keys before anything opens, :func:`open_force_meter` opens it once the robot is
  connected), wrapped in :class:`GuardedForceMeter`;
- a simulated rig's ``[simulation] force_meter = {sigma_force = 3.5, sigma_moment = 0.2}``
  (:func:`simulation_force_meter`: :class:`stiffbayes.hardware.sim.SimulatedForceMeter`).
"""

from __future__ import annotations

import math

import numpy as np

from stiffbayes.errors import ConfigurationError, HardwareError
from stiffbayes.hardware.config import LinkLost, MeasurementInterrupted
from stiffbayes.hardware.drivers import resolve_driver

__all__ = ["GuardedForceMeter", "check_force_meter", "open_force_meter", "simulation_force_meter",
           "sim_force_meter_table", "zero", "read", "record"]

_SIM_KEYS = ("sigma_force", "sigma_moment", "seed", "bias_force", "bias_moment")


# ================================================================ real rigs
def _factory(hw, allow):
    t = dict(hw.force_meter)
    driver = t.pop("driver")
    w = f"{hw.where} [hardware.force_meter]"
    factory = resolve_driver(driver, w, allow=allow)
    if getattr(factory, "from_config", None) is None:
        raise ConfigurationError(f"{w}: driver {driver!r} has no from_config(table, where=, open=) (a force-meter driver)")
    return factory, t, w


def check_force_meter(hw, allow=()) -> None:
    """Validate the rig's ``[hardware.force_meter]`` keys with its driver (``open=False``); opens nothing."""
    if hw.force_meter is None:
        return
    factory, t, w = _factory(hw, allow)
    factory.from_config(t, where=w, open=False)


def open_force_meter(hw, robot, allow=()):
    """The rig's force meter, opened (``from_config(..., open=True, robot=robot)``), behind
    a :class:`GuardedForceMeter` on ``robot`` (the :class:`~stiffbayes.hardware.guard.GuardedRobot`);
    None when the rig declares none."""
    if hw.force_meter is None:
        return None
    factory, t, w = _factory(hw, allow)
    return GuardedForceMeter(factory.from_config(t, where=w, open=True, robot=robot), robot, w)


class GuardedForceMeter:
    """A force meter whose loaded reading is refused across a robot-link fault.

    :meth:`zero` records the guard's fault epoch; :meth:`read` checks, before and after
    the meter reads, that the link is live and the epoch unchanged (a drop, a stale
    stream, a stop or a silent reconnection since the zero), else
    :class:`~stiffbayes.hardware.config.MeasurementInterrupted`: the experiment is redone.
    The meter's own faults (a silent box, garbage, a server gone) stay HardwareErrors
    naming its table: the campaign stops with that line, and resumes once it is fixed.
    """

    def __init__(self, meter, guard, where: str):
        self.meter, self.guard, self.where = meter, guard, where
        self.needs_nominal = bool(getattr(meter, "needs_nominal", False))
        self._epoch = None

    def _live(self, what: str) -> None:
        try:
            self.guard.check_live(what)
        except LinkLost as err:
            raise self._interrupted(err) from None
        if self._epoch is not None and self.guard.epoch() != self._epoch:
            raise self._interrupted(None)

    def _interrupted(self, cause) -> MeasurementInterrupted:
        why = f" ({cause})" if cause is not None else ""
        return MeasurementInterrupted(f"{self.where}: the robot link was interrupted between the zero and the loaded "
                                      f"reading{why}; the readings of this experiment are discarded and it is redone")

    def zero(self) -> None:
        self._epoch = None
        self._live("zeroing the force meter")
        self._epoch = self.guard.epoch()
        call = getattr(self.guard, "_call", None)
        if call is not None and getattr(self.meter, "on_robot_link", False):
            call("zeroFtSensor", self.meter.zero)  # a UR command failing on a dead link is a link fault
        else:
            self.meter.zero()  # the meter's own faults stay its own (one line naming its table)

    def read(self, **kw):
        if self._epoch is None:
            raise HardwareError(f"{self.where}: read before zero")
        self._live("the force meter's loaded reading")
        out = self.meter.read(**kw)  # its robot calls (ur-wrist-ft) go through the guard's fault translation
        self._live("the force meter's loaded reading")
        return out

    def close(self) -> None:
        self.meter.close()


# ================================================================ simulation
def sim_force_meter_table(t, where: str) -> dict:
    """Validate ``[simulation] force_meter`` (``sigma_force`` [N], ``sigma_moment`` [N m], ``seed``,
    ``bias_force``, ``bias_moment``; a table, possibly empty: the defaults 3.5 N, 0.2 N m)."""
    if not isinstance(t, dict):
        raise ConfigurationError(f"{where}: key 'force_meter' must be a table (sigma_force, sigma_moment), got {t!r}")
    unknown = sorted(set(t) - set(_SIM_KEYS))
    if unknown:
        raise ConfigurationError(f"{where}: unknown key 'force_meter.{unknown[0]}' (known: {', '.join(_SIM_KEYS)})")
    out = {}
    for k in _SIM_KEYS:
        if k not in t:
            continue
        v = t[k]
        if k == "seed":
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigurationError(f"{where}: key 'force_meter.seed' must be an integer >= 0, got {v!r}")
            out[k] = int(v)
        elif isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ConfigurationError(f"{where}: key 'force_meter.{k}' must be a number >= 0, got {v!r}")
        else:
            out[k] = float(v)
    return out


def simulation_force_meter(robot, table: dict | None, seed: int):
    """The simulated rig's meter (None without ``[simulation] force_meter``)."""
    if table is None:
        return None
    from stiffbayes.hardware.sim import SimulatedForceMeter

    t = dict(table)
    s = t.pop("seed", None)
    return SimulatedForceMeter(robot, seed=np.random.SeedSequence([int(seed), 0xF0CE]) if s is None else s, **t)


# ================================================================ the loop's calls
def zero(backends):
    """Zero the backends' force meter (the arm settled, unloaded); returns it, or None."""
    meter = getattr(backends, "force_meter", None)
    if meter is not None:
        meter.zero()
    return meter


def read(meter, robot, load, q) -> tuple[np.ndarray, np.ndarray] | None:
    """The meter's (wrench (6,), sd (6,)) under the load, or None without a meter.

    A 1-axis meter (``needs_nominal``) is given the load's nominal wrench at ``q``.
    Raises HardwareError (one line) for a reading that is not 6 finite values with
    positive finite sds: nothing wrong reaches the store.
    """
    if meter is None:
        return None
    if getattr(meter, "needs_nominal", False):
        from stiffbayes.mechanics.loads import wrench_base

        w, sd = meter.read(nominal_wrench=np.asarray(wrench_base(robot, load, q), dtype=np.float64))
    else:
        w, sd = meter.read()
    w = np.asarray(w, dtype=np.float64).reshape(-1)
    sd = np.asarray(sd, dtype=np.float64).reshape(-1)
    if w.shape != (6,) or sd.shape != (6,) or not (np.all(np.isfinite(w)) and np.all(np.isfinite(sd)) and np.all(sd >= 0)):
        raise HardwareError(f"force meter {type(getattr(meter, 'meter', meter)).__name__}: expected a wrench (6,) and sds (6,) "
                            f"finite and >= 0, got {w.tolist()} / {sd.tolist()}")
    return w, sd


def record(store, experiment: int, measured) -> None:
    """Store ``measured`` = (wrench, sd) on the experiment's row (nothing when None)."""
    if measured is not None:
        store.record_measured_load(experiment, measured[0], measured[1])

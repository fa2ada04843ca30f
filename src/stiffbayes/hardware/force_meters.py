r"""What the force meters of ``[hardware.force_meter]`` share: key checks, and a 1-axis force as a wrench.

A force meter measures the load a campaign applies (:attr:`stiffbayes.hardware.bundle.Backends.force_meter`):
``zero()`` with the arm settled and unloaded just before the load goes on, then
``read() -> (wrench (6,), sd (6,))`` after the load is on and the arm settled: [f; m]
at the TCP, base frame, N and N m, and the standard deviation of each component.
The drivers (entry points of the group ``stiffbayes.drivers``, each a class with
``from_config(table, *, where, open, robot=None)``):

- ``ur-wrist-ft``: the UR e-Series wrist F/T through ur_rtde (:mod:`stiffbayes.hardware.ur_ft`);
- ``ati-netft``: an ATI Net F/T box over UDP RDT (:mod:`stiffbayes.hardware.netft`);
- ``modbus-loadcell``: a 1-axis load-cell amplifier over Modbus TCP / RTU
  (:mod:`stiffbayes.hardware.modbus_cell`).

A 1-axis meter (a load cell in the pull's cable) measures the pull's magnitude F
only; it declares ``needs_nominal = True`` and its ``read(nominal_wrench=w0)`` is
given the load's nominal wrench w0 = [f0; m0] at the pose (the campaign computes it,
:func:`stiffbayes.mechanics.loads.wrench_base`). The cell sits in the cable, so the
pull keeps its nominal line of action (direction u = f0/|f0| and the attachment
point, hence m0 = r × f0): the measured wrench is w0 scaled by F/|f0|,
:func:`wrench_from_magnitude`, with sd(w_i) = σ_F |w0_i| / |f0| (the only uncertain
number is F; its components are fully correlated, the sd of each is reported).
"""

from __future__ import annotations

import math

import numpy as np

from stiffbayes.errors import ConfigurationError, HardwareError

__all__ = ["check_keys", "number", "integer", "wrench_from_magnitude"]


def check_keys(table, known, where: str) -> dict:
    """``table`` as a dict; a ConfigurationError naming ``where`` for an unknown key."""
    if not isinstance(table, dict):
        raise ConfigurationError(f"{where}: expected a table, got {type(table).__name__}")
    unknown = sorted(set(table) - set(known) - {"driver"})
    if unknown:
        raise ConfigurationError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")
    return dict(table)


def number(t, key, where, default, *, positive=True, lo=None, hi=None) -> float:
    """A finite float from ``t[key]`` (``default`` when absent), within bounds."""
    if key not in t:
        return default
    v = t[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigurationError(f"{where}: key {key!r} must be a finite number, got {v!r}")
    if positive and not v > 0:
        raise ConfigurationError(f"{where}: key {key!r} must be > 0, got {v!r}")
    if lo is not None and v < lo:
        raise ConfigurationError(f"{where}: key {key!r} must be >= {lo:g}, got {v!r}")
    if hi is not None and v > hi:
        raise ConfigurationError(f"{where}: key {key!r} must be <= {hi:g}, got {v!r}")
    return float(v)


def integer(t, key, where, default, *, lo=0, hi=None) -> int:
    """An int from ``t[key]`` (``default`` when absent), ``lo <= v <= hi``."""
    if key not in t:
        return default
    v = t[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < lo or (hi is not None and v > hi):
        rng = f">= {lo}" + ("" if hi is None else f" and <= {hi}")
        raise ConfigurationError(f"{where}: key {key!r} must be an integer {rng}, got {v!r}")
    return int(v)


def wrench_from_magnitude(force_n: float, sd_n: float, nominal_wrench, where: str) -> tuple[np.ndarray, np.ndarray]:
    r"""The wrench of a pull whose magnitude was measured, on its nominal line of action.

    .. math:: w = w_0 \, F / \lVert f_0 \rVert, \qquad \mathrm{sd}(w_i) = \sigma_F\, |w_{0,i}| / \lVert f_0 \rVert

    Parameters
    ----------
    force_n : measured magnitude F [N] (along the nominal direction; negative: pushing)
    sd_n : its standard deviation σ_F [N]
    nominal_wrench : (6,) the load's nominal [f0; m0] at the TCP, base frame
    where : for messages

    Raises HardwareError when there is no nominal force to scale (a zero load).
    """
    w0 = np.asarray(nominal_wrench, dtype=np.float64).reshape(6)
    f0 = float(np.linalg.norm(w0[:3]))
    if not f0 > 0:
        raise HardwareError(f"{where}: the load's nominal force is zero; a 1-axis force meter cannot orient its reading")
    return w0 * (float(force_n) / f0), np.abs(w0) * (float(sd_n) / f0)

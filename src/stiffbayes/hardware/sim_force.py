r"""A simulated force/torque meter: what measures the applied load on a simulated rig.

:class:`SimulatedForceMeter` reads the *true* wrench the load exerts at the TCP
(base frame, at the deflected pose; :meth:`stiffbayes.hardware.sim.SimulatedRobot.tcp_wrench`,
which includes the simulator's load errors: a pull that lost a few percent over a
pulley, a mass that is not what its label says), plus Gaussian noise, like the UR
e-Series wrist F/T (±3.5 N force precision) or a load cell:

    w_read = w_true + b − b_zero + ε,   ε ~ N(0, diag(σ²)),

with σ = (σ_f, σ_f, σ_f, σ_m, σ_m, σ_m). ``b`` is the sensor's bias (drawn once,
``bias_force`` / ``bias_moment`` sd) and ``b_zero`` what :meth:`zero` recorded (the
bias plus whatever load was on then: zero it unloaded). ``read`` returns the reading
and σ: the contract of :attr:`stiffbayes.hardware.bundle.Backends.force_meter`.

The noise stream is spawned from the rig's seed unless ``seed`` is given, so a
campaign is reproducible for a seed. It does not import the simulator (the
simulator re-exports it); any robot backend with ``tcp_wrench()`` and
``spawn_seed()`` can be measured.
"""

from __future__ import annotations

import math

import numpy as np

from stiffbayes.errors import ConfigurationError, HardwareError

__all__ = ["SimulatedForceMeter"]


def _sd(v, name) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v) or v < 0:
        raise ConfigurationError(f"argument {name!r} must be a finite number >= 0, got {v!r}")
    return float(v)


class SimulatedForceMeter:
    """A wrist F/T sensor or load cell on a simulated rig.

    Parameters
    ----------
    robot : SimulatedRobot (anything with ``tcp_wrench()`` and ``spawn_seed()``)
    sigma_force : float, sd [N] of each force component of one reading (default 3.5,
        the UR e-Series F/T's stated precision)
    sigma_moment : float, sd [N m] of each moment component (default 0.2)
    seed : int or SeedSequence, optional (default: spawned from the rig's seed)
    bias_force, bias_moment : float, sd [N, N m] of the sensor's bias, drawn once
        (default 0: an ideal zero); :meth:`zero` removes it
    """

    def __init__(self, robot, sigma_force=3.5, sigma_moment=0.2, seed=None, *, bias_force=0.0, bias_moment=0.0):
        if not callable(getattr(robot, "tcp_wrench", None)):
            raise ConfigurationError(f"argument 'robot': expected a robot backend with tcp_wrench(), got {type(robot).__name__}")
        sf, sm = _sd(sigma_force, "sigma_force"), _sd(sigma_moment, "sigma_moment")
        bf, bm = _sd(bias_force, "bias_force"), _sd(bias_moment, "bias_moment")
        if seed is None:
            spawn = getattr(robot, "spawn_seed", None)
            seed = spawn() if callable(spawn) else 0
        self.robot = robot
        self.sd = np.array([sf, sf, sf, sm, sm, sm])
        self._rng = np.random.default_rng(seed)
        scale = np.array([bf, bf, bf, bm, bm, bm])
        self._bias = self._rng.normal(0.0, 1.0, 6) * scale
        self._zero = np.zeros(6)
        self._closed = False
        self._cache = None
        self.n_reads = 0

    def _true(self) -> np.ndarray:
        if self._closed:
            raise HardwareError("simulated force meter: read after close()")
        version = getattr(self.robot, "_version", None)  # the simulator's state counter: one wrench per state
        if version is None or self._cache is None or self._cache[0] != version:
            self._cache = (version, np.asarray(self.robot.tcp_wrench(), dtype=np.float64).reshape(6))
        return self._cache[1].copy()

    def zero(self) -> None:
        """Tare: the next readings are relative to the wrench on the sensor now (the bias,
        plus any load applied now; call it unloaded and settled). Noise-free (a tare
        averages many samples)."""
        self._zero = self._true() + self._bias

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """``(wrench (6,), sd (6,))``: [f; m] at the TCP in the base frame [N, N m] (the
        true applied wrench plus the bias left after :meth:`zero` plus N(0, sd²) noise),
        and each component's standard deviation."""
        w = self._true() + self._bias - self._zero + self._rng.normal(0.0, 1.0, 6) * self.sd
        self.n_reads += 1
        return w, self.sd.copy()

    def close(self) -> None:
        """Release the meter; later reads raise :class:`HardwareError`."""
        self._closed = True

    def __repr__(self) -> str:
        return f"SimulatedForceMeter(sigma_force={self.sd[0]:g}, sigma_moment={self.sd[3]:g})"

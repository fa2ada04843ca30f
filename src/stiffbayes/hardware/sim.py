r"""The simulated rig: the embedded default robot and sensor backends (DESIGN §10).

:class:`SimulatedRobot` holds a *true* joint stiffness that the estimator never
sees (kept private; :meth:`SimulatedRobot.reveal_truth` is for tests and
benchmarks). Its physics is the exact elastostatic model of
:func:`stiffbayes.mechanics.elastostatics.deflection_exact`: the controller holds the motor
side at the commanded q (what ``actual_q`` reports, like the UR's motor encoders) and
the link side settles at q + δq with

    K δq = J(q+δq)ᵀ w(q+δq) + τ_g(q+δq)

under the current load and, unless ``gravity=False``, the links' own weight.
``tcp_pose`` is the true, deflected TCP pose.

:class:`SimulatedSensor` reads a sensor model (:mod:`stiffbayes.mechanics.sensors`) at the
true deflected configuration and adds Gaussian noise of standard deviation σ/√2
per absolute reading, so that a differential reading (loaded − unloaded, the
``value`` of the measurement table) has standard deviation σ: the sensor's σ is
the sd of one differential value. For the pose tracker the rotation noise is a
small base-frame rotation exp([ε]×) R with ε ~ N(0, σ²/2 I).

Everything is deterministic for a seed (NumPy ``default_rng``; sensor streams are
spawned from the robot's seed unless given their own).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from stiffbayes.errors import ConfigurationError, HardwareError, SafetyError
from stiffbayes.kinematics.chain import fk
from stiffbayes.kinematics.robot import Robot
from stiffbayes.mechanics.elastostatics import deflection_exact
from stiffbayes.mechanics.loads import ForcePull, HangingMass, wrench_base
from stiffbayes.mechanics.sensors import (
    PoseTracker,
    Sensor,
    differential,
    matrix_from_rotvec,
    reading,
    rotvec_from_matrix,
)

__all__ = ["SimulatedRobot", "SimulatedSensor"]


class SimulatedRobot:
    """A simulated arm with hidden true joint stiffness (the embedded default backend).

    Parameters
    ----------
    robot : Robot
    k_true : (n,) true joint stiffness [Nm/rad], > 0 (hidden from the estimator)
    seed : int, seed of every random stream of the rig (positioning, sensors)
    gravity : bool, include the links' weight in the physics (default True)
    q_noise : float, sd [rad] of the positioning error: after ``move_joints(q)`` the
        motor side sits at q + N(0, q_noise²) per joint, and ``actual_q`` reports
        where it really is (the campaign should store ``actual_q``, not the command)
    q_start : (n,), optional, initial motor-side configuration (default: 0 clipped
        into the joint limits)
    """

    def __init__(self, robot, k_true, *, seed=0, gravity=True, q_noise=0.0, q_start=None):
        if not isinstance(robot, Robot):
            raise ConfigurationError(f"argument 'robot': expected a Robot, got {type(robot).__name__}")
        n = robot.n_joints
        k = _vector(k_true, "k_true", n)
        if np.any(k <= 0):
            raise ConfigurationError(f"argument 'k_true': stiffness must be > 0, joint {int(np.argmax(k <= 0)) + 1} is {k[np.argmax(k <= 0)]}")
        if not np.isfinite(q_noise) or q_noise < 0:
            raise ConfigurationError(f"argument 'q_noise' must be finite and >= 0, got {q_noise}")
        self.robot = robot
        self.__k_true = k.copy()
        self.gravity = bool(gravity)
        self.q_noise = float(q_noise)
        self._seeds = np.random.SeedSequence(int(seed))
        self._rng = np.random.default_rng(self._seeds.spawn(1)[0])
        lower, upper = np.asarray(robot.lower), np.asarray(robot.upper)
        q0 = np.clip(np.zeros(n), lower, upper) if q_start is None else _vector(q_start, "q_start", n)
        self._check_limits(q0, "q_start")
        self._q = q0
        self._load = None
        self._closed = False
        self._stopped = False
        self._version = 0  # bumped whenever the physical state changes
        self._cache: tuple[int, np.ndarray] | None = None
        self.n_moves = 0

    # ----------------------------------------------------------------- internals
    def _alive(self, what: str) -> None:
        if self._closed:
            raise HardwareError(f"simulated robot: {what} after close()")

    def _check_limits(self, q, name):
        lower, upper = np.asarray(self.robot.lower), np.asarray(self.robot.upper)
        bad = (q < lower) | (q > upper)
        if np.any(bad):
            j = int(np.argmax(bad))
            raise SafetyError(
                f"argument {name!r}: joint {j + 1} at {q[j]:.6g} rad is outside its limits [{lower[j]:.6g}, {upper[j]:.6g}]"
            )

    def _changed(self) -> None:
        self._version += 1
        self._cache = None

    def _link_q(self) -> np.ndarray:
        """True link-side configuration q + δq under the current load (and gravity)."""
        if self._cache is None or self._cache[0] != self._version:
            dq = deflection_exact(self.robot, self._q, self._load, self.__k_true, gravity=self.gravity)
            self._cache = (self._version, self._q + np.asarray(dq))
        return self._cache[1]

    # ------------------------------------------------------------ robot interface
    def move_joints(self, q, speed=None, acceleration=None) -> None:
        """Move the motor side to ``q`` [rad] (instantaneous; ``speed`` [rad/s] and
        ``acceleration`` [rad/s²] are checked, then ignored)."""
        self._alive("move_joints")
        n = self.robot.n_joints
        q = _vector(q, "q", n)
        self._check_limits(q, "q")
        for name, v in (("speed", speed), ("acceleration", acceleration)):
            if v is not None and (not np.isfinite(v) or v <= 0):
                raise ConfigurationError(f"argument {name!r} must be a positive number, got {v}")
        vmax = float(np.max(np.asarray(self.robot.velocity_max)))
        if speed is not None and speed > vmax:
            raise SafetyError(f"argument 'speed': {speed} rad/s exceeds the fastest joint's limit {vmax} rad/s")
        if self.q_noise > 0:
            q = q + self._rng.normal(0.0, self.q_noise, n)
        self._q = q
        self._stopped = False
        self.n_moves += 1
        self._changed()

    def actual_q(self) -> np.ndarray:
        """Motor-side joint positions [rad] (what the motor encoders report), shape (n,)."""
        self._alive("actual_q")
        return self._q.copy()

    def tcp_pose(self) -> np.ndarray:
        """True (deflected) TCP pose in the base frame, 4x4."""
        self._alive("tcp_pose")
        return np.asarray(fk(self.robot, self._link_q()))

    def tcp_wrench(self) -> np.ndarray:
        """Wrench [f; m] the current load exerts at the TCP (base frame, deflected pose), (6,)."""
        self._alive("tcp_wrench")
        return np.asarray(wrench_base(self.robot, self._load, self._link_q()))

    def is_steady(self) -> bool:
        """The simulated arm settles instantly: True while open."""
        self._alive("is_steady")
        return True

    def stop(self) -> None:
        """Stop motion (nothing moves in between commands in simulation)."""
        self._alive("stop")
        self._stopped = True

    def close(self) -> None:
        """Release the rig; any later call raises :class:`HardwareError`."""
        self._closed = True

    # -------------------------------------------------------------- load handling
    @property
    def current_load(self):
        """The load now applied (``None`` when unloaded)."""
        return self._load

    def apply_load(self, load) -> None:
        """Apply a load case (the simulated rig hangs the mass / pulls the cable)."""
        self._alive("apply_load")
        if not isinstance(load, (HangingMass, ForcePull)):
            raise ConfigurationError(f"argument 'load': expected HangingMass or ForcePull, got {type(load).__name__}")
        if self._load is not None:
            raise HardwareError("simulated robot: a load is already applied; remove_load() first")
        pay, cap = float(load.payload_kg), float(self.robot.payload_max)
        if cap > 0 and pay > cap:
            raise SafetyError(f"argument 'load': payload {pay} kg exceeds {self.robot.name!r}'s rating of {cap} kg")
        self._load = load
        self._changed()

    def remove_load(self) -> None:
        """Take the load off (no-op when unloaded)."""
        self._alive("remove_load")
        if self._load is not None:
            self._load = None
            self._changed()

    # -------------------------------------------------------------------- helpers
    def reveal_truth(self) -> np.ndarray:
        """The true joint stiffness [Nm/rad] (tests and benchmarks only, never the estimator)."""
        return self.__k_true.copy()

    def spawn_seed(self) -> np.random.SeedSequence:
        """A fresh, deterministic child seed of this rig (for sensors)."""
        return self._seeds.spawn(1)[0]

    def sensor(self, sensor, *, seed=None, sigma=None) -> "SimulatedSensor":
        """A :class:`SimulatedSensor` reading ``sensor`` on this rig."""
        return SimulatedSensor(self, sensor, seed=seed, sigma=sigma)

    def measure(self, q, load, sensor):
        """One experiment like a real rig: move, read unloaded, apply the load, read, remove it.

        ``sensor`` is a :class:`SimulatedSensor` (or anything with ``read()``), a sensor
        model (wrapped in a fresh SimulatedSensor seeded from this rig), or a list /
        dict of them (read at the same states). Returns ``(unloaded, loaded)``
        absolute readings (arrays, or lists / dicts of arrays); the differential is
        :func:`stiffbayes.mechanics.sensors.differential`.
        """
        self._alive("measure")
        if self._load is not None:
            raise HardwareError("simulated robot: measure() needs an unloaded rig; remove_load() first")
        if isinstance(sensor, dict):
            backends = {k: self._as_backend(v) for k, v in sensor.items()}
            read = lambda: {k: b.read() for k, b in backends.items()}
        elif isinstance(sensor, (list, tuple)):
            backends_l = [self._as_backend(v) for v in sensor]
            read = lambda: [b.read() for b in backends_l]
        else:
            b = self._as_backend(sensor)
            read = b.read
        self.move_joints(q)
        unloaded = read()
        self.apply_load(load)
        try:
            loaded = read()
        finally:
            self.remove_load()
        return unloaded, loaded

    def _as_backend(self, sensor):
        if isinstance(sensor, Sensor):
            return SimulatedSensor(self, sensor)
        if callable(getattr(sensor, "read", None)):
            return sensor
        raise ConfigurationError(f"argument 'sensor': expected a sensor model or a sensor backend, got {type(sensor).__name__}")

    def __repr__(self) -> str:  # never show the truth
        return f"SimulatedRobot({self.robot.name!r}, gravity={self.gravity}, q_noise={self.q_noise})"


class SimulatedSensor:
    """A sensor model read on a :class:`SimulatedRobot` with seeded Gaussian noise.

    Parameters
    ----------
    sim_robot : SimulatedRobot
    sensor : a sensor model (:mod:`stiffbayes.mechanics.sensors`)
    seed : int or SeedSequence, optional (default: spawned from the rig's seed)
    sigma : float, optional, the true σ (default ``sensor.sigma``; needed when the
        model says "infer"); σ is the sd of a differential reading, each absolute
        ``read()`` gets noise of sd σ/√2.
    """

    def __init__(self, sim_robot, sensor, *, seed=None, sigma=None):
        if not isinstance(sim_robot, SimulatedRobot):
            raise ConfigurationError(f"argument 'sim_robot': expected a SimulatedRobot, got {type(sim_robot).__name__}")
        if not isinstance(sensor, Sensor):
            raise ConfigurationError(f"argument 'sensor': expected a sensor model, got {type(sensor).__name__}")
        true_sigma = sensor.sigma if sigma is None else sigma
        if true_sigma is None:
            raise ConfigurationError(f"argument 'sigma': the {sensor.kind} says sigma='infer'; give the simulated sensor its true sigma")
        true_sigma = float(true_sigma)
        if not np.isfinite(true_sigma) or true_sigma < 0:
            raise ConfigurationError(f"argument 'sigma' must be finite and >= 0, got {true_sigma}")
        # validates the sensor against the robot (e.g. JointEncoders(n))
        reading(sim_robot.robot, sensor, np.zeros(sim_robot.robot.n_joints))
        self.sim_robot = sim_robot
        self.sensor = sensor
        self.sigma = true_sigma
        self._rng = np.random.default_rng(sim_robot.spawn_seed() if seed is None else seed)
        self._cache: tuple[int, np.ndarray] | None = None

    @property
    def n_components(self) -> int:
        return self.sensor.n_components

    def _exact(self) -> np.ndarray:
        sim = self.sim_robot
        sim._alive("sensor read")
        if self._cache is None or self._cache[0] != sim._version:
            self._cache = (sim._version, np.asarray(reading(sim.robot, self.sensor, sim._link_q())))
        return self._cache[1]

    def read(self) -> np.ndarray:
        """Absolute reading (SI) at the true deflected configuration plus N(0, σ²/2) noise, (m,)."""
        exact = self._exact()
        sd = self.sigma / math.sqrt(2.0)
        noise = self._rng.normal(0.0, sd, exact.shape) if sd > 0 else np.zeros(exact.shape)
        if isinstance(self.sensor, PoseTracker):
            return np.asarray(_noisy_pose(exact, noise))
        return exact + noise

    def differential(self, unloaded, loaded) -> np.ndarray:
        """Differential reading loaded − unloaded (see :func:`stiffbayes.mechanics.sensors.differential`)."""
        return np.asarray(differential(self.sensor, unloaded, loaded))

    def close(self) -> None:
        """Nothing to release in simulation."""


@jax.jit
def _noisy_pose(exact, noise):
    rot = matrix_from_rotvec(noise[3:]) @ matrix_from_rotvec(exact[3:])
    return jnp.concatenate([exact[:3] + noise[:3], rotvec_from_matrix(rot)])


def _vector(x, name, n) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigurationError(f"argument {name!r}: not numeric") from None
    if a.shape != (n,):
        raise ConfigurationError(f"argument {name!r}: expected shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigurationError(f"argument {name!r}: non-finite value at joint {int(np.argmax(~np.isfinite(a))) + 1}")
    return a

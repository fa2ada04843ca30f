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

Non-ideal effects (``effects=``, :mod:`stiffbayes.hardware.sim_effects`; each off unless
named, and with none the numbers are the ideal simulator's bit for bit)
    harmonic-drive joints δq = φ(τ) (:func:`stiffbayes.mechanics.joints.deflection_exact_hd`
    instead of K δq = τ); a lost-motion band whose state (the play operator,
    :func:`stiffbayes.mechanics.joints.play_step`) is advanced at every state change
    (move, load on, load off) by the joint torques there: the link side is
    q + δq + u with δq = φ(τ(q + δq + u)) solved by Newton for the current u and u
    updated by fixed-point iteration (it converges in a few steps: |∂u/∂τ ∂τ/∂q| ~ 1e-3);
    compliant links (:mod:`stiffbayes.mechanics.links`): the tool moves by the small twist
    C_links(q') w (the true load's wrench; first order, no feedback on the joint
    torques), which every sensor but the link-side encoders sees; fixture errors
    (each named sensor's true offset / anchor / axis and each load case's true
    attachment point, drawn once per rig from the tolerances); load errors (true
    force = nominal × (1 + ε) per application, a pulley's loss up to ``pull_loss``, a
    load case's calibration error); a linear baseline drift of each
    sensor in the simulated clock (``clock_s``: ``move_time_s`` per move,
    ``load_time_s`` per load change); rare gross outliers. The effect streams are
    seeded apart from the noise streams. :attr:`SimulatedRobot.truth` holds what was
    drawn (tests and studies only).
"""

from __future__ import annotations

import copy
import math
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from stiffbayes.errors import ConfigurationError, HardwareError, SafetyError
from stiffbayes.hardware.sim_effects import effects_from_dict
from stiffbayes.hardware.sim_force import SimulatedForceMeter  # re-exported: the rig's F/T meter
from stiffbayes.kinematics.chain import fk
from stiffbayes.kinematics.robot import Robot
from stiffbayes.mechanics.elastostatics import deflection_exact
from stiffbayes.mechanics.loads import ForcePull, HangingMass, wrench_base
from stiffbayes.mechanics.sensors import (
    DialGauge,
    JointEncoders,
    PointTracker,
    PoseTracker,
    Sensor,
    WirePotentiometer,
    differential,
    matrix_from_rotvec,
    reading,
    rotvec_from_matrix,
)

__all__ = ["SimulatedRobot", "SimulatedSensor", "SimulatedForceMeter"]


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
    effects : dict, optional, the non-ideal effects (module docstring,
        :mod:`stiffbayes.hardware.sim_effects`; e.g. ``realistic_effects(robot, k_true)``)
    """

    def __init__(self, robot, k_true, *, seed=0, gravity=True, q_noise=0.0, q_start=None, effects=None):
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
        self.clock_s = 0.0
        self._seed = int(seed)
        self._setup_effects(effects_from_dict(effects, robot, k, "argument 'effects'"))

    # ------------------------------------------------------------------- effects
    def _setup_effects(self, fx: dict) -> None:
        from stiffbayes.mechanics.joints import HarmonicDrive, LostMotion
        from stiffbayes.mechanics.links import Tube

        self._fx = fx
        n = self.robot.n_joints
        hd = fx.get("harmonic_drive")
        self._hd = HarmonicDrive(*(np.asarray(hd[k]) for k in ("k1", "k2", "k3", "t1", "t2")), width=np.asarray(hd["width"])) if hd else None
        hy = fx.get("hysteresis")
        self._lm = LostMotion(np.asarray(hy["band"]), np.asarray(hy["torque"])) if hy else None
        if self._lm is not None and self._hd is None:
            self._hd = HarmonicDrive.linear(self.__k_true)
        self._play = np.zeros(n)  # play-operator state [Nm]: the virgin joint
        self._u = np.zeros(n)  # lost-motion offset [rad] now
        self._links = {}
        for t in fx.get("links", []):
            self._links[t["joint"]] = (np.asarray(t["compliance"]) if "compliance" in t
                                       else Tube(t["outer_d"], t["inner_d"], t["length"], t["e"], t["nu"]))
        self._fixture = fx.get("fixture", {})
        self._fx_rng = np.random.default_rng(np.random.SeedSequence([self._seed, 0xEFFEC7]))
        self._true_load = None
        self._twist_cache = (None, None)
        self._truth = {"effects": fx, "sensors": {}, "load_offsets": {}, "load_factors": [], "drift_per_s": {}, "outliers": []}

    def _named_rng(self, tag: int, name: str):
        return np.random.default_rng(np.random.SeedSequence([self._seed, tag, zlib.crc32(name.encode())]))

    def _true_sensor(self, name: str, sensor):
        """The sensor as mounted (fixture errors drawn once per name), or ``sensor`` itself."""
        fix = self._fixture
        if not fix or isinstance(sensor, JointEncoders):
            return sensor
        if name in self._truth["sensors"]:
            return self._truth["sensors"][name]["model"]
        own = fix.get(name, {})
        sd = {k: float(own.get(k, fix.get(k, 0.0))) for k in ("offset_sd", "anchor_sd", "axis_sd")}
        rng = self._named_rng(0xF1C5, name)
        off = np.asarray(sensor.offset_tool) + rng.normal(0.0, 1.0, 3) * sd["offset_sd"]
        rec = {"offset": off.tolist()}
        if isinstance(sensor, PointTracker):
            true = PointTracker(off, sensor.sigma)
        elif isinstance(sensor, PoseTracker):
            true = PoseTracker(off, sensor.sigma)
        elif isinstance(sensor, WirePotentiometer):
            anchor = np.asarray(sensor.anchor_base) + rng.normal(0.0, 1.0, 3) * sd["anchor_sd"]
            true = WirePotentiometer(anchor, off, sensor.sigma, range_m=sensor.range_m)
            rec["anchor"] = anchor.tolist()
        elif isinstance(sensor, DialGauge):
            axis = np.asarray(matrix_from_rotvec(rng.normal(0.0, 1.0, 3) * sd["axis_sd"])) @ np.asarray(sensor.axis_base)
            true = DialGauge(axis, off, sensor.sigma)
            rec["axis"] = axis.tolist()
        else:  # pragma: no cover - every sensor kind is above
            return sensor
        rec["model"] = true
        self._truth["sensors"][name] = rec
        return true

    def _drift_rate(self, name: str, m: int, sigma: float) -> np.ndarray | None:
        rate = self._fx.get("drift_per_s", 0.0)
        if not rate:
            return None
        if name not in self._truth["drift_per_s"]:
            self._truth["drift_per_s"][name] = (self._named_rng(0xD21F7, name).normal(0.0, 1.0, m) * rate * sigma).tolist()
        return np.asarray(self._truth["drift_per_s"][name])

    def _make_true_load(self, load):
        fx, fix = self._fx, self._fixture
        pull = isinstance(load, ForcePull)
        sd, bias = fx.get("load_error_sd", 0.0), fx.get("pull_bias", 0.0) if pull else 0.0
        loss, case_sd = fx.get("pull_loss", 0.0) if pull else 0.0, fx.get("load_case_error_sd", 0.0)
        off_sd = fix.get("load_offset_sd", 0.0)
        if not (sd or bias or off_sd or loss or case_sd):
            return load
        offset = np.asarray(load.offset_tool)
        if off_sd:
            key = load.label
            if key not in self._truth["load_offsets"]:
                self._truth["load_offsets"][key] = (offset + self._named_rng(0x10AD, key).normal(0.0, off_sd, 3)).tolist()
            offset = np.asarray(self._truth["load_offsets"][key])
        factor = 1.0 + bias + (self._fx_rng.normal(0.0, sd) if sd else 0.0)
        if loss:  # friction over the pulley: a loss in [0, pull_loss) per application
            factor -= self._fx_rng.uniform(0.0, loss)
        if case_sd:  # the case's calibration error (a mass that is not what its label says): once per label
            factor += float(self._named_rng(0xCA5E, load.label).normal(0.0, case_sd))
        self._truth["load_factors"].append((load.label, factor))
        if isinstance(load, HangingMass):
            return HangingMass(float(load.mass) * factor, offset, label=load.label)
        return ForcePull(float(load.force) * factor, np.asarray(load.direction_base), offset, payload=float(load.payload), label=load.label)

    @property
    def truth(self) -> dict:
        """What the simulator drew (tests and studies only, never the estimator): ``k_true``,
        the normalised ``effects``, the mounted ``sensors`` (offset / anchor / axis per name),
        the true ``load_offsets`` per load label, the ``load_factors`` (label, 1 + ε) per
        application, the ``drift_per_s`` rates per sensor name, the ``outliers`` (sensor
        name, clock, size) and the current lost-motion offset ``lost_motion`` [rad]."""
        t = copy.deepcopy({k: v for k, v in self._truth.items() if k != "sensors"})
        t["sensors"] = {nm: {k: v for k, v in rec.items() if k != "model"} for nm, rec in self._truth["sensors"].items()}
        t["k_true"] = self.__k_true.tolist()
        t["lost_motion"] = self._u.tolist()
        return t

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
        if self._lm is not None:  # the play operator sees every state the arm passes through
            self._link_q()

    def _link_q(self) -> np.ndarray:
        """True link-side configuration q + δq under the current load (and gravity)."""
        if self._cache is None or self._cache[0] != self._version:
            if self._hd is None:
                load = self._true_load if self._load is not None else None
                dq = deflection_exact(self.robot, self._q, load, self.__k_true, gravity=self.gravity)
            else:
                dq = self._curve_equilibrium()
            self._cache = (self._version, self._q + np.asarray(dq))
        return self._cache[1]

    def _curve_equilibrium(self) -> np.ndarray:
        from stiffbayes.mechanics.joints import deflection_exact_hd, play_step

        load = self._true_load if self._load is not None else None
        u = self._u
        for _ in range(50):
            dq, tau = deflection_exact_hd(self.robot, self._q, load, self._hd, offset=u, gravity=self.gravity, return_torque=True)
            if self._lm is None:
                return np.asarray(dq)
            state, u_new = (np.asarray(x) for x in play_step(self._lm, self._play, tau))
            done = np.max(np.abs(u_new - u)) <= 1e-15
            u = u_new
            if done:
                break
        self._play, self._u = state, u
        return np.asarray(dq) + u

    def _link_twist(self) -> np.ndarray | None:
        """Small TCP twist [δp; δθ] of the compliant links under the true load (None: rigid links)."""
        if not self._links or self._load is None:
            return None
        if self._twist_cache[0] != self._version:
            from stiffbayes.mechanics.links import link_tcp_displacement

            ql = self._link_q()
            w = np.asarray(wrench_base(self.robot, self._true_load, ql))
            self._twist_cache = (self._version, np.asarray(link_tcp_displacement(self.robot, ql, w, self._links)))
        return self._twist_cache[1]

    def _pose(self) -> np.ndarray:
        """True TCP pose: the joints' deflection, then the links' twist."""
        t = np.asarray(fk(self.robot, self._link_q()))
        tw = self._link_twist()
        if tw is not None:
            t = t.copy()
            t[:3, :3] = np.asarray(matrix_from_rotvec(tw[3:])) @ t[:3, :3]
            t[:3, 3] += tw[:3]
        return t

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
        self.clock_s += self._fx.get("move_time_s", 10.0)
        self._changed()

    def actual_q(self) -> np.ndarray:
        """Motor-side joint positions [rad] (what the motor encoders report), shape (n,)."""
        self._alive("actual_q")
        return self._q.copy()

    def tcp_pose(self) -> np.ndarray:
        """True (deflected) TCP pose in the base frame, 4x4."""
        self._alive("tcp_pose")
        return self._pose()

    def tcp_wrench(self) -> np.ndarray:
        """Wrench [f; m] the current (true) load exerts at the TCP (base frame, deflected pose), (6,)."""
        self._alive("tcp_wrench")
        return np.asarray(wrench_base(self.robot, self._true_load if self._load is not None else None, self._link_q()))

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
        self._true_load = self._make_true_load(load)
        self._load = load
        self.clock_s += self._fx.get("load_time_s", 30.0)
        self._changed()

    def remove_load(self) -> None:
        """Take the load off (no-op when unloaded)."""
        self._alive("remove_load")
        if self._load is not None:
            self._load = None
            self._true_load = None
            self.clock_s += self._fx.get("load_time_s", 30.0)
            self._changed()

    # -------------------------------------------------------------------- helpers
    def reveal_truth(self) -> np.ndarray:
        """The true joint stiffness [Nm/rad] (tests and benchmarks only, never the estimator)."""
        return self.__k_true.copy()

    def spawn_seed(self) -> np.random.SeedSequence:
        """A fresh, deterministic child seed of this rig (for sensors)."""
        return self._seeds.spawn(1)[0]

    def force_meter(self, sigma_force=3.5, sigma_moment=0.2, *, seed=None) -> SimulatedForceMeter:
        """A :class:`SimulatedForceMeter` measuring the true applied wrench on this rig."""
        return SimulatedForceMeter(self, sigma_force, sigma_moment, seed=seed)

    def sensor(self, sensor, *, seed=None, sigma=None, name=None) -> "SimulatedSensor":
        """A :class:`SimulatedSensor` reading ``sensor`` on this rig."""
        return SimulatedSensor(self, sensor, seed=seed, sigma=sigma, name=name)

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
    name : str, optional, the rig's name of the sensor (default its kind): the key of
        its fixture errors and drift, the same for every backend of one physical sensor
    """

    def __init__(self, sim_robot, sensor, *, seed=None, sigma=None, name=None):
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
        self.name = sensor.kind if name is None else str(name)
        ss = sim_robot.spawn_seed() if seed is None else seed
        self._rng = np.random.default_rng(ss)
        self._cache: tuple[int, np.ndarray] | None = None
        fx = sim_robot._fx
        self._outliers = (float(fx.get("outlier_rate", 0.0)), float(fx.get("outlier_sd", 0.0)) * true_sigma)
        self._fx_rng = None
        if self._outliers[0] > 0:
            base = ss if isinstance(ss, np.random.SeedSequence) else np.random.SeedSequence(ss)
            self._fx_rng = np.random.default_rng(np.random.SeedSequence(base.entropy, spawn_key=tuple(base.spawn_key) + (0x0717,)))

    @property
    def n_components(self) -> int:
        return self.sensor.n_components

    def _exact(self) -> np.ndarray:
        sim = self.sim_robot
        sim._alive("sensor read")
        if self._cache is None or self._cache[0] != sim._version:
            true = sim._true_sensor(self.name, self.sensor)
            twist = None if isinstance(true, JointEncoders) else sim._link_twist()
            if twist is None:
                value = np.asarray(reading(sim.robot, true, sim._link_q()))
            else:
                value = _reading_at_pose(true, sim._pose())
            self._cache = (sim._version, value)
        return self._cache[1]

    def read(self) -> np.ndarray:
        """Absolute reading (SI) at the true deflected configuration plus N(0, σ²/2) noise, (m,)
        (plus, when the rig has them, the baseline drift and a rare gross outlier)."""
        exact = self._exact()
        sd = self.sigma / math.sqrt(2.0)
        noise = self._rng.normal(0.0, sd, exact.shape) if sd > 0 else np.zeros(exact.shape)
        if isinstance(self.sensor, PoseTracker):
            out = np.asarray(_noisy_pose(exact, noise))
        else:
            out = exact + noise
        sim = self.sim_robot
        rate = sim._drift_rate(self.name, exact.shape[-1], self.sigma)
        if rate is not None:
            out = out + rate * sim.clock_s
        if self._fx_rng is not None and self._fx_rng.random() < self._outliers[0]:
            gross = self._fx_rng.normal(0.0, self._outliers[1], exact.shape)
            sim._truth["outliers"].append((self.name, sim.clock_s, gross.tolist()))
            out = out + gross
        return out

    def differential(self, unloaded, loaded) -> np.ndarray:
        """Differential reading loaded − unloaded (see :func:`stiffbayes.mechanics.sensors.differential`)."""
        return np.asarray(differential(self.sensor, unloaded, loaded))

    def close(self) -> None:
        """Nothing to release in simulation."""


@jax.jit
def _noisy_pose(exact, noise):
    rot = matrix_from_rotvec(noise[3:]) @ matrix_from_rotvec(exact[3:])
    return jnp.concatenate([exact[:3] + noise[:3], rotvec_from_matrix(rot)])


def _reading_at_pose(sensor, pose) -> np.ndarray:
    """The absolute reading of a Cartesian sensor at a TCP pose (4x4), as ``reading`` does
    from q (:mod:`stiffbayes.mechanics.sensors`: s = p + R r)."""
    rot, p = pose[:3, :3], pose[:3, 3]
    s = p + rot @ np.asarray(sensor.offset_tool)
    if isinstance(sensor, PointTracker):
        return s
    if isinstance(sensor, PoseTracker):
        return np.concatenate([s, np.asarray(rotvec_from_matrix(rot))])
    if isinstance(sensor, WirePotentiometer):
        return np.array([np.linalg.norm(s - np.asarray(sensor.anchor_base))])
    if isinstance(sensor, DialGauge):
        return np.array([s @ np.asarray(sensor.axis_base)])
    raise ConfigurationError(f"argument 'sensor': unknown sensor type {type(sensor).__name__}")  # pragma: no cover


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

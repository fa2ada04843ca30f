r"""The UR e-Series wrist force/torque sensor as a force meter (driver ``ur-wrist-ft``).

The sensor is read through the campaign's own ur_rtde link (the robot backend,
:class:`stiffbayes.hardware.ur.URRobot` behind its guard): :meth:`URWristFT.zero` sends
``zeroFtSensor`` (ur_rtde's control script, command 8) with the arm settled and
unloaded, :meth:`URWristFT.read` averages ``n_samples`` packages of RTDE's
``actual_TCP_force`` streamed *after* the call (each one a new controller timestamp).

Convention (UR's RTDE guide, ur_rtde's ``getActualTCPForce``): ``actual_TCP_force``
is the generalized force at the TCP, [Fx, Fy, Fz, Tx, Ty, Tz] in N and N m,
expressed in the robot's base frame, torques about the TCP point, with the
payload's own weight compensated (so the controller's payload must be the tool's
only — the campaign sets it so — and the controller's TCP must be the rig's TCP, the
robot model's tool frame). It is the wrench the environment exerts on the tool:
a mass m hung at the TCP reads (0, 0, −m g) — the convention of
:func:`stiffbayes.mechanics.loads.wrench_base`, so no sign is changed here. After
``zeroFtSensor`` the reading is relative to the wrench at the zero (the unloaded arm).

Standard deviation: each component's sd is sqrt(σ² + s²/n), σ the keys ``force_sd`` /
``moment_sd`` (default the sensor's stated *precision*, UR5e: 3.5 N and 0.2 N m;
UR10e/UR16e: 5.0 N and 0.2 N m; UR3e: 2.0 N and 0.1 N m) and s the n packages' sample
sd. Averaging n packages shrinks the white part of the noise (s²/n) but not the
sensor's drift and hysteresis between the zero and the reading, which σ covers: σ is
not divided by √n (a lab that characterised its sensor's drift over the seconds
between zero and reading may state a smaller σ).

``[hardware.force_meter]`` keys: ``driver = "ur-wrist-ft"``, ``n_samples`` (25),
``force_sd`` [N] (3.5), ``moment_sd`` [N m] (0.2), ``timeout_s`` (2.0: the n
fresh packages must arrive within it, else a one-line HardwareError "stalled").
"""

from __future__ import annotations

import time

import numpy as np

from stiffbayes.errors import ConfigurationError, HardwareError
from stiffbayes.hardware.force_meters import check_keys, integer, number

__all__ = ["URWristFT"]

_KEYS = ("n_samples", "force_sd", "moment_sd", "timeout_s")


class URWristFT:
    """The wrist F/T of a UR e-Series arm, zeroed unloaded and averaged loaded (module docstring).

    Parameters
    ----------
    robot : the robot backend (``zero_ft_sensor()``, ``tcp_wrench()``, ``status()["timestamp"]``)
    n_samples : packages averaged per reading
    force_sd, moment_sd : sd [N], [N m] reported for each component
    timeout_s : seconds for the n fresh packages
    where : for messages
    """

    n_components = 6
    needs_nominal = False
    on_robot_link = True  # zero() is a UR command: the campaign's guard classifies its failures

    def __init__(self, robot, *, n_samples: int = 25, force_sd: float = 3.5, moment_sd: float = 0.2,
                 timeout_s: float = 2.0, where: str = "[hardware.force_meter] ur-wrist-ft"):
        self.robot, self.n_samples, self.timeout_s, self.where = robot, int(n_samples), float(timeout_s), where
        self.sd = np.array([force_sd] * 3 + [moment_sd] * 3, dtype=np.float64)
        self._zeroed = False
        self.n_reads = 0

    @classmethod
    def from_config(cls, table, *, where: str, open: bool = True, robot=None) -> "URWristFT | dict":
        """Validate ``table`` (module docstring for the keys); with ``open`` the meter on ``robot``.

        ``open=False`` only validates and returns the checked keys. Raises ConfigurationError.
        """
        t = check_keys(table, _KEYS, where)
        kw = dict(n_samples=integer(t, "n_samples", where, 25, lo=1, hi=10000),
                  force_sd=number(t, "force_sd", where, 3.5), moment_sd=number(t, "moment_sd", where, 0.2),
                  timeout_s=number(t, "timeout_s", where, 2.0))
        if not open:
            return kw
        if robot is None or not callable(getattr(robot, "zero_ft_sensor", None)):
            raise ConfigurationError(f"{where}: driver 'ur-wrist-ft' reads the UR arm's own sensor: it needs "
                                     "[hardware] robot = 'ur' (an e-Series arm)")
        return cls(robot, where=where, **kw)

    def _timestamp(self) -> float:
        return float(self.robot.status().get("timestamp", float("nan")))

    def zero(self) -> None:
        """``zeroFtSensor`` now (the arm settled, unloaded); the next reading is relative to it."""
        self.robot.zero_ft_sensor()
        self._zeroed = True

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """The mean of ``n_samples`` fresh ``actual_TCP_force`` packages, and the sd (module docstring).

        Only packages with a controller timestamp later than the one current when the
        call began count (never a buffered one from before the load settled).
        Raises HardwareError (one line) before :meth:`zero`, on a stalled stream or a
        non-finite value.
        """
        if not self._zeroed:
            raise HardwareError(f"{self.where}: read before zero (zeroFtSensor must be sent with the arm unloaded)")
        last = self._timestamp()
        samples = []
        deadline = time.monotonic() + self.timeout_s
        while len(samples) < self.n_samples:
            # tcp_wrench() returns once the stream has advanced (URRobot's freshness check; a
            # stale stream is its HardwareError); the timestamp read right after names the package
            w = np.asarray(self.robot.tcp_wrench(), dtype=np.float64).reshape(6)
            t = self._timestamp()
            if t > last:  # a package newer than the last one taken
                if not np.all(np.isfinite(w)):
                    raise HardwareError(f"{self.where}: actual_TCP_force is not finite ({w.tolist()})")
                samples.append(w)
                last = t
            elif time.monotonic() > deadline:
                raise HardwareError(f"{self.where}: actual_TCP_force stalled: {len(samples)} of {self.n_samples} fresh "
                                    f"packages within {self.timeout_s:g} s (controller timestamp stuck at {last:.3f} s)")
            else:
                time.sleep(0.002)
        self.n_reads += 1
        x = np.asarray(samples)
        sem2 = x.var(axis=0, ddof=1) / len(x) if len(x) > 1 else np.zeros(6)
        return x.mean(axis=0), np.sqrt(self.sd**2 + sem2)

    def close(self) -> None:
        """Nothing of its own to release (the robot link is the campaign's)."""

    def __repr__(self) -> str:
        return f"URWristFT(n_samples={self.n_samples}, sd={self.sd.tolist()})"

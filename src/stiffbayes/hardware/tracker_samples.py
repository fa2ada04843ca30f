r"""What the network trackers share: fresh samples only, the instrument's clock, pose averages.

A tracker streams samples whether anyone reads them or not (NatNet frames at 120 Hz, a
laser tracker's line stream); its reader keeps receiving in a thread and a
:meth:`~TrackerSamples.take` at host time :math:`t_c` (the call of ``read()``, after the
arm settled: ``is_steady`` + dwell) returns only samples that

1. arrived after :math:`t_c` (host monotonic clock), **and**
2. were *taken* after :math:`t_c` by the instrument's own timestamp mapped to the host
   clock, :math:`t^{dev}_i + \hat o \ge t_c` (:class:`InstrumentClock`), **and**
3. carry a frame number and a timestamp above every one seen before (an instrument
   repeating an old frame, or whose clock went back, is refused until it is ahead again).

A sample that fails 1-2 is old data delivered late (a buffer, a backlog after a stall),
one that fails 3 a stale stream; neither is ever averaged. When too few fresh samples
arrive within the time-out the read fails with a one-line
:class:`~stiffbayes.errors.HardwareError` that says which of these it saw. The reading
is therefore correct (samples of the settled pose) or refused, never an average of
samples of another pose.

Clock offset. With one-way timestamps the offset o (host − instrument) is estimated by
the smallest delay seen,

.. math:: \hat o_i = \min\bigl(\hat o_{i-1} + \rho\,(t^{rx}_i - t^{rx}_{i-1}),\;
          t^{rx}_i - t^{dev}_i - \lambda\bigr) \;\ge\; o

(:math:`\lambda` the declared exposure-to-send latency, ``latency_s``; a larger one
than the true errs on the safe side: samples look older than they are)

which may rise only at the drift rate ρ (``clock_drift_ppm``, default 200 ppm, quartz
clocks drift < 50 ppm): a stream that suddenly lags (a backlog) keeps the earlier,
smaller offset and its samples look as old as they are; a steady drift of the
instrument's clock is followed. A constant latency cannot be told from an offset (declare
it as ``latency_s``). The estimate is trusted once the stream has run ``clock_warmup_s``
(default 0.25 s) since it was (re)connected; the time-out of a read that had to wait for
that trust counts from it (a read that reconnects waits the connection, the warm-up and
then at most ``timeout_s``), so a slow reconnection cannot fail a read whose samples
would have come in time.

Averaging and outliers: :func:`robust_pose_mean`, the serial sensor's median/MAD rule
(:func:`stiffbayes.hardware.serial_sensor.robust_mean`) per component; a sample out on
any component is dropped whole (the threshold ``outlier_k`` raised to
:math:`\Phi^{-1}(1 - (1 - \Phi(k))/m)` for m components, so that a Gaussian sample is
dropped about as often as by a 1-component sensor); rotations are averaged as small rotations about the
first sample's (:math:`\bar R = \exp(\overline{\log(R_i R_0^T)}) R_0`).

Frames. The instrument reports the tracked body in its own *world* frame; ``base_from_world``
(a 4x4 list, or a table ``{xyz = [m], quat_wxyz = [...]}``) maps it to the robot base frame
(find it once with a few poses, e.g. a hand-eye calibration). ``point_in_body`` [m] is the
tracked point in the body's frame (default the body's pivot): the reading is
:math:`[T_{bw}(p + R\,r);\ \mathrm{rotvec}(R_{bw} R)]` for a pose tracker (the absolute reading of
:class:`stiffbayes.mechanics.sensors.PoseTracker`; the rig sensor's ``offset`` is where that
point sits in the tool frame; how the body's axes sit on the tool cancels in the campaign's
differential :math:`\log(R_l R_u^T)`), :math:`T_{bw}(p + R\,r)` for a point tracker.
"""

from __future__ import annotations

import collections
import math
import threading
import time

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import norm

from stiffbayes.errors import ConfigurationError, HardwareError

__all__ = [
    "LENGTH_UNITS",
    "InstrumentClock",
    "TrackerSamples",
    "TrackerSettings",
    "parse_transform",
    "robust_pose_mean",
]

#: metres per unit of a tracker's lengths
LENGTH_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6, "in": 0.0254}


class InstrumentClock:
    """Offset of an instrument's clock from the host's monotonic clock (module docstring).

    Parameters
    ----------
    latency_s : declared exposure-to-send latency λ [s]
    drift_ppm : the rate ρ at which the estimate may rise [1e-6 s/s]
    warmup_s : host seconds of stream before the estimate is trusted
    """

    def __init__(self, latency_s: float = 0.0, drift_ppm: float = 200.0, warmup_s: float = 0.25):
        self.latency_s, self.rho, self.warmup_s = float(latency_s), float(drift_ppm) * 1e-6, float(warmup_s)
        self.reset()

    def reset(self) -> None:
        """A new connection: forget the estimate (the instrument may have restarted)."""
        self.offset: float | None = None
        self._last_rx: float | None = None
        self.since: float | None = None

    def add(self, t_rx: float, t_dev: float) -> None:
        """One sample, received at host time ``t_rx``, stamped ``t_dev`` (instrument, s)."""
        d = t_rx - t_dev - self.latency_s
        if self.offset is None:
            self.offset, self.since = d, t_rx
        else:
            self.offset = min(self.offset + self.rho * max(t_rx - self._last_rx, 0.0), d)
        self._last_rx = t_rx

    def trusted(self, now: float) -> bool:
        return self.since is not None and now - self.since >= self.warmup_s

    def host_time(self, t_dev: float) -> float:
        """When (host clock) the instrument took a sample it stamped ``t_dev``."""
        return t_dev + self.offset


def _finite_list(v, n, where, key):
    if not (isinstance(v, list) and len(v) == n and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                        and math.isfinite(x) for x in v)):
        raise ConfigurationError(f"{where}: key {key!r} must be a list of {n} finite numbers, got {v!r}")
    return np.asarray(v, dtype=np.float64)


def parse_transform(v, where: str, key: str = "base_from_world") -> np.ndarray:
    """A rigid transform (4, 4) from a 4x4 nested list or ``{xyz = [...], quat_wxyz = [...]}``."""
    if isinstance(v, dict):
        unknown = sorted(set(v) - {"xyz", "quat_wxyz"})
        if unknown:
            raise ConfigurationError(f"{where}: key {key!r}: unknown key {unknown[0]!r} (known: quat_wxyz, xyz)")
        xyz = _finite_list(v.get("xyz", [0.0, 0.0, 0.0]), 3, where, f"{key}.xyz")
        q = _finite_list(v.get("quat_wxyz", [1.0, 0.0, 0.0, 0.0]), 4, where, f"{key}.quat_wxyz")
        if abs(np.linalg.norm(q) - 1.0) > 1e-6:
            raise ConfigurationError(f"{where}: key '{key}.quat_wxyz' must be a unit quaternion, |q| = {np.linalg.norm(q):.9g}")
        t = np.eye(4)
        t[:3, :3] = Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix()
        t[:3, 3] = xyz
        return t
    if not (isinstance(v, list) and len(v) == 4):
        raise ConfigurationError(f"{where}: key {key!r} must be a 4x4 list of rows or a table {{xyz, quat_wxyz}}, got {v!r}")
    t = np.stack([_finite_list(r, 4, where, key) for r in v])
    r = t[:3, :3]
    if not (np.allclose(t[3], [0, 0, 0, 1], atol=1e-12) and np.allclose(r @ r.T, np.eye(3), atol=1e-6)
            and np.linalg.det(r) > 0):
        raise ConfigurationError(f"{where}: key {key!r} is not a rigid transform (rotation block orthonormal, det +1, "
                                 "last row 0 0 0 1)")
    return t


class TrackerSettings:
    """The keys every tracker driver shares (validated; SI).

    ``output`` ("pose" | "point"), ``base_from_world``, ``point_in_body`` [m],
    ``n_average`` (10), ``timeout_s`` (1.0: for the fresh samples of one read),
    ``outlier_k`` (3.5), ``max_bad`` (malformed packets/lines tolerated per read,
    default max(5, n_average)), ``latency_s`` (0), ``clock_drift_ppm`` (200),
    ``clock_warmup_s`` (0.25), ``connect_timeout_s`` (2.0).
    """

    KEYS = ("output", "base_from_world", "point_in_body", "n_average", "timeout_s", "outlier_k", "max_bad",
            "latency_s", "clock_drift_ppm", "clock_warmup_s", "connect_timeout_s")

    def __init__(self, table: dict, where: str, *, output_default: str = "pose"):
        def num(key, default, *, integer=False, positive=True):
            if key not in table:
                return default
            v = table[key]
            ok = isinstance(v, int) if integer else isinstance(v, (int, float)) and math.isfinite(v)
            if isinstance(v, bool) or not ok or (positive and not v > 0) or (not positive and v < 0):
                kind = "a positive integer" if integer else ("a positive number" if positive else "a number >= 0")
                raise ConfigurationError(f"{where}: key {key!r} must be {kind}, got {v!r}")
            return int(v) if integer else float(v)

        self.output = table.get("output", output_default)
        if self.output not in ("pose", "point"):
            raise ConfigurationError(f"{where}: key 'output' must be 'pose' (6 components) or 'point' (3), got {self.output!r}")
        self.base_from_world = parse_transform(table["base_from_world"], where) if "base_from_world" in table else np.eye(4)
        self.point_in_body = _finite_list(table.get("point_in_body", [0.0, 0.0, 0.0]), 3, where, "point_in_body")
        self.n_average = num("n_average", 10, integer=True)
        self.timeout_s = num("timeout_s", 1.0)
        self.outlier_k = num("outlier_k", 3.5)
        self.max_bad = num("max_bad", max(5, self.n_average), integer=True, positive=False)
        self.latency_s = num("latency_s", 0.0, positive=False)
        self.clock_drift_ppm = num("clock_drift_ppm", 200.0, positive=False)
        self.clock_warmup_s = num("clock_warmup_s", 0.25, positive=False)
        self.connect_timeout_s = num("connect_timeout_s", 2.0)

    @property
    def n_components(self) -> int:
        return 6 if self.output == "pose" else 3

    def clock(self) -> InstrumentClock:
        return InstrumentClock(self.latency_s, self.clock_drift_ppm, self.clock_warmup_s)


class TrackerSamples:
    """Samples received in a thread, taken fresh by a reader (module docstring).

    ``push(t_rx, t_dev, frame, value)`` from the receiving thread (``value``: (7,)
    [x y z qw qx qy qz] world frame, metres, or (3,) for a point; None: the body was
    not tracked in that frame); ``bad()`` counts a malformed packet; ``lost(msg)``
    records a dead link; :meth:`take` blocks for the fresh ones.
    """

    def __init__(self, clock: InstrumentClock, maxlen: int = 4096):
        self.clock = clock
        self._cond = threading.Condition()
        self._q: collections.deque = collections.deque(maxlen=maxlen)  # (t_rx, t_dev, value)
        self.hw_frame = None  # high-water marks
        self.hw_time = None
        self.n_frames = self.n_stale = self.n_bad = self.n_untracked = 0
        self.last_bad = b""
        self.lost_reason: str | None = None
        self.last_rx: float | None = None

    def reset(self) -> None:
        """A new connection: the instrument's clock and frame numbers start afresh."""
        with self._cond:
            self._q.clear()
            self.hw_frame = self.hw_time = None
            self.lost_reason = None
            self.clock.reset()

    def push(self, t_rx: float, t_dev: float, frame, value) -> None:
        with self._cond:
            self.n_frames += 1
            self.last_rx = t_rx
            if (self.hw_time is not None and t_dev <= self.hw_time) or \
                    (frame is not None and self.hw_frame is not None and frame <= self.hw_frame):
                self.n_stale += 1  # a repeated or older frame: never used, never moves the clock
                self._cond.notify_all()
                return
            self.hw_time = t_dev
            if frame is not None:
                self.hw_frame = frame
            self.clock.add(t_rx, t_dev)
            if value is None:
                self.n_untracked += 1
            else:
                self._q.append((t_rx, t_dev, np.asarray(value, dtype=np.float64)))
            self._cond.notify_all()

    def bad(self, raw: bytes = b"") -> None:
        with self._cond:
            self.n_bad += 1
            self.last_bad = bytes(raw[:24])
            self._cond.notify_all()

    def lost(self, reason: str) -> None:
        with self._cond:
            self.lost_reason = reason
            self._cond.notify_all()

    def counts(self) -> tuple[int, int, int, int]:
        """(frames, stale, malformed, untracked) so far: a :meth:`take`'s starting point."""
        with self._cond:
            return (self.n_frames, self.n_stale, self.n_bad, self.n_untracked)

    def take(self, n: int, t_call: float, timeout_s: float, *, who: str, max_bad: int,
             counts0: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """``n`` fresh samples (n, 7 or 3), taken after host time ``t_call``, within ``timeout_s``.

        The time-out runs from ``t_call``, or from the moment the clock estimate became
        trusted when that came later (a reconnection: module docstring). ``counts0``:
        :meth:`counts` at ``t_call``, when a reconnection came between (what the error
        message counts).

        Raises HardwareError (one line, naming ``who``): the link lost, too many
        malformed packets, or not enough fresh samples (what arrived instead is said).
        """
        with self._cond:
            c0 = counts0 or (self.n_frames, self.n_stale, self.n_bad, self.n_untracked)
            while True:
                deadline = t_call + timeout_s
                if self.clock.since is not None:  # the wait for trust does not count against the time-out
                    deadline = max(deadline, self.clock.since + self.clock.warmup_s + timeout_s)
                if self.lost_reason is not None:
                    raise HardwareError(f"{who}: {self.lost_reason}")
                if self.n_bad - c0[2] > max_bad:
                    raise HardwareError(f"{who}: {self.n_bad - c0[2]} malformed packets while reading {n} samples "
                                        f"(last {self.last_bad!r}); is it the instrument's stream and protocol?")
                now = time.monotonic()
                got = []
                if self.clock.offset is not None and self.clock.trusted(now):
                    got = [v for (t_rx, t_dev, v) in self._q if t_rx > t_call and self.clock.host_time(t_dev) >= t_call]
                if len(got) >= n:
                    return np.stack(got[:n])
                if now >= deadline:
                    break
                self._cond.wait(min(deadline - now, 0.05))
            frames, stale = self.n_frames - c0[0], self.n_stale - c0[1]
            untracked = self.n_untracked - c0[3]
            late = sum(1 for (t_rx, t_dev, v) in self._q if t_rx > t_call) - len(got)
        why = ("no sample arrived (instrument silent, streaming off or unplugged?)" if frames == 0 else
               f"{stale} of {frames} samples repeated an old frame number or timestamp (a stale stream, or the "
               "instrument's clock went back)" if stale else
               f"the body was not tracked in {untracked} of {frames} frames (occluded?)" if untracked else
               f"{late} of {frames} samples were taken before the read began (a late buffer); {len(got)} fresh"
               if late else f"{len(got)} of {frames} samples fresh")
        raise HardwareError(f"{who}: fewer than {n} fresh samples within the {timeout_s:g} s time-out: {why}")


def robust_pose_mean(samples: np.ndarray, k: float) -> tuple[np.ndarray, dict]:
    """Average of (N, 7) [x y z qw qx qy qz] (pose) or (N, 3) (point) samples with outliers dropped.

    Returns the mean ((7,) with a unit quaternion, or (3,)) and stats (n_samples,
    n_used, n_rejected, std per component of the kept samples).
    """
    from stiffbayes.hardware.serial_sensor import robust_mean

    x = np.asarray(samples, dtype=np.float64)
    if x.shape[1] == 7:
        rot = Rotation.from_quat(x[:, [4, 5, 6, 3]])
        r0 = rot[0]
        d = (rot * r0.inv()).as_rotvec()  # small rotations about the first sample's
        comps = np.concatenate([x[:, :3], d], axis=1)
    else:
        comps = x
    # a sample is dropped when any component is out; the per-component threshold is raised
    # (Šidák) so that a Gaussian sample is dropped about as often as one of a 1-component sensor
    m = comps.shape[1]
    k_m = float(norm.isf(norm.sf(k) / m)) if m > 1 else k
    keep = np.ones(len(x), dtype=bool)
    for j in range(m):
        keep &= robust_mean(comps[:, j], k_m)[1]
    if not keep.any():
        keep[:] = True
    mean_c = comps[keep].mean(axis=0)
    if x.shape[1] == 7:
        q = (Rotation.from_rotvec(mean_c[3:]) * r0).as_quat()  # x y z w
        mean = np.concatenate([mean_c[:3], [q[3], q[0], q[1], q[2]]])
    else:
        mean = mean_c
    stats = {"n_samples": len(x), "n_used": int(keep.sum()), "n_rejected": int((~keep).sum()),
             "std": comps[keep].std(axis=0, ddof=1).tolist() if keep.sum() > 1 else [0.0] * comps.shape[1]}
    return mean, stats


def to_base_reading(mean: np.ndarray, settings: TrackerSettings) -> np.ndarray:
    """The base-frame reading of an averaged world sample: (6,) [s; rotvec] or (3,) s."""
    t = settings.base_from_world
    if mean.shape[0] == 7:
        r = Rotation.from_quat(mean[[4, 5, 6, 3]]).as_matrix()
        p = mean[:3] + r @ settings.point_in_body
    else:
        r, p = None, mean[:3]
    s = t[:3, :3] @ p + t[:3, 3]
    if settings.output == "point":
        return s
    if r is None:
        raise HardwareError("a point sample cannot give a pose reading")  # pragma: no cover - validated at open
    return np.concatenate([s, Rotation.from_matrix(t[:3, :3] @ r).as_rotvec()])

r"""Any tracker with an SDK, as a TCP line stream: a point (laser tracker) or a pose.

The instrument side is a short adapter around the vendor's SDK (Leica LMF/emScon,
FARO Tracker SDK, API T3/Radian; README "Trackers") that accepts TCP connections and
writes, to each client, one optional header line and then one ASCII line per sample:

.. code-block:: text

    # stiffbayes-tracker-stream v1 length_unit=mm fields=t,x,y,z
    8123.412500 512.0312 -20.4871 300.0018
    8123.420833 512.0309 -20.4874 300.0021

- fields separated by blanks; ``t`` the instrument's timestamp in **seconds** of its own
  clock (strictly increasing; any origin), ``x y z`` the target's position in the
  tracker's world frame, optionally ``qw qx qy qz`` (a unit quaternion, the target's
  orientation in that frame: ``fields=t,x,y,z,qw,qx,qy,qz``) for a 6-D probe;
- length unit: the header's ``length_unit`` (m, mm, um, in) if the stream sends one, else
  the rig table's ``length_unit`` (default m); a header contradicting a ``length_unit``
  the table gives is refused (HardwareError);
- lines starting with ``#`` are headers or comments; ``\n`` or ``\r\n`` terminated, ASCII.

Rig TOML (driver ``tcp-stream``)::

    [hardware.sensors.tracker]
    driver = "tcp-stream"
    host = "192.168.1.30"       # the adapter's address
    port = 7711
    output = "point"            # "point" (3 components) or "pose" (6, needs quaternions)
    length_unit = "mm"          # if the stream has no header
    base_from_world = { xyz = [1.2, 0.0, 0.0], quat_wxyz = [0.0, 0.0, 0.0, 1.0] }
    n_average = 10
    timeout_s = 1.0

plus the shared keys of :class:`~stiffbayes.hardware.tracker_samples.TrackerSettings`
(``point_in_body``, ``outlier_k``, ``max_bad``, ``latency_s``, ``clock_drift_ppm``,
``clock_warmup_s``, ``connect_timeout_s``). Samples are taken fresh (after the
``read()`` call, by arrival and by the instrument's clock mapped to the host's; see
:mod:`stiffbayes.hardware.tracker_samples`), averaged with outliers dropped. A dropped
connection is reopened at the next ``read()`` (its samples count only once the new
stream's clock is trusted); a stalled stream, a refused connection, malformed lines or
a stale stream end the read with a one-line HardwareError naming host and port.
"""

from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
from scipy.spatial.transform import Rotation

from stiffbayes.errors import ConfigurationError, HardwareError
from stiffbayes.hardware.tracker_samples import (
    LENGTH_UNITS,
    TrackerSamples,
    TrackerSettings,
    robust_pose_mean,
    to_base_reading,
)

__all__ = ["HEADER_PREFIX", "StreamTracker", "parse_sample"]

HEADER_PREFIX = "# stiffbayes-tracker-stream"
_IGNORE = ("type", "kind", "name", "anchor", "offset", "axis", "sigma")
_KNOWN = ("host", "port", "length_unit") + TrackerSettings.KEYS


def parse_sample(line: str, scale: float):
    """``(t, value)`` of one sample line: value (3,) [m] or (7,) [x y z qw qx qy qz]; None if malformed."""
    parts = line.split()
    if len(parts) not in (4, 8):
        return None
    try:
        v = [float(p) for p in parts]
    except ValueError:
        return None
    if not all(math.isfinite(x) for x in v):
        return None
    xyz = np.asarray(v[1:4]) * scale
    if len(v) == 4:
        return v[0], xyz
    q = np.asarray(v[4:8])
    if abs(np.linalg.norm(q) - 1.0) > 1e-3:  # not a unit quaternion: a corrupt line
        return None
    return v[0], np.concatenate([xyz, q / np.linalg.norm(q)])


def parse_header(line: str) -> dict:
    """The ``key=value`` pairs of a header line (``# stiffbayes-tracker-stream v1 k=v ...``)."""
    out = {}
    for tok in line[len(HEADER_PREFIX):].split():
        k, sep, v = tok.partition("=")
        if sep:
            out[k] = v
    return out


class StreamTracker:
    """A TCP line stream as a point or pose tracker (module docstring for the format and keys)."""

    def __init__(self, host: str, port: int, *, settings: TrackerSettings, length_unit: str | None = None,
                 open: bool = True):
        self.host, self.port = host, int(port)
        self.settings = settings
        self.table_unit = length_unit
        self.n_components = settings.n_components
        self.samples = TrackerSamples(settings.clock())
        self.who = f"tracker stream at {host}:{self.port}"
        self._sock = None
        self._thread = None
        self._scale = LENGTH_UNITS[length_unit or "m"]
        self.header: dict = {}
        self.last_stats: dict = {}
        self.last_read_s = float("nan")
        self.n_connects = 0
        if open:
            self.open()

    @classmethod
    def from_config(cls, table: dict, *, where: str = "[sensor]", open: bool = True) -> StreamTracker:
        """Build from a ``[hardware.sensors.<name>]`` table (without ``driver``); validates every key."""
        if not isinstance(table, dict):
            raise ConfigurationError(f"{where}: expected a table, got {type(table).__name__}")
        for key in table:
            if key not in _KNOWN and key not in _IGNORE:
                raise ConfigurationError(f"{where}: unknown key {key!r} (known: {', '.join(_KNOWN)})")
        host = table.get("host")
        if not isinstance(host, str) or not host.strip():
            raise ConfigurationError(f"{where}: missing key 'host' (the stream's address, e.g. host = \"192.168.1.30\")")
        port = table.get("port")
        if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
            raise ConfigurationError(f"{where}: key 'port' must be a port number 1-65535, got {port!r}")
        unit = table.get("length_unit")
        if unit is not None and unit not in LENGTH_UNITS:
            raise ConfigurationError(f"{where}: key 'length_unit' must be one of {', '.join(LENGTH_UNITS)}, got {unit!r}")
        settings = TrackerSettings(table, where, output_default="point")
        return cls(host.strip(), port, settings=settings, length_unit=unit, open=open)

    # ------------------------------------------------------------------ link
    def open(self) -> None:
        """Connect and start receiving (a new stream: its clock is estimated afresh)."""
        if self._sock is not None:
            return
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.settings.connect_timeout_s)
        except OSError as exc:
            raise HardwareError(f"{self.who}: cannot connect ({' '.join(str(exc).split()) or type(exc).__name__}); "
                                "is the tracker's adapter running on that address?") from None
        sock.settimeout(0.2)
        self.samples.reset()
        self.header = {}
        self._sock = sock
        self.n_connects += 1
        self._thread = threading.Thread(target=self._receive, args=(sock,), name=f"tracker {self.who}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()
        th, self._thread = self._thread, None
        if th is not None and th is not threading.current_thread():
            th.join(1.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _receive(self, sock) -> None:
        buf = bytearray()
        while self._sock is sock:
            try:
                chunk = sock.recv(65536)
            except TimeoutError:
                continue
            except OSError as exc:
                if self._sock is sock:
                    self.samples.lost(f"connection lost ({' '.join(str(exc).split()) or type(exc).__name__})")
                return
            t_rx = time.monotonic()
            if not chunk:
                if self._sock is sock:
                    self.samples.lost("connection closed by the tracker's adapter")
                return
            buf.extend(chunk)
            while True:
                i = buf.find(b"\n")
                if i < 0:
                    if len(buf) > 4096:  # a runaway line
                        self.samples.bad(bytes(buf[:24]))
                        buf.clear()
                    break
                raw = bytes(buf[:i]).rstrip(b"\r")
                del buf[: i + 1]
                self._line(raw, t_rx)

    def _line(self, raw: bytes, t_rx: float) -> None:
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            self.samples.bad(raw)
            return
        if not line:
            return
        if line.startswith("#"):
            if line.startswith(HEADER_PREFIX):
                self.header = parse_header(line)
                unit = self.header.get("length_unit")
                if unit is not None:
                    if unit not in LENGTH_UNITS or (self.table_unit is not None and unit != self.table_unit):
                        self.samples.lost(f"the stream's header says length_unit={unit} but the rig table says "
                                          f"{self.table_unit or 'one of ' + ', '.join(LENGTH_UNITS)}")
                        return
                    self._scale = LENGTH_UNITS[unit]
            return
        got = parse_sample(line, self._scale)
        if got is None or (self.settings.output == "pose" and got[1].shape[0] != 7):
            self.samples.bad(raw)
            return
        t, value = got
        if self.settings.output == "point" and value.shape[0] == 7:
            value = value[:3] + Rotation.from_quat(value[[4, 5, 6, 3]]).as_matrix() @ self.settings.point_in_body
        self.samples.push(t_rx, t, None, value)

    # ------------------------------------------------------------------ reading
    def read(self) -> np.ndarray:
        """The averaged reading of ``n_average`` fresh samples, base frame, SI: (6,) or (3,)."""
        t_call, counts0 = time.monotonic(), self.samples.counts()
        if self._sock is None or self.samples.lost_reason is not None:
            self.close()
            self.open()  # a dropped connection: reconnect (HardwareError if the adapter is gone)
        try:
            x = self.samples.take(self.settings.n_average, t_call, self.settings.timeout_s, who=self.who,
                                  max_bad=self.settings.max_bad, counts0=counts0)
        except HardwareError:
            self.close()
            raise
        mean, stats = robust_pose_mean(x, self.settings.outlier_k)
        self.last_stats = stats
        self.last_read_s = time.monotonic() - t_call
        return to_base_reading(mean, self.settings)

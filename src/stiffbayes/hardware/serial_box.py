r"""A multi-channel serial gauge box: several rig sensors on one port, the port opened once.

A box (a USB hub of dial gauges, a multi-channel ADC of wire potentiometers) sends one
ASCII line per sample carrying every channel, optionally led by its own clock::

    12.345678 1.2345 -0.0310 7.5000       # [t_dev [s]]  ch1  ch2  ch3   (unit: mm)

streamed, or in answer to a request. Each rig sensor on the box is one
``[hardware.sensors.<name>]`` table with ``driver = "serial-box"`` and its
``channel``::

    [hardware.sensors.gauge_x]
    driver = "serial-box"       # this module's SerialBoxChannel (entry point)
    port = "/dev/ttyUSB0"       # the box's port: every channel on it names the same
    channels = 3                # values per line
    channel = 1                 # this sensor's (1-based)
    unit = "mm"                 # of the values: m, cm, mm, um, in (distance) or V, mV (volts)
    timestamp = false           # true: the line's first field is the device clock [s]
    # request = "R"             # poll mode: written before each line
    # request = "M{channel}"    # addressed: "M1", "M2", ... each answered by one channel, "[t_dev] v"
    baudrate = 115200
    n_average = 10              # lines averaged per reading (median/MAD outlier rejection)
    timeout_s = 1.0             # s for one complete line
    zero = 0.0                  # m, this channel's zero (subtracted)
    # length_m, supply_volts    # a volts channel: x = (L / V_s) V_o - zero (seed 000 eq. 112)

The box's keys (``port``, ``baudrate``, ``channels``, ``unit``, ``timestamp``,
``request``, ``n_average``, ``timeout_s``, ``max_bad_lines``, ``separator``) must agree
across the channels of one port; the channel's own are ``channel``, ``zero``,
``length_m``, ``supply_volts``, ``outlier_k``.

One port, one reader: a registry keyed by the port path hands every channel of the
port the same :class:`SerialBox` (opened by the first channel, closed with the last).
Channels read together (:func:`stiffbayes.hardware.sample_set.read_together`) share one
acquisition: the first ``read()`` waits ``gather_s`` (20 ms) for the others, then takes
``n_average`` fresh lines (:meth:`SerialSensor._acquire`: the input buffer discarded,
timestamped lines judged against the device clock) and each channel averages its
column; a channel whose ``read()`` came after that acquisition began starts a new one.
A failed acquisition fails every channel that shared it with the same one-line error.
"""

from __future__ import annotations

import re
import threading
import time

import numpy as np

from stiffbayes.errors import ConfigurationError
from stiffbayes.hardware.serial_sensor import (_DISTANCE_UNITS, _VOLT_UNITS, MORE, Calibration, LineProtocol,
                                                SerialSensor, _as_request, _is_number, robust_mean)

__all__ = ["SerialBox", "SerialBoxChannel", "open_boxes"]

#: the keys that belong to the box (equal on every channel of one port)
BOX_KEYS = ("port", "baudrate", "channels", "unit", "timestamp", "request", "n_average", "timeout_s", "max_bad_lines",
            "separator")
CHANNEL_KEYS = ("channel", "zero", "length_m", "supply_volts", "outlier_k")
_IGNORED = ("type", "kind", "name", "anchor", "offset", "axis", "sigma")

_REGISTRY: dict[str, "SerialBox"] = {}
_REGISTRY_LOCK = threading.Lock()


def open_boxes() -> dict[str, int]:
    """The boxes open in this process: port -> number of channels using it."""
    with _REGISTRY_LOCK:
        return {p: len(b.users) for p, b in _REGISTRY.items()}


class SerialBox(SerialSensor):
    """The shared port of a multi-channel box (a :class:`SerialSensor` whose lines carry N values).

    Parameters
    ----------
    port, baudrate, request, n_average, timeout, max_bad_lines : as :class:`SerialSensor`
    channels : N, values per line
    unit : unit of the values (distance or volts units)
    timestamp : the first field of a line is the device clock [s]
    separator : regular expression between fields (default whitespace, comma or semicolon)
    gather_s : how long the first ``read`` of an acquisition waits for the other channels
    """

    def __init__(self, port: str, *, channels: int, unit: str = "mm", timestamp: bool = False, request=None,
                 separator: str = r"[\s,;]+", gather_s: float = 0.02, **kw):
        volts = unit in _VOLT_UNITS
        proto = LineProtocol(pattern=r"(?P<value>.*)", quantity="volts" if volts else "distance", unit=unit,
                             request=_as_request(request))
        super().__init__(port, protocol=proto, calibration=Calibration(1.0, 1.0) if volts else None, **kw)
        self.channels, self.unit, self.timestamp = int(channels), unit, bool(timestamp)
        self.factor = (_VOLT_UNITS if volts else _DISTANCE_UNITS)[unit]
        self._sep = re.compile(separator)
        self.gather_s = float(gather_s)
        self.users: set = set()
        self._lock = threading.Lock()
        self._last = None  # (t_start, samples (n, N) in V or m, error)
        self.addressed = self.protocol.request is not None and b"{channel}" in self.protocol.request
        self._order, self._k, self._row, self._row_t = [], 0, None, []

    def expected(self) -> str:
        return ("t " if self.timestamp else "") + " ".join(f"ch{i + 1}" for i in range(self.channels))

    def parse_line(self, line: bytes):
        """``(device time or None, (N,) values in V or m)``, or None for a line that does not parse."""
        try:
            fields = [f for f in self._sep.split(line.decode("ascii").strip()) if f]
            x = np.array([float(f) for f in fields], dtype=np.float64)
        except (UnicodeDecodeError, ValueError):
            return None
        if x.size != self.channels + self.timestamp or not np.all(np.isfinite(x)):
            return None
        return (float(x[0]) if self.timestamp else None), x[int(self.timestamp):] * self.factor

    def _request(self) -> bytes:
        if not self.addressed:
            return self.protocol.request
        return self.protocol.request.replace(b"{channel}", str(self._order[self._k]).encode())

    def parse_part(self, line: bytes):
        """Addressed mode: one channel's answer ``[t_dev] v``; MORE until every channel in use has
        answered, then ``(the earliest of their times or None, (N,) row, NaN where not in use)``."""
        try:
            fields = [f for f in self._sep.split(line.decode("ascii").strip()) if f]
            x = np.array([float(f) for f in fields], dtype=np.float64)
        except (UnicodeDecodeError, ValueError):
            return None
        if x.size != 1 + self.timestamp or not np.all(np.isfinite(x)):
            return None  # the same channel is asked again
        self._row[self._order[self._k] - 1] = x[-1] * self.factor
        if self.timestamp:
            self._row_t.append(float(x[0]))
        self._k += 1
        if self._k < len(self._order):
            return MORE
        row, t = self._row.copy(), (min(self._row_t) if self.timestamp else None)
        self._k, self._row_t = 0, []
        self._row[:] = np.nan
        return t, row

    def acquire(self, t_call: float):
        """``(rows (n, N) in V or m, unparseable lines, stale lines)``: ``n_average`` lines taken after
        host monotonic time ``t_call``, shared by every channel whose call came before it began (the module)."""
        with self._lock:
            last = self._last
            if last is None or last[0] < t_call:
                time.sleep(self.gather_s)  # let the other channels' reads of this instant arrive
                t_start = time.monotonic()
                self._order = sorted(u.channel for u in self.users) or list(range(1, self.channels + 1))
                self._k, self._row, self._row_t = 0, np.full(self.channels, np.nan), []
                parse = self.parse_part if self.addressed else self.parse_line
                try:
                    rows, bad, stale = self._acquire(self.n_average, parse, self.expected())
                    last = (t_start, np.asarray(rows, dtype=np.float64).reshape(-1, self.channels), None, bad, stale)
                except Exception as err:  # noqa: BLE001 - every channel of this acquisition gets it
                    last = (t_start, None, err, 0, 0)
                self._last = last
        if last[2] is not None:
            raise last[2]
        return last[1], last[3], last[4]


class SerialBoxChannel:
    """One channel of a :class:`SerialBox`: a 1-component sensor (the ``serial-box`` driver).

    Built by :meth:`from_config` (module docstring for the keys); ``read() -> (1,)`` [m],
    ``close()`` releases the box (closed with its last channel).
    """

    n_components = 1

    def __init__(self, box_settings: dict, channel: int, calibration: Calibration, *, outlier_k: float = 3.5,
                 where: str = "[sensor]", open: bool = True):
        self.settings, self.channel, self.calibration = dict(box_settings), int(channel), calibration
        self.port = self.settings["port"]
        self.outlier_k, self.where = float(outlier_k), where
        self.box: SerialBox | None = None
        self.last_stats: dict = {}
        if open:
            self.open()

    def open(self) -> None:
        """Join the box on this port (opening it when this is its first channel)."""
        if self.box is not None:
            return
        s = dict(self.settings)
        with _REGISTRY_LOCK:
            box = _REGISTRY.get(self.port)
            if box is not None:
                for key in BOX_KEYS:
                    if box.settings.get(key) != s.get(key):
                        raise ConfigurationError(
                            f"{self.where}: key {key!r} = {s.get(key)!r} differs from {box.settings.get(key)!r} given by "
                            f"another channel of the box on {self.port} (the box's keys must agree: {', '.join(BOX_KEYS)})")
                if self.channel in {u.channel for u in box.users}:
                    raise ConfigurationError(f"{self.where}: channel {self.channel} of the box on {self.port} is "
                                             "already read by another rig sensor")
            else:
                kw = {"baudrate": s["baudrate"], "n_average": s["n_average"], "timeout": s["timeout_s"],
                      "max_bad_lines": s["max_bad_lines"], "channels": s["channels"], "unit": s["unit"],
                      "timestamp": s["timestamp"], "request": s["request"]}
                if s.get("separator") is not None:
                    kw["separator"] = s["separator"]
                box = SerialBox(self.port, open=True, **kw)
                box.settings = s
                _REGISTRY[self.port] = box
            box.users.add(self)
        self.box = box

    def close(self) -> None:
        """Leave the box; the last channel closes the port (idempotent)."""
        box, self.box = self.box, None
        if box is None:
            return
        with _REGISTRY_LOCK:
            box.users.discard(self)
            if not box.users:
                if _REGISTRY.get(box.port) is box:
                    del _REGISTRY[box.port]
                box.close()

    def read(self) -> np.ndarray:
        """This channel's averaged, calibrated reading, shape (1,) [m], from lines taken after the call."""
        t_call = time.monotonic()
        self.open()
        rows, bad, stale = self.box.acquire(t_call)
        q = self.box.protocol.quantity
        x = np.array([self.calibration.to_metres(v, q) for v in rows[:, self.channel - 1]])
        mean, keep = robust_mean(x, self.outlier_k)
        self.last_stats = {"n_samples": int(x.size), "n_used": int(np.sum(keep)), "n_rejected": int(x.size - np.sum(keep)),
                           "n_bad_lines": int(bad), "n_stale": int(stale), "median": float(np.median(x)),
                           "std": float(np.std(x[keep], ddof=1)) if np.sum(keep) > 1 else 0.0}
        return np.array([mean])

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @classmethod
    def from_config(cls, config: dict, *, where: str = "[sensor]", open: bool = True) -> "SerialBoxChannel":
        """A channel from its ``[hardware.sensors.<name>]`` table (module docstring); ConfigurationError
        naming ``where`` and the key for a missing or bad key. ``open=False`` validates only."""
        if not isinstance(config, dict):
            raise ConfigurationError(f"{where}: expected a table, got {type(config).__name__}")
        known = BOX_KEYS + CHANNEL_KEYS
        for key in config:
            if key not in known and key not in _IGNORED and key != "driver":
                raise ConfigurationError(f"{where}: unknown key {key!r} for a serial-box channel (known: {', '.join(known)})")
        for key in ("port", "channels", "channel"):
            if key not in config:
                raise ConfigurationError(f"{where}: missing key {key!r} (a serial-box channel needs port, channels, channel)")

        def num(key, default, *, integer=False, positive=True):
            v = config.get(key, default)
            if v is None:
                return None
            ok = (isinstance(v, int) if integer else _is_number(v)) and not isinstance(v, bool)
            if not ok or (positive and not v > 0) or (not positive and integer and v < 0):
                raise ConfigurationError(f"{where}: key {key!r} must be {'an integer' if integer else 'a number'}"
                                         f"{' > 0' if positive else ''}, got {v!r}")
            return int(v) if integer else float(v)

        port = config["port"]
        if not isinstance(port, str) or not port:
            raise ConfigurationError(f"{where}: key 'port' must be a device path string, got {port!r}")
        channels, channel = num("channels", None, integer=True), num("channel", None, integer=True)
        if channel > channels:
            raise ConfigurationError(f"{where}: key 'channel' {channel} is beyond the box's {channels} channels")
        unit = config.get("unit", "mm")
        if unit not in _DISTANCE_UNITS and unit not in _VOLT_UNITS:
            raise ConfigurationError(f"{where}: key 'unit' {unit!r} is not one of {', '.join([*_DISTANCE_UNITS, *_VOLT_UNITS])}")
        stamp = config.get("timestamp", False)
        if not isinstance(stamp, bool):
            raise ConfigurationError(f"{where}: key 'timestamp' must be true or false, got {stamp!r}")
        request = _as_request(config["request"], where=f"{where}: key 'request'") if "request" in config else None
        sep = config.get("separator")
        if sep is not None:
            try:
                re.compile(sep)
            except (re.error, TypeError):
                raise ConfigurationError(f"{where}: key 'separator' must be a regular expression, got {sep!r}") from None
        n_average = num("n_average", 10, integer=True)
        bad = num("max_bad_lines", None, integer=True, positive=False)
        settings = {"port": port, "baudrate": num("baudrate", 115200, integer=True), "channels": channels, "unit": unit,
                    "timestamp": stamp, "request": request, "n_average": n_average, "timeout_s": num("timeout_s", 1.0),
                    "max_bad_lines": max(5, n_average) if bad is None else bad, "separator": sep}
        length, supply = num("length_m", None), num("supply_volts", None)
        if unit in _VOLT_UNITS and (length is None or supply is None):
            raise ConfigurationError(f"{where}: a volts channel needs keys 'length_m' and 'supply_volts' (seed 000 eq. 112)")
        try:
            cal = Calibration(length, supply, zero_m=num("zero", 0.0, positive=False))
        except ConfigurationError as exc:
            raise ConfigurationError(f"{where}: {exc}") from None
        return cls(settings, channel, cal, outlier_k=num("outlier_k", 3.5), where=where, open=open)

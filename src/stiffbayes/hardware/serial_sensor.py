r"""A displacement sensor read over a serial line (pyserial): wire potentiometer, gauge.

The instrument sends (or answers a request with) one ASCII line per sample, for
example ``V=1.2345`` (volts across the wiper of a wire potentiometer) or
``D=12.345 mm`` (a distance with its unit). :class:`SerialSensor` parses the lines
with a :class:`LineProtocol`, converts them to metres with a :class:`Calibration`,
averages ``n_average`` samples with median/MAD outlier rejection and returns a (1,)
array in SI units (DESIGN §6, sensor backend interface of docs/internals.md).

Calibration of a wire potentiometer used as a voltage divider (seed 000 eq. 110-113):
the wiper resistance is R_x / R_L = x / L (110), so V_o = (x / L) V_s (111) and

.. math:: x = \frac{L}{V_s} V_o \qquad (112), \qquad
          \text{reading} = x - x_0

with L the wire's measuring length, V_s the supply voltage and x_0 a zero offset
(the campaign differences loaded − unloaded readings, so x_0 cancels there).

Robustness: unparseable lines (garbage, partial lines glued to the next one, unknown
units) are skipped and counted; more than ``max_bad_lines`` in one read raises
:class:`~stiffbayes.errors.HardwareError`. No complete line within ``timeout`` → a
HardwareError naming the port and the time-out. A vanished device (USB unplugged,
pty master closed, I/O error) → a HardwareError saying so; the next ``read()`` tries
to reopen the port. Every failure is a one-line :class:`StiffbayesError`, so the CLI
prints it without a traceback. The port is opened exclusively (pyserial's flock), so a
second reader of the same device fails at once instead of stealing lines.

Rig TOML (:meth:`SerialSensor.from_config`)::

    [sensor]
    port = "/dev/ttyUSB0"
    baudrate = 115200
    protocol = "volts"          # "volts" | "distance" | a table, see LineProtocol
    request = "R\n"             # optional: poll mode (written before each sample)
    length_m = 1.0              # wire measuring length L (volts protocol)
    supply_volts = 10.0         # V_s (volts protocol)
    zero = 0.0                  # x_0 [m]
    n_average = 10
    timeout_s = 1.0
"""

from __future__ import annotations

import dataclasses
import math
import re
import termios
import time

import numpy as np
import serial

from stiffbayes.errors import ConfigurationError, HardwareError
from stiffbayes.hardware.sample_set import DeviceClock

__all__ = ["LineProtocol", "Calibration", "SerialSensor", "PRESETS", "robust_mean"]

_NUM = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"

#: metres per unit (distance) or volts per unit (volts)
_DISTANCE_UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6, "µm": 1e-6, "μm": 1e-6, "in": 0.0254}
_VOLT_UNITS = {"V": 1.0, "mV": 1e-3}


@dataclasses.dataclass(frozen=True)
class LineProtocol:
    """How one sample looks on the wire.

    Attributes
    ----------
    pattern : regular expression matched against the whole line (``re.fullmatch``,
        after stripping whitespace and ``\\r``) with a named group ``value`` and,
        optionally, ``unit``
    quantity : ``"volts"`` (calibrated with eq. 112) or ``"distance"``
    unit : unit assumed when the line carries none (``"V"`` or e.g. ``"mm"``)
    request : bytes written before each sample (poll mode), or None (streaming)
    encoding : text encoding of the lines
    """

    pattern: str
    quantity: str = "volts"
    unit: str = "V"
    request: bytes | None = None
    encoding: str = "ascii"

    def __post_init__(self):
        if self.quantity not in ("volts", "distance"):
            raise ConfigurationError(f"protocol: 'quantity' must be 'volts' or 'distance', got {self.quantity!r}")
        try:
            rx = re.compile(self.pattern)
        except re.error as exc:
            raise ConfigurationError(f"protocol: 'pattern' is not a valid regular expression ({exc})") from None
        if "value" not in rx.groupindex:
            raise ConfigurationError("protocol: 'pattern' needs a named group (?P<value>...)")
        if self.unit not in self._units():
            raise ConfigurationError(
                f"protocol: unknown unit {self.unit!r} for {self.quantity} (known: {', '.join(self._units())})"
            )
        object.__setattr__(self, "_rx", rx)

    def _units(self):
        return _VOLT_UNITS if self.quantity == "volts" else _DISTANCE_UNITS

    @property
    def mode(self) -> str:
        """``"poll"`` when a request is written before each sample, else ``"stream"``."""
        return "stream" if self.request is None else "poll"

    def with_request(self, request) -> "LineProtocol":
        """The same protocol in poll mode (a str gets ``\\n`` appended unless it ends a line)."""
        return dataclasses.replace(self, request=_as_request(request))

    @property
    def has_time(self) -> bool:
        """True when the lines carry the device's timestamp (a named group ``time``, seconds)."""
        return "time" in self._rx.groupindex

    def parse(self, line: bytes):
        """``(value, unit)`` of one line in the line's unit, or None if it does not parse."""
        got = self.parse_timed(line)
        return None if got is None else got[1:]

    def parse_timed(self, line: bytes):
        """``(device time [s] or None, value, unit)`` of one line, or None if it does not parse."""
        try:
            text = line.decode(self.encoding).strip()
        except UnicodeDecodeError:
            return None
        m = self._rx.fullmatch(text)
        if m is None:
            return None
        try:
            value = float(m.group("value"))
            t = float(m.group("time")) if self.has_time else None
        except (TypeError, ValueError):
            return None
        unit = m.groupdict().get("unit") or self.unit
        if unit not in self._units() or not math.isfinite(value) or (t is not None and not math.isfinite(t)):
            return None
        return t, value, unit

    def to_base(self, value: float, unit: str) -> float:
        """Value in V (volts) or m (distance)."""
        return value * self._units()[unit]

    @classmethod
    def from_spec(cls, spec, *, where: str = "protocol") -> "LineProtocol":
        """A protocol from a preset name, a regular expression, a table or a LineProtocol.

        A table has ``pattern`` or ``preset``, and optionally ``quantity``, ``unit``,
        ``request``, ``encoding``.
        """
        if isinstance(spec, LineProtocol):
            return spec
        if isinstance(spec, str):
            if spec in PRESETS:
                return PRESETS[spec]
            if "(?P<value>" in spec:
                return cls(pattern=spec)
            raise ConfigurationError(
                f"{where}: unknown protocol {spec!r} (presets: {', '.join(PRESETS)}; or a regex with (?P<value>...))"
            )
        if isinstance(spec, dict):
            known = {"pattern", "preset", "quantity", "unit", "request", "encoding", "timestamp"}
            for key in spec:
                if key not in known:
                    raise ConfigurationError(f"{where}: unknown key {key!r} (known: {', '.join(sorted(known))})")
            if "preset" in spec:
                if spec["preset"] not in PRESETS:
                    raise ConfigurationError(f"{where}: unknown preset {spec['preset']!r} (known: {', '.join(PRESETS)})")
                base = dataclasses.asdict(PRESETS[spec["preset"]])
            elif "pattern" in spec:
                base = {"pattern": spec["pattern"]}
            else:
                raise ConfigurationError(f"{where}: needs 'pattern' or 'preset'")
            for key in ("pattern", "quantity", "unit", "encoding"):
                if key in spec:
                    if not isinstance(spec[key], str):
                        raise ConfigurationError(f"{where}: key {key!r} must be a string, got {spec[key]!r}")
                    base[key] = spec[key]
            if "request" in spec:
                base["request"] = _as_request(spec["request"], where=f"{where}: key 'request'")
            if "unit" not in spec and "quantity" in spec and "preset" not in spec:
                base["unit"] = "V" if spec["quantity"] == "volts" else "mm"
            stamp = spec.get("timestamp", False)
            if not isinstance(stamp, bool):
                raise ConfigurationError(f"{where}: key 'timestamp' must be true or false, got {stamp!r}")
            if stamp:  # each line starts with the device's clock: "T=<seconds> <sample>"
                base["pattern"] = TIME_PREFIX + base["pattern"]
            try:
                return cls(**base)
            except ConfigurationError as exc:
                raise ConfigurationError(f"{where}: {str(exc).removeprefix('protocol: ')}") from None
        raise ConfigurationError(f"{where}: expected a preset name, a regex or a table, got {type(spec).__name__}")


def _as_request(request, *, where: str = "request"):
    if request is None:
        return None
    if isinstance(request, str):
        request = request.encode("ascii", errors="strict") if request.isascii() else None
        if request is None:
            raise ConfigurationError(f"{where}: must be ASCII")
    if not isinstance(request, (bytes, bytearray)) or not request:
        raise ConfigurationError(f"{where}: must be a non-empty string, got {request!r}")
    request = bytes(request)
    if not request.endswith((b"\n", b"\r")):
        request += b"\n"
    return request


#: what a parser returns for a line that is one part of a sample (the next request follows)
MORE = object()

#: the prefix of a timestamped line (protocol key ``timestamp = true``): ``T=<device clock, s> ``
TIME_PREFIX = rf"T\s*=\s*(?P<time>{_NUM})\s+"

#: built-in protocols: ``V=1.2345`` (optionally ``V=1.2 V``/``mV``) and ``D=12.345 mm``
PRESETS = {
    "volts": LineProtocol(pattern=rf"V\s*=\s*(?P<value>{_NUM})\s*(?P<unit>m?V)?", quantity="volts", unit="V"),
    "distance": LineProtocol(
        pattern=rf"D\s*=\s*(?P<value>{_NUM})\s*(?P<unit>[a-zµμ]+)?", quantity="distance", unit="mm"
    ),
}


@dataclasses.dataclass(frozen=True)
class Calibration:
    r"""Volts or distance → metres.

    ``reading = (L / V_s) V_o − zero_m`` for volts (seed 000 eq. 112) and
    ``reading = d − zero_m`` for a distance already converted to metres.

    Attributes
    ----------
    length_m : L, the potentiometer's measuring length [m] (volts only)
    supply_volts : V_s, the supply voltage [V] (volts only)
    zero_m : x_0, subtracted from every reading [m]
    """

    length_m: float | None = None
    supply_volts: float | None = None
    zero_m: float = 0.0

    def __post_init__(self):
        for name in ("length_m", "supply_volts"):
            v = getattr(self, name)
            if v is not None and (not _is_number(v) or not v > 0):
                raise ConfigurationError(f"calibration: {name!r} must be a positive number, got {v!r}")
        if not _is_number(self.zero_m):
            raise ConfigurationError(f"calibration: 'zero_m' must be a finite number, got {self.zero_m!r}")

    def to_metres(self, value: float, quantity: str) -> float:
        """Apply eq. (112) (volts) or pass a distance through, then subtract the zero."""
        if quantity == "volts":
            return (self.length_m / self.supply_volts) * value - self.zero_m
        return value - self.zero_m


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def robust_mean(samples, k: float = 3.5):
    r"""Mean of the samples within ``k`` robust standard deviations of the median.

    .. math:: s = 1.4826\,\mathrm{median}|x_i - \tilde x|, \qquad
              \bar x = \mathrm{mean}\{x_i : |x_i - \tilde x| \le k s\}

    (MAD scale, consistent for Gaussian noise). When more than half the samples are
    identical (MAD = 0, e.g. a quantised ADC) the scale falls back to
    1.2533·mean|x_i − x̃|. Returns ``(mean, inlier mask)``.
    """
    x = np.asarray(samples, dtype=np.float64)
    med = np.median(x)
    dev = np.abs(x - med)
    scale = 1.4826 * np.median(dev)
    if scale == 0.0:
        scale = 1.2533 * np.mean(dev)
    keep = dev <= k * scale if scale > 0 else dev == 0
    return float(np.mean(x[keep])), keep


class SerialSensor:
    """A 1-component displacement sensor on a serial port (pyserial).

    Parameters
    ----------
    port : device path (``/dev/ttyUSB0``, a pty slave, ...)
    baudrate : line speed
    protocol : preset name (``"volts"``, ``"distance"``), regex, table or LineProtocol
    request : write this before each sample (poll mode); overrides the protocol's
    calibration : Calibration (volts protocols need ``length_m`` and ``supply_volts``)
    n_average : samples averaged per :meth:`read`
    timeout : seconds to wait for one complete line
    outlier_k : outlier threshold in robust standard deviations (:func:`robust_mean`)
    max_bad_lines : unparseable lines tolerated per read (default ``max(5, n_average)``)
    open : open the port now (else at the first read)

    Attributes
    ----------
    last_stats : dict of the last read: ``n_samples, n_used, n_rejected, n_bad_lines,
        median, std`` (SI)
    n_bad_lines_total : unparseable lines seen since construction
    """

    n_components = 1

    def __init__(
        self,
        port: str,
        *,
        baudrate: int = 115200,
        protocol="volts",
        request=None,
        calibration: Calibration | None = None,
        n_average: int = 10,
        timeout: float = 1.0,
        outlier_k: float = 3.5,
        max_bad_lines: int | None = None,
        open: bool = True,
    ):
        if not isinstance(port, str) or not port:
            raise ConfigurationError(f"serial sensor: 'port' must be a device path, got {port!r}")
        self.port = port
        self.protocol = LineProtocol.from_spec(protocol)
        if request is not None:
            self.protocol = self.protocol.with_request(request)
        self.calibration = calibration if calibration is not None else Calibration()
        if self.protocol.quantity == "volts" and (
            self.calibration.length_m is None or self.calibration.supply_volts is None
        ):
            raise ConfigurationError(
                f"serial sensor {port}: a volts protocol needs calibration length_m and supply_volts (seed 000 eq. 112)"
            )
        for name, v, lo in (("baudrate", baudrate, 1), ("n_average", n_average, 1)):
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise ConfigurationError(f"serial sensor {port}: {name!r} must be an integer >= {lo}, got {v!r}")
        for name, v in (("timeout", timeout), ("outlier_k", outlier_k)):
            if not _is_number(v) or not v > 0:
                raise ConfigurationError(f"serial sensor {port}: {name!r} must be a positive number, got {v!r}")
        self.baudrate = baudrate
        self.n_average = n_average
        self.timeout = float(timeout)
        self.outlier_k = float(outlier_k)
        self.max_bad_lines = max(5, n_average) if max_bad_lines is None else int(max_bad_lines)
        self.max_line_bytes = 256
        self.last_stats: dict = {}
        self.n_bad_lines_total = 0
        self._ser = None
        self._buf = bytearray()
        self._n_stale = 0
        self.clock = DeviceClock()  # the device clock's offset (timestamped lines)
        if open:
            self.open()

    # ----------------------------------------------------------------- lifecycle
    def open(self) -> None:
        """Open the port (no-op when open); HardwareError if it cannot be opened."""
        if self._ser is not None:
            return
        try:
            self._ser = serial.Serial(
                self.port, self.baudrate, timeout=min(self.timeout, 0.05), write_timeout=self.timeout, exclusive=True
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise HardwareError(f"sensor on {self.port}: could not open the serial port ({_short(exc)})") from None
        self._buf.clear()
        self.clock.reset()  # another device (or the same one replugged) may have another clock

    def close(self) -> None:
        """Close the port (idempotent)."""
        ser, self._ser = self._ser, None
        self._buf.clear()
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError, termios.error):
                pass

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    @classmethod
    def from_config(
        cls,
        config: dict,
        *,
        where: str = "[sensor]",
        ignore=("type", "kind", "name", "anchor", "offset", "axis", "sigma"),
        open: bool = True,
    ) -> "SerialSensor":
        """Build from a rig-TOML ``[sensor]`` table (module docstring for the keys).

        Keys in ``ignore`` (the measurement model's: type, anchor, offset, sigma, ...)
        are skipped; any other unknown key, a missing ``port`` or a bad value raises
        ConfigurationError naming the key.
        """
        if not isinstance(config, dict):
            raise ConfigurationError(f"{where}: expected a table, got {type(config).__name__}")
        known = (
            "port", "baudrate", "protocol", "request", "length_m", "supply_volts", "zero",
            "n_average", "timeout_s", "outlier_k", "max_bad_lines",
        )  # fmt: skip
        for key in config:
            if key not in known and key not in ignore:
                raise ConfigurationError(f"{where}: unknown key {key!r} (known: {', '.join(known)})")
        if "port" not in config:
            raise ConfigurationError(f"{where}: missing key 'port' (e.g. port = \"/dev/ttyUSB0\")")
        if not isinstance(config["port"], str) or not config["port"]:
            raise ConfigurationError(f"{where}: key 'port' must be a device path string, got {config['port']!r}")

        def num(key, default, *, positive=True, integer=False):
            if key not in config:
                return default
            v = config[key]
            ok = (isinstance(v, int) if integer else _is_number(v)) and not isinstance(v, bool)
            if not ok or (positive and not v > 0):
                kind = "a positive integer" if integer else ("a positive number" if positive else "a finite number")
                raise ConfigurationError(f"{where}: key {key!r} must be {kind}, got {v!r}")
            return int(v) if integer else float(v)

        protocol = LineProtocol.from_spec(config.get("protocol", "volts"), where=f"{where}: key 'protocol'")
        if "request" in config:
            protocol = dataclasses.replace(protocol, request=_as_request(config["request"], where=f"{where}: key 'request'"))
        length = num("length_m", None)
        supply = num("supply_volts", None)
        if protocol.quantity == "volts":
            for key, v in (("length_m", length), ("supply_volts", supply)):
                if v is None:
                    raise ConfigurationError(f"{where}: missing key {key!r} (needed by a volts protocol, seed 000 eq. 112)")
        calibration = Calibration(length_m=length, supply_volts=supply, zero_m=num("zero", 0.0, positive=False))
        return cls(
            config["port"],
            baudrate=num("baudrate", 115200, integer=True),
            protocol=protocol,
            calibration=calibration,
            n_average=num("n_average", 10, integer=True),
            timeout=num("timeout_s", 1.0),
            outlier_k=num("outlier_k", 3.5),
            max_bad_lines=_non_negative(num("max_bad_lines", None, positive=False, integer=True), where),
            open=open,
        )

    # ----------------------------------------------------------------- reading
    def _lost(self, exc) -> HardwareError:
        self.close()
        return HardwareError(
            f"sensor on {self.port}: device disconnected or unreadable ({_short(exc)}); "
            "check the cable and the port, the next read reopens it"
        )

    def _read_line(self) -> bytes:
        """One line (without terminator) within ``timeout`` seconds, else HardwareError."""
        ser = self._ser
        deadline = time.monotonic() + self.timeout
        while True:
            idx = self._buf.find(b"\n")
            if idx >= 0:
                line = bytes(self._buf[:idx])
                del self._buf[: idx + 1]
                return line.rstrip(b"\r")
            if len(self._buf) > self.max_line_bytes:  # a runaway line without terminator
                line = bytes(self._buf)
                self._buf.clear()
                return line
            if time.monotonic() >= deadline:
                what = f" after the request {self.protocol.request!r}" if self.protocol.request else ""
                raise HardwareError(
                    f"sensor on {self.port}: no complete line within the {self.timeout:g} s time-out{what} "
                    "(device silent, wrong baud rate or protocol?)"
                )
            try:
                waiting = ser.in_waiting
                chunk = ser.read(waiting if waiting > 0 else 1)
            except (serial.SerialException, OSError, termios.error) as exc:
                raise self._lost(exc) from None
            self._buf.extend(chunk)

    # ----------------------------------------------------------------- freshness
    def _acquire(self, n: int, parse, expected: str):
        """``n`` samples taken after this call: (payloads, unparseable lines, stale lines).

        ``parse(line) -> None | MORE | (device time or None, payload)``. Everything buffered
        before the call is discarded (the input buffer; a stream's first, maybe partial,
        line). Timestamped lines are judged by ``self.clock`` (:class:`DeviceClock`): those stamped before
        the call are dropped; none fresh within ``timeout`` (the device keeps sending
        old samples) raises HardwareError.
        """
        self.open()
        ser = self._ser
        t_call = time.monotonic()
        try:
            ser.reset_input_buffer()
        except (serial.SerialException, OSError, termios.error) as exc:
            raise self._lost(exc) from None
        self._buf.clear()
        if self.protocol.request is None:
            self._read_line()  # the first line after a flush may be a fragment: drop it
        rows, bad, last_bad, n_fresh, t_progress = [], 0, b"", 0, None
        fresh, n_judged, o_judged = [], 0, None  # rows judged so far, against the estimate o_judged
        while True:
            judged, offset = True, None
            if rows and rows[-1][0] is not None:
                offset, judged = self.clock.offset()[0], self.clock.trusted
                if judged:  # O(1) a line unless the estimate moved (then every row is judged again)
                    new = rows if offset != o_judged else rows[n_judged:]
                    ok = [p for t, p in new if t is not None and self.clock.fresh(t, t_call)]
                    fresh = ok if offset != o_judged else fresh + ok
                    n_judged, o_judged = len(rows), offset
            else:
                fresh = [p for _, p in rows]
            if judged:
                if len(fresh) >= n:
                    return fresh[:n], bad, len(rows) - len(fresh)
                now = time.monotonic()
                if t_progress is None or len(fresh) > n_fresh:
                    n_fresh, t_progress = len(fresh), now
                elif now - t_progress > self.timeout and (self._caught_up() or now - t_call > 10 * self.timeout):
                    self.clock.reset()  # the device clock may have been reset: the next read estimates anew
                    raise HardwareError(
                        f"sensor on {self.port}: no fresh sample within the {self.timeout:g} s time-out: "
                        f"{len(rows) - len(fresh)} lines were timestamped before the read (device clock "
                        f"{offset:+.3f} s from the host's); samples from before the arm settled are refused")
            if self.protocol.request is not None:
                try:
                    ser.reset_input_buffer()
                    self._buf.clear()
                    ser.write(self._request())
                except serial.SerialTimeoutException:
                    raise HardwareError(
                        f"sensor on {self.port}: writing the request timed out after {self.timeout:g} s"
                    ) from None
                except (serial.SerialException, OSError, termios.error) as exc:
                    raise self._lost(exc) from None
            line = self._read_line()
            t_rx = time.monotonic()
            parsed = parse(line)
            if parsed is MORE:  # one part of a sample (a box's addressed channel): ask for the next
                continue
            if parsed is None:
                bad += 1
                self.n_bad_lines_total += 1
                last_bad = line
                if bad > self.max_bad_lines:
                    raise HardwareError(
                        f"sensor on {self.port}: {bad} unparseable lines while reading {n} samples "
                        f"(last {last_bad[:40]!r}; expected lines matching {expected[:60]!r})"
                    )
                continue
            if parsed[0] is not None:
                self.clock.add(t_rx, parsed[0])
            rows.append(parsed)

    def _caught_up(self) -> bool:
        """Nothing received is left to parse (a late backlog is judged to its end before a refusal)."""
        try:
            return b"\n" not in self._buf and self._ser.in_waiting == 0
        except (serial.SerialException, OSError, termios.error, AttributeError):
            return True

    def _request(self) -> bytes:
        """The request written before the next line (poll mode)."""
        return self.protocol.request

    def read_samples(self, n: int | None = None):
        """``n`` (default ``n_average``) calibrated samples [m] and the unparseable line count.

        Only samples taken after the call (:meth:`_acquire`): a read begins after the arm
        settled, so nothing from the previous pose reaches the average.
        """
        n = self.n_average if n is None else int(n)
        proto, cal = self.protocol, self.calibration

        def parse(line):
            got = proto.parse_timed(line)
            if got is None:
                return None
            t, value, unit = got
            return t, cal.to_metres(proto.to_base(value, unit), proto.quantity)

        samples, bad, self._n_stale = self._acquire(n, parse, proto.pattern)
        return np.asarray(samples, dtype=np.float64), bad

    def read(self) -> np.ndarray:
        """Averaged, calibrated reading, shape (1,) [m] (robust mean of ``n_average`` samples)."""
        x, bad = self.read_samples()
        mean, keep = robust_mean(x, self.outlier_k)
        self.last_stats = {
            "n_samples": int(x.size),
            "n_used": int(np.sum(keep)),
            "n_rejected": int(x.size - np.sum(keep)),
            "n_bad_lines": int(bad),
            "median": float(np.median(x)),
            "std": float(np.std(x[keep], ddof=1)) if np.sum(keep) > 1 else 0.0,
            "n_stale": int(self._n_stale),
        }
        return np.array([mean])

    def tare(self) -> float:
        """Set the zero offset so that the current position reads 0; returns it [m]."""
        current = float(self.read()[0]) + self.calibration.zero_m
        self.calibration = dataclasses.replace(self.calibration, zero_m=current)
        return current


def _non_negative(v, where):
    if v is not None and v < 0:
        raise ConfigurationError(f"{where}: key 'max_bad_lines' must be >= 0, got {v!r}")
    return v


def _short(exc) -> str:
    args = getattr(exc, "args", ())
    if len(args) == 2 and isinstance(args[0], int) and isinstance(args[1], str):  # termios.error
        return f"[Errno {args[0]}] {args[1]}"
    return " ".join(str(exc).split()) or type(exc).__name__

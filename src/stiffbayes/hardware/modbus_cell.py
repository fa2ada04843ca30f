r"""A load-cell amplifier over Modbus TCP or RTU as a force meter (driver ``modbus-loadcell``).

The cell sits in the pull's cable (or under the hanging mass) and measures one
number, the pull's magnitude F [N]; the amplifier (HBM/HBK, Flintec, Laumas, Mettler
and most DIN-rail weighing transmitters) publishes it in a holding or input
register, read here with pymodbus (``pymodbus.client.ModbusTcpClient`` /
``ModbusSerialClient``, the RTU framer over a serial port):

    F = scale · raw + offset − F_zero

where ``raw`` is the register(s) decoded as ``data_type`` in ``word_order``,
``F_zero`` the mean taken by :meth:`ModbusLoadCell.zero` (the cable unloaded, just
before the load goes on) and F the mean of ``n_samples`` requests sent after
:meth:`ModbusLoadCell.read` was called (a Modbus read is a request, answered with the
amplifier's current value: nothing buffered from before).

A 1-axis reading becomes a wrench on the load's nominal line of action
(:func:`stiffbayes.hardware.force_meters.wrench_from_magnitude`): the campaign hands
:meth:`read` the nominal wrench w0 = [f0; m0] at the pose and the measured one is
w0 F/|f0|, each component's sd σ_w,i = σ_F |w0_i| / |f0|, with
σ_F = sqrt(force_sd² + s²/n) (``force_sd``: the cell's calibrated accuracy [N], s the
samples' standard deviation).

``[hardware.force_meter]`` keys: ``driver = "modbus-loadcell"``; ``transport``
("tcp" | "rtu", default "tcp"); TCP: ``host``, ``port`` (502); RTU: ``serial_port``,
``baudrate`` (19200), ``parity`` ("N" | "E" | "O"), ``stopbits`` (1), ``bytesize`` (8);
``unit_id`` (1, the device id), ``register`` (0-based address), ``register_type``
("holding" | "input", default "holding"), ``data_type`` ("int16", "uint16", "int32",
"uint32", "float32"; default "int32"), ``word_order`` ("big" | "little": which
16-bit word comes first, default "big"), ``scale`` [N per count] (1.0, may be
negative: a cell that reads compression positive), ``offset`` [N] (0.0), ``force_sd``
[N] (required), ``n_samples`` (10), ``timeout_s`` (1.0).
"""

from __future__ import annotations

import math

import numpy as np

from stiffbayes.errors import ConfigurationError, HardwareError
from stiffbayes.hardware.force_meters import check_keys, integer, number, wrench_from_magnitude

__all__ = ["ModbusLoadCell"]

_KEYS = ("transport", "host", "port", "serial_port", "baudrate", "parity", "stopbits", "bytesize", "unit_id", "register",
         "register_type", "data_type", "word_order", "scale", "offset", "force_sd", "n_samples", "timeout_s")
_WORDS = {"int16": 1, "uint16": 1, "int32": 2, "uint32": 2, "float32": 2}


def _choice(t, key, where, default, options):
    v = t.get(key, default)
    if v not in options:
        raise ConfigurationError(f"{where}: key {key!r} must be one of {', '.join(map(repr, options))}, got {v!r}")
    return v


class ModbusLoadCell:
    """A 1-axis load cell read over Modbus (module docstring); ``read(nominal_wrench=w0)``."""

    n_components = 1
    needs_nominal = True

    def __init__(self, settings: dict, where: str):
        self.s, self.where = dict(settings), where
        self.client = None
        self._zero = None
        s = self.s
        self.peer = f"{s['host']}:{s['port']}" if s["transport"] == "tcp" else str(s["serial_port"])

    # --------------------------------------------------------------- config
    @classmethod
    def settings_from_table(cls, table, where: str) -> dict:
        t = check_keys(table, _KEYS, where)
        s = {"transport": _choice(t, "transport", where, "tcp", ("tcp", "rtu"))}
        if s["transport"] == "tcp":
            host = t.get("host")
            if not isinstance(host, str) or not host.strip():
                raise ConfigurationError(f"{where}: transport 'tcp' needs key 'host' (the amplifier's address), got {host!r}")
            s.update(host=host.strip(), port=integer(t, "port", where, 502, lo=1, hi=65535))
        else:
            port = t.get("serial_port")
            if not isinstance(port, str) or not port.strip():
                raise ConfigurationError(f"{where}: transport 'rtu' needs key 'serial_port' (e.g. '/dev/ttyUSB0'), got {port!r}")
            s.update(serial_port=port.strip(), baudrate=integer(t, "baudrate", where, 19200, lo=300, hi=4000000),
                     parity=_choice(t, "parity", where, "N", ("N", "E", "O")),
                     stopbits=_choice(t, "stopbits", where, 1, (1, 2)), bytesize=_choice(t, "bytesize", where, 8, (7, 8)))
        if "force_sd" not in t:
            raise ConfigurationError(f"{where}: missing key 'force_sd' (the cell's calibrated accuracy [N], 1 sd)")
        scale = number(t, "scale", where, 1.0, positive=False)
        if scale == 0:
            raise ConfigurationError(f"{where}: key 'scale' must not be 0 [N per count]")
        s.update(unit_id=integer(t, "unit_id", where, 1, lo=0, hi=247), register=integer(t, "register", where, 0, lo=0, hi=65535),
                 register_type=_choice(t, "register_type", where, "holding", ("holding", "input")),
                 data_type=_choice(t, "data_type", where, "int32", tuple(_WORDS)),
                 word_order=_choice(t, "word_order", where, "big", ("big", "little")), scale=scale,
                 offset=number(t, "offset", where, 0.0, positive=False), force_sd=number(t, "force_sd", where, None, positive=False, lo=0.0),
                 n_samples=integer(t, "n_samples", where, 10, lo=1, hi=10000), timeout_s=number(t, "timeout_s", where, 1.0))
        return s

    @classmethod
    def from_config(cls, table, *, where: str, open: bool = True, robot=None):
        """Validate ``table``; with ``open`` connect (HardwareError naming the server when it cannot)."""
        s = cls.settings_from_table(table, where)
        if not open:
            return s
        cell = cls(s, where)
        cell.open()
        return cell

    # --------------------------------------------------------------- link
    def open(self) -> None:
        try:
            from pymodbus.client import ModbusSerialClient, ModbusTcpClient
        except ImportError as exc:
            raise HardwareError(f"{self.where}: pymodbus is not installed ({exc}); pip install 'stiffbayes[modbus]'") from None
        s = self.s
        if s["transport"] == "tcp":
            self.client = ModbusTcpClient(s["host"], port=s["port"], timeout=s["timeout_s"], retries=1, reconnect_delay=0.0)
        else:
            self.client = ModbusSerialClient(s["serial_port"], baudrate=s["baudrate"], parity=s["parity"], stopbits=s["stopbits"],
                                             bytesize=s["bytesize"], timeout=s["timeout_s"], retries=1, reconnect_delay=0.0)
        try:
            ok = self.client.connect()
        except Exception as exc:  # noqa: BLE001 - pymodbus / the OS: one line
            ok, why = False, f" ({exc})"
        else:
            why = ""
        if not ok:
            self.close()
            raise HardwareError(f"{self.where}: cannot connect to the Modbus load-cell amplifier at {self.peer}{why}")

    def _raw(self) -> float:
        s, c = self.s, self.client
        if c is None:
            raise HardwareError(f"{self.where}: the Modbus link to {self.peer} is closed")
        n = _WORDS[s["data_type"]]
        fn = c.read_holding_registers if s["register_type"] == "holding" else c.read_input_registers
        try:
            rr = fn(s["register"], count=n, device_id=s["unit_id"])
        except Exception as exc:  # noqa: BLE001 - ModbusException, ConnectionException, OSError
            raise HardwareError(f"{self.where}: no answer from the Modbus amplifier at {self.peer} "
                                f"({' '.join(str(exc).split())[:160]})") from None
        if rr.isError() or len(getattr(rr, "registers", ())) != n:
            raise HardwareError(f"{self.where}: the Modbus amplifier at {self.peer} refused reading {s['register_type']} "
                                f"register {s['register']} of unit {s['unit_id']} ({' '.join(str(rr).split())[:120]})")
        v = c.convert_from_registers(rr.registers, getattr(c.DATATYPE, s["data_type"].upper()), word_order=s["word_order"])
        v = float(v)
        if not math.isfinite(v):
            raise HardwareError(f"{self.where}: the Modbus amplifier at {self.peer} sent a non-finite value")
        return s["scale"] * v + s["offset"]

    def _mean(self) -> tuple[float, float]:
        x = np.array([self._raw() for _ in range(self.s["n_samples"])], dtype=np.float64)
        return float(x.mean()), float(x.std(ddof=1)) if x.size > 1 else 0.0

    # --------------------------------------------------------------- meter
    def zero(self) -> None:
        """Tare: the mean force with the cable unloaded (subtracted from the next reading)."""
        self._zero = self._mean()[0]

    def read(self, nominal_wrench=None) -> tuple[np.ndarray, np.ndarray]:
        """(wrench (6,), sd (6,)) of the pull measured now on its nominal line (module docstring)."""
        if self._zero is None:
            raise HardwareError(f"{self.where}: read before zero (tare the cell unloaded first)")
        if nominal_wrench is None:
            raise HardwareError(f"{self.where}: a 1-axis load cell needs the load's nominal wrench (argument 'nominal_wrench')")
        f, s = self._mean()
        sd = math.sqrt(self.s["force_sd"] ** 2 + s * s / self.s["n_samples"])
        return wrench_from_magnitude(f - self._zero, sd, nominal_wrench, self.where)

    def close(self) -> None:
        c, self.client = self.client, None
        if c is not None:
            try:
                c.close()
            except Exception:  # noqa: BLE001
                pass

    def __repr__(self) -> str:
        return f"ModbusLoadCell({self.peer}, unit {self.s['unit_id']}, {self.s['register_type']} {self.s['register']})"

"""A sensor plug-in: a dial gauge speaking a vendor's protocol (answers "1\\r" with "01A+00012.345\\r", mm).

    [hardware.sensors.gauge]          # in the rig TOML
    driver = "plugin_sensor:DigimaticGauge"
    port = "/dev/ttyUSB0"

    stiffbayes campaign run --config campaign.toml --armed --allow-driver plugin_sensor:DigimaticGauge

(run where ``plugin_sensor.py`` is importable, e.g. ``PYTHONPATH=examples``). The contract:
``from_config(table, *, where, open)`` checks the keys (``open=False``: nothing else);
``read()`` returns the (m,) reading in SI from samples taken after the call; ``close()``;
``n_components``; every failure a one-line HardwareError naming the instrument.
"""

import time

import numpy as np
import serial

from stiffbayes.errors import ConfigurationError, HardwareError


class DigimaticGauge:
    n_components = 1

    def __init__(self, port, n_average=5, timeout_s=0.5, where="gauge"):
        self.port, self.n, self.timeout, self.where, self.ser, self.t_read = port, int(n_average), float(timeout_s), where, None, None

    @classmethod
    def from_config(cls, table, *, where, open=True):
        if "port" not in table or set(table) - {"port", "n_average", "timeout_s"}:
            raise ConfigurationError(f"{where}: expected keys port [, n_average, timeout_s], got {', '.join(sorted(table))}")
        gauge = cls(table["port"], table.get("n_average", 5), table.get("timeout_s", 0.5), where)
        if open:
            gauge.open()
        return gauge

    def open(self):
        try:
            self.ser = serial.Serial(self.port, 9600, timeout=self.timeout, exclusive=True)
        except (serial.SerialException, OSError) as exc:
            raise HardwareError(f"{self.where}: cannot open {self.port} ({exc})") from None

    def read(self):
        if self.ser is None:
            self.open()
        values, self.t_read = [], time.time()  # the samples below are all taken after this instant
        try:
            self.ser.reset_input_buffer()  # nothing from before the call
            while len(values) < self.n:
                self.ser.write(b"1\r")
                line = self.ser.read_until(b"\r")
                if not line.startswith(b"01A") or not line.endswith(b"\r"):
                    raise HardwareError(f"{self.where}: no valid answer from {self.port} within {self.timeout:g} s (got {line[:20]!r})")
                values.append(float(line[3:]) * 1e-3)  # mm -> m
        except (serial.SerialException, OSError) as exc:
            self.close()
            raise HardwareError(f"{self.where}: {self.port} disconnected ({exc})") from None
        except ValueError:
            raise HardwareError(f"{self.where}: unreadable answer {line[:20]!r} from {self.port}") from None
        return np.array([np.median(values)])

    def close(self):
        ser, self.ser = self.ser, None
        if ser is not None:
            ser.close()

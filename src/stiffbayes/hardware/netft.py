r"""An ATI Net F/T box over UDP RDT as a force meter (driver ``ati-netft``).

The RDT protocol (ATI's Net F/T manual, "Raw Data Transfer"): UDP port 49152. The
client sends an 8-byte request, big-endian ``uint16 command_header = 0x1234``,
``uint16 command`` (0 stop streaming, 2 start real-time streaming, 0x42 set software
bias) and ``uint32 sample_count`` (0 = until stopped); the box answers each sample
with a 36-byte record, big-endian ``uint32 rdt_sequence, uint32 ft_sequence, uint32
status, int32 Fx, Fy, Fz, Tx, Ty, Tz``, in counts: force = Fx / counts_per_force,
torque = Tx / counts_per_torque (the box's configured calibration, 1 000 000 per N and
per N m by default on a Net F/T; read them from its web page or netftapi2.xml).

Why our own client: the only Python package for it on PyPI (``netft``) has had no
release since 2021 (not maintained), and RDT is a two-struct protocol: :class:`RDTClient`
is the ~60 lines that send the request and parse the records, checking their length,
status word and sequence numbers (so a reading only takes records streamed after
it was asked for).

A reading: :meth:`NetFT.zero` averages ``n_samples`` records with the load off (a
software tare, the box's own bias is left alone), :meth:`NetFT.read` asks for
``n_samples`` fresh ones, averages them, subtracts the tare, and turns the sensor-frame
wrench [f_s; m_s] (about the sensor origin) into [f; m] at the TCP, base frame:

.. math:: f = R f_s, \qquad m = R\,(m_s - r \times f_s)

with r (``tcp_offset``, sensor frame [m]) the TCP's position from the sensor origin
and R the sensor's axes in the base frame: ``frame = "base"`` (a sensor fixed in the
cell, e.g. at the cable's anchor: R = ``rotation``) or ``frame = "tool"`` (on the
wrist: R = R_base_tool(q) ``rotation``, R_base_tool from the robot's TCP pose at the
reading). ``rotation`` is a 3x3 list of rows (default the identity). The sd of each
component is sqrt(stated² + s²/n + s0²/n) (s, s0: the samples' sd under the load and
at the tare): ``force_sd`` [N] and ``moment_sd`` [N m] (the
sensor's calibrated accuracy, required).

``[hardware.force_meter]`` keys: ``driver = "ati-netft"``, ``host`` (required),
``port`` (49152), ``counts_per_force`` (1e6), ``counts_per_torque`` (1e6),
``n_samples`` (100), ``timeout_s`` (0.5: a record must come within it), ``frame``
("base" | "tool"), ``rotation``, ``tcp_offset`` ([0, 0, 0]), ``force_sd``, ``moment_sd``.
"""

from __future__ import annotations

import math
import socket
import struct

import numpy as np

from stiffbayes.errors import ConfigurationError, HardwareError
from stiffbayes.hardware.force_meters import check_keys, integer, number

__all__ = ["NetFT", "RDTClient", "RDT_PORT", "REQUEST", "RECORD", "encode_request", "decode_record"]

#: the Net F/T's RDT port
RDT_PORT = 49152
#: request: command header 0x1234, command, sample count (big-endian)
REQUEST = struct.Struct(">HHI")
#: record: rdt_sequence, ft_sequence, status, Fx Fy Fz Tx Ty Tz (counts)
RECORD = struct.Struct(">III6i")
HEADER = 0x1234
CMD_STOP, CMD_START = 0, 2

_KEYS = ("host", "port", "counts_per_force", "counts_per_torque", "n_samples", "timeout_s", "frame", "rotation", "tcp_offset",
         "force_sd", "moment_sd")


def encode_request(command: int, sample_count: int = 0) -> bytes:
    """The 8-byte RDT request."""
    return REQUEST.pack(HEADER, int(command), int(sample_count))


def decode_record(data: bytes) -> tuple[int, int, int, tuple]:
    """(rdt_sequence, ft_sequence, status, (Fx..Tz counts)) of one 36-byte record (ValueError otherwise)."""
    if len(data) != RECORD.size:
        raise ValueError(f"{len(data)} bytes, an RDT record has {RECORD.size}")
    v = RECORD.unpack(data)
    return v[0], v[1], v[2], v[3:]


class RDTClient:
    """One UDP socket to a Net F/T box: :meth:`records` asks for n records and returns them.

    Raises HardwareError (one line, naming the box) on silence (no record within
    ``timeout_s``), a malformed record, a status word with an error or a sequence
    number that does not increase.
    """

    def __init__(self, host: str, port: int = RDT_PORT, timeout_s: float = 0.5, where: str = "ati-netft"):
        self.host, self.port, self.timeout_s, self.where = host, int(port), float(timeout_s), where
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(self.timeout_s)
        self.last_rdt = None

    def _drain(self) -> None:
        self.sock.setblocking(False)
        try:
            while True:
                self.sock.recvfrom(65536)
        except (BlockingIOError, OSError):
            pass
        finally:
            self.sock.settimeout(self.timeout_s)

    def records(self, n: int) -> np.ndarray:
        """``n`` fresh records (asked for now) as an (n, 6) array of counts."""
        self._drain()  # nothing streamed before this call is used
        peer = f"{self.host}:{self.port}"
        try:
            self.sock.sendto(encode_request(CMD_START, n), (self.host, self.port))
        except OSError as exc:
            raise HardwareError(f"{self.where}: cannot send the RDT request to the Net F/T at {peer} ({exc})") from None
        out = []
        try:
            while len(out) < n:
                try:
                    data, addr = self.sock.recvfrom(65536)
                except socket.timeout:
                    raise HardwareError(f"{self.where}: the Net F/T at {peer} sent {len(out)} of {n} RDT records, then "
                                        f"nothing for {self.timeout_s:g} s (silent box, wrong address or a firewall)") from None
                except OSError as exc:
                    raise HardwareError(f"{self.where}: the Net F/T at {peer} is unreachable ({exc})") from None
                if addr[0] != self.host:
                    continue  # another sender: not ours
                try:
                    rdt, _ft, status, counts = decode_record(data)
                except ValueError as exc:
                    raise HardwareError(f"{self.where}: malformed RDT record from the Net F/T at {peer} ({exc})") from None
                if status & 0x80000000 or status & 0x0000FFFF:
                    raise HardwareError(f"{self.where}: the Net F/T at {peer} reports status 0x{status:08x} "
                                        "(saturation or a gage/hardware error, see its web page)")
                if self.last_rdt is not None and rdt <= self.last_rdt and self.last_rdt - rdt < 2**31:
                    raise HardwareError(f"{self.where}: RDT sequence from the Net F/T at {peer} went back "
                                        f"({self.last_rdt} then {rdt}): a stale or replayed record")
                self.last_rdt = rdt
                out.append(counts)
        finally:
            try:
                self.sock.sendto(encode_request(CMD_STOP, 0), (self.host, self.port))
            except OSError:
                pass
        return np.asarray(out, dtype=np.float64)

    def close(self) -> None:
        self.sock.close()


def _rotation(v, where) -> np.ndarray:
    r = np.asarray(v, dtype=np.float64) if isinstance(v, list) else None
    if r is None or r.shape != (3, 3) or not np.all(np.isfinite(r)) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) \
            or np.linalg.det(r) < 0:
        raise ConfigurationError(f"{where}: key 'rotation' must be a 3x3 rotation matrix (a list of 3 rows), got {v!r}")
    return r


class NetFT:
    """An ATI Net F/T read over RDT (module docstring)."""

    n_components = 6
    needs_nominal = False

    def __init__(self, settings: dict, where: str, robot=None):
        self.s, self.where, self.robot = dict(settings), where, robot
        self.client = None
        self._tare = None
        self.scale = np.array([1.0 / self.s["counts_per_force"]] * 3 + [1.0 / self.s["counts_per_torque"]] * 3)

    @classmethod
    def settings_from_table(cls, table, where: str) -> dict:
        t = check_keys(table, _KEYS, where)
        host = t.get("host")
        if not isinstance(host, str) or not host.strip():
            raise ConfigurationError(f"{where}: missing key 'host' (the Net F/T box's address)")
        frame = t.get("frame", "base")
        if frame not in ("base", "tool"):
            raise ConfigurationError(f"{where}: key 'frame' must be 'base' or 'tool', got {frame!r}")
        off = t.get("tcp_offset", [0.0, 0.0, 0.0])
        if not (isinstance(off, list) and len(off) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                                 and math.isfinite(x) for x in off)):
            raise ConfigurationError(f"{where}: key 'tcp_offset' must be a list of 3 numbers [m, sensor frame], got {off!r}")
        for k in ("force_sd", "moment_sd"):
            if k not in t:
                raise ConfigurationError(f"{where}: missing key {k!r} (the sensor's calibrated accuracy, 1 sd)")
        return dict(host=host.strip(), port=integer(t, "port", where, RDT_PORT, lo=1, hi=65535),
                    counts_per_force=number(t, "counts_per_force", where, 1e6), counts_per_torque=number(t, "counts_per_torque", where, 1e6),
                    n_samples=integer(t, "n_samples", where, 100, lo=1, hi=100000), timeout_s=number(t, "timeout_s", where, 0.5),
                    frame=frame, rotation=_rotation(t.get("rotation", np.eye(3).tolist()), where).tolist(),
                    tcp_offset=[float(x) for x in off], force_sd=number(t, "force_sd", where, None, positive=False, lo=0.0),
                    moment_sd=number(t, "moment_sd", where, None, positive=False, lo=0.0))

    @classmethod
    def from_config(cls, table, *, where: str, open: bool = True, robot=None):
        """Validate ``table``; with ``open`` the socket (``frame = "tool"`` needs the robot's ``tcp_pose()``)."""
        s = cls.settings_from_table(table, where)
        if not open:
            return s
        if s["frame"] == "tool" and (robot is None or not callable(getattr(robot, "tcp_pose", None))):
            raise ConfigurationError(f"{where}: frame = 'tool' needs the robot's TCP pose ([hardware] robot = 'ur')")
        m = cls(s, where, robot)
        m.client = RDTClient(s["host"], s["port"], s["timeout_s"], where)
        return m

    def _mean(self) -> tuple[np.ndarray, np.ndarray]:
        if self.client is None:
            raise HardwareError(f"{self.where}: the Net F/T link is closed")
        x = self.client.records(self.s["n_samples"]) * self.scale
        sem = x.std(axis=0, ddof=1) / math.sqrt(len(x)) if len(x) > 1 else np.zeros(6)
        return x.mean(axis=0), sem

    def zero(self) -> None:
        """Software tare: the mean sensor-frame wrench with the load off."""
        self._tare, self._tare_sem = self._mean()

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """(wrench (6,), sd (6,)) at the TCP, base frame (module docstring)."""
        if self._tare is None:
            raise HardwareError(f"{self.where}: read before zero (tare the sensor unloaded first)")
        x, sem = self._mean()
        ws = x - self._tare
        r = np.asarray(self.s["rotation"])
        if self.s["frame"] == "tool":
            r = np.asarray(self.robot.tcp_pose(), dtype=np.float64)[:3, :3] @ r
        off = np.asarray(self.s["tcp_offset"])
        f, m = r @ ws[:3], r @ (ws[3:] - np.cross(off, ws[:3]))
        stated = np.array([self.s["force_sd"]] * 3 + [self.s["moment_sd"]] * 3)
        sd_s = np.sqrt(stated**2 + sem**2 + self._tare_sem**2)
        # sd of a rotated component: sqrt(sum_j R_ij^2 sd_j^2) (independent sensor components; the
        # offset's cross term adds |r x| to the moments' sd)
        r2 = r**2
        cross = np.abs(np.array([[0, -off[2], off[1]], [off[2], 0, -off[0]], [-off[1], off[0], 0]]))
        sd_f = np.sqrt(r2 @ sd_s[:3] ** 2)
        sd_m = np.sqrt(r2 @ (sd_s[3:] ** 2 + (cross**2) @ sd_s[:3] ** 2))
        return np.concatenate([f, m]), np.concatenate([sd_f, sd_m])

    def close(self) -> None:
        c, self.client = self.client, None
        if c is not None:
            c.close()

    def __repr__(self) -> str:
        return f"NetFT({self.s['host']}:{self.s['port']}, frame={self.s['frame']!r})"

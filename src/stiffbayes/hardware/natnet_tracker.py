r"""An OptiTrack rigid body (pose tracker) or marker (point tracker) over NatNet unicast.

Read through the ``natnet`` client package (PyPI ``natnet`` 0.3, ``pip install
stiffbayes[natnet]``): it connects to Motive's command port, and Motive streams frames of
data (120 Hz typically) that the client parses in its threads; each frame's rigid body
(position, quaternion, tracking-valid bit) or labeled marker goes, with the frame number,
the frame's ``timestamp`` (Motive's clock) and the host time it arrived, into a
:class:`~stiffbayes.hardware.tracker_samples.TrackerSamples`. ``read()`` then takes the
first ``n_average`` *fresh* samples (taken after the call: arrival, the instrument's
clock mapped to the host's, increasing frame numbers; see
:mod:`stiffbayes.hardware.tracker_samples`), drops outliers, averages them and returns
the reading in the robot base frame, SI: (6,) ``[s; rotvec(R)]`` (the absolute reading of
:class:`stiffbayes.mechanics.sensors.PoseTracker`) or (3,) ``s`` (``PointTracker``).

Rig TOML (driver ``natnet``, an entry point of ``stiffbayes.drivers``)::

    [hardware.sensors.tracker]
    driver = "natnet"
    server = "192.168.1.20"        # Motive's address (Streaming: unicast, local interface)
    local_address = "192.168.1.10" # this computer's address on that network (default: 127.0.0.1 for a
                                   # loopback server, else 0.0.0.0, every interface)
    command_port = 1510            # Motive's command port (data_port 1511: not used in unicast)
    rigid_body = "tool_body"       # the streaming ID (an integer) or the asset's name
    # marker = [1, 1]              # or a labeled marker: [model id, marker id] (point output)
    output = "pose"                # "pose" (6) or "point" (3): the rig sensor's n_components
    base_from_world = { xyz = [0.0, 0.0, 0.0], quat_wxyz = [0.7071068, 0.7071068, 0.0, 0.0] }
    point_in_body = [0.0, 0.0, 0.0]  # the tracked point in the body frame [m] (default its pivot)
    units = "m"                    # Motive's length unit
    n_average = 10                 # frames averaged per reading
    timeout_s = 1.0                # for the fresh frames of one reading
    outlier_k = 3.5                # robust standard deviations (serial_sensor.robust_mean)
    latency_s = 0.005              # Motive's system latency (exposure to send)

The rig sensor's ``offset`` is where the tracked point (the body's pivot, or
``point_in_body``) sits in the tool frame; its ``sigma`` is the precision of one
*differential* reading (σ of one frame / sqrt(n_average/2)). Failures are one-line
HardwareErrors naming the server: no answer to the connection (Motive off, wrong address,
multicast instead of unicast), silence, malformed packets, a stale stream, a body not
tracked; the next ``read()`` reconnects.
"""

from __future__ import annotations

import ipaddress
import struct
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

__all__ = ["NatNetTracker"]

_IGNORE = ("type", "kind", "name", "anchor", "offset", "axis", "sigma")
_KNOWN = ("server", "local_address", "command_port", "data_port", "rigid_body", "marker", "units") + TrackerSettings.KEYS
_MESSAGE_IDS = {1, 3, 5, 7, 8, 100}  # server info, response, model def, frame, message string, unrecognised
_CLIENT_CLASS = None


def _client_class():
    """``natnet.NatNetClient`` with a guarded receive step.

    The package's receive loop (``NatNetClient.__process_socket``, run by its two threads)
    prints a warning on a packet whose size header is wrong and lets a parse error of a
    malformed packet end its thread (the stream then looks silent). This subclass replaces
    that one private step (natnet 0.3.x; pinned in pyproject): it checks the header, hands
    a well-formed packet to the package's own parser (``__process_message``), counts a
    malformed one, rate-limits the keep-alives to 2 Hz and stamps each packet's arrival.
    """
    global _CLIENT_CLASS
    if _CLIENT_CLASS is not None:
        return _CLIENT_CLASS
    try:
        import natnet
    except ImportError:
        raise HardwareError("the NatNet tracker needs the natnet package: pip install 'stiffbayes[natnet]'") from None

    base = natnet.NatNetClient

    class _Client(base):
        sb_on_bad = None
        sb_arrival = 0.0
        sb_last_keepalive = 0.0

        def _NatNetClient__process_socket(self, in_socket, recv_buffer_size=64 * 1024, send_keep_alive=False):
            now = time.monotonic()
            if send_keep_alive and now - self.sb_last_keepalive >= 0.5:
                self.sb_last_keepalive = now
                try:
                    self.send_request(self.NAT_KEEPALIVE)
                except OSError:
                    pass
            try:
                data, _ = in_socket.recvfrom(recv_buffer_size)
            except (TimeoutError, BlockingIOError):
                return False
            except OSError:
                time.sleep(0.05)
                return False
            self.sb_arrival = time.monotonic()
            ok = len(data) >= 4 and struct.unpack_from("<H", data)[0] in _MESSAGE_IDS \
                and struct.unpack_from("<H", data, 2)[0] == len(data) - 4
            if ok:
                try:
                    base._NatNetClient__process_message(self, natnet.PacketBuffer(data))
                    return True
                except Exception:  # noqa: BLE001 - a malformed packet: counted, the threads live on
                    pass
            if self.sb_on_bad is not None:
                self.sb_on_bad(data)
            return True

    _CLIENT_CLASS = _Client
    return _Client


class NatNetTracker:
    """A NatNet rigid body or marker as a tracker (module docstring for the keys)."""

    def __init__(self, server: str, *, settings: TrackerSettings, local_address: str = "127.0.0.1",
                 command_port: int = 1510, data_port: int = 1511, rigid_body=None, marker=None, units: str = "m",
                 open: bool = True):
        self.server, self.local_address = server, local_address
        self.command_port, self.data_port = int(command_port), int(data_port)
        self.rigid_body, self.marker = rigid_body, marker
        self.scale = LENGTH_UNITS[units]
        self.settings = settings
        self.n_components = settings.n_components
        self.samples = TrackerSamples(settings.clock())
        self.who = f"NatNet tracker at {server}:{self.command_port}"
        self._client = None
        self._body_id = rigid_body if isinstance(rigid_body, int) else None
        self._marker_id = None if marker is None else (marker if isinstance(marker, int) else (marker[0] << 16) | marker[1])
        self.descriptions = None
        self.server_info = None
        self.last_stats: dict = {}
        self.last_read_s = float("nan")
        if open:
            self.open()

    # ------------------------------------------------------------------ config
    @classmethod
    def from_config(cls, table: dict, *, where: str = "[sensor]", open: bool = True) -> NatNetTracker:
        """Build from a ``[hardware.sensors.<name>]`` table (without ``driver``); validates every key."""
        if not isinstance(table, dict):
            raise ConfigurationError(f"{where}: expected a table, got {type(table).__name__}")
        for key in table:
            if key not in _KNOWN and key not in _IGNORE:
                raise ConfigurationError(f"{where}: unknown key {key!r} (known: {', '.join(_KNOWN)})")
        server = table.get("server")
        if not isinstance(server, str) or not server.strip():
            raise ConfigurationError(f"{where}: missing key 'server' (Motive's address, e.g. server = \"192.168.1.20\")")
        try:
            loop = ipaddress.ip_address(server.strip()).is_loopback
        except ValueError:
            loop = False
        local = table.get("local_address", "127.0.0.1" if loop else "0.0.0.0")  # unicast replies come back to it
        for key, v in (("server", server), ("local_address", local)):
            try:
                ipaddress.ip_address(v)
            except ValueError:
                raise ConfigurationError(f"{where}: key {key!r} must be an IPv4 address, got {v!r}") from None
        ports = {}
        for key, default in (("command_port", 1510), ("data_port", 1511)):
            v = table.get(key, default)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 < v < 65536:
                raise ConfigurationError(f"{where}: key {key!r} must be a port number 1-65535, got {v!r}")
            ports[key] = v
        body, marker = table.get("rigid_body"), table.get("marker")
        if (body is None) == (marker is None):
            raise ConfigurationError(f"{where}: give key 'rigid_body' (streaming ID or name) or 'marker' "
                                     "([model id, marker id]), one of them")
        if body is not None and (isinstance(body, bool) or not isinstance(body, (int, str)) or body == ""):
            raise ConfigurationError(f"{where}: key 'rigid_body' must be the streaming ID (integer) or the name, got {body!r}")
        if marker is not None and not (isinstance(marker, int) and not isinstance(marker, bool) and marker > 0) and not (
                isinstance(marker, list) and len(marker) == 2 and all(isinstance(m, int) and not isinstance(m, bool)
                                                                       and 0 <= m < 65536 for m in marker)):
            raise ConfigurationError(f"{where}: key 'marker' must be [model id, marker id] or the labeled marker's id, got {marker!r}")
        units = table.get("units", "m")
        if units not in LENGTH_UNITS:
            raise ConfigurationError(f"{where}: key 'units' must be one of {', '.join(LENGTH_UNITS)}, got {units!r}")
        settings = TrackerSettings(table, where, output_default="pose" if body is not None else "point")
        if marker is not None and settings.output == "pose":
            raise ConfigurationError(f"{where}: a marker gives a point (output = \"point\"); a pose needs 'rigid_body'")
        return cls(server.strip(), settings=settings, local_address=local, rigid_body=body, marker=marker, units=units,
                   open=open, **ports)

    # ------------------------------------------------------------------ link
    def open(self) -> None:
        """Connect (NAT_CONNECT → server info), ask for the model definitions, start receiving."""
        if self._client is not None:
            return
        cls = _client_class()
        client = cls(server_ip_address=self.server, local_ip_address=self.local_address, command_port=self.command_port,
                     data_port=self.data_port, use_multicast=False)
        client.sb_on_bad = self.samples.bad
        client.on_data_frame_received_event.handlers.append(self._on_frame)
        client.on_data_description_received_event.handlers.append(self._on_descriptions)
        self.samples.reset()
        try:
            client.connect(timeout=self.settings.connect_timeout_s)
        except TimeoutError:
            raise HardwareError(f"{self.who}: no answer to the connection request within {self.settings.connect_timeout_s:g} s "
                                "(Motive running, streaming on, unicast, this address?)") from None
        except Exception as exc:  # noqa: BLE001 - natnet's socket errors (NatNetNetworkError, OSError)
            raise HardwareError(f"{self.who}: cannot open the NatNet sockets ({' '.join(str(exc).split())})") from None
        self.server_info = client.server_info
        self._client = client
        try:
            client.run_async()
            client.request_modeldef()
            if self._body_id is None and self.rigid_body is not None:
                deadline = time.monotonic() + self.settings.connect_timeout_s
                while self.descriptions is None and time.monotonic() < deadline:
                    time.sleep(0.01)
                if self.descriptions is None:
                    raise HardwareError(f"{self.who}: no model definitions within {self.settings.connect_timeout_s:g} s "
                                        f"(needed to find rigid body {self.rigid_body!r} by name)")
                names = {d.name: d.id_num for d in self.descriptions.rigid_bodies}
                if self.rigid_body not in names:
                    raise HardwareError(f"{self.who}: no rigid body named {self.rigid_body!r} is streamed "
                                        f"(streamed: {', '.join(names) or 'none'})")
                self._body_id = int(names[self.rigid_body])
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            try:
                client.shutdown()
            except Exception:  # noqa: BLE001 - closing must not hide the caller's error
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ frames
    def _on_descriptions(self, desc) -> None:
        self.descriptions = desc

    def _on_frame(self, frame) -> None:
        t_rx = self._client.sb_arrival if self._client is not None else time.monotonic()
        value = None
        if self.marker is not None:
            for m in frame.labeled_markers or ():
                if m.id_num == self._marker_id and not (m.param or 0) & 0x01:  # not occluded
                    value = np.asarray(m.pos, dtype=np.float64) * self.scale
        else:
            for rb in frame.rigid_bodies:
                if rb.id_num == self._body_id and rb.tracking_valid:
                    qx, qy, qz, qw = rb.rot
                    value = np.concatenate([np.asarray(rb.pos, dtype=np.float64) * self.scale, [qw, qx, qy, qz]])
                    if self.settings.output == "point":
                        value = _point_of(value, self.settings)
        self.samples.push(t_rx, float(frame.suffix.timestamp), int(frame.prefix.frame_number), value)

    # ------------------------------------------------------------------ reading
    def read(self) -> np.ndarray:
        """The averaged reading of ``n_average`` fresh frames, base frame, SI: (6,) or (3,)."""
        t_call, counts0 = time.monotonic(), self.samples.counts()
        if self._client is None:
            self.open()  # after a failure: a new connection (Motive may have been restarted)
        try:
            x = self.samples.take(self.settings.n_average, t_call, self.settings.timeout_s, who=self.who,
                                  max_bad=self.settings.max_bad, counts0=counts0)
        except HardwareError:
            self.close()  # the next read reconnects
            raise
        mean, stats = robust_pose_mean(x, self.settings.outlier_k)
        self.last_stats = stats
        self.last_read_s = time.monotonic() - t_call
        out = to_base_reading(mean, self.settings)
        if not np.all(np.isfinite(out)):
            raise HardwareError(f"{self.who}: a non-finite reading")
        return out


def _point_of(value, settings):
    """A rigid body sample reduced to its tracked point (world frame, (3,))."""
    r = Rotation.from_quat(value[[4, 5, 6, 3]]).as_matrix()
    return value[:3] + r @ settings.point_in_body


"""The RTDE wire format (Universal Robots' Real-Time Data Exchange, protocol v1/v2).

Written from UR's RTDE guide and from reading the ur_rtde 1.6.5 client
(``src/rtde.cpp``, ``include/ur_rtde/rtde_utility.h``); no code is copied.

Every message is ``uint16 size | uint8 command | payload`` in network (big-endian)
byte order, ``size`` counting the 3-byte header. Commands (ASCII letters):

========  ====  =========================================================
``V``      86   request protocol version: client uint16 version; server uint8 accepted
``v``     118   get URControl version: server 4 x uint32 (major, minor, bugfix, build)
``M``      77   text message: v2 uint8 len, text, uint8 len, source, uint8 level
``O``      79   setup outputs: client [double frequency (v2)] + names joined by ',';
                server uint8 recipe id + types joined by ',' (``NOT_FOUND`` per unknown name)
``I``      73   setup inputs: client names; server uint8 recipe id + types
                (``NOT_FOUND`` / ``IN_USE``)
``S``      83   start: server uint8 accepted
``P``      80   pause: server uint8 accepted
``U``      85   data package: uint8 recipe id + the recipe's values in order
========  ====  =========================================================

Field types (RTDE guide): BOOL, UINT8, UINT32, UINT64, INT32, DOUBLE, VECTOR3D,
VECTOR6D, VECTOR6INT32, VECTOR6UINT32. This module also holds the field-name ->
type tables the fake controller serves and a small blocking client
(:class:`RTDEClient`) used by tests and by :mod:`stiffbayes.hardware.ur_link` to probe a
controller with a time-out before handing it to ur_rtde (whose constructors block
without one, holding the GIL).
"""

from __future__ import annotations

import socket
import struct
import time

__all__ = [
    "HEADER",
    "REQUEST_PROTOCOL_VERSION",
    "GET_URCONTROL_VERSION",
    "TEXT_MESSAGE",
    "DATA_PACKAGE",
    "SETUP_OUTPUTS",
    "SETUP_INPUTS",
    "START",
    "PAUSE",
    "TYPE_FORMATS",
    "OUTPUT_TYPES",
    "INPUT_TYPES",
    "ProtocolError",
    "pack_message",
    "read_message",
    "recipe_struct",
    "encode_values",
    "decode_values",
    "encode_text_message",
    "decode_text_message",
    "RTDEClient",
    "probe_stream",
]

HEADER = struct.Struct(">HB")

REQUEST_PROTOCOL_VERSION = 86  # 'V'
GET_URCONTROL_VERSION = 118  # 'v'
TEXT_MESSAGE = 77  # 'M'
DATA_PACKAGE = 85  # 'U'
SETUP_OUTPUTS = 79  # 'O'
SETUP_INPUTS = 73  # 'I'
START = 83  # 'S'
PAUSE = 80  # 'P'

#: struct format of each RTDE field type (without the byte-order prefix) and its
#: number of scalar components.
TYPE_FORMATS: dict[str, tuple[str, int]] = {
    "BOOL": ("?", 1),
    "UINT8": ("B", 1),
    "UINT32": ("I", 1),
    "UINT64": ("Q", 1),
    "INT32": ("i", 1),
    "DOUBLE": ("d", 1),
    "VECTOR3D": ("3d", 3),
    "VECTOR6D": ("6d", 6),
    "VECTOR6INT32": ("6i", 6),
    "VECTOR6UINT32": ("6I", 6),
}


def _output_types() -> dict[str, str]:
    v6 = "VECTOR6D"
    t = {
        "timestamp": "DOUBLE",
        "target_q": v6,
        "target_qd": v6,
        "target_qdd": v6,
        "target_current": v6,
        "target_moment": v6,
        "actual_q": v6,
        "actual_qd": v6,
        "actual_qdd": v6,
        "actual_current": v6,
        "actual_current_as_torque": v6,
        "actual_moment": v6,
        "joint_control_output": v6,
        "actual_TCP_pose": v6,
        "actual_TCP_speed": v6,
        "actual_TCP_force": v6,
        "target_TCP_pose": v6,
        "target_TCP_speed": v6,
        "actual_digital_input_bits": "UINT64",
        "joint_temperatures": v6,
        "actual_execution_time": "DOUBLE",
        "robot_mode": "INT32",
        "joint_mode": "VECTOR6INT32",
        "safety_mode": "INT32",
        "safety_status": "INT32",
        "actual_tool_accelerometer": "VECTOR3D",
        "speed_scaling": "DOUBLE",
        "target_speed_fraction": "DOUBLE",
        "actual_momentum": "DOUBLE",
        "actual_main_voltage": "DOUBLE",
        "actual_robot_voltage": "DOUBLE",
        "actual_robot_current": "DOUBLE",
        "actual_joint_voltage": v6,
        "actual_digital_output_bits": "UINT64",
        "runtime_state": "UINT32",
        "elbow_position": "VECTOR3D",
        "elbow_velocity": "VECTOR3D",
        "robot_status_bits": "UINT32",
        "safety_status_bits": "UINT32",
        "analog_io_types": "UINT32",
        "standard_analog_input0": "DOUBLE",
        "standard_analog_input1": "DOUBLE",
        "standard_analog_output0": "DOUBLE",
        "standard_analog_output1": "DOUBLE",
        "io_current": "DOUBLE",
        "tool_mode": "UINT32",
        "tool_analog_input_types": "UINT32",
        "tool_analog_input0": "DOUBLE",
        "tool_analog_input1": "DOUBLE",
        "tool_output_voltage": "INT32",
        "tool_output_current": "DOUBLE",
        "tool_temperature": "DOUBLE",
        "tcp_force_scalar": "DOUBLE",
        "output_bit_registers0_to_31": "UINT32",
        "output_bit_registers32_to_63": "UINT32",
        "input_bit_registers0_to_31": "UINT32",
        "input_bit_registers32_to_63": "UINT32",
        "ft_raw_wrench": v6,
        "payload": "DOUBLE",
        "payload_cog": "VECTOR3D",
        "payload_inertia": v6,
        "script_control_line": "UINT32",
    }
    for i in range(48):
        t[f"output_int_register_{i}"] = "INT32"
        t[f"output_double_register_{i}"] = "DOUBLE"
        t[f"input_int_register_{i}"] = "INT32"
        t[f"input_double_register_{i}"] = "DOUBLE"
    return t


def _input_types() -> dict[str, str]:
    t = {
        "speed_slider_mask": "UINT32",
        "speed_slider_fraction": "DOUBLE",
        "standard_digital_output_mask": "UINT8",
        "standard_digital_output": "UINT8",
        "configurable_digital_output_mask": "UINT8",
        "configurable_digital_output": "UINT8",
        "tool_digital_output_mask": "UINT8",
        "tool_digital_output": "UINT8",
        "standard_analog_output_mask": "UINT8",
        "standard_analog_output_type": "UINT8",
        "standard_analog_output_0": "DOUBLE",
        "standard_analog_output_1": "DOUBLE",
        "input_bit_registers0_to_31": "UINT32",
        "input_bit_registers32_to_63": "UINT32",
        "external_force_torque": "VECTOR6D",
    }
    for i in range(48):
        t[f"input_int_register_{i}"] = "INT32"
        t[f"input_double_register_{i}"] = "DOUBLE"
    return t


#: Output fields (controller -> client) the fake controller serves, name -> type.
OUTPUT_TYPES: dict[str, str] = _output_types()
#: Input fields (client -> controller) the fake controller accepts, name -> type.
INPUT_TYPES: dict[str, str] = _input_types()


class ProtocolError(Exception):
    """A malformed or unexpected RTDE message (or a closed connection)."""


def pack_message(command: int, payload: bytes = b"") -> bytes:
    """Frame ``payload`` as one RTDE message of type ``command``."""
    return HEADER.pack(HEADER.size + len(payload), command) + payload


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ProtocolError("connection closed by peer")
        buf += chunk
    return bytes(buf)


def read_message(sock: socket.socket) -> tuple[int, bytes]:
    """Read one whole message from a blocking socket: ``(command, payload)``."""
    size, command = HEADER.unpack(_recv_exact(sock, HEADER.size))
    if size < HEADER.size:
        raise ProtocolError(f"bad RTDE message size {size}")
    return command, _recv_exact(sock, size - HEADER.size)


def recipe_struct(types) -> struct.Struct:
    """The big-endian struct of a recipe's values (without the recipe-id byte)."""
    try:
        return struct.Struct(">" + "".join(TYPE_FORMATS[t][0] for t in types))
    except KeyError as exc:
        raise ProtocolError(f"unknown RTDE type {exc.args[0]!r}") from None


def encode_values(types, values, st: struct.Struct | None = None) -> bytes:
    """Pack values (scalars or sequences for vector types) in recipe order."""
    flat = []
    for t, v in zip(types, values):
        if TYPE_FORMATS[t][1] == 1:
            flat.append(v)
        else:
            flat.extend(v)
    return (st or recipe_struct(types)).pack(*flat)


def decode_values(types, data: bytes, st: struct.Struct | None = None) -> list:
    """Unpack recipe values; vector types come back as tuples."""
    st = st or recipe_struct(types)
    if len(data) != st.size:
        raise ProtocolError(f"data package of {len(data)} bytes, recipe needs {st.size}")
    flat = st.unpack(data)
    out, i = [], 0
    for t in types:
        k = TYPE_FORMATS[t][1]
        out.append(flat[i] if k == 1 else tuple(flat[i : i + k]))
        i += k
    return out


def encode_text_message(text: str, source: str = "fake_ur", level: int = 1) -> bytes:
    """Payload of a v2 text message (``level``: 0 exception, 1 error, 2 warning, 3 info)."""
    t = text.encode()[:255]
    s = source.encode()[:255]
    return bytes([len(t)]) + t + bytes([len(s)]) + s + bytes([level])


def decode_text_message(payload: bytes) -> tuple[str, str, int]:
    """``(text, source, level)`` of a v2 text message payload (lenient)."""
    if not payload:
        return "", "", 0
    n = payload[0]
    text = payload[1 : 1 + n].decode(errors="replace")
    rest = payload[1 + n :]
    if not rest:
        return text, "", 0
    m = rest[0]
    source = rest[1 : 1 + m].decode(errors="replace")
    level = rest[1 + m] if len(rest) > 1 + m else 0
    return text, source, level


class RTDEClient:
    """A minimal blocking RTDE client with time-outs (protocol v2).

    Used to probe a controller before ur_rtde's constructors (which block without a
    time-out) are called, and by tests to talk to the fake controller directly.
    """

    def __init__(self, host: str, port: int = 30004, *, timeout: float = 2.0):
        self.host, self.port, self.timeout = host, port, timeout
        self.sock = socket.create_connection((host, port), timeout=timeout)
        self.sock.settimeout(timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.output_names: list[str] = []
        self.output_types: list[str] = []
        self._out_struct: struct.Struct | None = None
        self.inputs: dict[int, tuple[list[str], list[str]]] = {}

    # -- plumbing
    def send(self, command: int, payload: bytes = b"") -> None:
        self.sock.sendall(pack_message(command, payload))

    def expect(self, command: int) -> bytes:
        """Read messages until one of type ``command`` (text messages are skipped)."""
        while True:
            cmd, payload = read_message(self.sock)
            if cmd == command:
                return payload
            if cmd not in (TEXT_MESSAGE, DATA_PACKAGE):
                raise ProtocolError(f"expected RTDE message {chr(command)!r}, got {chr(cmd)!r}")

    # -- requests
    def negotiate(self, version: int = 2) -> bool:
        self.send(REQUEST_PROTOCOL_VERSION, struct.pack(">H", version))
        return bool(self.expect(REQUEST_PROTOCOL_VERSION)[0])

    def controller_version(self) -> tuple[int, int, int, int]:
        self.send(GET_URCONTROL_VERSION)
        return struct.unpack(">IIII", self.expect(GET_URCONTROL_VERSION)[:16])

    def setup_outputs(self, names, frequency: float = 125.0) -> tuple[int, list[str]]:
        self.send(SETUP_OUTPUTS, struct.pack(">d", frequency) + ",".join(names).encode())
        reply = self.expect(SETUP_OUTPUTS)
        rid, types = reply[0], reply[1:].decode().split(",")
        if rid:
            self.output_names, self.output_types = list(names), types
            self._out_struct = recipe_struct(types)
        return rid, types

    def setup_inputs(self, names) -> tuple[int, list[str]]:
        self.send(SETUP_INPUTS, ",".join(names).encode())
        reply = self.expect(SETUP_INPUTS)
        rid, types = reply[0], reply[1:].decode().split(",")
        if rid:
            self.inputs[rid] = (list(names), types)
        return rid, types

    def start(self) -> bool:
        self.send(START)
        return bool(self.expect(START)[0])

    def pause(self) -> bool:
        self.send(PAUSE)
        return bool(self.expect(PAUSE)[0])

    def receive(self) -> dict:
        """The next data package as ``{name: value}``."""
        payload = self.expect(DATA_PACKAGE)
        values = decode_values(self.output_types, payload[1:], self._out_struct)
        return dict(zip(self.output_names, values))

    def send_inputs(self, recipe_id: int, values) -> None:
        names, types = self.inputs[recipe_id]
        self.send(DATA_PACKAGE, bytes([recipe_id]) + encode_values(types, values))

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def probe_stream(host: str, port: int = 30004, *, timeout: float = 2.0, frequency: float = 125.0,
                 advance_timeout: float | None = None) -> float:
    """Check that a controller answers RTDE and that its ``timestamp`` advances.

    Returns the controller time reached [s]; raises :class:`OSError` or
    :class:`ProtocolError` (connection refused, no answer within ``timeout``, or a
    timestamp that does not advance within ``advance_timeout``, default ``timeout``,
    after the first data package).
    """
    advance_timeout = timeout if advance_timeout is None else advance_timeout
    with RTDEClient(host, port, timeout=timeout) as c:
        if not c.negotiate(2):
            raise ProtocolError("controller refused RTDE protocol version 2")
        rid, types = c.setup_outputs(["timestamp"], frequency)
        if not rid:
            raise ProtocolError(f"controller refused the output recipe ({','.join(types)})")
        if not c.start():
            raise ProtocolError("controller refused to start RTDE synchronisation")
        t0 = c.receive()["timestamp"]
        deadline = time.monotonic() + advance_timeout
        while True:
            t1 = c.receive()["timestamp"]
            if t1 > t0:
                return t1
            if time.monotonic() > deadline:
                raise ProtocolError(f"RTDE timestamp stuck at {t0:.3f} s")

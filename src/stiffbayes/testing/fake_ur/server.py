"""The fake controller's sockets: RTDE (30004), dashboard (29999), script (30003), control (30098).

- **RTDE**: protocol version negotiation (v1/v2), controller version, output recipes
  (unknown names -> ``NOT_FOUND``), input recipes (an input field owned by another
  connection -> ``IN_USE``, as on a real controller), start / pause, data packages
  streamed at the requested frequency (<= the control rate) from the controller's
  latest cycle, input data packages written into the controller's registers;
- the **dashboard server**: the PolyScope 5 text commands ur_rtde uses
  (``PolyscopeVersion``, ``get serial number``, ``is in remote control``, ``stop``,
  ``play``, ``pause``, ``load``, ``running``, ``robotmode``, ``safetystatus``,
  ``unlock protective stop``, ``close popup`` ...);
- the **script port**: the programs ur_rtde uploads; ur_rtde's control script
  (``def rtde_control(): ...``) runs in :mod:`~stiffbayes.testing.fake_ur.script`,
  any other program replaces it and ends at once;
- the **control port** (JSON lines) for tests: handled by the controller process
  (:mod:`~stiffbayes.testing.fake_ur.process`).

Each accepted socket has its own thread; each RTDE output stream its own sender thread.
"""

from __future__ import annotations

import json
import re
import socket
import struct
import threading
import time

from stiffbayes.hardware import rtde as rp
from stiffbayes.testing.fake_ur.config import (
    PLAYING,
    ROBOT_MODE,
    RUNTIME_STATE,
    SAFETY_MODE,
    json_default,
    now_wall,
)
from stiffbayes.testing.fake_ur.plants import PlantError

__all__ = ["Servers"]


class _Conn:
    """One accepted client socket of a service."""

    _ids = iter(range(1, 1 << 30))
    _ids_lock = threading.Lock()

    def __init__(self, fake, service: str, sock: socket.socket, peer):
        with _Conn._ids_lock:
            self.id = next(_Conn._ids)
        self.fake, self.service, self.sock, self.peer = fake, service, sock, peer
        self.closed = False
        self.send_lock = threading.Lock()

    def close(self):
        if self.closed:
            return
        self.closed = True
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        try:
            self.sock.close()
        except OSError:
            pass
        self.fake.servers.forget(self)
        self.fake.log.write("disconnect", service=self.service, conn=self.id, **self.on_close())

    def on_close(self) -> dict:
        """Clean up after the socket closed; fields for the ``disconnect`` log record."""
        return {}

    def send(self, data: bytes):
        with self.send_lock:
            self.sock.sendall(data)


class _RTDEConn(_Conn):
    def __init__(self, *a):
        super().__init__(*a)
        self.protocol = 1
        self.out_names: list[str] | None = None
        self.out_types: list[str] | None = None
        self.out_struct = None
        self.frequency = None
        self.inputs: dict[int, tuple] = {}
        self.next_input_id = 1
        self.started = False
        self.sender = None
        self.n_sent = 0  # data packages streamed
        self.max_gap = 0.0  # the longest wall-clock wait between two of them [s]
        self.max_gap_at = None  # ... and when it ended (wall clock, as the log's "t")

    def run(self):
        c = self.fake.ctrl
        try:
            while not self.closed:
                cmd, payload = rp.read_message(self.sock)
                self.handle(cmd, payload, c)
        except (rp.ProtocolError, OSError):
            pass
        finally:
            self.close()

    def reply(self, cmd, payload=b""):
        self.send(rp.pack_message(cmd, payload))

    def handle(self, cmd, payload, c):
        log = self.fake.log
        if cmd == rp.REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", payload[:2])
            ok = version in (1, 2)
            if ok:
                self.protocol = version
            log.write("rtde", conn=self.id, request="protocol_version", version=version, accepted=ok)
            self.reply(cmd, bytes([1 if ok else 0]))
        elif cmd == rp.GET_URCONTROL_VERSION:
            log.write("rtde", conn=self.id, request="controller_version")
            self.reply(cmd, struct.pack(">IIII", *self.fake.cfg.version))
        elif cmd == rp.SETUP_OUTPUTS:
            if self.protocol >= 2:
                (freq,) = struct.unpack(">d", payload[:8])
                text = payload[8:].decode(errors="replace")
            else:
                freq, text = self.fake.cfg.rate, payload.decode(errors="replace")
            names = [n for n in text.split(",") if n]
            types = [rp.OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            ok = bool(names) and "NOT_FOUND" not in types and 0.0 < freq <= self.fake.cfg.max_frequency
            if ok:
                self.out_names, self.out_types, self.frequency = names, types, freq
                self.out_struct = rp.recipe_struct(types)
            log.write("rtde", conn=self.id, request="setup_outputs", frequency=freq, variables=names,
                      types=types, accepted=ok)
            self.reply(cmd, bytes([1 if ok else 0]) + ",".join(types).encode())
        elif cmd == rp.SETUP_INPUTS:
            names = [n for n in payload.decode(errors="replace").split(",") if n]
            with c.lock:
                types = []
                for n in names:
                    t = rp.INPUT_TYPES.get(n, "NOT_FOUND")
                    owner = c.input_owner.get(n)
                    if t != "NOT_FOUND" and owner is not None and owner != self.id:
                        t = "IN_USE"
                    types.append(t)
                ok = bool(names) and all(t not in ("NOT_FOUND", "IN_USE") for t in types)
                rid = 0
                if ok:
                    rid = self.next_input_id
                    self.next_input_id += 1
                    self.inputs[rid] = (names, types, rp.recipe_struct(types))
                    for n in names:
                        c.input_owner[n] = self.id
            log.write("rtde", conn=self.id, request="setup_inputs", recipe=rid, variables=names, types=types)
            self.reply(cmd, bytes([rid]) + ",".join(types).encode())
        elif cmd == rp.START:
            ok = self.out_names is not None or bool(self.inputs)
            log.write("rtde", conn=self.id, request="start", accepted=ok)
            self.reply(cmd, bytes([1 if ok else 0]))
            if ok and not self.started:
                self.started = True
                if self.out_names is not None:
                    self.sender = threading.Thread(target=self._stream, daemon=True, name=f"rtde-send-{self.id}")
                    self.sender.start()
        elif cmd == rp.PAUSE:
            self.started = False
            log.write("rtde", conn=self.id, request="pause")
            self.reply(cmd, bytes([1]))
        elif cmd == rp.DATA_PACKAGE:
            rid = payload[0] if payload else -1
            recipe = self.inputs.get(rid)
            if recipe is None:
                log.write("rtde_input", conn=self.id, recipe=rid, error="unknown input recipe")
                self.reply(rp.TEXT_MESSAGE, rp.encode_text_message(f"unknown input recipe {rid}", level=1))
                return
            names, types, st = recipe
            try:
                values = rp.decode_values(types, payload[1:], st)
            except rp.ProtocolError as exc:
                log.write("rtde_input", conn=self.id, recipe=rid, error=str(exc))
                return
            with c.lock:
                c.apply_inputs(names, values)
            log.write("rtde_input", conn=self.id, recipe=rid, values=dict(zip(names, values)))
        elif cmd == rp.TEXT_MESSAGE:
            text, source, level = rp.decode_text_message(payload)
            log.write("rtde", conn=self.id, request="text_message", text=text, source=source, level=level)
        else:
            log.write("rtde", conn=self.id, request="unknown", command=cmd, length=len(payload))

    def _stream(self):
        c = self.fake.ctrl
        every = max(1, int(round(c.cfg.rate / min(self.frequency, c.cfg.rate))))
        with c.lock:
            last = c.seq  # the first package comes from a cycle after the start
        sent_at = time.monotonic()
        try:
            while self.started and not self.closed:
                with c.cond:
                    c.cond.wait_for(lambda: c.seq != last or self.closed or not self.started, timeout=0.5)
                    seq = c.seq
                    if seq == last:
                        continue
                    last = seq
                    if seq % every:
                        continue
                    mode = c.stream_mode
                    snap = c.frozen if mode == "freeze" else c.snapshot
                if mode == "silence" or snap is None or not self.started:
                    continue
                values = [snap[n] for n in self.out_names]
                data = bytes([1]) + rp.encode_values(self.out_types, values, self.out_struct)
                self.send(rp.pack_message(rp.DATA_PACKAGE, data))
                now = time.monotonic()
                if self.n_sent and now - sent_at > self.max_gap:
                    self.max_gap, self.max_gap_at = now - sent_at, now_wall()
                self.n_sent, sent_at = self.n_sent + 1, now
        except OSError:
            self.close()

    def on_close(self):
        self.started = False
        c = self.fake.ctrl
        with c.lock:
            for n, owner in list(c.input_owner.items()):
                if owner == self.id:
                    del c.input_owner[n]
        if self.out_names is None:
            return {}
        return {"packages": self.n_sent, "max_send_gap_s": round(self.max_gap, 6), "max_send_gap_at": self.max_gap_at}


class _DashboardConn(_Conn):
    def run(self):
        try:
            self.send(b"Connected: Universal Robots Dashboard Server\n")
            f = self.sock.makefile("rb")
            for raw in f:
                line = raw.decode(errors="replace").strip()
                reply, close_after = self.answer(line)
                self.fake.log.write("dashboard", conn=self.id, request=line, reply=reply)
                self.send((reply + "\n").encode())
                if close_after:
                    break
        except OSError:
            pass
        finally:
            self.close()

    def answer(self, line: str) -> tuple[str, bool]:
        cfg, c = self.fake.cfg, self.fake.ctrl
        low = line.lower()
        v = cfg.version
        with c.lock:
            if low == "polyscopeversion":
                return f"URSoftware {v[0]}.{v[1]}.{v[2]}.{v[3]} (Dec 12 2023)", False
            if low == "version":
                return f"{v[0]}.{v[1]}.{v[2]}.{v[3]}", False
            if low == "get serial number":
                return cfg.serial_number, False
            if low == "get robot model":
                return cfg.robot_model, False
            if low == "is in remote control":
                return "true", False
            if low == "robotmode":
                return f"Robotmode: {ROBOT_MODE.get(c.robot_mode, 'UNKNOWN')}", False
            if low == "safetymode":
                return f"Safetymode: {SAFETY_MODE.get(c.safety_mode, 'UNKNOWN')}", False
            if low == "safetystatus":
                return f"Safetystatus: {SAFETY_MODE.get(c.safety_mode, 'UNKNOWN')}", False
            if low == "running":
                return f"Program running: {'true' if c.runtime == PLAYING else 'false'}", False
            if low == "programstate":
                return f"{RUNTIME_STATE.get(c.runtime, 'STOPPED')} {c.program_name}", False
            if low == "get loaded program":
                return (f"Loaded program: {c.program_name}" if c.last_program else "No program loaded"), False
            if low == "isprogramsaved":
                return f"true {c.program_name}", False
            if low == "stop":
                c.end_program("dashboard stop")
                return "Stopped", False
            if low == "play":
                return ("Starting program" if c.play() else "Failed to execute: play"), False
            if low == "pause":
                return ("Pausing program" if c.pause() else "Failed to execute: pause"), False
            if low.startswith("load "):
                return f"Loading program: {line[5:].strip()}", False
            if low == "unlock protective stop":
                if c.safety_mode == 3:
                    c.clear_safety("dashboard: unlock protective stop")
                return "Protective stop releasing", False
            if low == "close popup":
                return "closing popup", False
            if low.startswith("popup "):
                return "showing popup", False
            if low == "close safety popup":
                return "closing safety popup", False
            if low == "power on":
                c.robot_mode = 5
                return "Powering on", False
            if low == "power off":
                c.end_program("power off")
                c.robot_mode = 3
                return "Powering off", False
            if low == "brake release":
                if c.robot_mode in (4, 5):
                    c.robot_mode = 7
                return "Brake releasing", False
            if low == "restart safety":
                c.clear_safety("dashboard: restart safety")
                c.robot_mode = 3
                return "Restarting safety", False
            if low.startswith("addtolog "):
                return "Added log message", False
            if low.startswith("setuserrole "):
                return "Setting user role: " + line[12:].strip(), False
            if low == "quit":
                return "Disconnected", True
            if low == "shutdown":
                return "Shutting down", False
        return f"could not understand: '{line}'", False


_DEF_RE = re.compile(r"^[ \t]*(def|sec)[ \t]+(\w+)[ \t]*\(\)[ \t]*:", re.MULTILINE)
_END_RE = re.compile(r"^end[ \t]*\r?$", re.MULTILINE)
_OFFSET_RE = re.compile(r"global reg_offset_int\s*=\s*(\d+)")


class _ScriptConn(_Conn):
    def run(self):
        buf = ""
        try:
            while not self.closed:
                chunk = self.sock.recv(65536)
                if not chunk:
                    break
                buf += chunk.decode(errors="replace")
                buf = self._consume(buf)
        except OSError:
            pass
        finally:
            self.close()

    def _consume(self, buf: str) -> str:
        import hashlib

        while True:
            stripped = buf.lstrip()
            if not stripped:
                return ""
            m = _DEF_RE.match(stripped)
            if m is None:
                if "\n" not in stripped:
                    return stripped
                line, _, rest = stripped.partition("\n")
                self.fake.log.write("script", conn=self.id, event="line", text=line[:500])
                buf = rest
                continue
            e = _END_RE.search(stripped, m.end())
            if e is None:
                return stripped
            prog = stripped[: e.end()]
            buf = stripped[e.end():]
            name = m.group(2)
            off_m = _OFFSET_RE.search(prog)
            is_rtde = name == "rtde_control" and "signal_ready" in prog and "rtde_cmd" in prog
            meta = {"conn": self.id, "bytes": len(prog), "sha256": hashlib.sha256(prog.encode()).hexdigest(),
                    "ur_rtde_control_script": is_rtde}
            c = self.fake.ctrl
            with c.lock:
                if is_rtde:
                    c.start_program(name, int(off_m.group(1)) if off_m else 0, meta)
                else:
                    # a program we cannot run: it replaces the running one and ends at once
                    c.end_program(f"replaced by program {name!r}")
                    self.fake.log.write("script", event="unsupported_program", program=name, **meta)


class _ControlConn(_Conn):
    def run(self):
        try:
            f = self.sock.makefile("rb")
            for raw in f:
                try:
                    req = json.loads(raw)
                    reply = {"ok": True, "result": self.fake.control(req)}
                except PlantError as exc:  # already "<the plant's exception type>: message"
                    reply = {"ok": False, "error": str(exc)}
                except Exception as exc:
                    reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
                self.send((json.dumps(reply, default=json_default) + "\n").encode())
        except OSError:
            pass
        finally:
            self.closed = True
            try:
                self.sock.close()
            except OSError:
                pass
            self.fake.servers.forget(self)


class Servers:
    """The listening sockets and accepted connections of one fake controller."""

    SERVICES = {"rtde": _RTDEConn, "dashboard": _DashboardConn, "script": _ScriptConn, "control": _ControlConn}

    def __init__(self, fake):
        self.fake = fake
        cfg = fake.cfg
        self.ports = {"rtde": cfg.rtde_port, "dashboard": cfg.dashboard_port, "script": cfg.script_port,
                      "control": cfg.control_port}
        self.listeners: dict[str, socket.socket | None] = {}
        self.conns: set[_Conn] = set()
        self.lock = threading.Lock()
        self.refusing = False
        self.reopen_timer: threading.Timer | None = None
        self.closed = False

    def open(self, services=None):
        for s in services or self.SERVICES:
            if self.listeners.get(s) is not None:
                continue
            ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            ls.bind((self.fake.cfg.host, self.ports[s]))
            ls.listen(16)
            ls.settimeout(0.1)
            self.listeners[s] = ls
            threading.Thread(target=self._accept, args=(s, ls), daemon=True, name=f"accept-{s}").start()

    def _accept(self, service, ls):
        while not self.closed and self.listeners.get(service) is ls:
            try:
                sock, peer = ls.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            sock.settimeout(None)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn = self.SERVICES[service](self.fake, service, sock, peer)
            with self.lock:
                self.conns.add(conn)
            if service != "control":
                self.fake.log.write("connect", service=service, conn=conn.id, peer=list(peer))
            threading.Thread(target=conn.run, daemon=True, name=f"{service}-{conn.id}").start()

    def close_listeners(self, services):
        for s in services:
            ls = self.listeners.pop(s, None)
            if ls is not None:
                try:  # leaves LISTEN at once (a poll() in the accept thread would keep it alive)
                    ls.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                ls.close()

    def robot_services(self):
        return ("rtde", "dashboard", "script")

    def drop(self, refuse_s: float):
        """Close every client socket; refuse new connections for ``refuse_s`` seconds.

        With ``refuse_s > 0`` the listeners close first, so that no client can
        reconnect between the two steps.
        """
        if refuse_s > 0:
            self.close_listeners(self.robot_services())
        with self.lock:
            victims = [c for c in self.conns if c.service != "control"]
        for c in victims:
            c.close()
        if refuse_s > 0:
            if self.reopen_timer is not None:
                self.reopen_timer.cancel()
            self.reopen_timer = threading.Timer(refuse_s, self._reopen)
            self.reopen_timer.daemon = True
            self.reopen_timer.start()

    def _reopen(self):
        if not self.closed and not self.refusing:
            self.open(self.robot_services())

    def refuse(self, on: bool):
        self.refusing = on
        if on:
            self.close_listeners(self.robot_services())
        elif not self.closed:
            self.open(self.robot_services())

    def forget(self, conn):
        with self.lock:
            self.conns.discard(conn)

    def counts(self):
        with self.lock:
            out = {}
            for c in self.conns:
                out[c.service] = out.get(c.service, 0) + 1
            return out

    def close(self):
        self.closed = True
        if self.reopen_timer is not None:
            self.reopen_timer.cancel()
        self.close_listeners(list(self.listeners))
        with self.lock:
            conns = list(self.conns)
        for c in conns:
            c.close() if c.service != "control" else c.sock.close()

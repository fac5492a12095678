"""A tiny RTDE protocol server for tests: the subset ur_rtde's RTDEReceiveInterface speaks.

It plays a UR controller's port 30004 on a loopback address: the protocol-version and
controller-version handshake, the output recipe setup ('O', answering each variable's type or
NOT_FOUND), start/pause, and then data packages ('U') at the requested frequency carrying the
values a test sets with :meth:`RtdeServer.set`. Packets are ``uint16 size + uint8 type`` then the
payload, big-endian, as in UR's RTDE guide.

ur_rtde 1.6.5 hard-codes port 30004 (RTDEReceiveInterface has no port argument), so the server
cannot use an ephemeral port. It binds port 30004 on the first free address of the loopback
range (127.0.0.1 first, then 127.0.0.2, ...; all of 127.0.0.0/8 is loopback on Linux), and the
test points the client at that address. ``mode="silent"`` accepts connections and never answers,
to reproduce a port that hangs a client's handshake. ur_rtde's Python constructors hold the GIL while they
block, so the client must not run in the same process as this server: the ur backend runs it in
its own worker process; a test that uses RTDEReceiveInterface directly runs it in a subprocess.

Every loop is bounded: the server stops itself after ``max_lifetime_s`` even if nobody closes it.
"""

from __future__ import annotations

import contextlib
import errno
import re
import select
import socket
import struct
import threading
import time
from collections.abc import Sequence
from typing import Literal

RTDE_PORT = 30004

REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
CONTROL_PACKAGE_START = ord("S")
CONTROL_PACKAGE_PAUSE = ord("P")

# RTDE type names and their struct formats (UR's RTDE guide, "Data types").
_FORMATS: dict[str, str] = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}

# Output variables and their types (UR's RTDE guide, "Robot controller outputs").
OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE",
    "target_q": "VECTOR6D",
    "target_qd": "VECTOR6D",
    "target_qdd": "VECTOR6D",
    "target_current": "VECTOR6D",
    "target_moment": "VECTOR6D",
    "actual_q": "VECTOR6D",
    "actual_qd": "VECTOR6D",
    "actual_current": "VECTOR6D",
    "joint_control_output": "VECTOR6D",
    "actual_TCP_pose": "VECTOR6D",
    "actual_TCP_speed": "VECTOR6D",
    "actual_TCP_force": "VECTOR6D",
    "target_TCP_pose": "VECTOR6D",
    "target_TCP_speed": "VECTOR6D",
    "actual_digital_input_bits": "UINT64",
    "joint_temperatures": "VECTOR6D",
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32",
    "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE",
    "actual_joint_voltage": "VECTOR6D",
    "actual_digital_output_bits": "UINT64",
    "runtime_state": "UINT32",
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE",
    "ft_raw_wrench": "VECTOR6D",
    "payload": "DOUBLE",
    "payload_cog": "VECTOR3D",
    "payload_inertia": "VECTOR6D",
    "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32",
}
_REGISTER = re.compile(r"output_(int|double)_register_(\d+)$")

# Robot / safety values of a robot that is powered, running and in normal safety mode.
ROBOT_MODE_RUNNING = 7
SAFETY_MODE_NORMAL = 1
SAFETY_BIT_NORMAL = 1 << 0
SAFETY_BIT_PROTECTIVE_STOP = 1 << 2
SAFETY_BIT_EMERGENCY_STOP = 1 << 7


def output_type(name: str) -> str:
    """The RTDE type of an output variable, or ``NOT_FOUND`` as a controller answers."""
    if name in OUTPUT_TYPES:
        return OUTPUT_TYPES[name]
    m = _REGISTER.match(name)
    if m and int(m.group(2)) < 48:
        return "INT32" if m.group(1) == "int" else "DOUBLE"
    return "NOT_FOUND"


def _zero(type_name: str) -> object:
    fmt = _FORMATS[type_name]
    if fmt[0].isdigit():
        return [0] * int(fmt[0])
    return False if fmt == "?" else 0


def pack(ptype: int, payload: bytes = b"") -> bytes:
    """One RTDE packet: big-endian uint16 total size, uint8 type, payload."""
    return struct.pack(">HB", 3 + len(payload), ptype) + payload


def _read_exact(conn: socket.socket, n: int) -> bytes | None:
    buf = b""
    while len(buf) < n:
        chunk = conn.recv(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf


class RtdeServer:
    """Serve RTDE on ``host:30004`` from a background thread until :meth:`close`.

    ``values`` are the current outputs (by RTDE variable name), sent in every data package;
    ``timestamp`` advances by 1/frequency per package unless ``freeze_timestamp`` is set.
    """

    def __init__(
        self,
        mode: Literal["rtde", "silent"] = "rtde",
        controller_version: tuple[int, int, int, int] = (5, 11, 0, 0),
        max_rate_hz: float = 125.0,
        max_lifetime_s: float = 60.0,
        hosts: Sequence[str] | None = None,
    ) -> None:
        self.mode = mode
        self.controller_version = controller_version
        self.max_rate_hz = max_rate_hz
        self.deadline = time.monotonic() + max_lifetime_s
        self._lock = threading.Lock()
        self._values: dict[str, object] = {
            "robot_mode": ROBOT_MODE_RUNNING,
            "safety_mode": SAFETY_MODE_NORMAL,
            "safety_status_bits": SAFETY_BIT_NORMAL,
            "runtime_state": 2,
        }
        self.freeze_timestamp = False
        self.protocol_version: int | None = None
        self.requested_outputs: list[str] = []
        self.requested_frequency: float | None = None
        self.packets_sent = 0
        self.connections = 0
        self._stop = threading.Event()
        self._conns: list[socket.socket] = []
        self._sock, self.host = self._bind(hosts or [f"127.0.0.{i}" for i in range(1, 64)])
        self._thread = threading.Thread(target=self._serve, name="rtde-test-server", daemon=True)
        self._thread.start()

    @staticmethod
    def _bind(hosts: Sequence[str]) -> tuple[socket.socket, str]:
        for host in hosts:
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind((host, RTDE_PORT))
            except OSError as exc:
                sock.close()
                if exc.errno in (errno.EADDRINUSE, errno.EADDRNOTAVAIL):
                    continue
                raise
            sock.listen(4)
            sock.settimeout(0.05)
            return sock, host
        raise RuntimeError(f"no free loopback address for port {RTDE_PORT} among {list(hosts)[:3]}...")

    # ---- test-facing API ----------------------------------------------------------------
    def set(self, **values: object) -> None:
        """Set output values sent from the next data package on (e.g. ``actual_TCP_pose=[...]``)."""
        with self._lock:
            self._values.update(values)

    def drop_clients(self) -> None:
        """Close every client connection (as a controller restart would); keep listening."""
        with self._lock:
            conns, self._conns = self._conns, []
        for c in conns:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)
            c.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.drop_clients()
        self._sock.close()

    def __enter__(self) -> RtdeServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- server loop --------------------------------------------------------------------
    def _running(self) -> bool:
        return not self._stop.is_set() and time.monotonic() < self.deadline

    def _serve(self) -> None:
        workers: list[threading.Thread] = []
        while self._running():
            try:
                conn, _ = self._sock.accept()
            except (TimeoutError, OSError):
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._conns.append(conn)
                self.connections += 1
            target = self._hold if self.mode == "silent" else self._session
            t = threading.Thread(target=target, args=(conn,), daemon=True)
            t.start()
            workers.append(t)
        self.drop_clients()
        for t in workers:
            t.join(timeout=5.0)

    def _hold(self, conn: socket.socket) -> None:
        """Accept and never answer: read and discard until the client or the server closes."""
        with contextlib.suppress(OSError):
            conn.settimeout(0.05)
            while self._running():
                try:
                    if not conn.recv(4096):
                        return
                except TimeoutError:
                    continue

    def _session(self, conn: socket.socket) -> None:
        streaming = False
        outputs: list[str] = []
        period = 1.0 / self.max_rate_hz
        next_send = time.monotonic()
        stamp = 0.0
        with contextlib.suppress(OSError):
            while self._running():
                timeout = max(0.0, next_send - time.monotonic()) if streaming else 0.05
                readable, _, _ = select.select([conn], [], [], timeout)
                if readable:
                    header = _read_exact(conn, 3)
                    if header is None:
                        return
                    size, ptype = struct.unpack(">HB", header)
                    body = _read_exact(conn, size - 3)
                    if body is None:
                        return
                    reply, start = self._answer(ptype, body, outputs)
                    if start is not None:
                        streaming = start
                        next_send = time.monotonic()
                    if reply:
                        conn.sendall(reply)
                    if ptype == CONTROL_PACKAGE_SETUP_OUTPUTS and self.requested_frequency:
                        period = 1.0 / min(self.requested_frequency, self.max_rate_hz)
                if streaming and time.monotonic() >= next_send:
                    conn.sendall(self._data_package(outputs, stamp))
                    if not self.freeze_timestamp:
                        stamp += period
                    next_send += period

    def _answer(self, ptype: int, body: bytes, outputs: list[str]) -> tuple[bytes, bool | None]:
        """The reply to one client packet and whether it starts (True) or pauses (False) streaming."""
        if ptype == REQUEST_PROTOCOL_VERSION:
            (self.protocol_version,) = struct.unpack(">H", body[:2])
            return pack(ptype, b"\x01"), None
        if ptype == GET_URCONTROL_VERSION:
            return pack(ptype, struct.pack(">IIII", *self.controller_version)), None
        if ptype == CONTROL_PACKAGE_SETUP_OUTPUTS:
            (freq,) = struct.unpack(">d", body[:8])
            names = [n for n in body[8:].decode().split(",") if n]
            outputs[:] = names
            self.requested_frequency = freq
            self.requested_outputs = list(names)
            types = ",".join(output_type(n) for n in names)
            return pack(ptype, b"\x01" + types.encode()), None
        if ptype == CONTROL_PACKAGE_SETUP_INPUTS:
            names = [n for n in body.decode().split(",") if n]
            return pack(ptype, b"\x00" + ",".join("NOT_FOUND" for _ in names).encode()), None
        if ptype == CONTROL_PACKAGE_START:
            return pack(ptype, b"\x01"), True
        if ptype == CONTROL_PACKAGE_PAUSE:
            return pack(ptype, b"\x01"), False
        return b"", None

    def _data_package(self, outputs: list[str], stamp: float) -> bytes:
        parts = [b"\x01"]  # output recipe id
        with self._lock:
            values = dict(self._values)
        values.setdefault("timestamp", stamp)
        for name in outputs:
            tname = output_type(name)
            value = values.get(name, _zero(tname))
            fmt = _FORMATS[tname]
            if fmt[0].isdigit():
                parts.append(struct.pack(">" + fmt, *value))  # type: ignore[misc]
            else:
                parts.append(struct.pack(">" + fmt, value))
        self.packets_sent += 1
        return pack(DATA_PACKAGE, b"".join(parts))


class RecordingControl:
    """Stands in for RTDEControlInterface (whose real connection needs a dashboard server and a
    script upload that no test server here plays): accepts every command and counts it."""

    def __init__(self, hostname: str, frequency: float = -1.0) -> None:
        self.hostname = hostname
        self.calls: list[str] = []

    def servoL(self, pose: list[float], speed: float, acc: float, t: float, lookahead: float, gain: float) -> bool:
        self.calls.append("servoL")
        return True

    def moveL(self, pose: list[float], speed: float, acc: float, asynchronous: bool) -> bool:
        self.calls.append("moveL")
        return True

    def servoStop(self, a: float) -> bool:
        self.calls.append("servoStop")
        return True

    def stopL(self, a: float, asynchronous: bool) -> None:
        self.calls.append("stopL")

    def isConnected(self) -> bool:
        return True

    def isProgramRunning(self) -> bool:
        return True

    def disconnect(self) -> None:
        self.calls.append("disconnect")

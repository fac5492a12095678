"""The UR backend: ur_rtde's RTDEReceiveInterface and RTDEControlInterface on a UR robot or URSim.

Why a child process: ur_rtde 1.6.5's Python constructors hold the GIL for as long as they block,
and against a port that accepts but never answers they block forever. A worker *thread* with a
timeout therefore cannot work: the whole interpreter freezes with it (measured here: the main
thread did not run for the 5 s the constructor was blocked). A blocked native thread could not be
killed either. So the interfaces live in a child process (``services.arm.ur_worker``, spawned, not
forked); every call waits on the pipe with a timeout, and a worker that does not answer in time
is killed, which also ends its hung connection attempt. A lost or hung worker means
"disconnected"; the backend reconnects with exponential back-off from :meth:`state`.

Never commands motion unless the last state (read within ``robot_state_stale_ms``) says: both
interfaces connected, the RTDE timestamp still advancing, robot running, safety mode normal or
reduced, no protective or emergency stop, and the control script running.

Units: the robot speaks metres and axis-angle rotation vectors; conversion happens here only.
"""

from __future__ import annotations

import logging
import multiprocessing
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.process import BaseProcess
from typing import Any

import numpy as np

from services.arm import ur_worker
from services.arm.backend import (
    ArmBackendError,
    ArmConnectError,
    BackendState,
    MotionRefused,
    disconnected_state,
)
from services.arm.config import ArmConfig
from services.common.transforms import FloatArray, pose_from_rotvec, pose_to_rotvec

log = logging.getLogger("irisnav.arm.ur")

RTDE_PORT = 30004  # fixed in ur_rtde 1.6.5 (RTDEReceiveInterface has no port argument)
ROBOT_MODE_RUNNING = 7
SAFETY_MODES_OK = (1, 2)  # normal, reduced
SAFETY_MODES_PROTECTIVE = (3, 5, 12, 13)  # protective, safeguard, automatic-mode safeguard, 3-position stop
SAFETY_MODES_EMERGENCY = (6, 7)  # system / robot emergency stop
DEFAULT_CONTROL = "rtde_control:RTDEControlInterface"
_STARTUP_TIMEOUT_S = 20.0  # for the spawned interpreter to import ur_rtde, before connecting
_DEAD_STREAM_S = 2.0  # RTDE timestamp frozen this long: the stream is dead, reconnect


def to_ur(T: FloatArray) -> list[float]:
    """A 4x4 pose in mm to ur_rtde's [x, y, z, rx, ry, rz] in metres and radians."""
    v = pose_to_rotvec(T)
    return [*(float(x) / 1000.0 for x in v[:3]), *(float(x) for x in v[3:])]


def from_ur(p: list[float]) -> FloatArray:
    return pose_from_rotvec(np.array([p[0] * 1000.0, p[1] * 1000.0, p[2] * 1000.0, p[3], p[4], p[5]]))


@dataclass
class Backoff:
    """Exponential reconnect back-off: delays initial, 2*initial, ... capped at maximum."""

    initial_s: float
    maximum_s: float
    next_s: float = 0.0

    def __post_init__(self) -> None:
        self.next_s = self.initial_s

    def failed(self) -> float:
        """The delay before the next attempt; doubles it for the one after."""
        delay = self.next_s
        self.next_s = min(self.next_s * 2.0, self.maximum_s)
        return delay

    def reset(self) -> None:
        self.next_s = self.initial_s


class _Worker:
    """One child process holding one connection, and the pipe to it."""

    def __init__(self, host: str, frequency: float, control: str | None) -> None:
        ctx = multiprocessing.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc: BaseProcess = ctx.Process(target=ur_worker.serve, args=(child, host, frequency, control),
                                             name=f"irisnav-ur-{host}", daemon=True)
        self.proc.start()
        child.close()

    def call(self, request: tuple[Any, ...], timeout_s: float) -> Any:
        self.conn.send(request)
        return self.reply(timeout_s, request[0])

    def reply(self, timeout_s: float, what: str) -> Any:
        if not self.conn.poll(timeout_s):
            raise TimeoutError(f"{what} did not answer within {timeout_s:.2f} s")
        status, value = self.conn.recv()
        if status != "ok":
            raise ArmBackendError(str(value))
        return value

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(timeout=2.0)
        self.conn.close()

    def close(self, timeout_s: float) -> None:
        try:
            self.conn.send(("close",))
            self.proc.join(timeout=timeout_s)
        except (OSError, ValueError):
            pass
        self.kill()


class UrBackend:
    """The ur backend. ``control=None`` connects the receive side only (monitoring; motion is
    refused); ``control`` may name another factory ("module:attr") taking (host, frequency)."""

    def __init__(self, cfg: ArmConfig, control: str | None = DEFAULT_CONTROL,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg
        self.host = cfg.host
        self.control = control
        self._clock = clock
        self._lock = threading.RLock()
        self._worker: _Worker | None = None
        self._want = False
        self._reconnecting = False
        self._next_attempt = 0.0
        self._backoff = Backoff(cfg.reconnect_initial_s, cfg.reconnect_max_s)
        self._detail = "not connected"
        self._last: BackendState | None = None
        self._last_at = -1e9
        self._stamp = -1.0
        self._stamp_changed_at = -1e9
        self.calls_sent = 0
        self.reconnects = 0

    # ---- connection ---------------------------------------------------------------------------
    def connect(self, timeout_s: float) -> None:
        """Connect within ``timeout_s`` or raise ArmConnectError saying what failed."""
        with self._lock:
            self._want = True
            self._drop("reconnecting")
        try:
            worker = self._open(timeout_s)  # slow: outside the lock, so state() keeps answering
        except ArmConnectError:
            self._next_attempt = self._clock() + self._backoff.failed()
            raise
        with self._lock:
            if not self._want:  # closed while connecting
                worker.close(self.cfg.call_timeout_s)
                return
            self._worker = worker
            self._on_connected()

    def _open(self, timeout_s: float) -> _Worker:
        where = f"ur: {self.host}:{RTDE_PORT}"
        worker = _Worker(self.host, self.cfg.rtde_frequency_hz, self.control)
        try:
            worker.reply(_STARTUP_TIMEOUT_S, "the ur_rtde worker process")
            worker.reply(timeout_s, "the robot")
        except TimeoutError as exc:
            worker.kill()
            self._detail = (f"{where}: connection not completed: {exc} (the host does not respond, or the port "
                            "accepted the connection but never answered the RTDE handshake); the hung attempt "
                            "was ended by killing its worker process")
            raise ArmConnectError(self._detail) from None
        except (ArmBackendError, EOFError, OSError) as exc:
            worker.kill()
            self._detail = f"{where}: connection failed: {exc}"
            raise ArmConnectError(self._detail) from None
        return worker

    def close(self) -> None:
        with self._lock:
            self._want = False
            if self._worker is not None:
                self._worker.close(self.cfg.call_timeout_s)
                self._worker = None
            self._detail = "closed"

    def _on_connected(self) -> None:
        self._backoff.reset()
        self._stamp, self._stamp_changed_at = -1.0, self._clock()
        self._detail = ""
        log.info("ur: connected to %s", self.host)

    def _drop(self, why: str) -> None:
        if self._worker is not None:
            self._worker.kill()
            self._worker = None
            log.warning("ur: connection to %s lost: %s", self.host, why)
            self._next_attempt = self._clock() + self._backoff.failed()
        self._detail = why
        self._last = None

    def _maybe_reconnect(self) -> None:
        if not self._want or self._reconnecting or self._clock() < self._next_attempt:
            return
        self._reconnecting = True
        threading.Thread(target=self._reconnect, name="irisnav-ur-reconnect", daemon=True).start()

    def _reconnect(self) -> None:
        try:
            self.connect(self.cfg.connect_timeout_s)
            self.reconnects += 1
        except ArmConnectError as exc:
            log.warning("%s; next attempt in %.1f s", exc, max(0.0, self._next_attempt - self._clock()))
        finally:
            self._reconnecting = False

    # ---- state --------------------------------------------------------------------------------
    def state(self) -> BackendState:
        with self._lock:
            if self._worker is None:
                self._maybe_reconnect()
                return disconnected_state(self._detail)
            try:
                raw = self._worker.call(("state",), self.cfg.call_timeout_s)
            except (TimeoutError, ArmBackendError, OSError, EOFError) as exc:
                self._drop(f"state: {exc}")
                return disconnected_state(self._detail)
            st = self._interpret(raw)
            if not st.connected or self._clock() - self._stamp_changed_at > _DEAD_STREAM_S:
                # ur_rtde's receive thread never recovers by itself: start afresh.
                self._drop(f"RTDE stream lost ({st.detail or 'interface disconnected'})")
                return disconnected_state(self._detail)
            self._last, self._last_at = st, self._clock()
            return st

    def _interpret(self, raw: dict[str, Any]) -> BackendState:
        now = self._clock()
        if raw["timestamp"] != self._stamp:
            self._stamp, self._stamp_changed_at = raw["timestamp"], now
        fresh = raw["timestamp"] > 0 and (now - self._stamp_changed_at) * 1e3 <= self.cfg.robot_state_stale_ms
        connected = bool(raw["recv_connected"]) and raw["ctrl_connected"] is not False
        mode, safety = raw["robot_mode"], raw["safety_mode"]
        reasons = [r for r, bad in (
            ("RTDE data stale", not fresh),
            (f"robot mode {mode} (not running)", mode != ROBOT_MODE_RUNNING),
            (f"safety mode {safety}", safety not in SAFETY_MODES_OK),
            ("control script not running", raw["program_running"] is False),
            ("receive-only", self.control is None),
        ) if bad]
        return BackendState(
            tcp=from_ur(raw["tcp"]),
            joints=tuple(float(x) for x in raw["q"]),
            connected=connected,
            protective_stop=bool(raw["protective_stop"]) or safety in SAFETY_MODES_PROTECTIVE,
            emergency_stop=bool(raw["emergency_stop"]) or safety in SAFETY_MODES_EMERGENCY,
            ready=not reasons,
            detail="; ".join(reasons),
        )

    # ---- motion -------------------------------------------------------------------------------
    def servo(self, tcp: FloatArray) -> None:
        dt = 1.0 / self.cfg.control_rate_hz
        self._command(("servo", to_ur(tcp), dt, self.cfg.servo_lookahead_s, self.cfg.servo_gain))

    def move(self, tcp: FloatArray, speed_mm_s: float, accel_mm_s2: float, w_max_rad_s: float | None = None,
             alpha_max_rad_s2: float | None = None) -> None:
        """A linear move (moveL). It has one speed for the whole move, which the node has already lowered for a
        move that turns a lot for its length, so the rotation limits need no separate argument."""
        self._command(("move", to_ur(tcp), speed_mm_s / 1000.0, accel_mm_s2 / 1000.0))

    def stop(self) -> None:
        """Stop is always allowed while a connection exists; without one there is nothing to stop."""
        with self._lock:
            if self._worker is not None and self.control is not None:
                self._send(("stop", self.cfg.stop_decel_mm_s2 / 1000.0))

    def _command(self, request: tuple[Any, ...]) -> None:
        with self._lock:
            last, age = self._last, self._clock() - self._last_at
            if self._worker is None or last is None:
                raise MotionRefused(f"ur: motion refused (disconnected: {self._detail})")
            if age * 1e3 > self.cfg.robot_state_stale_ms:
                raise MotionRefused(f"ur: motion refused (robot state is {age * 1e3:.0f} ms old)")
            if not last.ok_to_move:
                raise MotionRefused(f"ur: motion refused ({last.limit}{': ' + last.detail if last.detail else ''})")
            self._send(request)

    def _send(self, request: tuple[Any, ...]) -> None:
        assert self._worker is not None
        try:
            result = self._worker.call(request, self.cfg.call_timeout_s)
        except (TimeoutError, OSError, EOFError) as exc:
            self._drop(f"{request[0]}: {exc}")
            raise ArmBackendError(f"ur: {request[0]} failed: {exc}") from None
        self.calls_sent += 1
        if result is False:
            raise ArmBackendError(f"ur: {request[0]} was not accepted by the controller")

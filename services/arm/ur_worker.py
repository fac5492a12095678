"""The child process that owns the ur_rtde interfaces (see :mod:`services.arm.ur` for why).

It imports only the standard library and ur_rtde, connects, then answers requests on a
``multiprocessing`` connection until told to close or the parent goes away. Units here are
ur_rtde's: metres, axis-angle rotation vectors, seconds.
"""

from __future__ import annotations

import contextlib
import importlib
from multiprocessing.connection import Connection
from typing import Any

# What arm/state and the safety checks need; a small recipe keeps the RTDE stream light.
RECEIVE_VARIABLES = ["timestamp", "actual_TCP_pose", "actual_q", "robot_mode", "safety_mode",
                     "safety_status_bits", "runtime_state"]


def _load(spec: str) -> Any:
    module, _, attr = spec.partition(":")
    return getattr(importlib.import_module(module), attr)


def _state(recv: Any, ctrl: Any) -> dict[str, Any]:
    return {
        "timestamp": recv.getTimestamp(),
        "tcp": list(recv.getActualTCPPose()),
        "q": list(recv.getActualQ()),
        "robot_mode": recv.getRobotMode(),
        "safety_mode": recv.getSafetyMode(),
        "protective_stop": recv.isProtectiveStopped(),
        "emergency_stop": recv.isEmergencyStopped(),
        "recv_connected": recv.isConnected(),
        "ctrl_connected": ctrl.isConnected() if ctrl is not None else None,
        "program_running": ctrl.isProgramRunning() if ctrl is not None else None,
    }


def _disconnect(*interfaces: Any) -> None:
    for itf in interfaces:
        if itf is not None:
            with contextlib.suppress(Exception):  # best effort while shutting down
                itf.disconnect()


def serve(conn: Connection, host: str, frequency: float, control_spec: str | None) -> None:
    """Report ("ok", "started") once ur_rtde is imported, then ("ok", None) or ("error", text) for
    the connection, then serve requests until "close" or until the parent's end of the pipe closes."""
    recv = ctrl = None
    from rtde_receive import RTDEReceiveInterface

    conn.send(("ok", "started"))
    try:
        # rt_priority=-1: do not switch this process to SCHED_FIFO on a realtime kernel.
        recv = RTDEReceiveInterface(host, frequency, RECEIVE_VARIABLES, False, False, -1)
        if control_spec is not None:
            ctrl = _load(control_spec)(host, frequency)
    except Exception as exc:  # reported to the parent, which raises a clear error
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        _disconnect(ctrl, recv)
        return
    conn.send(("ok", None))
    servoing = False
    while True:
        try:
            req = conn.recv()
        except (EOFError, OSError):
            break
        op = req[0]
        try:
            if op == "state":
                conn.send(("ok", _state(recv, ctrl)))
                continue
            if op == "close":
                break
            if ctrl is None:
                raise RuntimeError("no control interface (receive-only)")
            if op == "servo":
                _, pose, dt, lookahead, gain = req
                result = ctrl.servoL(pose, 0.0, 0.0, dt, lookahead, gain)
                servoing = True
            elif op == "move":
                _, pose, speed, accel = req
                result = ctrl.moveL(pose, speed, accel, True)
                servoing = False
            elif op == "stop":
                _, decel = req
                result = ctrl.servoStop(decel) if servoing else ctrl.stopL(decel, False)
                servoing = False
            else:
                raise ValueError(f"unknown request {op!r}")
            conn.send(("ok", result))
        except Exception as exc:  # every failure goes back to the parent
            conn.send(("error", f"{op}: {type(exc).__name__}: {exc}"))
    _disconnect(ctrl, recv)
    conn.close()

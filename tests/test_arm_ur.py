"""The ur backend against a small RTDE protocol server on the loopback, and its connection failures.

The receive side is the real ur_rtde 1.6.5 RTDEReceiveInterface talking to tests/rtde_server.py.
The control side needs a dashboard server and a URScript upload that no test server plays, so
motion gating is checked with a recording stand-in for RTDEControlInterface (in the same worker
process, behind the same pipe).
"""

from __future__ import annotations

import json
import math
import multiprocessing
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from services.arm.backend import ArmConnectError, MotionRefused
from services.arm.config import ArmConfig
from services.arm.ur import Backoff, UrBackend, from_ur, to_ur
from services.arm.ur_worker import RECEIVE_VARIABLES
from services.common.transforms import pose_delta, pose_from_rotvec, rotvec_to_matrix
from tests.rtde_server import (
    RTDE_PORT,
    SAFETY_BIT_EMERGENCY_STOP,
    SAFETY_BIT_NORMAL,
    SAFETY_BIT_PROTECTIVE_STOP,
    RtdeServer,
)

POSE_M = [0.1234, -0.4321, 0.2718, 0.3, -2.9, 0.05]  # metres, axis-angle
JOINTS = [0.1, -1.7, 1.9, -1.8, -1.57, 0.2]
CONTROL = "tests.rtde_server:RecordingControl"


def _wait_for(pred: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def _free_loopback() -> str:
    """A loopback address with nothing listening on the RTDE port."""
    for i in range(200, 255):
        host = f"127.0.0.{i}"
        with socket.socket() as s:
            s.settimeout(0.5)
            if s.connect_ex((host, RTDE_PORT)) != 0:
                return host
    raise AssertionError("every probed loopback address has something on port 30004")


@pytest.fixture
def server() -> Iterator[RtdeServer]:
    with RtdeServer() as srv:
        srv.set(actual_TCP_pose=POSE_M, actual_q=JOINTS)
        yield srv


def _backend(host: str, control: str | None = CONTROL, **cfg: object) -> UrBackend:
    return UrBackend(ArmConfig(backend="ur", host=host, **cfg), control=control)  # type: ignore[arg-type]


def _ready_state(b: UrBackend) -> None:
    assert _wait_for(lambda: b.state().ok_to_move, 2.0), b.state().detail


def test_units_convert_at_the_boundary() -> None:
    T = from_ur(POSE_M)
    assert np.allclose(T[:3, 3], [123.4, -432.1, 271.8])
    assert np.allclose(T[:3, :3], rotvec_to_matrix(np.array(POSE_M[3:])))
    assert np.allclose(to_ur(T), POSE_M, atol=1e-12)


def test_backoff_doubles_to_the_cap_and_resets() -> None:
    b = Backoff(0.5, 3.0)
    assert [b.failed() for _ in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    b.reset()
    assert b.failed() == 0.5


def test_raw_receive_interface_returns_what_the_server_sends(server: RtdeServer) -> None:
    # Directly, without the backend: in a subprocess, since the constructor holds the GIL.
    server.set(safety_status_bits=SAFETY_BIT_NORMAL | SAFETY_BIT_PROTECTIVE_STOP)
    code = (
        "import json, sys, time, rtde_receive\n"
        f"r = rtde_receive.RTDEReceiveInterface({server.host!r}, 125.0, {RECEIVE_VARIABLES!r}, False, False, -1)\n"
        "end = time.monotonic() + 5\n"
        "while r.getTimestamp() <= 0 and time.monotonic() < end: time.sleep(0.01)\n"
        "print(json.dumps([r.getActualTCPPose(), r.getActualQ(), r.getRobotMode(), r.getSafetyMode(),"
        " r.isProtectiveStopped(), r.isEmergencyStopped(), r.getTimestamp()]))\n"
        "r.disconnect()\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30, check=True)
    pose, q, robot_mode, safety_mode, protective, emergency, stamp = json.loads(proc.stdout.strip().splitlines()[-1])
    assert pose == POSE_M and q == JOINTS  # doubles travel bit-exact
    assert (robot_mode, safety_mode, protective, emergency) == (7, 1, True, False)
    assert stamp > 0
    assert server.protocol_version == 2
    assert server.requested_outputs == RECEIVE_VARIABLES and server.requested_frequency == 125.0


def test_backend_state_from_the_rtde_stream(server: RtdeServer) -> None:
    b = _backend(server.host, control=None, rtde_frequency_hz=100.0)
    b.connect(3.0)
    try:
        assert _wait_for(lambda: b.state().detail == "receive-only", 2.0), b.state().detail
        st = b.state()
        assert st.connected and not st.protective_stop and not st.emergency_stop
        d, a = pose_delta(st.tcp, pose_from_rotvec(np.array([123.4, -432.1, 271.8, *POSE_M[3:]])))
        assert d < 1e-9 and a < 1e-12
        assert st.joints == pytest.approx(JOINTS, abs=0.0)
        assert server.requested_outputs == RECEIVE_VARIABLES and server.requested_frequency == 100.0
        with pytest.raises(MotionRefused, match="receive-only"):
            b.servo(st.tcp)
    finally:
        b.close()


@pytest.mark.parametrize(
    ("values", "limit", "flag"),
    [
        ({"safety_status_bits": SAFETY_BIT_PROTECTIVE_STOP, "safety_mode": 3}, "protective_stop", "protective_stop"),
        ({"safety_status_bits": SAFETY_BIT_EMERGENCY_STOP, "safety_mode": 7}, "estop", "emergency_stop"),
        ({"robot_mode": 5}, "robot_not_ready", ""),  # idle: not running
        ({"safety_mode": 9}, "robot_not_ready", ""),  # fault
    ],
)
def test_no_motion_while_the_robot_is_stopped(server: RtdeServer, values: dict[str, int], limit: str,
                                              flag: str) -> None:
    b = _backend(server.host)
    b.connect(3.0)
    try:
        _ready_state(b)
        b.servo(b.state().tcp)
        b.move(b.state().tcp, 50.0, 100.0)
        assert b.calls_sent == 2
        server.set(**values)
        assert _wait_for(lambda: b.state().limit == limit, 2.0), b.state()
        if flag:
            assert getattr(b.state(), flag)
        for command in (lambda: b.servo(b.state().tcp), lambda: b.move(b.state().tcp, 50.0, 100.0)):
            with pytest.raises(MotionRefused, match=limit):
                command()
        assert b.calls_sent == 2  # nothing reached the controller
        b.stop()  # stopping is always allowed
        assert b.calls_sent == 3
    finally:
        b.close()


def test_frozen_rtde_timestamp_means_not_ready(server: RtdeServer) -> None:
    b = _backend(server.host)
    b.connect(3.0)
    try:
        _ready_state(b)
        server.freeze_timestamp = True
        server.set(timestamp=123.0)
        assert _wait_for(lambda: "RTDE data stale" in b.state().detail, 2.0), b.state().detail
        with pytest.raises(MotionRefused, match="stale"):
            b.servo(b.state().tcp)
    finally:
        b.close()


def test_lost_stream_reconnects_with_backoff(server: RtdeServer) -> None:
    b = _backend(server.host, reconnect_initial_s=0.2)
    b.connect(3.0)
    try:
        _ready_state(b)
        server.drop_clients()  # as a controller restart would
        assert _wait_for(lambda: not b.state().connected, 3.0)
        with pytest.raises(MotionRefused, match="disconnected"):
            b.servo(np.eye(4))
        assert _wait_for(lambda: b.state().ok_to_move, 5.0), b.state().detail
        assert b.reconnects == 1 and server.connections == 2
    finally:
        b.close()


def test_refused_connection_fails_fast_and_clearly() -> None:
    host = _free_loopback()
    b = _backend(host)
    t0 = time.monotonic()
    with pytest.raises(ArmConnectError, match=rf"ur: {host}:30004: connection failed: .*Could not connect"):
        b.connect(3.0)
    assert time.monotonic() - t0 < 2.0
    assert not b.state().connected
    with pytest.raises(MotionRefused, match="disconnected"):
        b.servo(np.eye(4))


def test_port_that_never_answers_fails_within_the_timeout() -> None:
    with RtdeServer(mode="silent") as silent:
        b = _backend(silent.host)
        t0 = time.monotonic()
        with pytest.raises(ArmConnectError, match="never answered the RTDE handshake"):
            b.connect(1.0)
        elapsed = time.monotonic() - t0
        assert silent.connections == 1
    assert 1.0 <= elapsed < 2.5  # the timeout, plus starting the worker interpreter
    assert not [p for p in multiprocessing.active_children() if p.name.startswith("irisnav-ur")]
    assert not b.state().connected


def test_motion_refused_before_connecting() -> None:
    b = _backend("127.0.0.1")
    st = b.state()
    assert not st.connected and st.limit == "disconnected" and math.isnan(st.tcp[0, 0])
    with pytest.raises(MotionRefused, match="disconnected"):
        b.move(np.eye(4), 10.0, 10.0)

"""The arm node closed on the simulated UR5e: tracking, and every safety rule holding the arm.

The rig plays a perfect perception stage: an eye fixed in the robot base frame is seen from the
sim's current camera pose and sent as EyePose messages at 30 Hz; the node ticks at 125 Hz and
its commands go to the sim, stepped in lockstep (no wall clock anywhere).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import msgspec
import numpy as np
import pytest

from schemas.arm import ArmEnable, ArmState, ArmTarget
from schemas.base import Header, Message
from schemas.eye import EyePose
from services.arm.backend import BackendState, MoveCommand, ServoCommand, StopCommand, apply_commands
from services.arm.config import ArmConfig
from services.arm.core import EyeInBase, FloatArray, gaze_error
from services.arm.node import ArmNode
from services.arm.sim import SimUR5e
from services.common.transforms import invert, pose_delta, pose_from_msg

DT_NS = 8_000_000  # 125 Hz
EYE_EVERY = 4  # an eye pose every 4 ticks: ~31 Hz
HAND_EYE = {"hand_eye_xyz_mm": (0.0, 40.0, 50.0), "hand_eye_rpy_deg": (0.0, 0.0, 0.0)}


def _normal(tilt_x_deg: float, tilt_y_deg: float) -> FloatArray:
    """A gaze normal pointing up (+z base, towards the camera above) tilted about x then y."""
    ax, ay = math.radians(tilt_x_deg), math.radians(tilt_y_deg)
    n = np.array([math.sin(ay) * math.cos(ax), -math.sin(ax), math.cos(ay) * math.cos(ax)])
    return n / np.linalg.norm(n)


class Rig:
    def __init__(self, **cfg: object) -> None:
        self.cfg = ArmConfig(**{**HAND_EYE, **cfg})  # type: ignore[arg-type]
        self.node = ArmNode(self.cfg)
        self.sim = SimUR5e()
        self.sim.connect(1.0)
        self.now_ns = 1_000_000_000
        self.ticks = 0
        self.seq = 0
        self.states: list[ArmState] = []
        self.targets: list[ArmTarget] = []
        self.commands: list[object] = []
        self.tcp_log: list[FloatArray] = []
        cam = self.camera()
        # By default the eye sits 230 mm below the camera, 8 mm off-axis, gaze tilted 10 deg.
        self.eye = EyeInBase(cam[:3, 3] + cam[:3, :3] @ np.array([8.0, -5.0, 230.0]), _normal(10.0, -4.0))
        self.confidence = 0.9
        self.sending = True
        self.eye_override: Callable[[EyePose], EyePose] | None = None

    def camera(self) -> FloatArray:
        return self.sim.state().tcp @ self.cfg.hand_eye()

    def eye_msg(self) -> EyePose:
        cam = self.camera()
        inv = invert(cam)
        c = inv[:3, :3] @ self.eye.center + inv[:3, 3]
        n = inv[:3, :3] @ self.eye.normal
        self.seq += 1
        msg = EyePose(header=Header(self.seq, self.now_ns), tracked=True, center_mm=tuple(c),  # type: ignore[arg-type]
                      normal=tuple(n), confidence=self.confidence)  # type: ignore[arg-type]
        return self.eye_override(msg) if self.eye_override else msg

    def send(self, topic: str, msg: Message) -> list[tuple[str, Message]]:
        out = self.node.handle(topic, msg, self.now_ns)
        self.targets += [m for _, m in out if isinstance(m, ArmTarget)]
        return out

    def enable(self, enable: bool = True, estop: bool = False) -> None:
        """An operator's command: a new decision each call (its own id, issued now)."""
        self.n_commands = getattr(self, "n_commands", 0) + 1
        self.send("arm/enable", ArmEnable(header=Header(0, self.now_ns), enable=enable, estop=estop,
                                          command_id=f"rig-{self.n_commands}", issued_ns=self.now_ns))

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds * 1e9 / DT_NS)):
            if self.sending and self.ticks % EYE_EVERY == 0:
                self.send("eye", self.eye_msg())
            state = self.sim.state()
            out = self.node.tick(self.now_ns, state)
            self.commands += out.commands
            apply_commands(self.sim, out.commands)
            self.states += [m for t, m in out.messages if t == "arm/state" and isinstance(m, ArmState)]
            self.sim.step(DT_NS / 1e9)
            self.tcp_log.append(self.sim.state().tcp)
            self.now_ns += DT_NS
            self.ticks += 1

    @property
    def tcp(self) -> FloatArray:
        return self.sim.state().tcp

    def error(self) -> tuple[float, float, float]:
        return tuple(gaze_error(self.eye, self.camera()))  # type: ignore[return-value]

    def moved_since(self, tcp: FloatArray) -> float:
        d, a = pose_delta(tcp, self.tcp)
        return d + math.degrees(a)

    def last_state(self) -> ArmState:
        return self.states[-1]


def _assert_never_moved(rig: Rig, start: FloatArray) -> None:
    assert rig.moved_since(start) < 1e-9
    assert not any(isinstance(c, (ServoCommand, MoveCommand)) for c in rig.commands)
    assert rig.sim.servo_calls == rig.sim.move_calls == 0


# ---- tracking -----------------------------------------------------------------------------------
def test_tracks_to_standoff_within_speed_limits() -> None:
    rig = Rig()
    d0, e0, off0 = rig.error()
    assert e0 > 5.0 and off0 > 5.0  # starts visibly off
    rig.enable()
    rig.run(6.0)
    dist, err_deg, off = rig.error()
    assert dist == pytest.approx(210.0, abs=0.2)
    assert err_deg < 0.1 and off < 0.2
    st = rig.last_state()
    assert st.mode == "tracking" and st.limit == "" and st.enabled and st.connected
    assert st.distance_mm == pytest.approx(dist, abs=0.5) and st.error_deg is not None and st.error_deg < 0.2
    assert st.camera is not None and st.target is not None
    # Speeds of the real (simulated) TCP, tick to tick, never exceed the limits (5% for the lag).
    steps = [pose_delta(a, b) for a, b in zip(rig.tcp_log, rig.tcp_log[1:], strict=False)]
    v = max(d for d, _ in steps) * 125.0
    w = math.degrees(max(a for _, a in steps)) * 125.0
    assert 0.0 < v <= 50.0 * 1.05 and 0.0 < w <= 20.0 * 1.05


def test_follows_a_moving_eye() -> None:
    rig = Rig()
    rig.enable()
    rig.run(5.0)
    for _ in range(40):  # the eye drifts 0.5 mm per 0.1 s (5 mm/s) sideways
        rig.eye = EyeInBase(rig.eye.center + np.array([0.5, 0.0, 0.0]), rig.eye.normal)
        rig.run(0.1)
    rig.run(1.0)
    dist, err_deg, off = rig.error()
    assert dist == pytest.approx(210.0, abs=0.3) and err_deg < 0.2 and off < 0.3


def test_step_mode_uses_move_commands() -> None:
    rig = Rig(mode="step", step_min_mm=2.0, step_min_deg=1.0)
    rig.enable()
    rig.run(6.0)
    moves = [c for c in rig.commands if isinstance(c, MoveCommand)]
    assert moves and not any(isinstance(c, ServoCommand) for c in rig.commands)
    assert all(m.speed_mm_s == 50.0 and m.accel_mm_s2 == 100.0 for m in moves)
    assert len(moves) < 40  # one per changed target, not one per tick
    dist, err_deg, _ = rig.error()
    assert dist == pytest.approx(210.0, abs=2.5) and err_deg < 1.5


def test_arm_target_copies_the_eye_header() -> None:
    rig = Rig()
    rig.run(0.1)
    assert rig.targets
    t = rig.targets[-1]
    assert t.header.seq == t.source_seq == rig.seq
    assert t.header.frame_id == "base"
    t.validate()


# ---- the rules ----------------------------------------------------------------------------------
def test_no_motion_without_enable() -> None:
    rig = Rig()
    start = rig.tcp
    rig.run(2.0)
    _assert_never_moved(rig, start)
    st = rig.last_state()
    assert st.mode == "disabled" and st.limit == "not_enabled" and not st.enabled
    assert rig.node.counters["accepted"] > 50  # poses were fine; only the enable was missing


def _moving_rig() -> Rig:
    rig = Rig()
    rig.eye = EyeInBase(rig.eye.center + np.array([60.0, 0.0, 0.0]), rig.eye.normal)  # far: a long move
    rig.enable()
    rig.run(0.8)
    assert rig.last_state().mode == "tracking"
    assert pose_delta(rig.tcp_log[-2], rig.tcp_log[-1])[0] * 125.0 > 20.0  # at speed
    return rig


def _assert_stops(rig: Rig, limit: str, mode: str) -> None:
    n_cmd = len(rig.commands)
    rig.run(0.3)  # braking
    stops = [c for c in rig.commands[n_cmd - 1:] if isinstance(c, StopCommand)]
    assert stops and stops[0].reason == limit
    held = rig.tcp
    rig.run(1.0)
    assert rig.moved_since(held) < 1e-6
    assert not any(isinstance(c, (ServoCommand, MoveCommand)) for c in rig.commands[n_cmd:])
    st = rig.last_state()
    assert st.limit == limit and st.mode == mode


def test_disable_mid_motion_stops() -> None:
    rig = _moving_rig()
    start = rig.tcp
    rig.enable(False)
    _assert_stops(rig, "not_enabled", "disabled")
    assert rig.moved_since(start) < 3.0  # braked within a few mm


def test_estop_stops_and_latches() -> None:
    rig = _moving_rig()
    rig.enable(False, estop=True)
    _assert_stops(rig, "estop", "estop")
    held = rig.tcp
    rig.enable(False)  # a plain disable does not clear the latch
    rig.run(0.3)
    assert rig.last_state().limit == "estop" and rig.moved_since(held) < 1e-9
    rig.enable(True)  # only a new enable does
    rig.run(1.0)
    assert rig.last_state().mode == "tracking" and rig.moved_since(held) > 1.0


def test_stale_poses_stop_within_the_timeout() -> None:
    rig = _moving_rig()
    rig.sending = False
    n = len(rig.commands)
    rig.run(0.3)
    servo_after = sum(isinstance(c, ServoCommand) for c in rig.commands[n:])
    # The last pose arrived at most 4 ticks before: motion stops after <= 150 ms (+ 1 tick).
    assert 14 <= servo_after <= 19
    _assert_stops(rig, "stale_pose", "holding")


def _rejecting_rig(reason: str, override: Callable[[EyePose], EyePose], **cfg: object) -> Rig:
    rig = Rig(**cfg)
    rig.eye_override = override
    start = rig.tcp
    rig.enable()
    rig.run(1.5)
    _assert_never_moved(rig, start)
    assert rig.node.counters[f"rejected.{reason}"] > 30 and rig.node.counters["accepted"] == 0
    st = rig.last_state()
    assert st.limit == reason and st.mode == "idle" and st.rejected == rig.node.rejected
    return rig


def test_low_confidence_never_moves() -> None:
    _rejecting_rig("low_confidence", lambda m: msgspec.structs.replace(m, confidence=0.3))


def test_the_state_names_refused_poses_while_they_arrive_and_staleness_once_none_do() -> None:
    rig = _rejecting_rig("low_confidence", lambda m: msgspec.structs.replace(m, confidence=0.3))
    rig.sending = False
    rig.run(0.5)  # no pose at all for longer than stale_ms
    assert rig.last_state().limit == "stale_pose" and rig.last_state().mode == "idle"


def test_nan_pose_never_moves() -> None:
    _rejecting_rig("invalid_pose", lambda m: msgspec.structs.replace(m, center_mm=(math.nan, 0.0, 200.0)))


def test_non_unit_normal_never_moves() -> None:
    _rejecting_rig("invalid_pose", lambda m: msgspec.structs.replace(m, normal=(0.0, 0.0, -2.0)))


def test_not_tracked_never_moves() -> None:
    _rejecting_rig("not_tracked", lambda m: EyePose(header=m.header, tracked=False))


def test_gaze_out_of_range_never_moves() -> None:
    th = math.radians(70.0)
    _rejecting_rig("out_of_range", lambda m: msgspec.structs.replace(m, normal=(math.sin(th), 0.0, -math.cos(th))))


@pytest.mark.parametrize("z_mm", [80.0, 600.0])
def test_eye_distance_bounds_never_move(z_mm: float) -> None:
    _rejecting_rig("distance", lambda m: msgspec.structs.replace(m, center_mm=(0.0, 0.0, z_mm)))


def test_target_outside_workspace_never_moves() -> None:
    # The box floor just below the current camera: reaching the eye would need to go lower.
    rig = Rig()
    floor = rig.camera()[2, 3] - 5.0
    _rejecting_rig("workspace", lambda m: m, workspace_min_mm=(-700.0, -700.0, floor))


def test_jump_is_rejected_and_the_arm_holds() -> None:
    rig = Rig(max_eyeball_drift_mm=1000.0)  # the jump rule alone (a 40 mm move also trips the drift bound)
    rig.enable()
    rig.run(6.0)
    held = rig.tcp
    rig.eye = EyeInBase(rig.eye.center + np.array([40.0, 0.0, 0.0]), rig.eye.normal)  # 40 mm > 25 mm
    rig.run(1.5)
    assert rig.moved_since(held) < 0.05  # did not follow the jump
    # held back as inconsistent with the recent poses first (its eyeball centre moved 40 mm), then as a jump
    assert rig.node.counters["rejected.inconsistent_pose"] >= 5 and rig.node.counters["rejected.jump"] > 25
    st = rig.last_state()
    assert st.limit == "jump" and st.mode == "holding"
    rig.enable()  # the operator acknowledges: the new position is accepted
    rig.run(3.0)
    assert rig.error()[2] < 0.5 and rig.moved_since(held) > 35.0


def test_small_step_within_jump_limit_is_followed() -> None:
    rig = Rig()
    rig.enable()
    rig.run(6.0)
    rig.eye = EyeInBase(rig.eye.center + np.array([15.0, 0.0, 0.0]), rig.eye.normal)
    rig.run(2.0)
    assert rig.node.counters["rejected.jump"] == 0 and rig.error()[2] < 0.3


def test_bad_messages_are_counted_and_ignored() -> None:
    rig = Rig()
    start = rig.tcp
    rig.enable()
    rig.sending = False
    hdr = Header(1, rig.now_ns)
    assert rig.send("eye", ArmEnable(header=hdr, enable=True)) == []
    assert rig.send("arm/enable", EyePose(header=hdr, tracked=False)) == []
    assert rig.send("camera_info", EyePose(header=hdr, tracked=False)) == []
    rig.run(1.0)
    _assert_never_moved(rig, start)
    c = rig.node.counters
    assert c["rejected.bad_message"] == 2 and c["rejected.unknown_topic"] == 1
    assert rig.last_state().limit == "stale_pose"


@pytest.mark.parametrize(("fault", "limit", "mode"), [
    ("protective", "protective_stop", "stopped"),
    ("emergency", "estop", "estop"),
    ("disconnect", "disconnected", "disconnected"),
])
def test_robot_faults_stop_and_require_a_new_enable(fault: str, limit: str, mode: str) -> None:
    rig = _moving_rig()
    {"protective": rig.sim.trigger_protective_stop, "emergency": rig.sim.trigger_emergency_stop,
     "disconnect": rig.sim.drop_connection}[fault]()
    n = len(rig.commands)
    rig.run(0.5)
    assert not any(isinstance(c, (ServoCommand, MoveCommand)) for c in rig.commands[n:])
    assert isinstance(rig.commands[n], StopCommand)
    st = rig.last_state()
    assert st.limit == limit and st.mode == mode and not st.enabled
    rig.sim.clear_stops()
    rig.sim.connect(1.0)
    held = rig.tcp
    rig.run(0.5)
    assert rig.last_state().limit == "not_enabled" and rig.moved_since(held) < 1e-6
    rig.enable()
    rig.run(1.0)
    assert rig.last_state().mode == "tracking"


def test_state_reports_disconnected_backend_without_crashing() -> None:
    node = ArmNode(ArmConfig())
    out = node.tick(0, BackendState(tcp=np.full((4, 4), np.nan), connected=False, ready=False))
    (topic, st), = out.messages
    assert topic == "arm/state" and isinstance(st, ArmState)
    assert st.mode == "disconnected" and st.limit == "disconnected" and out.commands == []
    st.validate()


def test_target_uses_the_tcp_pose_at_capture_time() -> None:
    # The arm moves +1 mm in x per tick; an eye pose captured 10 ticks ago must be placed using
    # the TCP pose of that moment, not the latest one.
    cfg = ArmConfig(**HAND_EYE)  # type: ignore[arg-type]
    node = ArmNode(cfg)
    base = SimUR5e().state().tcp
    poses = []
    for k in range(20):
        T = base.copy()
        T[0, 3] += k
        poses.append(T)
        node.tick(k * DT_NS, BackendState(tcp=T))
    eye = EyeInBase(base[:3, 3] + np.array([0.0, 0.0, -250.0]), np.array([0.0, 0.0, 1.0]))
    cam_then = poses[9] @ cfg.hand_eye()
    inv = invert(cam_then)
    c, n = inv[:3, :3] @ eye.center + inv[:3, 3], inv[:3, :3] @ eye.normal
    msg = EyePose(header=Header(1, 9 * DT_NS), tracked=True, center_mm=tuple(c),  # type: ignore[arg-type]
                  normal=tuple(n), confidence=1.0)  # type: ignore[arg-type]
    (_, target), = node.handle("eye", msg, 19 * DT_NS)
    assert isinstance(target, ArmTarget)
    cam_target = pose_from_msg(target.tcp) @ cfg.hand_eye()
    err = gaze_error(eye, cam_target)
    assert err.off_axis_mm < 1e-6 and err.distance_mm == pytest.approx(210.0, abs=1e-6)

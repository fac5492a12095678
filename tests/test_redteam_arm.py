"""Red team, the arm must not move when (issue 12, requirements 1-5): an e-stop was given and an enable is resent
or replayed; a pose is old, from the future or replayed; the wall clock steps; the robot does not follow; small
steps add up. Each test drives the real node (or the real control loop) on the simulated UR5e."""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
import tomllib
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import msgspec
import numpy as np
import pytest

from schemas import ArmEnable, ArmState, EyePose, Header, encode
from services.arm.backend import BackendState, MoveCommand, ServoCommand, StopCommand
from services.arm.config import ArmConfig
from services.arm.core import EyeInBase, FloatArray
from services.arm.sim import SimUR5e
from services.common.bus import Inbox, Received
from services.common.transforms import pose_delta, pose_from_msg
from tests.test_arm_safety import Rig, _normal

ROOT = Path(__file__).resolve().parents[1]
WALL0 = 1_765_000_000_000_000_000  # a realistic wall clock for the rigs (2025)


def command(enable: bool = True, estop: bool = False, cid: str = "", issued_ns: int = 0,
            stamp_ns: int = 0) -> ArmEnable:
    """An operator command; the id and issue time only where the schema has them (so the same test runs, and
    fails, on a build without them)."""
    kw: dict[str, Any] = {"command_id": cid, "issued_ns": issued_ns}
    kw = {k: v for k, v in kw.items() if k in ArmEnable.__struct_fields__}
    return ArmEnable(header=Header(0, stamp_ns or issued_ns), enable=enable, estop=estop, operator="red", **kw)


class RedRig(Rig):
    """The safety suite's rig on a realistic clock, with operator commands that carry ids."""

    def __init__(self, **cfg: object) -> None:
        super().__init__(**cfg)
        self.now_ns = WALL0
        self.n = 0

    def enable(self, enable: bool = True, estop: bool = False) -> None:
        self.n += 1
        self.send("arm/enable", command(enable, estop, f"red-{self.n}", self.now_ns))

    def moving(self) -> RedRig:
        self.eye = EyeInBase(self.eye.center + np.array([60.0, 0.0, 0.0]), self.eye.normal)
        self.enable()
        self.run(0.8)
        assert self.last_state().mode == "tracking"
        return self


def motion_commands(cmds: list[object]) -> int:
    return sum(isinstance(c, ServoCommand | MoveCommand) for c in cmds)


# ---- 1. an e-stop holds against resent, replayed and id-less enables --------------------------------------------
def test_resent_or_replayed_enable_does_not_undo_an_estop() -> None:
    rig = RedRig().moving()
    first = command(True, False, "console-A-1", rig.now_ns - 200_000_000)  # the enable being resent
    rig.send("arm/enable", first)
    rig.run(0.2)
    rig.send("arm/enable", command(False, True, "console-B-1", rig.now_ns))  # e-stop from another console
    rig.run(0.3)
    held = rig.tcp
    n = len(rig.commands)
    rig.send("arm/enable", first)  # console A's resend: same id, same issue time
    rig.send("arm/enable", msgspec.structs.replace(first, command_id="console-A-9"))  # a replay, new id, old time
    rig.send("arm/enable", command(True, False, "", 0, rig.now_ns))  # an enable without an id
    rig.run(1.0)
    assert motion_commands(rig.commands[n:]) == 0 and rig.moved_since(held) < 1e-9
    st = rig.last_state()
    assert st.mode == "estop" and st.limit == "estop" and not st.enabled
    c = rig.node.counters
    assert c["duplicate_command"] >= 1 and c["rejected.enable_before_estop"] >= 1
    assert c["rejected.enable_without_id"] >= 1
    rig.run(0.1)
    rig.send("arm/enable", command(True, False, "console-A-2", rig.now_ns))  # a new, deliberate enable
    rig.run(1.0)
    assert rig.last_state().mode == "tracking" and rig.moved_since(held) > 1.0


def test_an_old_enable_is_refused_and_resends_are_idempotent() -> None:
    rig = RedRig()
    rig.send("arm/enable", command(True, False, "old", rig.now_ns - 3600 * 10**9))  # an hour old
    rig.run(0.5)
    assert not rig.last_state().enabled and rig.node.counters["rejected.stale_command"] == 1
    cmd = command(True, False, "c1", rig.now_ns)
    for _ in range(5):
        rig.send("arm/enable", cmd)
    rig.run(0.1)
    assert rig.node.counters["enabled"] == 1 and rig.node.counters["duplicate_command"] == 4
    assert rig.last_state().command_id == "c1"


class FakeStatus:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.arm: ArmState | None = None


def fake_operator_service(on_put: Any) -> SimpleNamespace:
    return SimpleNamespace(stop=threading.Event(),
                           publisher=SimpleNamespace(wait_matching=lambda *a: True, put=on_put))


def test_status_stops_resending_an_enable_the_moment_it_sees_an_estop() -> None:
    from irisnav.status import build_parser, command_arm

    args = build_parser().parse_args(["--enable", "--operator", "Dr. A", "--confirm-timeout", "3"])
    status = FakeStatus()
    sent: list[ArmEnable] = []

    def on_put(topic: str, msg: ArmEnable) -> None:
        sent.append(msg)
        if len(sent) == 2:  # after the first resend, the arm reports an e-stop given after this enable
            with status.lock:
                status.arm = ArmState(header=Header(1, time.time_ns()), mode="estop", tcp=_pose(), enabled=False,
                                      estop_ns=time.time_ns())

    said: list[str] = []
    t0 = time.monotonic()
    assert command_arm(fake_operator_service(on_put), status, args, said.append) is False  # type: ignore[arg-type]
    assert time.monotonic() - t0 < 1.5, "gave up at once, not after the timeout"
    assert len(sent) == 2 and "e-stop" in said[0]
    assert len({m.command_id for m in sent}) == 1 and len({m.issued_ns for m in sent}) == 1  # resends repeat it
    assert sent[0].command_id and sent[0].issued_ns > 0


def _pose() -> Any:
    from schemas import Pose, Quaternion, Vector3

    return Pose(Vector3(0.0, 0.0, 300.0), Quaternion(0.0, 0.0, 0.0, 1.0))


# ---- 2. poses that are old, from the future, or replayed ----------------------------------------------------------
@pytest.mark.parametrize(("name", "stamp"), [
    ("1970", lambda now: 1_000),
    ("an hour ago", lambda now: now - 3600 * 10**9),
    ("a second ago", lambda now: now - 10**9),
    ("a year ahead", lambda now: now + 365 * 86400 * 10**9),
    ("a second ahead", lambda now: now + 10**9),
])
def test_poses_with_old_or_future_stamps_never_move_the_arm(name: str, stamp: Any) -> None:
    rig = RedRig()
    rig.eye_override = lambda m: msgspec.structs.replace(m, header=Header(m.header.seq, stamp(rig.now_ns)))
    start = rig.tcp
    rig.enable()
    rig.run(1.5)
    assert rig.moved_since(start) < 1e-9 and motion_commands(rig.commands) == 0, name
    assert rig.node.counters["accepted"] == 0
    assert rig.last_state().limit in ("stale_stamp", "future_stamp")


def test_a_replayed_pose_is_refused() -> None:
    rig = RedRig()
    rig.enable()
    rig.run(0.5)
    msg = rig.eye_msg()
    rig.send("eye", msg)
    accepted = rig.node.counters["accepted"]
    rig.send("eye", msg)  # the same pose again (a replay within the freshness window)
    older = msgspec.structs.replace(msg, header=Header(msg.header.seq - 5, msg.header.stamp_ns - 10**8))
    rig.send("eye", older)
    assert rig.node.counters["accepted"] == accepted and rig.node.counters["rejected.replayed"] == 2


def test_replay_does_not_drive_a_live_system_by_default(tmp_path: Path) -> None:
    """``irisnav replay`` of a log with eye poses, arm state and an enable: by default nothing reaches the
    recorded cell and no arm key is published at all."""
    import subprocess
    import sys

    import zenoh

    from irisnav.tools.procs import endpoint, free_port
    from services.common.topics import Keys
    from services.recorder.mcaplog import McapLog
    from tests.busutil import session

    keys = Keys()
    log = McapLog(tmp_path / "or.mcap")
    t0 = time.time_ns()
    for i in range(5):
        eye = EyePose(header=Header(i, t0 + i), tracked=True, center_mm=(0.0, 0.0, 210.0), normal=(0.0, 0.0, -1.0),
                      confidence=0.9)
        for key, msg in ((keys.topic("eye"), eye), (keys.topic("arm/enable"), command(True, False, f"x{i}", t0)),
                         (keys.topic("arm/state"), ArmState(header=Header(i, t0), mode="idle", tcp=_pose()))):
            payload, enc = encode(msg)
            log.write(key, enc, payload, t0 + i * 1_000_000, t0, i)
    log.close()
    got: list[str] = []
    port = free_port()
    with session(listen=[endpoint(port)]) as s:
        s.declare_subscriber("irisnav/**", lambda sample: got.append(str(sample.key_expr)))
        r = subprocess.run([sys.executable, "-m", "irisnav", "replay", str(tmp_path / "or.mcap"),
                            "--as-fast-as-possible", "--wait-match", "2", "--connect", endpoint(port)],
                           capture_output=True, text=True, timeout=60, cwd=ROOT)
        time.sleep(0.3)
    assert r.returncode == 0, r.stderr
    data = [k for k in got if "/alive/" not in k and "/health/" not in k]
    assert data and all(k.startswith("irisnav/replay/") for k in data), sorted(set(data))
    assert not [k for k in data if "/arm/" in k], sorted(set(data))
    assert isinstance(zenoh, object)


# ---- 3. the wall clock steps: every timeout is on the monotonic clock --------------------------------------------
def test_a_wall_clock_step_back_does_not_keep_the_arm_servoing(monkeypatch: pytest.MonkeyPatch) -> None:
    """The real control loop (services.arm.__main__) on the sim: poses stop and, at the same moment, the robot
    PC's wall clock steps back 10 s. The arm must stop within the 150 ms stale-pose timeout all the same."""
    from services.arm.__main__ import control_loop
    from services.arm.node import ArmNode

    cfg = ArmConfig()
    node = ArmNode(cfg)
    sim = SimUR5e(clock=time.monotonic)
    sim.connect(1.0)
    puts: list[tuple[str, Any]] = []
    svc = SimpleNamespace(stop=threading.Event(), inbox=Inbox(), counters=collections.Counter(),
                          log=logging.getLogger("test.redteam"),
                          publisher=SimpleNamespace(put=lambda t, m: puts.append((t, m))),
                          maybe_report_health=lambda *a, **k: None)
    svc.inbox.add("eye", "latest")
    svc.inbox.add("arm/enable", "queue")
    loop = threading.Thread(target=control_loop, args=(svc, node, sim, cfg.control_rate_hz), daemon=True)

    def push(topic: str, msg: Any) -> None:
        payload, enc = encode(msg)
        svc.inbox.push(Received(topic, payload, enc, time.time_ns(), *(
            [time.monotonic_ns()] if "arrival_mono_ns" in Received.__dataclass_fields__ else [])))

    loop.start()
    try:
        time.sleep(0.1)
        push("arm/enable", command(True, False, "wall-1", time.time_ns()))
        for seq in range(15):  # an eye straight ahead at 210 mm: the arm tracks (servoes) in place
            push("eye", EyePose(header=Header(seq, time.time_ns()), tracked=True, center_mm=(0.0, 0.0, 210.0),
                                normal=(0.0, 0.0, -1.0), confidence=0.95))
            time.sleep(1 / 30)
        servo_before = sim.servo_calls
        assert servo_before > 20, "the arm was servoing"
        real = time.time_ns
        monkeypatch.setattr(time, "time_ns", lambda: real() - 10 * 10**9)  # the step, as the poses stop
        time.sleep(0.25)  # 150 ms timeout + a few ticks
        after = sim.servo_calls
        time.sleep(0.5)
        assert sim.servo_calls == after, f"still servoing {sim.servo_calls - after} ticks after the timeout"
    finally:
        svc.stop.set()
        loop.join(5.0)
    states = [m for t, m in puts if t == "arm/state"]
    assert states[-1].limit == "stale_pose" and states[-1].mode == "holding"


# ---- 4. the robot does not follow ---------------------------------------------------------------------------------
class FreezableSim(SimUR5e):
    """A sim whose measured TCP can be frozen (a stuck encoder, a dead RTDE stream that still ticks)."""

    frozen: FloatArray | None = None

    def state(self) -> BackendState:
        st = super().state()
        if self.frozen is None:
            return st
        return BackendState(tcp=self.frozen.copy(), joints=st.joints, connected=st.connected,
                            protective_stop=st.protective_stop, emergency_stop=st.emergency_stop)


@pytest.mark.parametrize("mode", ["servo", "step"])
def test_a_robot_that_does_not_follow_is_stopped(mode: str) -> None:
    rig = RedRig(mode=mode)
    rig.sim = FreezableSim()
    rig.sim.connect(1.0)
    rig.eye = EyeInBase(rig.eye.center + np.array([80.0, 0.0, 0.0]), rig.eye.normal)  # far: a long move
    rig.enable()
    rig.run(0.6)
    rig.sim.frozen = rig.sim.state().tcp
    n = len(rig.commands)
    rig.run(2.5)
    stops = [c for c in rig.commands[n:] if isinstance(c, StopCommand)]
    assert stops and stops[0].reason == "not_following", [type(c).__name__ for c in rig.commands[n:]][:5]
    i = rig.commands.index(stops[0], n)
    assert motion_commands(rig.commands[i:]) == 0
    # it stopped within the window (servo) or once the move should have arrived (step), not after running on
    last_cmd = [c for c in rig.commands[n:i] if isinstance(c, ServoCommand | MoveCommand)]
    cfg = rig.cfg
    if mode == "servo":
        ahead = pose_delta(last_cmd[-1].tcp, rig.sim.frozen)[0] if last_cmd else 0.0
        bound = cfg.max_follow_error_mm + cfg.v_max_mm_s * cfg.follow_window_ms / 1e3 + 2.0
        assert ahead < bound, f"the command ran {ahead:.0f} mm ahead of the robot"
    st = rig.last_state()
    assert st.limit == "not_following" and st.mode == "stopped" and not st.enabled
    rig.sim.frozen = None
    rig.enable()  # only a new enable resumes
    rig.run(0.5)
    assert rig.last_state().mode == "tracking"


# ---- 5. small steps add up ----------------------------------------------------------------------------------------
def test_small_steps_cannot_walk_the_target_away() -> None:
    """Poses 24 mm apart (each under the 25 mm jump limit) at the pose rate: the target may move at most the jump
    allowance plus max_target_speed_mm_s per second, not 24 mm per pose. (The rate rule alone: with the default
    consistency check and drift bound these poses, whose eyeball centre moves 24 mm a pose, are held back before
    it.)"""
    rig = RedRig(consistency_mm=1000.0, max_eyeball_drift_mm=1000.0)
    rig.enable()
    rig.run(5.0)
    start = pose_from_msg(rig.targets[-1].tcp)
    n_targets = len(rig.targets)
    base = rig.eye.center.copy()
    k = {"i": 0}
    for _ in range(26):  # 26 poses of 4 ticks = 0.83 s
        k["i"] += 1
        rig.eye = EyeInBase(base + np.array([24.0 * k["i"], 0.0, 0.0]), rig.eye.normal)
        rig.run(4 * 0.008)
    walked = max(pose_delta(start, pose_from_msg(t.tcp))[0] for t in rig.targets[n_targets:])
    cfg = rig.cfg
    speed = getattr(cfg, "max_target_speed_mm_s", 60.0)
    assert walked <= cfg.max_jump_mm + speed * 0.85 + 1.0, f"target walked {walked:.0f} mm"
    assert rig.node.counters["rejected.target_rate"] > 0


def test_camera_orientation_is_bounded_in_the_base_frame() -> None:
    rig = RedRig(max_camera_tilt_deg=20.0)
    rig.eye = EyeInBase(rig.eye.center, _normal(28.0, 0.0))  # the camera would tilt ~28 deg from straight down
    start = rig.tcp
    rig.enable()
    rig.run(1.0)
    assert rig.moved_since(start) < 1e-9 and rig.node.counters["rejected.orientation"] > 10
    assert rig.last_state().limit == "orientation"


def test_step_mode_keeps_the_rotation_limit() -> None:
    """A step move that is mostly a turn: the robot turns at most w_max_deg_s (the sim would turn at 20 deg/s)."""
    rig = RedRig(mode="step", w_max_deg_s=6.0)
    cam = rig.camera()
    # the eye right below the camera at the stand-off, its gaze tilted 9 deg: the move is mostly a turn
    rig.eye = EyeInBase(cam[:3, 3] + cam[:3, :3] @ np.array([0.0, 0.0, 210.0]), _normal(9.0, 0.0))
    rig.enable()
    rig.run(3.0)
    steps = [pose_delta(a, b)[1] for a, b in zip(rig.tcp_log, rig.tcp_log[1:], strict=False)]
    w = math.degrees(max(steps)) * 125.0
    assert rig.sim.move_calls > 0 and 0.0 < w <= 6.0 * 1.05, f"turned at {w:.1f} deg/s"
    for c in rig.commands:
        if isinstance(c, MoveCommand):
            assert getattr(c, "w_max_rad_s", None) is not None and c.w_max_rad_s <= math.radians(6.0) + 1e-9


def test_or_settings_narrow_the_workspace_and_the_orientation() -> None:
    arm = tomllib.loads((ROOT / "deploy/or-settings.toml").read_text())["arm"]
    cfg = msgspec.convert(arm, ArmConfig)
    cfg.validate()
    default = ArmConfig()
    size = np.subtract(cfg.workspace_max_mm, cfg.workspace_min_mm)
    full = np.subtract(default.workspace_max_mm, default.workspace_min_mm)
    assert np.all(size <= 0.5 * full), f"OR workspace {size} is hardly narrower than the default {full}"
    assert cfg.max_camera_tilt_deg < default.max_camera_tilt_deg


def test_new_limits_are_validated_settings() -> None:
    from services.arm.config import ArmConfigError

    for bad in ({"max_pose_age_ms": 0.0}, {"max_clock_skew_ms": -1.0}, {"max_target_speed_mm_s": math.inf},
                {"follow_window_ms": 0.0}, {"max_follow_error_mm": -2.0}, {"camera_axis_base": (0.0, 0.0, 0.0)},
                {"max_camera_tilt_deg": 200.0}, {"command_max_age_s": 0.0}):
        with pytest.raises(ArmConfigError, match=next(iter(bad))):
            ArmConfig(**bad).validate()  # type: ignore[arg-type]

"""The closed-loop synthetic source: where it puts the eye, what the arm's camera sees, the scenario schedules."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas import ArmState, Header, Pose, Quaternion, Vector3
from services.arm.sim import HOME_Q, forward_kinematics
from services.capture.closedloop import ArmFollowingSource, rig_pose
from services.capture.sources import ArmFollower, open_source
from services.common.errors import BadInput
from services.common.transforms import invert, pose_to_msg, rot_x, rot_y, rot_z
from services.sim.scenes import (
    ARM_SCENARIOS,
    SCENES,
    EyeSteps,
    EyeSweep,
    get_arm_scenario,
)

HOME_CAM = forward_kinematics(np.array(HOME_Q))  # the sim's camera (hand-eye = identity): looking straight down


def state(T_base_cam: np.ndarray, stamp_ns: int = 123_456_789, connected: bool = True) -> ArmState:
    return ArmState(header=Header(seq=1, stamp_ns=stamp_ns, frame_id="base"), mode="idle",
                    tcp=pose_to_msg(T_base_cam), camera=pose_to_msg(T_base_cam), connected=connected)


def facing_pose(source: ArmFollowingSource, i: int, standoff_mm: float, roll_deg: float = 0.0) -> np.ndarray:
    """The base-frame camera pose on frame i's gaze axis, ``standoff_mm`` from the iris, looking back along it."""
    assert source.T_base_rig is not None
    eye = source.scenario.scene.spec(i).eye
    n = eye.gaze
    iris = eye.eyeball_center_mm + eye.limbus_depth_mm * n
    z = -n
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    T_rig_cam = np.eye(4)
    T_rig_cam[:3, :3] = np.column_stack([x, np.cross(z, x), z]) @ rot_z(roll_deg)
    T_rig_cam[:3, 3] = iris + standoff_mm * n
    return source.T_base_rig @ T_rig_cam


def test_first_arm_state_puts_the_eye_in_front_of_the_camera_seen_obliquely() -> None:
    src = ArmFollowingSource("arm640short")
    assert isinstance(src, ArmFollower) and not src.following
    src.follow(state(HOME_CAM))
    assert src.following and src.T_base_rig is not None
    # the eye turns about the base x axis
    assert np.allclose(src.T_base_rig[:3, 0], [1.0, 0.0, 0.0], atol=1e-12)
    img, truth = src.read(), src.last_truth
    assert img is not None and img.shape == (480, 640, 3) and truth is not None
    # the start: 8 deg around the eye from the reference camera, then (5, -4, -15) mm off in its own frame
    start = src.scenario.T_world_camera_start()
    iris = np.array([0.0, 0.0, 210.0])  # the rig's iris centre at 0 deg
    assert np.linalg.norm(truth.center_mm) == pytest.approx(np.linalg.norm(iris - start[:3, 3]), abs=1e-6)
    assert 220.0 < np.linalg.norm(truth.center_mm) < 230.0
    assert math.degrees(math.acos(-truth.normal[2])) == pytest.approx(8.0, abs=1e-6)  # seen 8 deg obliquely
    assert truth.iris_visible_fraction > 0.99 and truth.sclera_box is not None  # wholly in view
    assert all(0 < v < lim for v, lim in zip(truth.sclera_box, (640, 480, 640, 480), strict=True))
    assert 70.0 < 2 * truth.iris.a < 90.0  # ~80 px across at 225 mm with the 1500 px lens
    assert src.last_stamp_ns == 123_456_789  # stamped with the time of the pose it was rendered from


@pytest.mark.parametrize("name, eye_deg", [("arm640short", 0.0), ("arm1080", -30.0)])
def test_a_camera_on_the_gaze_axis_sees_the_iris_head_on_at_the_image_centre(name: str, eye_deg: float) -> None:
    src = ArmFollowingSource(name)
    src.follow(state(HOME_CAM))
    assert src.scenario.eye_deg(0) == pytest.approx(eye_deg, abs=1e-9)
    src.follow(state(facing_pose(src, 0, 210.0, roll_deg=37.0), stamp_ns=5))
    src.read()
    t = src.last_truth
    assert t is not None
    assert np.allclose(t.center_mm, [0.0, 0.0, 210.0], atol=1e-9)
    assert np.allclose(t.normal, [0.0, 0.0, -1.0], atol=1e-12)
    cam = src.scenario.scene.camera
    assert np.allclose(t.iris_center_px, (cam.cx, cam.cy), atol=1e-9)
    assert t.iris.a == pytest.approx(t.iris.b, rel=1e-9)


def test_the_view_follows_every_new_arm_pose() -> None:
    src = ArmFollowingSource("arm640short")
    src.follow(state(HOME_CAM))
    src.read()
    first = src.last_truth
    moved = HOME_CAM.copy()
    moved[:3, 3] += (0.0, 0.0, -20.0)  # 20 mm closer to the eye, below the camera
    src.follow(state(moved, stamp_ns=999))
    src.read()
    second = src.last_truth
    assert first is not None and second is not None and src.last_stamp_ns == 999
    los = np.array(first.center_mm) / np.linalg.norm(first.center_mm)  # the camera moved 20 mm along its axis
    assert np.allclose(np.array(second.center_mm), np.array(first.center_mm) - [0.0, 0.0, 20.0], atol=1e-6)
    assert los[2] > 0.99


def test_rig_pose_gives_the_start_pose_and_keeps_the_turning_axis_for_any_camera() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        R = rot_z(rng.uniform(-180, 180)) @ rot_y(rng.uniform(-60, 60)) @ rot_x(rng.uniform(-180, 180))
        T_cam0 = np.eye(4)
        T_cam0[:3, :3], T_cam0[:3, 3] = R, rng.uniform(-500, 500, 3)
        start = np.eye(4)
        start[:3, :3], start[:3, 3] = rot_x(rng.uniform(-10, 10)), rng.uniform(-20, 20, 3)
        T = rig_pose(T_cam0, start)
        cam_in_rig = invert(T) @ T_cam0
        assert np.allclose(cam_in_rig[:3, 3], start[:3, 3], atol=1e-9)
        assert np.allclose(cam_in_rig[:3, 2], start[:3, 2], atol=1e-9)  # same optical axis (the roll is free)
        x_ref = np.array([1.0, 0.0, 0.0]) - R[0, 2] * R[:3, 2]  # base x off the optical axis
        assert float(T[:3, 0] @ x_ref / np.linalg.norm(x_ref)) == pytest.approx(1.0, abs=1e-9)
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


def test_unusable_arm_states_are_counted_and_reading_needs_a_pose() -> None:
    src = ArmFollowingSource("arm640short")
    with pytest.raises(RuntimeError, match="follow"):
        src.read()
    src.follow(state(HOME_CAM, connected=False))
    bad = ArmState(header=Header(seq=2, stamp_ns=1), mode="idle", tcp=pose_to_msg(HOME_CAM), connected=True,
                   camera=Pose(Vector3(0.0, 0.0, 0.0), Quaternion(0.0, 0.0, 0.0, 3.0)))
    src.follow(bad)
    assert not src.following
    assert src.counters["rejected.no_camera_pose"] == 1 and src.counters["rejected.bad_camera_pose"] == 1


def test_a_camera_that_cannot_see_the_eye_gives_a_blank_frame_without_truth() -> None:
    src = ArmFollowingSource("arm640short")
    src.follow(state(HOME_CAM))
    away = HOME_CAM.copy()
    away[:3, :3] = HOME_CAM[:3, :3] @ rot_x(180.0)  # looking up, away from the eye
    src.follow(state(away))
    img = src.read()
    assert img is not None and img.shape == (480, 640, 3) and int(img.min()) == int(img.max()) == 128
    assert src.last_truth is None and src.counters["eye_out_of_view"] == 1


def test_the_source_plays_the_scenario_once_then_ends_and_rewinds() -> None:
    src = ArmFollowingSource("arm640short")
    src.follow(state(HOME_CAM))
    src._i = src.scenario.scene.frames - 1  # jump to the last frame (rendering all takes a while)
    assert src.read() is not None and src.last_truth is not None and src.last_truth.frame == src._i - 1
    assert src.read() is None
    assert src.rewind() and src.read() is not None and src.last_truth is not None and src.last_truth.frame == 0


def test_open_source_knows_the_closed_loop_scenarios() -> None:
    assert isinstance(open_source("synthetic-arm:arm640short"), ArmFollowingSource)
    with pytest.raises(BadInput, match="arm640steps"):
        open_source("synthetic-arm:nope")
    assert not isinstance(open_source("synthetic:paper360"), ArmFollower)


def test_the_step_protocol_holds_the_papers_angles_with_bounded_ramps() -> None:
    sc = get_arm_scenario("arm640steps")
    steps = sc.motion
    assert isinstance(steps, EyeSteps)
    assert [s.eye_deg for s in steps.steps()] == [-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0]
    scene = sc.scene
    assert scene.fps == 20.0 and scene.frames == round(steps.duration_s * 20.0) + 1
    assert steps.duration_s < 60.0  # the bench's run time
    for s in steps.steps():
        for i in range(math.ceil(s.ramp_end_s * scene.fps), math.floor(s.end_s * scene.fps)):
            assert sc.eye_deg(i) == pytest.approx(s.eye_deg, abs=1e-9)  # held
        assert s.end_s - s.ramp_end_s == steps.hold_s
    # the eye never moves faster than the arm's target can follow without a jump (25 mm, 10 deg per accepted pose)
    angles = np.array([sc.eye_deg(i) for i in range(scene.frames)])
    per_frame = np.abs(np.diff(angles))
    assert per_frame.max() <= 1.5 * steps.ramp_deg_s / scene.fps + 1e-9 < 2.0
    assert angles[0] == 0.0 and angles[-1] == pytest.approx(30.0, abs=1e-9)


def test_the_short_and_continuous_scenarios() -> None:
    short = get_arm_scenario("arm640short")
    assert isinstance(short.motion, EyeSteps) and short.motion.duration_s < 15.0
    sweep = get_arm_scenario("arm640sweep")
    assert isinstance(sweep.motion, EyeSweep)
    n = sweep.scene.frames
    angles = np.array([sweep.eye_deg(i) for i in range(n)])
    assert angles.max() == pytest.approx(30.0, abs=0.01) and angles.min() == pytest.approx(-30.0, abs=0.01)
    assert abs(angles[-1]) < 1e-9 and angles[0] == 0.0  # ends where it starts: loops without a jump
    assert np.abs(np.diff(angles)).max() * sweep.scene.fps < 10.0  # deg/s: within the arm's 20 deg/s
    assert EyeSteps((5.0,), hold_s=1.0).angle_at(1e9) == 5.0
    assert set(ARM_SCENARIOS) <= set(SCENES) | {"arm1080"}

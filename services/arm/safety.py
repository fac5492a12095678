"""The arm's safety rules as pure checks. Each returns the name of the rule that fails, or "".

Rule names are what ``ArmState.limit`` reports and what the node counts as ``rejected.<name>``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from schemas.eye import EyePose
from services.arm.config import ArmConfig
from services.arm.core import EyeInBase, FloatArray, axis_tilt, in_box
from services.common.anatomy import LIMBUS_DEPTH_MM
from services.common.transforms import is_finite_pose, pose_delta

NOT_ENABLED = "not_enabled"
ESTOP = "estop"
STALE_POSE = "stale_pose"
NOT_TRACKED = "not_tracked"
LOW_CONFIDENCE = "low_confidence"
INVALID = "invalid_pose"
OUT_OF_RANGE = "out_of_range"
DISTANCE = "distance"
WORKSPACE = "workspace"
JUMP = "jump"
NO_ARM_STATE = "no_arm_state"
STALE_STAMP = "stale_stamp"
FUTURE_STAMP = "future_stamp"
REPLAYED = "replayed"
TARGET_RATE = "target_rate"
ORIENTATION = "orientation"
NOT_FOLLOWING = "not_following"
INCONSISTENT = "inconsistent_pose"
EYEBALL_DRIFT = "eyeball_drift"
UNSURE_ACQUIRE = "unsure_acquire"
# operator commands refused
DUPLICATE_COMMAND = "duplicate_command"
STALE_COMMAND = "stale_command"
ENABLE_BEFORE_ESTOP = "enable_before_estop"
ENABLE_WITHOUT_ID = "enable_without_id"


def check_eye(eye: EyePose, cfg: ArmConfig) -> str:
    """An eye pose the controller may act on: tracked, valid, confident, in range."""
    if not eye.tracked:
        return NOT_TRACKED
    try:
        eye.validate()
    except ValueError:
        return INVALID
    if eye.center_mm is None or eye.normal is None:
        return INVALID
    if eye.confidence < cfg.min_confidence:
        return LOW_CONFIDENCE
    # The normal must face the camera (n_z < 0) within the allowed gaze angle.
    if -eye.normal[2] < math.cos(math.radians(cfg.max_gaze_angle_deg)):
        return OUT_OF_RANGE
    dist = math.sqrt(sum(c * c for c in eye.center_mm))
    if not cfg.min_eye_distance_mm <= dist <= cfg.max_eye_distance_mm:
        return DISTANCE
    return ""


def check_stamp(stamp_ns: int, wall_ns: int, cfg: ArmConfig) -> str:
    """A pose's capture stamp against the robot PC's wall clock: not older than ``max_pose_age_ms`` and not
    in the future, each give or take ``max_clock_skew_ms``."""
    age_ms = (wall_ns - stamp_ns) / 1e6
    if age_ms > cfg.max_pose_age_ms + cfg.max_clock_skew_ms:
        return STALE_STAMP
    if age_ms < -cfg.max_clock_skew_ms:
        return FUTURE_STAMP
    return ""


def check_pose_in_space(tcp: FloatArray, cfg: ArmConfig, T_tcp_cam: FloatArray) -> str:
    """A TCP pose (target or command): TCP and camera inside the workspace box, the camera's optical axis
    within ``max_camera_tilt_deg`` of ``camera_axis_base``."""
    cam = tcp @ T_tcp_cam
    for p in (tcp[:3, 3], cam[:3, 3]):
        if not in_box(p, cfg.workspace_min_mm, cfg.workspace_max_mm):
            return WORKSPACE
    if math.degrees(axis_tilt(cam, cfg.camera_axis_base)) > cfg.max_camera_tilt_deg:
        return ORIENTATION
    return ""


def check_target(target: FloatArray, eye: EyeInBase, previous: FloatArray | None, cfg: ArmConfig,
                 T_tcp_cam: FloatArray, recent: Sequence[tuple[int, FloatArray]] = (), now_ns: int = 0) -> str:
    """A target TCP pose the arm may go to: finite, camera and TCP inside the workspace box, the camera's
    orientation in bounds, not a jump from the previously accepted target, and not moving faster than the
    target rate limits from any target accepted recently (``recent``: (monotonic ns, target))."""
    if not is_finite_pose(target) or not bool(np.all(np.isfinite(eye.center))):
        return INVALID
    reason = check_pose_in_space(target, cfg, T_tcp_cam)
    if reason:
        return reason
    if previous is not None:
        dist, ang = pose_delta(previous, target)
        if dist > cfg.max_jump_mm or math.degrees(ang) > cfg.max_jump_deg:
            return JUMP
    for t_ns, old in recent:
        age_s = max(0.0, (now_ns - t_ns) / 1e9)
        dist, ang = pose_delta(old, target)
        if dist > cfg.max_jump_mm + cfg.max_target_speed_mm_s * age_s or \
                math.degrees(ang) > cfg.max_jump_deg + cfg.max_target_rate_deg_s * age_s:
            return TARGET_RATE
    return ""


def is_stale(last_accepted_ns: int | None, now_ns: int, cfg: ArmConfig) -> bool:
    return last_accepted_ns is None or (now_ns - last_accepted_ns) > cfg.stale_ms * 1e6


def implied_eyeball(T_base_cam: FloatArray, eye: EyePose) -> FloatArray:
    """The eyeball centre a pose implies, in the base frame: the iris centre minus the eyeball depth along the
    normal (the depth from the pose's own eyeball centre when it gives a plausible one, else the eye model's)."""
    assert eye.center_mm is not None and eye.normal is not None
    c, n = np.array(eye.center_mm, dtype=np.float64), np.array(eye.normal, dtype=np.float64)
    depth = LIMBUS_DEPTH_MM
    if eye.eyeball_center_mm is not None:
        d = float(np.linalg.norm(c - np.array(eye.eyeball_center_mm, dtype=np.float64)))
        depth = d if 1.0 <= d <= 30.0 else depth
    return np.asarray(T_base_cam[:3, :3] @ (c - depth * n) + T_base_cam[:3, 3], dtype=np.float64)


def check_consistency(ball: FloatArray, recent: Sequence[FloatArray], cfg: ArmConfig) -> str:
    """A pose must agree with the recently accepted ones: its implied eyeball centre within ``consistency_mm`` of
    theirs (the median). Nothing recent to compare with passes."""
    if not recent:
        return ""
    reference = np.median(np.asarray(recent, dtype=np.float64), axis=0)
    return INCONSISTENT if float(np.linalg.norm(ball - reference)) > cfg.consistency_mm else ""

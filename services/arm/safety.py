"""The arm's safety rules as pure checks. Each returns the name of the rule that fails, or "".

Rule names are what ``ArmState.limit`` reports and what the node counts as ``rejected.<name>``.
"""

from __future__ import annotations

import math

import numpy as np

from schemas.eye import EyePose
from services.arm.config import ArmConfig
from services.arm.core import EyeInBase, FloatArray, in_box, is_finite_pose, pose_delta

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


def check_target(target: FloatArray, eye: EyeInBase, previous: FloatArray | None, cfg: ArmConfig,
                 T_tcp_cam: FloatArray) -> str:
    """A target TCP pose the arm may go to: finite, camera and TCP inside the workspace box,
    and not a jump from the previously accepted target."""
    if not is_finite_pose(target) or not bool(np.all(np.isfinite(eye.center))):
        return INVALID
    cam = target @ T_tcp_cam
    for p in (target[:3, 3], cam[:3, 3]):
        if not in_box(p, cfg.workspace_min_mm, cfg.workspace_max_mm):
            return WORKSPACE
    if previous is not None:
        dist, ang = pose_delta(previous, target)
        if dist > cfg.max_jump_mm or math.degrees(ang) > cfg.max_jump_deg:
            return JUMP
    return ""


def is_stale(last_accepted_ns: int | None, now_ns: int, cfg: ArmConfig) -> bool:
    return last_accepted_ns is None or (now_ns - last_accepted_ns) > cfg.stale_ms * 1e6

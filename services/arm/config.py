"""Arm settings: every safety limit, the hand-eye transform, the backend. Units in the names."""

from __future__ import annotations

import math
from typing import Literal

import msgspec
import numpy as np

from services.common.anatomy import STANDOFF_MM
from services.common.settings import check_number, check_numbers
from services.common.transforms import FloatArray, transform_from_xyz_rpy

Vec3 = tuple[float, float, float]


class ArmConfigError(ValueError):
    """A setting is invalid; the message starts with the setting's name."""


class ArmConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    # controller
    standoff_mm: float = STANDOFF_MM
    mode: Literal["servo", "step"] = "servo"
    control_rate_hz: float = 125.0
    smoothing_tau_s: float = 0.08
    # servo mode: the smoothed goal's own velocity is fed forward (core.limit_step), so an eye turning steadily is
    # followed without the stop-at-the-goal profile's lag; the speed and acceleration limits bound the sum
    feedforward: bool = True
    # ... and the goal the arm steers to leads the smoothed one by its velocity over the smoothing's lag
    # (smoothing_tau_s) and the last pose's latency (capture -> arrival by the robot PC's clock, at most
    # max_pose_age_ms): where the eye is now, not where it was; at most lead_max_mm / lead_max_deg ahead (0 turns
    # the lead off); the goal's velocity less a dead band (its noise while the eye holds still must not shake the
    # camera)
    lead_max_mm: float = 10.0
    lead_max_deg: float = 3.0
    lead_deadband_mm_s: float = 4.0
    lead_deadband_deg_s: float = 1.0
    state_rate_hz: float = 25.0
    base_frame: str = "base"
    # speed / acceleration limits of the TCP
    v_max_mm_s: float = 50.0
    w_max_deg_s: float = 20.0
    a_max_mm_s2: float = 100.0
    alpha_max_deg_s2: float = 40.0
    # pose freshness and quality: ``stale_ms`` without an accepted pose (monotonic clock, at arrival) stops the arm;
    # a pose's stamp (capture time, the camera PC's clock) must also be at most ``max_pose_age_ms`` old by the
    # robot PC's clock, give or take ``max_clock_skew_ms`` (the clocks are synchronised: chrony, deploy/README.md)
    stale_ms: float = 150.0
    max_pose_age_ms: float = 250.0
    max_clock_skew_ms: float = 50.0
    # an operator command (enable) must have been issued within ``command_max_age_s`` by the robot PC's clock
    command_max_age_s: float = 10.0
    min_confidence: float = 0.5
    # the first target after an enable is the reference every later one is held to (the jump limits): it needs a
    # surer pose than the rest (a barely confident wrong pick would make every right pose after it a jump)
    acquire_min_confidence: float = 0.8
    max_gaze_angle_deg: float = 60.0
    min_eye_distance_mm: float = 120.0
    max_eye_distance_mm: float = 450.0
    # the one gaze estimator is the pose stage (it tracks the eyeball centre and resolves the ambiguity); the arm
    # only checks that a pose agrees with the recent ones: the eye turns about an eyeball centre that stays put in
    # the base frame, so a pose whose implied eyeball centre (iris centre minus the eyeball depth along the
    # normal) lies more than consistency_mm from the median of those accepted in the last consistency_window_s
    # is held back (``inconsistent_pose``: a wrong pick of the two-fold ambiguity, a mis-fit; the arm holds, and
    # stops once no pose was accepted for stale_ms); only when the agreeing poses have aged out of the window is a
    # lasting change (the head moved) taken up, still subject to every other rule (the jump limits among them)
    consistency_mm: float = 5.0
    consistency_window_s: float = 0.5
    # ... and however slowly, the implied eyeball centre may move at most max_eyeball_drift_mm from where it was
    # when the arm took the eye after an enable (a head on a head rest barely moves): a pose stream that walks the
    # eye away step by step (a view frozen with fresh stamps keeps the pose fixed in the moving camera's frame) is
    # refused (``eyeball_drift``): the arm holds while they are that far, and a new enable takes the eye where it is
    max_eyeball_drift_mm: float = 20.0
    # geometry limits
    workspace_min_mm: Vec3 = (-700.0, -700.0, -100.0)
    workspace_max_mm: Vec3 = (700.0, 700.0, 900.0)
    max_jump_mm: float = 25.0
    max_jump_deg: float = 10.0
    # a jump the eye made (a saccade: it turned about the same eyeball centre) is taken up without a new enable once
    # the refused targets have agreed with each other (within reacquire_spread_mm / _deg of the first of them) for
    # reacquire_after_s, every one of them at least acquire_min_confidence sure and its implied eyeball centre
    # within reacquire_eyeball_mm of the last accepted pose's (a moved head, a mirror pick of the ambiguity -- its
    # centre 1.8 mm or more off for any jump over 10 deg -- or a mis-fit never are); the arm then moves there
    # within every speed, acceleration and workspace limit, as after an enable. 0 = off: a jump holds the arm until
    # a new enable
    reacquire_after_s: float = 0.5
    reacquire_spread_mm: float = 3.0
    reacquire_spread_deg: float = 2.0
    reacquire_eyeball_mm: float = 1.0
    # target motion per unit time: a new target may be at most max_jump + rate * age from every target accepted
    # in the last target_rate_window_s (so small steps cannot add up to a large, fast move). Above what a
    # followed eye needs (20 deg/s of eye rotation moves the target ~73 mm/s at 210 mm): a legitimate target
    # refused here falls behind and the next one is a jump, which holds the arm (see reacquire_after_s)
    max_target_speed_mm_s: float = 150.0
    max_target_rate_deg_s: float = 40.0
    target_rate_window_s: float = 2.0
    # the camera's optical axis (base frame) within max_camera_tilt_deg of camera_axis_base, for targets and
    # every command
    camera_axis_base: Vec3 = (0.0, 0.0, -1.0)
    max_camera_tilt_deg: float = 60.0
    # the robot must follow: the measured TCP within max_follow_error_mm / _deg of the commanded pose (servo), or
    # on the way to and then at the move's goal (step), or the arm stops (``not_following``) after
    # follow_window_ms
    max_follow_error_mm: float = 15.0
    max_follow_error_deg: float = 5.0
    follow_window_ms: float = 150.0
    step_min_mm: float = 1.0
    step_min_deg: float = 0.5
    # hand-eye: TCP -> camera, as xyz (mm) + fixed-axis roll/pitch/yaw (deg), or a 4x4 row-major
    hand_eye_xyz_mm: Vec3 = (0.0, 0.0, 0.0)
    hand_eye_rpy_deg: Vec3 = (0.0, 0.0, 0.0)
    hand_eye_matrix: tuple[tuple[float, float, float, float], ...] | None = None
    # backend
    backend: Literal["sim", "ur"] = "sim"
    host: str = "127.0.0.1"
    connect_timeout_s: float = 3.0
    call_timeout_s: float = 0.5
    reconnect_initial_s: float = 0.5
    reconnect_max_s: float = 10.0
    rtde_frequency_hz: float = 125.0
    robot_state_stale_ms: float = 100.0
    servo_lookahead_s: float = 0.1
    servo_gain: float = 300.0
    stop_decel_mm_s2: float = 500.0

    def validate(self) -> None:
        """Raise ArmConfigError naming the first bad setting."""
        positive = ("standoff_mm", "control_rate_hz", "state_rate_hz", "v_max_mm_s", "w_max_deg_s",
                    "a_max_mm_s2", "alpha_max_deg_s2", "stale_ms", "min_eye_distance_mm", "max_jump_mm",
                    "max_jump_deg", "connect_timeout_s", "call_timeout_s", "reconnect_initial_s",
                    "reconnect_max_s", "rtde_frequency_hz", "robot_state_stale_ms", "stop_decel_mm_s2",
                    "consistency_mm", "consistency_window_s", "max_eyeball_drift_mm",
                    "max_pose_age_ms", "command_max_age_s", "max_target_speed_mm_s", "max_target_rate_deg_s",
                    "target_rate_window_s", "max_follow_error_mm", "max_follow_error_deg", "follow_window_ms")
        check_numbers(self, positive, lambda v: v > 0, "{name}={value} must be a positive finite number",
                      ArmConfigError)
        check_numbers(self, ("smoothing_tau_s", "lead_max_mm", "lead_max_deg", "lead_deadband_mm_s",
                             "lead_deadband_deg_s", "step_min_mm", "step_min_deg", "reacquire_after_s",
                             "reacquire_spread_mm", "reacquire_spread_deg", "reacquire_eyeball_mm"), lambda v: v >= 0,
                      "{name}={value} must be a non-negative finite number", ArmConfigError)
        _in_range("max_clock_skew_ms", self.max_clock_skew_ms, 0.0, 1000.0)
        _in_range("max_camera_tilt_deg", self.max_camera_tilt_deg, 0.0, 180.0)
        _finite_vec("camera_axis_base", self.camera_axis_base)
        if math.sqrt(sum(x * x for x in self.camera_axis_base)) < 1e-6:
            raise ArmConfigError(f"camera_axis_base={self.camera_axis_base} is not a direction")
        if self.max_pose_age_ms + self.max_clock_skew_ms > 2000.0:
            raise ArmConfigError("max_pose_age_ms + max_clock_skew_ms must stay below 2000 ms")
        _in_range("min_confidence", self.min_confidence, 0.0, 1.0)
        _in_range("acquire_min_confidence", self.acquire_min_confidence, 0.0, 1.0)
        _in_range("max_gaze_angle_deg", self.max_gaze_angle_deg, 0.0, 90.0)
        _in_range("servo_lookahead_s", self.servo_lookahead_s, 0.03, 0.2)
        _in_range("servo_gain", self.servo_gain, 100.0, 2000.0)
        _in_range("rtde_frequency_hz", self.rtde_frequency_hz, 1.0, 500.0)
        if self.max_eye_distance_mm <= self.min_eye_distance_mm:
            raise ArmConfigError(f"max_eye_distance_mm={self.max_eye_distance_mm} must exceed "
                                 f"min_eye_distance_mm={self.min_eye_distance_mm}")
        if not self.min_eye_distance_mm <= self.standoff_mm <= self.max_eye_distance_mm:
            raise ArmConfigError(f"standoff_mm={self.standoff_mm} is outside "
                                 f"[min_eye_distance_mm, max_eye_distance_mm]")
        if self.reconnect_max_s < self.reconnect_initial_s:
            raise ArmConfigError(f"reconnect_max_s={self.reconnect_max_s} is below reconnect_initial_s")
        for name in ("workspace_min_mm", "workspace_max_mm", "hand_eye_xyz_mm", "hand_eye_rpy_deg"):
            _finite_vec(name, getattr(self, name))
        if any(lo >= hi for lo, hi in zip(self.workspace_min_mm, self.workspace_max_mm, strict=True)):
            raise ArmConfigError(f"workspace_min_mm={self.workspace_min_mm} is not below "
                                 f"workspace_max_mm={self.workspace_max_mm} on every axis")
        if self.hand_eye_matrix is not None:
            _check_rigid("hand_eye_matrix", self.hand_eye_matrix)
        if not self.host.strip():
            raise ArmConfigError("host is empty")

    def hand_eye(self) -> FloatArray:
        """T_tcp_cam, the camera pose in the TCP frame (mm)."""
        if self.hand_eye_matrix is not None:
            return np.array(self.hand_eye_matrix, dtype=np.float64)
        rpy = tuple(math.radians(a) for a in self.hand_eye_rpy_deg)
        return transform_from_xyz_rpy(self.hand_eye_xyz_mm, (rpy[0], rpy[1], rpy[2]))


def _in_range(name: str, v: float, lo: float, hi: float) -> None:
    check_number(name, v, lambda x: lo <= x <= hi, f"{{name}}={{value}} is outside [{lo}, {hi}]", ArmConfigError)


def _finite_vec(name: str, v: Vec3) -> None:
    if not all(math.isfinite(x) for x in v):
        raise ArmConfigError(f"{name}={v} has a non-finite value")


def _check_rigid(name: str, rows: tuple[tuple[float, float, float, float], ...]) -> None:
    M = np.array(rows, dtype=np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise ArmConfigError(f"{name} must be a finite 4x4 matrix")
    R = M[:3, :3]
    if not (np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0
            and np.allclose(M[3], [0, 0, 0, 1])):
        raise ArmConfigError(f"{name} is not a rigid transform (rotation orthonormal, last row 0 0 0 1)")

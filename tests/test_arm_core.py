"""Arm controller geometry and motion limiting against analytic cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.arm.core import (
    EyeInBase,
    Limits,
    at_rest,
    camera_target,
    eye_in_base,
    gaze_error,
    lead_pose,
    limit_step,
    pose_velocity,
    tcp_target,
)
from services.common.transforms import (
    interpolate,
    invert,
    matrix_to_rotvec,
    pose_delta,
    pose_from_msg,
    pose_to_msg,
    rotvec_to_matrix,
    rpy_to_matrix,
    transform,
    transform_from_xyz_rpy,
)

STANDOFF = 210.0
# A non-trivial setup: the TCP somewhere above the table, the camera offset and tilted on the tool.
T_BASE_TCP = transform_from_xyz_rpy((-400.0, -130.0, 420.0), (math.pi, 0.05, 0.3))
T_TCP_CAM = transform_from_xyz_rpy((35.0, -10.0, 60.0), (0.02, -0.04, 0.5))
T_BASE_CAM = T_BASE_TCP @ T_TCP_CAM


def _rz(deg: float) -> np.ndarray:
    return rpy_to_matrix(0.0, 0.0, math.radians(deg))


def _target_cam_in_cam(center_cam: tuple[float, float, float], normal_cam: tuple[float, float, float]) -> np.ndarray:
    """The target camera pose expressed in the current camera frame."""
    eye = eye_in_base(T_BASE_CAM, np.array(center_cam), np.array(normal_cam))
    T_tcp = tcp_target(eye, T_BASE_TCP, T_TCP_CAM, STANDOFF)
    return invert(T_BASE_CAM) @ T_tcp @ T_TCP_CAM


def test_rotvec_round_trip_including_near_pi() -> None:
    rng = np.random.default_rng(1)
    for angle in (0.0, 1e-9, 0.3, 2.0, math.pi - 1e-7, math.pi):
        axis = rng.normal(size=3)
        rv = axis / np.linalg.norm(axis) * angle
        R = rotvec_to_matrix(rv)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
        back = rotvec_to_matrix(matrix_to_rotvec(R))
        assert np.allclose(back, R, atol=1e-9)


def test_pose_message_round_trip() -> None:
    msg = pose_to_msg(T_BASE_CAM)
    msg.validate()
    assert np.allclose(pose_from_msg(msg), T_BASE_CAM, atol=1e-12)


def test_eye_centred_frontal_moves_along_optical_axis_only() -> None:
    # Eye 250 mm straight ahead, facing the camera: the camera advances 40 mm, nothing else changes.
    T = _target_cam_in_cam((0.0, 0.0, 250.0), (0.0, 0.0, -1.0))
    assert np.allclose(T[:3, :3], np.eye(3), atol=1e-12)
    assert np.allclose(T[:3, 3], [0.0, 0.0, 40.0], atol=1e-9)


def test_eye_off_centre_translates_in_image_plane() -> None:
    T = _target_cam_in_cam((30.0, -20.0, 210.0), (0.0, 0.0, -1.0))
    assert np.allclose(T[:3, :3], np.eye(3), atol=1e-12)
    assert np.allclose(T[:3, 3], [30.0, -20.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("theta_deg", [5.0, 20.0, 45.0])
def test_eye_turned_about_y_swings_camera_onto_gaze_axis(theta_deg: float) -> None:
    th = math.radians(theta_deg)
    n = (math.sin(th), 0.0, -math.cos(th))
    T = _target_cam_in_cam((0.0, 0.0, 210.0), n)
    expected_pos = np.array([0.0, 0.0, 210.0]) + STANDOFF * np.array(n)
    assert np.allclose(T[:3, 3], expected_pos, atol=1e-9)
    # Optical axis along the reversed normal, x axis the old x projected (rotation about y).
    assert np.allclose(T[:3, 2], [-math.sin(th), 0.0, math.cos(th)], atol=1e-12)
    assert np.allclose(T[:3, 0], [math.cos(th), 0.0, math.sin(th)], atol=1e-12)
    assert np.allclose(T[:3, 1], [0.0, 1.0, 0.0], atol=1e-12)


def test_roll_is_kept_for_a_rolled_camera() -> None:
    # Current camera rolled 30 deg about its optical axis; a frontal eye keeps that roll exactly.
    rolled = T_BASE_CAM @ transform(_rz(30.0), np.zeros(3))
    eye = eye_in_base(rolled, np.array([5.0, 8.0, 230.0]), np.array([0.0, 0.0, -1.0]))
    target = camera_target(eye, rolled, STANDOFF)
    rel = invert(rolled) @ target
    assert np.allclose(rel[:3, :3], np.eye(3), atol=1e-12)
    assert np.allclose(rel[:3, 3], [5.0, 8.0, 20.0], atol=1e-9)


def test_roll_kept_when_eye_turned_about_camera_x() -> None:
    # Turning about the camera's x axis leaves x unchanged: zero roll change about the new axis.
    th = math.radians(25.0)
    T = _target_cam_in_cam((0.0, 0.0, 210.0), (0.0, math.sin(th), -math.cos(th)))
    assert np.allclose(T[:3, 0], [1.0, 0.0, 0.0], atol=1e-12)
    assert np.allclose(T[:3, 2], [0.0, -math.sin(th), math.cos(th)], atol=1e-12)


def test_roll_fallback_when_x_axis_is_parallel_to_new_optical_axis() -> None:
    eye = EyeInBase(np.array([0.0, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]))
    T = camera_target(eye, np.eye(4), STANDOFF)  # new z = +x = the old x axis
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R[:, 2], [1.0, 0.0, 0.0]) and np.allclose(R[:, 1], [0.0, 1.0, 0.0], atol=1e-12)


def test_target_faces_eye_exactly() -> None:
    th = math.radians(17.0)
    eye = eye_in_base(T_BASE_CAM, np.array([12.0, -7.0, 190.0]), np.array([0.0, math.sin(th), -math.cos(th)]))
    cam = tcp_target(eye, T_BASE_TCP, T_TCP_CAM, STANDOFF) @ T_TCP_CAM
    err = gaze_error(eye, cam)
    assert err.distance_mm == pytest.approx(STANDOFF, abs=1e-9)
    assert err.error_deg == pytest.approx(0.0, abs=1e-6)
    assert err.off_axis_mm == pytest.approx(0.0, abs=1e-9)


def test_gaze_error_analytic() -> None:
    # Camera 200 mm above an eye looking up (+z), offset 10 mm in x, tilted 5 deg about y.
    eye = EyeInBase(np.zeros(3), np.array([0.0, 0.0, 1.0]))
    R = rpy_to_matrix(math.pi, math.radians(5.0), 0.0)  # optical axis ~ -z
    err = gaze_error(eye, transform(R, np.array([10.0, 0.0, 200.0])))
    assert err.distance_mm == pytest.approx(math.hypot(10.0, 200.0), abs=1e-9)
    assert err.off_axis_mm == pytest.approx(10.0, abs=1e-9)
    assert err.error_deg == pytest.approx(5.0, abs=1e-9)


def test_interpolate_endpoints_and_midpoint() -> None:
    B = T_BASE_CAM
    A = np.eye(4)
    assert np.allclose(interpolate(A, B, 0.0), A) and np.allclose(interpolate(A, B, 1.0), B, atol=1e-12)
    d_full, a_full = pose_delta(A, B)
    d_half, a_half = pose_delta(A, interpolate(A, B, 0.5))
    assert d_half == pytest.approx(d_full / 2) and a_half == pytest.approx(a_full / 2)


def test_limit_step_trapezoid_translation() -> None:
    lim = Limits(v_max=50.0, w_max=math.radians(20.0), a_max=100.0, alpha_max=math.radians(40.0))
    dt = 1.0 / 125.0
    goal = transform(np.eye(3), np.array([100.0, 0.0, 0.0]))
    m = at_rest(np.eye(4))
    speeds, t, t_close = [0.0], 0.0, None
    for _ in range(500):
        prev = m.pose
        m = limit_step(m, goal, lim, dt)
        t += dt
        speeds.append(float(np.linalg.norm(m.pose[:3, 3] - prev[:3, 3])) / dt)
        if t_close is None and pose_delta(m.pose, goal)[0] < 0.1:
            t_close = t
    v = np.array(speeds)
    assert v.max() <= 50.0 + 1e-9
    assert np.abs(np.diff(v)).max() <= 100.0 * dt + 1e-9
    # Trapezoid: 0.5 s up, 1.5 s at 50 mm/s, 0.5 s down = 2.5 s; then it settles exactly.
    assert t_close == pytest.approx(2.5, abs=0.1)
    assert np.allclose(m.pose[:3, 3], [100.0, 0.0, 0.0], atol=1e-6)


def test_limit_step_feeds_a_moving_goals_velocity_forward_within_the_limits() -> None:
    """A goal moving steadily at 30 mm/s and 8 deg/s: without its velocity fed forward the command trails it by
    about v^2 / 2 a_max (4.5 mm; 0.8 deg); with it, by a fraction of a millimetre. A goal racing at 500 mm/s is
    still followed at 50 mm/s at most, the speed changing by a_max dt per tick at most."""
    lim = Limits(v_max=50.0, w_max=math.radians(20.0), a_max=100.0, alpha_max=math.radians(40.0))
    dt = 1.0 / 125.0

    def follow(v_mm_s: float, w_deg_s: float, ff: bool, ticks: int = 500) -> tuple[float, float, list[float]]:
        m, speeds = at_rest(np.eye(4)), []
        for i in range(1, ticks + 1):
            before = transform(rpy_to_matrix(0.0, 0.0, math.radians(w_deg_s * (i - 1) * dt)),
                               np.array([v_mm_s * (i - 1) * dt, 0.0, 0.0]))
            goal = transform(rpy_to_matrix(0.0, 0.0, math.radians(w_deg_s * i * dt)), np.array([v_mm_s * i * dt, 0, 0]))
            prev = m.pose
            m = limit_step(m, goal, lim, dt, pose_velocity(before, goal, dt) if ff else None)
            speeds.append(float(np.linalg.norm(m.pose[:3, 3] - prev[:3, 3])) / dt)
        lag_mm, lag_rad = pose_delta(m.pose, goal)
        return lag_mm, math.degrees(lag_rad), speeds

    lag, lag_deg, _ = follow(30.0, 8.0, ff=False)
    assert lag > 3.0 and lag_deg > 0.5
    lag, lag_deg, _ = follow(30.0, 8.0, ff=True)
    assert lag < 0.5 and lag_deg < 0.1
    _, _, speeds = follow(500.0, 0.0, ff=True, ticks=200)
    v = np.array([0.0, *speeds])
    assert v.max() <= 50.0 + 1e-9 and np.abs(np.diff(v)).max() <= 100.0 * dt + 1e-9


def test_lead_pose_moves_on_by_the_velocity_less_its_dead_band_and_at_most_the_cap() -> None:
    pose = transform(rpy_to_matrix(0.0, 0.0, 0.2), np.array([10.0, 0.0, 0.0]))
    v, w = np.array([20.0, 0.0, 0.0]), np.array([0.0, 0.0, math.radians(5.0)])
    led = lead_pose(pose, (v, w), 0.25, 10.0, math.radians(3.0), 4.0, math.radians(1.0))
    dist, ang = pose_delta(pose, led)
    assert dist == pytest.approx((20.0 - 4.0) * 0.25) and math.degrees(ang) == pytest.approx((5.0 - 1.0) * 0.25)
    still = lead_pose(pose, (np.array([3.0, 0.0, 0.0]), np.array([0.0, 0.0, math.radians(0.5)])), 0.25, 10.0,
                      math.radians(3.0), 4.0, math.radians(1.0))
    assert np.allclose(still, pose)  # noise inside the dead bands does not move the goal
    far = lead_pose(pose, (np.array([500.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])), 0.3, 10.0, math.radians(3.0))
    dist, ang = pose_delta(pose, far)
    assert dist == pytest.approx(10.0) and math.degrees(ang) == pytest.approx(3.0)


def test_pose_velocity_is_the_motion_per_second() -> None:
    a = transform(rpy_to_matrix(0.0, 0.0, 0.1), np.array([1.0, 2.0, 3.0]))
    b = transform(rpy_to_matrix(0.0, 0.0, 0.1 + 0.02), np.array([1.5, 2.0, 2.0]))
    v, w = pose_velocity(a, b, 0.5)
    assert np.allclose(v, [1.0, 0.0, -2.0]) and np.allclose(w, [0.0, 0.0, 0.04])


def test_limit_step_rotation_rate() -> None:
    lim = Limits(v_max=50.0, w_max=math.radians(20.0), a_max=100.0, alpha_max=math.radians(40.0))
    dt = 1.0 / 125.0
    goal = transform(rpy_to_matrix(0.0, 0.0, math.radians(30.0)), np.zeros(3))
    m = at_rest(np.eye(4))
    rates, t, t_close = [], 0.0, None
    for _ in range(400):
        prev = m.pose
        m = limit_step(m, goal, lim, dt)
        t += dt
        rates.append(math.degrees(pose_delta(prev, m.pose)[1]) / dt)
        if t_close is None and math.degrees(pose_delta(m.pose, goal)[1]) < 0.05:
            t_close = t
    assert max(rates) <= 20.0 + 1e-6
    # 0.5 s up, 1.0 s at 20 deg/s, 0.5 s down = 2.0 s for 30 deg.
    assert t_close == pytest.approx(2.0, abs=0.1)
    assert pose_delta(m.pose, goal)[1] < 1e-9

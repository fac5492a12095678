"""The rigid-transform module: round trips between rotation forms, inversion, and the Pose message conversions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas import Pose, Quaternion, Vector3
from services.common.transforms import (
    BadPose,
    checked_pose_from_msg,
    interpolate,
    invert,
    look_at,
    matrix_from_quat,
    matrix_to_rotvec,
    pose_delta,
    pose_from_msg,
    pose_from_rotvec,
    pose_to_msg,
    pose_to_rotvec,
    quat_from_matrix,
    rot_x,
    rot_y,
    rot_z,
    rotation_between,
    rotvec_to_matrix,
    rpy_to_matrix,
    transform,
    transform_from_xyz_rpy,
)

RNG = np.random.default_rng(7)
#: rotation vectors: random (angle below pi), tiny, and exact half turns
ROTVECS = [v / np.linalg.norm(v) * RNG.uniform(0.1, 3.1) for v in RNG.normal(size=(20, 3))] + [
    np.array([1e-9, -2e-9, 0.0]),
    np.array([0.0, 0.0, math.pi]),
    np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0) * math.pi,
]


def _is_rotation(R: np.ndarray) -> bool:
    return bool(np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0)


@pytest.mark.parametrize("rv", ROTVECS)
def test_rotvec_and_matrix_round_trip(rv: np.ndarray) -> None:
    R = rotvec_to_matrix(rv)
    assert _is_rotation(R)
    assert np.allclose(matrix_to_rotvec(R), rv, atol=1e-7)


@pytest.mark.parametrize("miss", [1e-7, 1e-5, 1e-4])
def test_rotvec_near_a_half_turn_is_recovered_to_within_its_distance_from_pi(miss: float) -> None:
    rv = np.array([1.0, -2.0, 3.0]) / math.sqrt(14.0) * (math.pi - miss)
    assert np.abs(matrix_to_rotvec(rotvec_to_matrix(rv)) - rv).max() < 2.0 * miss


@pytest.mark.parametrize("rv", ROTVECS)
def test_quaternion_and_matrix_round_trip(rv: np.ndarray) -> None:
    R = rotvec_to_matrix(rv)
    q = quat_from_matrix(R)
    assert math.isclose(math.hypot(*q), 1.0, abs_tol=1e-12) and q[3] >= -1e-15  # w >= 0 (up to rounding at pi)
    assert np.allclose(matrix_from_quat(*q), R, atol=1e-12)
    assert np.allclose(matrix_from_quat(*(2.0 * v for v in q)), R, atol=1e-12)  # any length is normalized


def test_quaternion_convention_is_xyzw() -> None:
    s = math.sin(math.radians(45.0))
    assert np.allclose(matrix_from_quat(0.0, 0.0, s, s), rot_z(90.0), atol=1e-15)
    assert np.allclose(quat_from_matrix(rot_x(90.0)), (s, 0.0, 0.0, s), atol=1e-15)


def test_rpy_is_yaw_pitch_roll_about_fixed_axes_and_degree_helpers_agree() -> None:
    roll, pitch, yaw = 0.3, -0.7, 2.1
    expected = rot_z(math.degrees(yaw)) @ rot_y(math.degrees(pitch)) @ rot_x(math.degrees(roll))
    assert np.allclose(rpy_to_matrix(roll, pitch, yaw), expected, atol=1e-15)


def test_invert_undoes_a_pose_and_rotvec_poses_round_trip() -> None:
    T = transform_from_xyz_rpy((-400.0, -130.0, 420.0), (math.pi, 0.05, 0.3))
    assert np.allclose(invert(T) @ T, np.eye(4), atol=1e-12)
    assert np.allclose(T @ invert(T), np.eye(4), atol=1e-12)
    assert np.allclose(invert(invert(T)), T, atol=1e-12)
    assert np.allclose(pose_from_rotvec(pose_to_rotvec(T)), T, atol=1e-9)


def test_pose_delta_and_interpolate() -> None:
    A = transform(np.eye(3), np.zeros(3))
    B = transform(rot_z(60.0), np.array([30.0, 40.0, 0.0]))
    assert pose_delta(A, B) == pytest.approx((50.0, math.radians(60.0)), abs=1e-12)
    mid = interpolate(A, B, 0.5)
    assert np.allclose(mid, transform(rot_z(30.0), np.array([15.0, 20.0, 0.0])), atol=1e-12)
    assert np.allclose(interpolate(A, B, 0.0), A) and np.allclose(interpolate(A, B, 1.0), B, atol=1e-12)


def test_rotation_between_takes_a_onto_b_including_opposite_and_equal() -> None:
    for a, b in [(RNG.normal(size=3), RNG.normal(size=3)), (np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -2.0])),
                 (np.array([1.0, 2.0, 3.0]), np.array([2.0, 4.0, 6.0]))]:
        R = rotation_between(a, b)
        assert _is_rotation(R)
        assert np.allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-12)


def test_look_at_centres_the_target_and_refuses_degenerate_views() -> None:
    target = np.array([10.0, 5.0, 200.0])
    T = look_at(np.array([-40.0, 30.0, 0.0]), target)
    p = T[:3, :3] @ target + T[:3, 3]
    assert np.allclose(p[:2], 0.0, atol=1e-9) and p[2] > 0
    with pytest.raises(ValueError, match="equals target"):
        look_at(target, target)
    with pytest.raises(ValueError, match="parallel"):
        look_at(np.zeros(3), np.array([0.0, 100.0, 0.0]))


def test_pose_messages_round_trip() -> None:
    T = transform_from_xyz_rpy((1.0, -2.0, 300.0), (0.4, -0.2, 2.9))
    msg = pose_to_msg(T)
    assert (msg.position.x, msg.position.y, msg.position.z) == (1.0, -2.0, 300.0)
    assert np.allclose(pose_from_msg(msg), T, atol=1e-12)
    assert np.allclose(checked_pose_from_msg(msg), T, atol=1e-12)


def test_checked_pose_from_msg_names_the_problem() -> None:
    q = (0.1, -0.3, 0.5, 0.806225774829855)
    T = checked_pose_from_msg(Pose(Vector3(1.0, 2.0, 3.0), Quaternion(*q)))
    assert np.allclose(T[:3, :3], matrix_from_quat(*q), atol=1e-12)
    assert np.allclose(T[:3, 3], [1.0, 2.0, 3.0])
    with pytest.raises(BadPose, match=r"not a unit quaternion \(length 2\)"):
        checked_pose_from_msg(Pose(Vector3(1.0, 2.0, 3.0), Quaternion(0.0, 0.0, 0.0, 2.0)))
    with pytest.raises(BadPose, match="not a unit quaternion"):
        checked_pose_from_msg(Pose(Vector3(1.0, 2.0, 3.0), Quaternion(0.0, 0.0, 0.0, 0.0)))
    with pytest.raises(BadPose, match="non-finite"):
        checked_pose_from_msg(Pose(Vector3(float("nan"), 2.0, 3.0), Quaternion(0.0, 0.0, 0.0, 1.0)))
    with pytest.raises(BadPose, match="non-finite"):
        checked_pose_from_msg(Pose(Vector3(1.0, 2.0, 3.0), Quaternion(0.0, float("inf"), 0.0, 1.0)))
    assert issubclass(BadPose, ValueError)

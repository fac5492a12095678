"""Rigid transforms: the one home for rotations and 4x4 homogeneous poses (mm, radians unless a name says deg).

Frames: ``T_a_b`` maps coordinates in frame ``b`` to frame ``a`` (so ``T_base_cam = T_base_tcp @ T_tcp_cam``);
``X_a = R X_b + t`` with ``R = T[:3, :3]``, ``t = T[:3, 3]``. Camera frames are OpenCV's (x right, y down,
z = optical axis forward). Quaternions are ``(x, y, z, w)``, as in :class:`schemas.arm.Quaternion`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from schemas.arm import Pose, Quaternion, Vector3

FloatArray = NDArray[np.float64]

_EPS = 1e-12
#: how far from 1 a pose message's quaternion norm may be before :func:`checked_pose_from_msg` refuses it
UNIT_QUATERNION_TOL = 1e-3


class BadPose(ValueError):
    """A pose is not a finite rigid pose (a non-finite value or a quaternion that is not unit length)."""


# ---- rotations ------------------------------------------------------------------------------
def _skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rotvec_to_matrix(rv: FloatArray) -> FloatArray:
    """Rodrigues: an axis-angle rotation vector (radians) to a 3x3 rotation matrix."""
    rv = np.asarray(rv, dtype=np.float64)
    theta = float(np.linalg.norm(rv))
    if theta < _EPS:
        return np.eye(3) + _skew(rv)
    k = _skew(rv / theta)
    return np.eye(3) + math.sin(theta) * k + (1.0 - math.cos(theta)) * (k @ k)


def matrix_to_rotvec(R: FloatArray) -> FloatArray:
    """Inverse of :func:`rotvec_to_matrix`, angle in [0, pi], stable near 0 and pi."""
    R = np.asarray(R, dtype=np.float64)
    cos_t = max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))
    theta = math.acos(cos_t)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-6:
        return w / 2.0
    if math.pi - theta > 1e-4:
        return w * (theta / (2.0 * math.sin(theta)))
    # Near pi: the axis from the symmetric part (R = 2 k k^T - I), sign from the skew part.
    S = (R + np.eye(3)) / 2.0
    i = int(np.argmax(np.diag(S)))
    axis = S[:, i] / math.sqrt(max(S[i, i], _EPS))
    if float(np.dot(axis, w)) < 0.0:
        axis = -axis
    return axis * theta


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> FloatArray:
    """Fixed-axis roll (x), pitch (y), yaw (z), radians: R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def quat_from_matrix(R: FloatArray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) with w >= 0 of a rotation matrix."""
    rv = matrix_to_rotvec(R)
    theta = float(np.linalg.norm(rv))
    if theta < _EPS:
        return (0.0, 0.0, 0.0, 1.0)
    axis = rv / theta * math.sin(theta / 2.0)
    return (float(axis[0]), float(axis[1]), float(axis[2]), math.cos(theta / 2.0))


def matrix_from_quat(x: float, y: float, z: float, w: float) -> FloatArray:
    """The rotation matrix of quaternion (x, y, z, w), normalized first (any non-zero length)."""
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rot_x(deg: float) -> FloatArray:
    """Right-handed rotation about x by ``deg`` degrees."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(deg: float) -> FloatArray:
    """Right-handed rotation about y by ``deg`` degrees."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(deg: float) -> FloatArray:
    """Right-handed rotation about z by ``deg`` degrees."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_between(a: FloatArray, b: FloatArray) -> FloatArray:
    """The smallest rotation taking the direction ``a`` to the direction ``b`` (a half turn if opposite)."""
    a = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
    b = np.asarray(b, dtype=np.float64) / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(np.dot(a, b))
    if s < _EPS:
        if c > 0:
            return np.eye(3)
        helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        k = np.cross(a, helper)
        k /= np.linalg.norm(k)
        return 2.0 * np.outer(k, k) - np.eye(3)
    kx = _skew(axis / s)
    return np.eye(3) + s * kx + (1.0 - c) * (kx @ kx)


# ---- homogeneous transforms -----------------------------------------------------------------
def transform(R: FloatArray, t: FloatArray) -> FloatArray:
    """The 4x4 rigid transform with rotation ``R`` and translation ``t``."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def transform_from_xyz_rpy(xyz_mm: tuple[float, float, float], rpy_rad: tuple[float, float, float]) -> FloatArray:
    """A pose from a position (mm) and fixed-axis roll, pitch, yaw (rad, see :func:`rpy_to_matrix`)."""
    return transform(rpy_to_matrix(*rpy_rad), np.asarray(xyz_mm, dtype=np.float64))


def invert(T: FloatArray) -> FloatArray:
    """The inverse of a rigid transform (``T_b_a`` from ``T_a_b``)."""
    R, t = T[:3, :3], T[:3, 3]
    return transform(R.T, -R.T @ t)


def pose_from_rotvec(v: FloatArray) -> FloatArray:
    """``[x, y, z, rx, ry, rz]`` (mm, axis-angle rad) to a 4x4 pose."""
    v = np.asarray(v, dtype=np.float64)
    return transform(rotvec_to_matrix(v[3:6]), v[:3])


def pose_to_rotvec(T: FloatArray) -> FloatArray:
    """A 4x4 pose as ``[x, y, z, rx, ry, rz]`` (mm, axis-angle rad): the inverse of :func:`pose_from_rotvec`."""
    return np.concatenate([T[:3, 3], matrix_to_rotvec(T[:3, :3])])


def pose_delta(A: FloatArray, B: FloatArray) -> tuple[float, float]:
    """Translation (mm) and rotation angle (rad) between two poses."""
    dist = float(np.linalg.norm(B[:3, 3] - A[:3, 3]))
    angle = float(np.linalg.norm(matrix_to_rotvec(B[:3, :3] @ A[:3, :3].T)))
    return dist, angle


def interpolate(A: FloatArray, B: FloatArray, s: float) -> FloatArray:
    """The pose a fraction ``s`` of the way from A to B (linear in position, geodesic in rotation)."""
    t = A[:3, 3] + s * (B[:3, 3] - A[:3, 3])
    rv = matrix_to_rotvec(B[:3, :3] @ A[:3, :3].T)
    return transform(rotvec_to_matrix(s * rv) @ A[:3, :3], t)


def is_finite_pose(T: FloatArray) -> bool:
    """True when every entry of ``T`` is finite."""
    return bool(np.all(np.isfinite(T)))


#: -y: "up" in a frame aligned with a level OpenCV camera
WORLD_UP = (0.0, -1.0, 0.0)


def look_at(
    camera_position: FloatArray, target: FloatArray, up: tuple[float, float, float] = WORLD_UP
) -> FloatArray:
    """``T_cam_world`` of an OpenCV camera at ``camera_position`` (world) whose optical axis passes through
    ``target``; ``up`` is the world direction that should appear upwards in the image (image -y).

    ValueError if the camera is at the target or ``up`` is parallel to the viewing direction.
    """
    p = np.asarray(camera_position, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - p
    if np.linalg.norm(z) < 1e-9:
        raise ValueError("look_at: camera_position equals target")
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: up is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_world_cam = np.column_stack([x, y, z])
    return transform(R_world_cam.T, -R_world_cam.T @ p)


# ---- schema conversion ----------------------------------------------------------------------
def pose_to_msg(T: FloatArray) -> Pose:
    """A 4x4 pose as a :class:`schemas.arm.Pose` (mm, unit quaternion with w >= 0)."""
    q = quat_from_matrix(T[:3, :3])
    return Pose(Vector3(float(T[0, 3]), float(T[1, 3]), float(T[2, 3])), Quaternion(*q))


def pose_from_msg(p: Pose) -> FloatArray:
    """The 4x4 pose of a :class:`schemas.arm.Pose` (its quaternion normalized, unchecked)."""
    o = p.orientation
    return transform(matrix_from_quat(o.x, o.y, o.z, o.w), np.array([p.position.x, p.position.y, p.position.z]))


def checked_pose_from_msg(p: Pose) -> FloatArray:
    """:func:`pose_from_msg` of a pose received from elsewhere: BadPose, naming the problem, unless every value is
    finite and the quaternion's length is within :data:`UNIT_QUATERNION_TOL` of 1."""
    o, t = p.orientation, p.position
    if not all(math.isfinite(v) for v in (t.x, t.y, t.z, o.x, o.y, o.z, o.w)):
        raise BadPose(f"pose has a non-finite value: {p}")
    n = math.sqrt(o.x * o.x + o.y * o.y + o.z * o.z + o.w * o.w)
    if not abs(n - 1.0) < UNIT_QUATERNION_TOL:
        raise BadPose(f"pose's orientation is not a unit quaternion (length {n:.6g}): {p}")
    return pose_from_msg(p)

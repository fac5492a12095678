"""Arm geometry and motion limiting: pure functions on 4x4 homogeneous poses (mm, radians).

Frames: ``T_a_b`` maps coordinates in frame ``b`` to frame ``a`` (so ``T_base_cam = T_base_tcp @
T_tcp_cam``). The camera frame is OpenCV's (x right, y down, z = optical axis forward). The eye's
gaze normal points out of the eye towards the camera.

The controller puts the camera on the gaze axis at the stand-off distance, looking back along it
(optical axis = reversed gaze normal), and keeps the camera's current roll about that axis.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from schemas.arm import Pose, Quaternion, Vector3

FloatArray = NDArray[np.float64]

_EPS = 1e-12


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
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


# ---- homogeneous transforms -----------------------------------------------------------------
def transform(R: FloatArray, t: FloatArray) -> FloatArray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def transform_from_xyz_rpy(xyz_mm: tuple[float, float, float], rpy_rad: tuple[float, float, float]) -> FloatArray:
    return transform(rpy_to_matrix(*rpy_rad), np.asarray(xyz_mm, dtype=np.float64))


def invert(T: FloatArray) -> FloatArray:
    R, t = T[:3, :3], T[:3, 3]
    return transform(R.T, -R.T @ t)


def pose_from_rotvec(v: FloatArray) -> FloatArray:
    """``[x, y, z, rx, ry, rz]`` (mm, axis-angle rad) to a 4x4 pose."""
    v = np.asarray(v, dtype=np.float64)
    return transform(rotvec_to_matrix(v[3:6]), v[:3])


def pose_to_rotvec(T: FloatArray) -> FloatArray:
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
    return bool(np.all(np.isfinite(T)))


# ---- the controller -------------------------------------------------------------------------
class EyeInBase(NamedTuple):
    """The iris centre (mm) and unit gaze normal in the robot base frame."""

    center: FloatArray
    normal: FloatArray


def eye_in_base(T_base_cam: FloatArray, center_cam: FloatArray, normal_cam: FloatArray) -> EyeInBase:
    c = T_base_cam[:3, :3] @ np.asarray(center_cam, dtype=np.float64) + T_base_cam[:3, 3]
    n = T_base_cam[:3, :3] @ np.asarray(normal_cam, dtype=np.float64)
    return EyeInBase(c, n / np.linalg.norm(n))


def mirror_normal(center_cam: FloatArray, normal_cam: FloatArray) -> FloatArray:
    """The other solution of a circle's pose from its image, given one: its normal reflected about the line of
    sight to the centre (within 0.06 deg of the exact second solution up to 35 deg off the line of sight and 25 mm
    off axis at 200 mm). Both solutions explain the same ellipse; only other cues tell them apart."""
    los = np.asarray(center_cam, dtype=np.float64) / np.linalg.norm(center_cam)
    n = np.asarray(normal_cam, dtype=np.float64)
    m = 2.0 * float(np.dot(n, los)) * los - n
    return m / np.linalg.norm(m)


def eyeball_in_base(T_base_cam: FloatArray, center_cam: FloatArray, normal_cam: FloatArray,
                    depth_mm: float) -> FloatArray:
    """The eyeball centre (``depth_mm`` behind the iris centre along the normal) in the base frame."""
    c = np.asarray(center_cam, dtype=np.float64) - depth_mm * np.asarray(normal_cam, dtype=np.float64)
    return T_base_cam[:3, :3] @ c + T_base_cam[:3, 3]


#: how fast the ellipse normal's uncertainty falls with the view's obliquity (its sine), and where it has halved
NORMAL_SIGMA_KNEE = math.sin(math.radians(4.0))


def normal_sigma(normal_cam: FloatArray, center_cam: FloatArray, frontal_sigma: float) -> float:
    """The expected error (rad) of a normal measured from the iris ellipse: largest (``frontal_sigma``) when the
    iris faces the camera, where the ellipse's shape hardly changes with the tilt, falling as the view gets
    oblique (about 0.8, 0.5 and 0.1 deg at 0, 3 and 10 deg for an 84 px iris)."""
    los = np.asarray(center_cam, dtype=np.float64) / np.linalg.norm(center_cam)
    sin_tilt = float(np.linalg.norm(np.cross(np.asarray(normal_cam, dtype=np.float64), los)))
    return frontal_sigma * NORMAL_SIGMA_KNEE / (NORMAL_SIGMA_KNEE + sin_tilt)


def fuse_directions(a: FloatArray, var_a: float, b: FloatArray, var_b: float) -> FloatArray:
    """Two unit vectors' inverse-variance weighted mean (small angles), normalized."""
    m = (np.asarray(a, dtype=np.float64) * var_b + np.asarray(b, dtype=np.float64) * var_a) / (var_a + var_b)
    return m / np.linalg.norm(m)


def camera_target(eye: EyeInBase, T_base_cam: FloatArray, standoff_mm: float) -> FloatArray:
    """The camera pose on the gaze axis at ``standoff_mm``, looking along the reversed normal.

    The roll about the new optical axis is the current camera's: its x axis projected onto the
    plane perpendicular to the new z axis (or its y axis when x is nearly parallel to z).
    """
    z = -eye.normal
    x_now, y_now = T_base_cam[:3, 0], T_base_cam[:3, 1]
    x = x_now - float(np.dot(x_now, z)) * z
    if np.linalg.norm(x) < 1e-6:
        y = y_now - float(np.dot(y_now, z)) * z
        y /= np.linalg.norm(y)
        x = np.cross(y, z)
    else:
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
    R = np.column_stack([x, y, z])
    return transform(R, eye.center + standoff_mm * eye.normal)


def tcp_target(eye: EyeInBase, T_base_tcp: FloatArray, T_tcp_cam: FloatArray, standoff_mm: float) -> FloatArray:
    """The TCP pose that puts the camera at :func:`camera_target`."""
    T_cam = camera_target(eye, T_base_tcp @ T_tcp_cam, standoff_mm)
    return T_cam @ invert(T_tcp_cam)


class GazeError(NamedTuple):
    """How far a camera is from facing an eye: the quantities the closed loop and bench report."""

    distance_mm: float  # camera centre to iris centre
    error_deg: float  # angle between the gaze normal and the reversed optical axis
    off_axis_mm: float  # camera centre's distance from the gaze axis


def gaze_error(eye: EyeInBase, T_base_cam: FloatArray) -> GazeError:
    d = T_base_cam[:3, 3] - eye.center
    axis = -T_base_cam[:3, 2]
    angle = math.atan2(float(np.linalg.norm(np.cross(eye.normal, axis))), float(np.dot(eye.normal, axis)))
    along = float(np.dot(d, eye.normal))
    off = float(np.linalg.norm(d - along * eye.normal))
    return GazeError(float(np.linalg.norm(d)), math.degrees(angle), off)


# ---- motion limiting ------------------------------------------------------------------------
class Limits(NamedTuple):
    v_max: float  # mm/s
    w_max: float  # rad/s
    a_max: float  # mm/s^2
    alpha_max: float  # rad/s^2


class Motion(NamedTuple):
    """The commanded pose and its linear (mm/s) and angular (rad/s, base frame) velocities."""

    pose: FloatArray
    v: FloatArray
    w: FloatArray


def at_rest(pose: FloatArray) -> Motion:
    return Motion(pose.copy(), np.zeros(3), np.zeros(3))


def _clip_norm(v: FloatArray, limit: float) -> FloatArray:
    n = float(np.linalg.norm(v))
    return v if n <= limit else v * (limit / n)


def _limited_velocity(err: FloatArray, v_prev: FloatArray, v_cruise: float, v_max: float, a_max: float,
                      dt: float) -> FloatArray:
    """Velocity towards ``err`` away: at most ``v_cruise`` (<= v_max), slowing so it can stop in time, changing by
    at most a_max*dt per tick, never above v_max, and never overshooting within one tick."""
    dist = float(np.linalg.norm(err))
    if dist < _EPS:
        v_des = np.zeros(3)
    else:
        speed = min(v_cruise, math.sqrt(2.0 * a_max * dist), dist / dt)
        v_des = err * (speed / dist)
    return _clip_norm(v_prev + _clip_norm(v_des - v_prev, a_max * dt), v_max)


def limit_step(m: Motion, goal: FloatArray, lim: Limits, dt: float) -> Motion:
    """One control tick: move the commanded pose towards ``goal`` within the speed and acceleration limits.

    Translation and rotation are synchronized, as in a robot's linear move: the one that would arrive first
    cruises slower, so that both arrive together and the pose stays near the straight interpolation from where
    it is to the goal (an eye-in-hand camera turning towards a target it has not reached yet would look past it).
    """
    err_t = goal[:3, 3] - m.pose[:3, 3]
    err_r = matrix_to_rotvec(goal[:3, :3] @ m.pose[:3, :3].T)
    dist, ang = float(np.linalg.norm(err_t)), float(np.linalg.norm(err_r))
    t_go = max(dist / lim.v_max, ang / lim.w_max)
    v_cruise = lim.v_max if t_go < _EPS else dist / t_go
    w_cruise = lim.w_max if t_go < _EPS else ang / t_go
    v = _limited_velocity(err_t, m.v, v_cruise, lim.v_max, lim.a_max, dt)
    w = _limited_velocity(err_r, m.w, w_cruise, lim.w_max, lim.alpha_max, dt)
    R = rotvec_to_matrix(w * dt) @ m.pose[:3, :3]
    return Motion(transform(R, m.pose[:3, 3] + v * dt), v, w)


def trapezoid_time(dist: float, v_max: float, a_max: float) -> float:
    """How long a move of ``dist`` from rest to rest takes at most ``v_max`` and ``a_max`` (s)."""
    if dist <= 0.0:
        return 0.0
    if dist <= v_max * v_max / a_max:
        return 2.0 * math.sqrt(dist / a_max)
    return dist / v_max + v_max / a_max


def segment_distance(p: FloatArray, a: FloatArray, b: FloatArray) -> float:
    """Distance of point ``p`` from the segment a-b."""
    ab = b - a
    n2 = float(np.dot(ab, ab))
    s = 0.0 if n2 < _EPS else min(1.0, max(0.0, float(np.dot(p - a, ab)) / n2))
    return float(np.linalg.norm(p - (a + s * ab)))


def axis_tilt(T_base_cam: FloatArray, axis: tuple[float, float, float]) -> float:
    """Angle (rad) between a camera's optical axis (its z axis, base frame) and the direction ``axis``."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    z = T_base_cam[:3, 2]
    return math.atan2(float(np.linalg.norm(np.cross(z, a))), float(np.dot(z, a)))


def in_box(p: FloatArray, lo: tuple[float, float, float], hi: tuple[float, float, float]) -> bool:
    return bool(np.all(p >= np.asarray(lo)) and np.all(p <= np.asarray(hi)))


# ---- schema conversion ----------------------------------------------------------------------
def pose_to_msg(T: FloatArray) -> Pose:
    q = quat_from_matrix(T[:3, :3])
    return Pose(Vector3(float(T[0, 3]), float(T[1, 3]), float(T[2, 3])), Quaternion(*q))


def pose_from_msg(p: Pose) -> FloatArray:
    o = p.orientation
    return transform(matrix_from_quat(o.x, o.y, o.z, o.w), np.array([p.position.x, p.position.y, p.position.z]))

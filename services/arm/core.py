"""Arm geometry and motion limiting: pure functions on 4x4 homogeneous poses (mm, radians).

Frames: ``T_a_b`` maps coordinates in frame ``b`` to frame ``a`` (so ``T_base_cam = T_base_tcp @
T_tcp_cam``). The camera frame is OpenCV's (x right, y down, z = optical axis forward). The eye's
gaze normal points out of the eye towards the camera.

The controller puts the camera on the gaze axis at the stand-off distance, looking back along it
(optical axis = reversed gaze normal), and keeps the camera's current roll about that axis. The generic rotation
and pose math (and the ``Pose`` message conversions) are in :mod:`services.common.transforms`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from services.common.transforms import FloatArray, invert, matrix_to_rotvec, rotvec_to_matrix, transform

_EPS = 1e-12


# ---- the controller -------------------------------------------------------------------------
class EyeInBase(NamedTuple):
    """The iris centre (mm) and unit gaze normal in the robot base frame."""

    center: FloatArray
    normal: FloatArray


def eye_in_base(T_base_cam: FloatArray, center_cam: FloatArray, normal_cam: FloatArray) -> EyeInBase:
    c = T_base_cam[:3, :3] @ np.asarray(center_cam, dtype=np.float64) + T_base_cam[:3, 3]
    n = T_base_cam[:3, :3] @ np.asarray(normal_cam, dtype=np.float64)
    return EyeInBase(c, n / np.linalg.norm(n))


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
                      dt: float, v_goal: FloatArray | None = None) -> FloatArray:
    """The goal's own velocity ``v_goal`` (if given) plus the velocity towards it, ``err`` away: at most
    ``v_cruise`` (<= v_max), slowing so it can stop in time, never overshooting within one tick; the sum changing
    by at most a_max*dt per tick and never above v_max."""
    dist = float(np.linalg.norm(err))
    if dist < _EPS:
        v_des = np.zeros(3)
    else:
        speed = min(v_cruise, math.sqrt(2.0 * a_max * dist), dist / dt)
        v_des = err * (speed / dist)
    if v_goal is not None:
        v_des = v_des + v_goal
    return _clip_norm(v_prev + _clip_norm(v_des - v_prev, a_max * dt), v_max)


def limit_step(m: Motion, goal: FloatArray, lim: Limits, dt: float,
               goal_velocity: tuple[FloatArray, FloatArray] | None = None) -> Motion:
    """One control tick: move the commanded pose towards ``goal`` within the speed and acceleration limits.

    Translation and rotation are synchronized, as in a robot's linear move: the one that would arrive first
    cruises slower, so that both arrive together and the pose stays near the straight interpolation from where
    it is to the goal (an eye-in-hand camera turning towards a target it has not reached yet would look past it).
    ``goal_velocity`` (linear mm/s, angular rad/s in the base frame; :func:`pose_velocity`) is the goal's own
    motion, fed forward: a goal moving steadily is followed without the lag a stop-at-the-goal profile has (it
    moves at speed v only v^2 / 2 a_max behind it: 7 mm at 37 mm/s), and every limit still holds.
    """
    err_t = goal[:3, 3] - m.pose[:3, 3]
    err_r = matrix_to_rotvec(goal[:3, :3] @ m.pose[:3, :3].T)
    dist, ang = float(np.linalg.norm(err_t)), float(np.linalg.norm(err_r))
    t_go = max(dist / lim.v_max, ang / lim.w_max)
    v_cruise = lim.v_max if t_go < _EPS else dist / t_go
    w_cruise = lim.w_max if t_go < _EPS else ang / t_go
    v_goal, w_goal = (None, None) if goal_velocity is None else goal_velocity
    v = _limited_velocity(err_t, m.v, v_cruise, lim.v_max, lim.a_max, dt, v_goal)
    w = _limited_velocity(err_r, m.w, w_cruise, lim.w_max, lim.alpha_max, dt, w_goal)
    R = rotvec_to_matrix(w * dt) @ m.pose[:3, :3]
    return Motion(transform(R, m.pose[:3, 3] + v * dt), v, w)


def _shrink(v: FloatArray, dead: float) -> FloatArray:
    """``v`` shortened by ``dead`` (zero if shorter): a dead band with no step at its edge."""
    n = float(np.linalg.norm(v))
    return np.zeros(3) if n <= dead else v * (1.0 - dead / n)


def lead_pose(pose: FloatArray, velocity: tuple[FloatArray, FloatArray], lead_s: float, max_mm: float,
              max_rad: float, dead_mm_s: float = 0.0, dead_rad_s: float = 0.0) -> FloatArray:
    """``pose`` moved on by ``velocity`` (linear mm/s, angular rad/s in the base frame), less its dead bands (the
    goal's noise at rest), for ``lead_s``: at most ``max_mm`` and ``max_rad`` ahead of it."""
    v, w = velocity
    step_t = _clip_norm(_shrink(v, dead_mm_s) * lead_s, max_mm)
    step_r = _clip_norm(_shrink(w, dead_rad_s) * lead_s, max_rad)
    return transform(rotvec_to_matrix(step_r) @ pose[:3, :3], pose[:3, 3] + step_t)


def pose_velocity(before: FloatArray, after: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """The linear (mm/s) and angular (rad/s, base frame) velocity that takes pose ``before`` to ``after`` in
    ``dt`` seconds."""
    return ((after[:3, 3] - before[:3, 3]) / dt, matrix_to_rotvec(after[:3, :3] @ before[:3, :3].T) / dt)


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

"""Eye pose from the iris ellipse: pure geometry, no I/O.

Frames and conventions (docs/ARCHITECTURE.md §7): camera frame is OpenCV's (x right, y down, z forward),
positions in mm; a circle's ``normal`` points towards the camera side (out of the eye through
the pupil), so an iris facing the camera has ``normal ≈ (0, 0, -1)`` and ``normal · center < 0``.

Two pose methods:

- :func:`circle_poses_from_conic` / :func:`exact_pose`: the exact perspective pose of a circle of
  known radius from its image conic (Safaee-Rad et al. 1992; Chen et al. 2004). The back-projected
  cone ``X^T Q X = 0`` with ``Q = K^T C K`` has eigenvalues ``l1 >= l2 > 0 > l3`` (after fixing the
  conic's arbitrary sign). Then ``Q - l2 I`` is a pair of planes, so
  ``X^T Q X = l2 |X|^2 - (l1 - l3) (n1 . X)(n2 . X)`` with, in the eigenframe,
  ``n1,2 = (±sqrt((l1 - l2)/(l1 - l3)), 0, sqrt((l2 - l3)/(l1 - l3)))``. On a plane ``n1 . X = d``
  the cone meets a sphere through the origin, i.e. a circle: planes with normal n1 (or n2) are
  exactly the circular sections. Its centre is ``d (k n2 - (k m - 1) n1)`` with
  ``k = (l1 - l3) / (2 l2)``, ``m = n1 . n2``, and its radius gives ``|d| = r l2 / sqrt(-l1 l3)``.
  The sign of ``d`` puts the centre in front of the camera. Swapping n1 and n2 gives the second
  solution; when ``l1 == l2`` (a circle seen head-on, on the optical axis) both coincide.
- :func:`paper_pose`: the paper's weak-perspective formulas, converted to this frame (see there).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from services.common.anatomy import EYEBALL_RADIUS_MM, IRIS_RADIUS_MM
from services.common.geometry import (
    Ellipse,
    FloatArray,
    angle_between_deg,
    conic_to_ellipse,
    ellipse_points,
    ellipse_to_conic,
)
from services.common.transforms import interpolate

Rule = Literal["sclera", "continuity", "none"]


class PoseError(ValueError):
    """The input cannot give a pose (degenerate conic, bad ellipse, bad intrinsics)."""


@dataclass(frozen=True)
class CirclePose:
    """One solution: the circle's centre (mm, camera frame) and its unit normal (towards the camera)."""

    center: FloatArray
    normal: FloatArray


Candidates = tuple[CirclePose, CirclePose]


# --------------------------------------------------------------------------- exact perspective pose


def circle_poses_from_conic(C: FloatArray, K: FloatArray, radius_mm: float) -> Candidates:
    """The two poses of a circle of radius ``radius_mm`` whose image is the conic ``C`` (pixels).

    Raises :class:`PoseError` if ``C`` is not the image of a real ellipse in front of the camera.
    """
    if not radius_mm > 0:
        raise PoseError(f"radius_mm={radius_mm} must be positive")
    C = np.asarray(C, dtype=np.float64)
    if not np.linalg.det(C[:2, :2]) > 0:
        raise PoseError("conic is not the image of a real ellipse (it is a hyperbola or parabola)")
    Q = K.T @ C @ K
    Q = (Q + Q.T) / 2.0
    if not np.all(np.isfinite(Q)):
        raise PoseError("conic or intrinsics have a non-finite value")
    evals, evecs = np.linalg.eigh(Q)
    if np.count_nonzero(evals > 0) == 1:  # the conic's overall sign is arbitrary: want (+, +, -)
        evals, evecs = -evals[::-1], evecs[:, ::-1]
    l3, l2, l1 = evals  # ascending after eigh: l3 < 0 < l2 <= l1
    if not (l3 < 0 < l2 <= l1):
        raise PoseError(f"conic is not the image of a real ellipse (cone eigenvalues {evals})")
    V = evecs[:, [2, 1, 0]]  # columns: eigenvectors of l1, l2, l3
    span = l1 - l3
    h = math.sqrt(max(l1 - l2, 0.0) / span)
    g = math.sqrt(max(l2 - l3, 0.0) / span)
    dist = radius_mm * l2 / math.sqrt(-l1 * l3)
    k = span / (2.0 * l2)
    m = g * g - h * h  # n1 . n2
    return (
        _circle_solution(V, np.array([h, 0.0, g]), np.array([-h, 0.0, g]), dist, k, m),
        _circle_solution(V, np.array([-h, 0.0, g]), np.array([h, 0.0, g]), dist, k, m),
    )


def _circle_solution(V: FloatArray, n1: FloatArray, n2: FloatArray, dist: float, k: float, m: float) -> CirclePose:
    """Centre and normal of the circular section of the cone on the plane ``n1 . X = ±dist``."""
    n1c, n2c = V @ n1, V @ n2
    w = k * n2c - (k * m - 1.0) * n1c  # centre for d = 1
    if w[2] == 0.0:
        raise PoseError("circle centre lies in the camera plane")
    d = dist if w[2] > 0 else -dist
    normal = -math.copysign(1.0, d) * n1c  # normal . centre = -|d| < 0: faces the camera
    return CirclePose(center=d * w, normal=normal / np.linalg.norm(normal))


def exact_pose(e: Ellipse, K: FloatArray, radius_mm: float) -> Candidates:
    """:func:`circle_poses_from_conic` for an :class:`Ellipse` in (undistorted) pixels."""
    return circle_poses_from_conic(ellipse_to_conic(e), K, radius_mm)


def undistort_ellipse(e: Ellipse, K: FloatArray, D: FloatArray, n_points: int = 72) -> Ellipse:
    """The ellipse through the undistorted images of ``n_points`` points of ``e`` (OpenCV model ``D``).

    A circle projects to an exact ellipse only in undistorted pixels; this maps an ellipse fitted
    in the raw image there (exact up to the distortion's curvature over the ellipse).
    """
    pts = ellipse_points(e, n_points).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pts, K, np.asarray(D, dtype=np.float64), P=K)
    try:
        return conic_to_ellipse(fit_conic(np.asarray(und, dtype=np.float64).reshape(-1, 2)))
    except ValueError as exc:
        raise PoseError(f"undistorted {e} is not an ellipse: {exc}") from exc


def fit_conic(points: FloatArray) -> FloatArray:
    """Algebraic least-squares conic through (N >= 5, 2) points, in float64 (exact for exact points)."""
    mean = points.mean(axis=0)
    scale = float(np.sqrt(((points - mean) ** 2).sum(axis=1).mean())) or 1.0
    x, y = ((points - mean) / scale).T
    design = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=1)
    A, B, Cc, D, E, F = np.linalg.svd(design)[2][-1]
    conic_n = np.array([[A, B / 2, D / 2], [B / 2, Cc, E / 2], [D / 2, E / 2, F]])
    T = np.array([[1 / scale, 0, -mean[0] / scale], [0, 1 / scale, -mean[1] / scale], [0, 0, 1]])
    return np.asarray(T.T @ conic_n @ T, dtype=np.float64)


def undistort_point(p: tuple[float, float], K: FloatArray, D: FloatArray) -> tuple[float, float]:
    """One pixel through the inverse of the OpenCV distortion ``D`` (result in pixels of ``K``)."""
    und = cv2.undistortPoints(np.array([[p]], dtype=np.float64), K, np.asarray(D, dtype=np.float64), P=K)
    return float(und[0, 0, 0]), float(und[0, 0, 1])


# --------------------------------------------------------------------------- the paper's formulas


def paper_pose(e: Ellipse, K: FloatArray, radius_mm: float) -> Candidates:
    """The paper's weak-perspective pose, in the project's frame and normal convention.

    The paper's equations, with ``a``/``b`` the semi-axes and ``(pr_x, pr_y)`` the principal point::

        Ir_z = f_z Ir_R / a,   Ir_x = -Ir_z (p_x - pr_x) / f_x,   Ir_y = Ir_z (p_y - pr_y) / f_y
        theta = arccos(b / a),  n = [-sin(theta) cos(psi), -sin(theta) sin(psi), cos(theta)]
        d = |(Ir_x, Ir_y)|,  gamma = arctan(d / Ir_z),  l = [Ir_y / d, Ir_x / d, 0],
        n' = Rodrigues(n; l, gamma)

    How they are read here, and why:

    - Positions: ``Ir_x`` has its sign flipped, so the paper's position frame has x to the left
      (``x_cam = -Ir_x``, ``y_cam = Ir_y``, ``z_cam = Ir_z``).
    - ``psi`` must be the angle of the *minor* axis (OpenCV's RotatedRect angle when its width is the
      minor axis): a tilted circle foreshortens along its tilt direction, so the normal's image-plane
      component lies along the minor axis. With the major-axis angle the tilt would be 90° off. Here
      ``psi = angle_deg + 90°``, measured in image axes (x right, y down).
    - Normals: ``n_z = cos(theta) > 0`` for an iris facing the camera, so the normal's frame has z
      towards the camera: (x right, y down, z backwards) = ``diag(1, 1, -1)`` of the camera frame.
      In that frame ``l = [Ir_y, Ir_x, 0] / d = [y_cam, -x_cam, 0] / d`` is perpendicular to the
      offset, and rotating by ``gamma`` about it is exactly the rotation that turns the optical axis
      onto the line of sight ``(x, y, z) / |.|`` (the weak-perspective view direction) — the only
      reading under which the correction is a rotation towards the line of sight. So ``n'`` is
      computed as written in that frame and converted with ``n_cam = diag(1, 1, -1) n'``. (Checked
      on 3000 random views 100 mm away, tilts up to 45°: mean error 10.0° with this reading, 17.3°
      without the correction, 32.5° with the opposite rotation.)
    - ``f_z = (f_x + f_y) / 2`` as in the paper; the paper's "screen centre" is taken to be the
      principal point of ``K``.
    - The two candidates are ``±theta`` (mirrored tilt), as the ellipse alone cannot tell them apart.
    """
    if not (e.a >= e.b > 0) or not radius_mm > 0:
        raise PoseError(f"ellipse semi-axes a={e.a}, b={e.b} / radius {radius_mm} are not usable")
    fx, fy, px, py = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    ir_z = (fx + fy) / 2.0 * radius_mm / e.a
    ir_x = -ir_z * (e.cx - px) / fx
    ir_y = ir_z * (e.cy - py) / fy
    center = np.array([-ir_x, ir_y, ir_z])
    theta = math.acos(min(1.0, e.b / e.a))
    psi = math.radians(e.angle_deg + 90.0)
    d = math.hypot(ir_x, ir_y)
    gamma = math.atan2(d, ir_z)
    axis = np.array([ir_y / d, ir_x / d, 0.0]) if d > 0 else np.array([1.0, 0.0, 0.0])
    to_camera_frame = np.diag([1.0, 1.0, -1.0])
    poses = []
    for t in (theta, -theta):
        n = np.array([-math.sin(t) * math.cos(psi), -math.sin(t) * math.sin(psi), math.cos(t)])
        n = to_camera_frame @ _rodrigues(n, axis, gamma)
        poses.append(CirclePose(center=center, normal=n / np.linalg.norm(n)))
    return poses[0], poses[1]


def _rodrigues(v: FloatArray, axis: FloatArray, angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return v * c + np.cross(axis, v) * s + axis * float(axis @ v) * (1.0 - c)


# --------------------------------------------------------------------------- eyeball centre and gaze fusion


def mirror_normal(center_cam: FloatArray, normal_cam: FloatArray) -> FloatArray:
    """The other solution of a circle's pose from its image, given one: its normal reflected about the line of
    sight to the centre (within 0.06 deg of the exact second solution up to 35 deg off the line of sight and 25 mm
    off axis at 200 mm). Both solutions explain the same ellipse; only other cues tell them apart."""
    los = np.asarray(center_cam, dtype=np.float64) / np.linalg.norm(center_cam)
    n = np.asarray(normal_cam, dtype=np.float64)
    m = 2.0 * float(np.dot(n, los)) * los - n
    return np.asarray(m / np.linalg.norm(m), dtype=np.float64)


def view_tilt_sin(normal_cam: FloatArray, center_cam: FloatArray) -> float:
    """The sine of the angle between the normal and the line of sight to the centre (0: the iris faces the
    camera head-on, where the ellipse is a circle and both solutions meet)."""
    los = np.asarray(center_cam, dtype=np.float64) / np.linalg.norm(center_cam)
    return float(np.linalg.norm(np.cross(np.asarray(normal_cam, dtype=np.float64), los)))


def normal_sigma(normal_cam: FloatArray, center_cam: FloatArray, a_px: float, axis_sigma_px: float) -> float:
    """The expected error (rad) of a normal measured from an iris ellipse of semi-major axis ``a_px`` whose axes
    are known to ``axis_sigma_px``: the tilt comes from ``b / a = cos(tilt)``, known to ``s = sqrt(2) sigma / a``,
    so its error is ``s / sin(tilt)``, at most ``sqrt(2 s)`` head-on, where the ellipse hardly changes with the
    tilt (a 40 px iris known to 0.2 px: 6.9 deg head-on, 2.4 deg at 10 deg, 0.8 deg at 30 deg)."""
    s = math.sqrt(2.0) * axis_sigma_px / max(a_px, 1.0)
    return min(math.sqrt(2.0 * s), s / max(view_tilt_sin(normal_cam, center_cam), 1e-9))


def fuse_directions(a: FloatArray, var_a: float, b: FloatArray, var_b: float) -> FloatArray:
    """Two unit vectors' inverse-variance weighted mean (small angles), normalized."""
    m = (np.asarray(a, dtype=np.float64) * var_b + np.asarray(b, dtype=np.float64) * var_a) / (var_a + var_b)
    return np.asarray(m / np.linalg.norm(m), dtype=np.float64)


def to_world(T_world_cam: FloatArray, p_cam: FloatArray) -> FloatArray:
    """A point from the camera frame to the world frame."""
    return np.asarray(T_world_cam[:3, :3] @ p_cam + T_world_cam[:3, 3], dtype=np.float64)


def to_camera(T_world_cam: FloatArray, p_world: FloatArray) -> FloatArray:
    """A point from the world frame to the camera frame."""
    return np.asarray(T_world_cam[:3, :3].T @ (p_world - T_world_cam[:3, 3]), dtype=np.float64)


@dataclass(frozen=True)
class EyeballParams:
    """The tracked eyeball centre (see :func:`update_eyeball`) and the gaze fusion (:func:`fuse_gaze`).

    ``process_mm2_s``: how fast the centre's variance grows while unobserved (the
    head may move; mm^2/s);
    ``axis_sigma_px`` / ``axis_floor_px``: how well a fit that does not report its residual knows the ellipse's
    semi-axes, and the least error granted to one that does (px; the normal's error follows from it, see
    :func:`normal_sigma` and :func:`axis_sigma_px`);
    ``center_sigma_mm``: the iris centre's error across the line of sight; ``gate_sigmas``: the normal and the
    direction from the tracked centre are fused only when they agree within this many combined sigmas (plus
    ``gate_floor_deg``), else the normal alone is used and the confidence says so; ``outlier_sigmas`` /
    ``outlier_floor_mm``: a sample that far from the tracked centre is left out, unless ``outlier_reset`` in a row
    are and agree with each other (then the tracked centre was wrong and they start it anew); ``memory_s``: the
    centre outlives the ambiguity's own history (a blink, an instrument across the eye) by this long, then
    is forgotten."""

    process_mm2_s: float = 0.001
    axis_sigma_px: float = 0.2
    axis_floor_px: float = 0.2
    support_power: float = 2.0
    center_sigma_mm: float = 0.05
    gate_sigmas: float = 4.0
    gate_floor_deg: float = 1.0
    outlier_sigmas: float = 4.0
    outlier_floor_mm: float = 1.0
    outlier_reset: int = 5
    memory_s: float = 5.0


@dataclass(frozen=True)
class Eyeball:
    """An eyeball centre in the world frame (mm), its variance (mm^2), when it was last updated (s), how many
    samples in a row it has left out as outliers, and those outliers' own running estimate (``pending``: where the
    centre is if they are right)."""

    center: FloatArray
    var: float
    t_s: float
    outliers: int = 0
    pending: Eyeball | None = None

    def at(self, t_s: float, p: EyeballParams) -> Eyeball:
        """The centre as expected at ``t_s``: where it was, its variance grown by the process noise."""
        return Eyeball(self.center, self.var + p.process_mm2_s * max(0.0, t_s - self.t_s), t_s, self.outliers,
                       self.pending)


def _agrees(a: Eyeball, b: Eyeball, p: EyeballParams) -> bool:
    """Two centres within ``outlier_sigmas`` combined sigmas plus ``outlier_floor_mm`` of each other."""
    return float(np.linalg.norm(a.center - b.center)) <= \
        p.outlier_sigmas * math.sqrt(a.var + b.var) + p.outlier_floor_mm


def _fold(prior: Eyeball, sample: Eyeball, t_s: float) -> Eyeball:
    """The Kalman update of a centre that stays put by one sample."""
    gain = prior.var / (prior.var + sample.var)
    return Eyeball(prior.center + gain * (sample.center - prior.center), (1.0 - gain) * prior.var, t_s)


def update_eyeball(ball: Eyeball | None, sample: Eyeball | None, t_s: float, p: EyeballParams) -> Eyeball | None:
    """Fold a sample into the tracked centre (a Kalman update of a point that stays put, up to process noise); a
    sample farther than ``outlier_sigmas`` combined sigmas plus ``outlier_floor_mm`` from it (a mis-fit, a lid
    over the limbus) is left out. The centre starts anew only from ``outlier_reset`` outliers in a row that agree
    with each other (the head moved, or the tracked centre came from a wrong pick): the scattered mis-fits of a
    blink or an instrument crossing the limbus never replace it."""
    if sample is None:
        return ball
    if ball is None:
        return sample
    prior = ball.at(t_s, p)
    if _agrees(prior, sample, p):
        return _fold(prior, sample, t_s)
    pending = prior.pending.at(t_s, p) if prior.pending is not None else None
    if pending is None or not _agrees(pending, sample, p):
        return Eyeball(prior.center, prior.var, t_s, 1, sample)  # a new run of outliers
    pending = _fold(pending, sample, t_s)
    if prior.outliers + 1 >= p.outlier_reset:  # they keep agreeing with each other, not with it: it was wrong
        return pending
    return Eyeball(prior.center, prior.var, t_s, prior.outliers + 1, pending)


@dataclass(frozen=True)
class Gaze:
    """The gaze normal to report (camera frame), its expected error (rad), whether the tracked eyeball centre
    took part (``fused``) or disagreed with the ellipse's normal (``disagree``), the ellipse normal's own
    expected error (``ellipse_sigma_rad``) and that of the direction from the tracked eyeball centre
    (``direction_sigma_rad``; infinite without one)."""

    normal: FloatArray
    sigma_rad: float
    fused: bool
    disagree: bool
    ellipse_sigma_rad: float
    direction_sigma_rad: float = math.inf
    direction: FloatArray | None = None
    """the unit direction from the tracked eyeball centre to the iris centre (camera frame), when there is one"""

    @property
    def unresolved(self) -> bool:
        """The two disagree and the ellipse's normal is the less sure of them (a near-frontal view, where a lid
        or an edge nudging the ellipse's axes by a fraction of a pixel tilts its normal by degrees): the normal
        alone would be reported, and nothing says it is the right one."""
        return self.disagree and self.ellipse_sigma_rad > self.direction_sigma_rad


def axis_sigma_px(residual_px: float, inliers: int, default_px: float, floor_px: float, support: float = 0.0,
                  support_power: float = 0.0, support_floor: float = 0.2) -> float:
    """How well a fit knows its ellipse's semi-axes (px): ``2 residual / sqrt(inliers)`` from the fit's own edge
    residual and inlier count, at least ``floor_px`` (blur, a limbus that is not a perfect circle); ``default_px``
    when the fit does not say (no inliers or no residual reported). Divided by ``support ** support_power`` (the
    share of the limbus the fit saw, at least ``support_floor``; 0: not reported, no change): the edge residual
    says how well the seen arcs fit, not how well they fix the rest -- a lid half over the limbus (a blink), an
    instrument across it leave the minor axis, and so the tilt, extrapolated."""
    if inliers < 5 or not (math.isfinite(residual_px) and residual_px > 0):
        sigma = default_px
    else:
        sigma = max(floor_px, 2.0 * residual_px / math.sqrt(inliers))
    return partly_seen_sigma(sigma, support, support_power, support_floor)


def partly_seen_sigma(sigma_px: float, support: float, support_power: float, support_floor: float = 0.2) -> float:
    """An axis error ``sigma_px`` divided by ``support ** support_power`` (the share of the limbus the fit saw, at
    least ``support_floor``; 0: not reported, unchanged): see :func:`axis_sigma_px`."""
    if support > 0.0 and support_power > 0.0:
        return sigma_px / max(min(support, 1.0), support_floor) ** support_power
    return sigma_px


def relative_support(state: tuple[float, float] | None, support: float, t_s: float,
                     memory_s: float) -> tuple[float, tuple[float, float] | None]:
    """``support`` against the reference ``state`` = (stamp, share): the most the recent fits saw, which decays
    towards each new one with time constant ``memory_s``; returns (``support`` / reference, the new state). 0 (not
    reported) leaves the state and returns 0; a later fit that saw more raises the reference at once."""
    if support <= 0.0:
        return 0.0, state
    if state is None or t_s < state[0]:
        return 1.0, (t_s, support)
    fade = math.exp(-max(t_s - state[0], 0.0) / memory_s) if memory_s > 0 else 0.0
    ref = max(support, support + (state[1] - support) * fade)
    return support / ref, (t_s, ref)


def limbus_settled(disturbed_s: float | None, t_s: float, disturbed: bool,
                   settle_s: float) -> tuple[bool, float | None]:
    """Whether the limbus has been seen undisturbed for ``settle_s`` up to this frame at ``t_s``: no fit missing it
    and none seeing markedly less of it than the recent ones (``disturbed``: the caller's test) since
    ``disturbed_s``, the last time one did (None: never). Returns (settled, the new ``disturbed_s``). A blink's lid
    biases the fits for a few frames around the ones it visibly cuts (in a closed-loop run the frame after a lid
    reopened saw 98 % of the limbus, its minor axis 0.5 px short: a 7 deg tilt in a head-on view). A time that went
    back starts anew."""
    if disturbed:
        return False, t_s
    if disturbed_s is None or t_s < disturbed_s:
        return True, None
    return t_s - disturbed_s >= settle_s, disturbed_s


def fuse_gaze(center_cam: FloatArray, normal_cam: FloatArray, a_px: float, ball: Eyeball | None,
              T_world_cam: FloatArray, depth_mm: float, p: EyeballParams, axis_px: float | None = None) -> Gaze:
    """The ellipse's normal fused with the direction from the tracked eyeball centre to the iris centre, by their
    expected errors: near frontal views, where the ellipse hardly tells its tilt, the eyeball centre's direction
    leads; from oblique views the normal does. Without a tracked centre, or when the two disagree beyond the gate,
    the normal alone. ``axis_px``: the fit's axis error (default ``p.axis_sigma_px``)."""
    sigma_n = normal_sigma(normal_cam, center_cam, a_px, p.axis_sigma_px if axis_px is None else axis_px)
    if ball is None:
        return Gaze(normal_cam, sigma_n, False, False, sigma_n)
    from_ball = center_cam - to_camera(T_world_cam, ball.center)
    dist = float(np.linalg.norm(from_ball))
    if not dist > 0.5 * depth_mm:
        return Gaze(normal_cam, sigma_n, False, True, sigma_n)
    direction = from_ball / dist
    var_dir = (ball.var + p.center_sigma_mm**2) / dist**2
    combined = math.sqrt(sigma_n**2 + var_dir)
    angle = math.radians(angle_between_deg(normal_cam, direction))
    if angle > p.gate_sigmas * combined + math.radians(p.gate_floor_deg):
        return Gaze(normal_cam, sigma_n, False, True, sigma_n, math.sqrt(var_dir), direction)
    fused = fuse_directions(normal_cam, sigma_n**2, direction, var_dir)
    return Gaze(fused, math.sqrt(sigma_n**2 * var_dir / (sigma_n**2 + var_dir)), True, False, sigma_n,
                math.sqrt(var_dir), direction)


@dataclass(frozen=True)
class Residuals:
    """The running, inverse-variance weighted mean of the normals' differences from the tracked centre's direction
    (world frame, small angles): ``sum_w`` of the weights ``1 / sigma_n^2``, ``sum_wr`` of the weighted differences,
    at ``t_s``, since ``t0_s``, against the tracked centre last at ``centre`` (world frame, mm)."""

    sum_w: float
    sum_wr: FloatArray
    t_s: float
    t0_s: float
    centre: FloatArray


def update_residuals(state: Residuals | None, normal_w: FloatArray, direction_w: FloatArray, sigma_n: float,
                     t_s: float, memory_s: float, centre: FloatArray, restart_mm: float) -> Residuals:
    """Fold one frame's ``normal - direction`` (both unit, world frame; the direction from the tracked centre at
    ``centre``) in, weighted by ``1 / sigma_n^2``; what came before fades with time constant ``memory_s``. A
    centre more than ``restart_mm`` from the one before (the centre started anew), or time going back, starts the
    average anew: the old differences were taken against another centre."""
    w = 1.0 / max(sigma_n, 1e-6) ** 2
    r = np.asarray(normal_w, dtype=np.float64) - np.asarray(direction_w, dtype=np.float64)
    c = np.asarray(centre, dtype=np.float64)
    if state is None or t_s < state.t_s or float(np.linalg.norm(c - state.centre)) > restart_mm:
        return Residuals(w, w * r, t_s, t_s, c)
    fade = math.exp(-(t_s - state.t_s) / memory_s)
    return Residuals(fade * state.sum_w + w, fade * state.sum_wr + w * r, t_s, state.t0_s, c)


def centre_biased(state: Residuals, direction_sigma: float, sigmas: float, least_s: float = 0.0,
                  floor_rad: float = 0.0) -> bool:
    """Whether the normals, averaged, lie further from the tracked centre's direction than their averaged noise
    (``1 / sqrt(sum_w)``), the centre's own error (``direction_sigma``, rad) and ``floor_rad`` (what neither says:
    the camera pose's timing while it moves, the model) explain, by ``sigmas``: a centre
    that is off (learnt from a wrong pick, a moved head) and that frontal views, each within the fusion's wide gate,
    would otherwise follow for good. A right centre's differences average out. Not before ``least_s`` of them."""
    if state.t_s - state.t0_s < least_s:
        return False
    mean = state.sum_wr / state.sum_w
    return float(np.linalg.norm(mean)) > sigmas * math.sqrt(1.0 / state.sum_w + direction_sigma**2 + floor_rad**2)


def coin_flip(choice: Choice, gaze: Gaze, other: CirclePose, a_px: float, ball: Eyeball | None,
              T_world_cam: FloatArray, depth_mm: float, p: EyeballParams, axis_px: float | None, min_margin: float,
              frontal_deg: float) -> bool:
    """Whether the pick is a coin flip that matters: less sure than ``min_margin``, and the other candidate, fused
    alike (see :func:`fuse_gaze`: a pick that the tracked eyeball centre outweighs costs little), would move the
    reported gaze by ``max(frontal_deg, 3 gaze sigma)`` or more."""
    if choice.margin >= min_margin:
        return False
    alt = fuse_gaze(other.center, other.normal, a_px, ball, T_world_cam, depth_mm, p, axis_px)
    return angle_between_deg(gaze.normal, alt.normal) >= max(frontal_deg, 3.0 * math.degrees(gaze.sigma_rad))


def gaze_confidence(gaze: Gaze) -> float:
    """The gaze's share of the confidence (how likely the pose is right): halved when the ellipse's normal and the
    tracked eyeball centre disagree (one of them is wrong: a mis-fit or a moved head). How precise the gaze is
    is reported apart (``Gaze.sigma_rad``)."""
    return 0.5 if gaze.disagree else 1.0


def camera_pose_at(history: Sequence[tuple[int, FloatArray]], stamp_ns: int, max_gap_ns: int) -> FloatArray | None:
    """The camera's pose (world frame) at ``stamp_ns`` from a stamp-ordered history of reported poses: interpolated
    between the two reports around it when they are at most ``max_gap_ns`` apart, else the nearest report within
    ``max_gap_ns``; None when no report is that near (the camera's pose at that time is unknown)."""
    if not history:
        return None
    stamps = [s for s, _ in history]
    i = bisect.bisect_left(stamps, stamp_ns)
    if i < len(stamps) and stamps[i] == stamp_ns:
        return history[i][1]
    if 0 < i < len(stamps) and stamps[i] - stamps[i - 1] <= max_gap_ns:
        s = (stamp_ns - stamps[i - 1]) / (stamps[i] - stamps[i - 1])
        return interpolate(history[i - 1][1], history[i][1], s)
    near = [j for j in (i - 1, i) if 0 <= j < len(stamps) and abs(stamps[j] - stamp_ns) <= max_gap_ns]
    if not near:
        return None
    return history[min(near, key=lambda j: abs(stamps[j] - stamp_ns))][1]


# --------------------------------------------------------------------------- ambiguity


def implied_eyeball_center(
    center: FloatArray, normal: FloatArray, eyeball_radius_mm: float, iris_radius_mm: float
) -> FloatArray:
    """Eyeball centre behind the iris: ``center - sqrt(R^2 - r^2) * normal`` (≈10.45 mm for 12, 5.9)."""
    if not eyeball_radius_mm > iris_radius_mm > 0:
        raise PoseError(f"need eyeball radius {eyeball_radius_mm} > iris radius {iris_radius_mm} > 0")
    depth = math.sqrt(eyeball_radius_mm**2 - iris_radius_mm**2)
    return np.asarray(center, dtype=np.float64) - depth * np.asarray(normal, dtype=np.float64)


@dataclass(frozen=True)
class Choice:
    """Which candidate was taken, by which rule, and how clearly.

    ``margin`` in [0, 1]: for "sclera", ``(d_other - d_chosen) / |p_0 - p_1|`` with ``d`` the pixel
    distances from the sclera centre to the projected eyeball centres ``p_i`` (0 = equidistant,
    1 = at the chosen ``p_i`` or beyond it on the line through both); for "continuity", the same with
    angles to the previous normal; 0 for "none". ``separation_deg`` is the angle between the two
    candidate normals.
    """

    pose: CirclePose
    index: int
    rule: Rule
    margin: float
    separation_deg: float


def choose_solution(
    candidates: Candidates,
    sclera_center_px: tuple[float, float] | None,
    K: FloatArray,
    previous_normal: FloatArray | None,
    *,
    eyeball_radius_mm: float = EYEBALL_RADIUS_MM,
    iris_radius_mm: float = IRIS_RADIUS_MM,
    frontal_deg: float = 5.0,
    min_separation_px: float = 4.0,
) -> Choice:
    """Resolve the two-fold ambiguity.

    Sclera rule: take the candidate whose implied eyeball centre projects closest to the sclera
    centre. It cannot tell when the normals are within ``frontal_deg`` (near frontal) or the two
    projected eyeball centres are within ``min_separation_px``; then, or without a sclera centre,
    take the candidate closest to ``previous_normal`` ("continuity"), else the first ("none").
    """
    separation = angle_between_deg(candidates[0].normal, candidates[1].normal)
    eyeballs = [implied_eyeball_center(c.center, c.normal, eyeball_radius_mm, iris_radius_mm) for c in candidates]
    seen = _sclera_distances(eyeballs, separation, sclera_center_px, K, frontal_deg, min_separation_px)
    if seen is not None:
        d0, d1, spread = seen
        return _decide(candidates, [d0, d1], spread, "sclera", separation)
    if previous_normal is not None:
        angles = [angle_between_deg(c.normal, previous_normal) for c in candidates]
        return _decide(candidates, angles, separation, "continuity", separation)
    return Choice(candidates[0], 0, "none", 0.0, separation)


def _sclera_distances(eyeballs: Sequence[FloatArray], separation_deg: float,
                      sclera_center_px: tuple[float, float] | None, K: FloatArray, frontal_deg: float,
                      min_separation_px: float) -> tuple[float, float, float] | None:
    """Pixel distances from the sclera centre to the two candidates' projected eyeball centres, and the spread
    between those; None where the sclera cannot tell the candidates apart (no sclera centre, normals within
    ``frontal_deg``, projected centres within ``min_separation_px``)."""
    if sclera_center_px is None or separation_deg < frontal_deg:
        return None
    p0, p1 = (_project(e, K) for e in eyeballs)
    spread = float(np.linalg.norm(p0 - p1))
    if spread < min_separation_px:
        return None
    s = np.asarray(sclera_center_px, dtype=np.float64)
    return float(np.linalg.norm(p0 - s)), float(np.linalg.norm(p1 - s)), spread


def _decide(candidates: Candidates, costs: list[float], spread: float, rule: Rule, separation: float) -> Choice:
    i = int(np.argmin(costs))
    margin = (costs[1 - i] - costs[i]) / spread if spread > 0 else 0.0
    return Choice(candidates[i], i, rule, float(min(1.0, max(0.0, margin))), separation)


@dataclass(frozen=True)
class AmbiguityParams:
    """Settings of :func:`track_ambiguity`.

    ``sclera_sigma_frac``: the sclera centre's uncertainty as a fraction of the iris ellipse's semi-major axis
    (px); ``evidence_clip``: the most one frame's sclera centre can add to the log-odds (so a few frames with
    a wrong sclera box cannot flip a long-held choice); ``memory``: the log-odds kept per frame that brings new
    sclera evidence (so consistent evidence overturns a wrong start within a few frames); ``max_log_odds``:
    the most certainty kept; ``timeout_s``: the history is forgotten after this long without a pose.
    ``eyeball_sigma_mm`` / ``eyeball_evidence_clip``: the eyeball centre stays put in the world frame while the
    eye turns (and the camera moves: the world is the robot's base when the camera's pose is known, else the
    camera's own frame); the candidate whose implied eyeball centre is nearer the tracked one (see
    :class:`Eyeball`, updated only while the choice is surer than ``eyeball_update_log_odds`` and the two
    candidates' centres are more than ``eyeball_update_apart_mm`` apart, so that an unsure stretch -- a frontal
    crossing -- cannot drag it after the wrong track, and the chosen candidate's centre stayed where its track
    predicted it, within ``eyeball_update_step_mm`` or two of its own sigmas: a lid half over the limbus, a
    mis-fit, a wrong track that moves while the eye turns teach it nothing; nor does a frame given with ``learn``
    false: a lid still moving over the limbus, see :func:`limbus_settled`) gains up to this much log-odds
    per frame (``eyeball_sigma_mm`` the spread of a candidate's centre about the tracked one). It decides near
    frontal views, where a sclera box off by a few pixels points to the wrong candidate, and is clipped below
    ``evidence_clip`` so that a consistent sclera centre still corrects a wrong start.

    **How sure the pick is** (``Choice.margin``, what the confidence and the coin-flip test use) is counted apart
    from the log-odds that make it, because the cues persist: a sclera box's error (a drape over part of the eye,
    the lids, the detector's own bias) is the same in every frame while the eye and the camera hold still, and a
    tracked centre learnt from such picks repeats them. Summed, a thousand frames of one biased box would make a
    wrong pick certain. So the certainty is the sclera's evidence with its sigma grown by the box's own persistent
    bias (``sclera_bias_frac`` of the semi-major axis: the real detector's boxes are 0.2-0.25 of it off the
    annotated eye region, and a drape over the rendered surgical eye put one 0.56 off, towards the mirror
    solution's eyeball centre), clipped to ``certainty_clip`` and averaged over the recent frames (weights
    ``memory``), never summed; plus the tracked centre's evidence (averaged alike) only as far as it has been
    **proven**: when the centre was learnt, the other candidate's centre was seen too; if the learnt one is the
    true eyeball centre, later views (the eye turned, the camera moved) keep showing a candidate there, and the
    other place empties; if it was the mirror's, the true centre stays where the other candidate was. The proof is
    ``(min_i |c_i - o|^2 - min_i |c_i - b|^2) / (2 s^2)`` (``c_i`` the candidates' centres, ``b`` the tracked
    centre, ``o`` the other one, ``s`` from ``proof_sigma_mm``, the centre's variance and the normals' error),
    averaged like the cues, less ``proof_deadzone``; the most it has reached, up to ``certainty_clip``, bounds the
    centre's say; gone below ``-proof_deadzone`` it is evidence for the candidate nearest the other place. A still
    eye under a still camera proves nothing, and its pick stays only as sure as one frame of the sclera says.
    ``ball``: the tracked centre's noise model."""

    eyeball_radius_mm: float = EYEBALL_RADIUS_MM
    iris_radius_mm: float = IRIS_RADIUS_MM
    frontal_deg: float = 5.0
    min_separation_px: float = 4.0
    sclera_sigma_frac: float = 0.25
    sclera_bias_frac: float = 0.5
    evidence_clip: float = 2.0
    memory: float = 0.9
    max_log_odds: float = 12.0
    timeout_s: float = 0.5
    eyeball_sigma_mm: float = 1.5
    eyeball_evidence_clip: float = 1.0
    eyeball_update_log_odds: float = 2.0
    eyeball_update_apart_mm: float = 2.0
    eyeball_update_step_mm: float = 1.0
    proof_sigma_mm: float = 0.25
    proof_deadzone: float = 1.0
    certainty_clip: float = 8.0
    ball: EyeballParams = field(default_factory=lambda: EyeballParams())

    @property
    def depth_mm(self) -> float:
        """How far the eyeball centre lies behind the iris centre."""
        return math.sqrt(self.eyeball_radius_mm**2 - self.iris_radius_mm**2)


@dataclass(frozen=True)
class Averaged:
    """A persistent cue's running mean (log-odds for the first track, ``eyeballs[0]``, unless said otherwise) and the
    weight of the frames in it."""

    mean: float = 0.0
    weight: float = 0.0

    def flipped(self, flip: bool, trust: float) -> Averaged:
        """As seen with the tracks swapped (``flip``), faded by ``trust`` (how clearly the frame's candidates continue
        the tracks: unclear, which track it spoke for is unknown)."""
        return Averaged(trust * (-self.mean if flip else self.mean), trust * self.weight)

    def add(self, value: float, memory: float) -> Averaged:
        w = memory * self.weight
        return Averaged((w * self.mean + value) / (w + 1.0), w + 1.0)


@dataclass(frozen=True)
class Proof:
    """What shows the tracked eyeball centre is the true one (see :class:`AmbiguityParams`): the other candidate's
    centre when it was learnt (world frame), the test's running mean, and the most that mean has reached (less
    the dead zone, at least 0)."""

    other: FloatArray
    test: Averaged = Averaged()
    earned: float = 0.0

    def step(self, eyeballs: Sequence[FloatArray], near_ball_mm2: float, sigma2_mm2: float,
             p: AmbiguityParams) -> Proof:
        """One frame's test: ``near_ball_mm2`` the squared distance from the tracked centre to the nearer candidate
        centre, ``sigma2_mm2`` the test's variance."""
        near_other = min(float(np.sum((e - self.other) ** 2)) for e in eyeballs)
        test = self.test.add((near_other - near_ball_mm2) / (2.0 * sigma2_mm2), p.memory)
        return Proof(self.other, test, max(self.earned, min(p.certainty_clip, test.mean - p.proof_deadzone)))


@dataclass(frozen=True)
class AmbiguityState:
    """The two solution tracks, followed by their implied eyeball centres (mm, world frame), the log-odds that
    the first (``eyeballs[0]``) is the true one, and which one was taken, at time ``t_s``."""

    t_s: float
    eyeballs: tuple[FloatArray, FloatArray]
    log_odds: float
    chosen: int
    rates: tuple[FloatArray, FloatArray]
    """how fast each track's eyeball centre moves (mm/s): through a frontal view the two tracks meet, and the
    mirror solution's keeps moving while the true one's stays put"""
    eyeball: Eyeball | None
    """the tracked eyeball centre (world frame); None until a choice is sure"""
    sclera: Averaged = Averaged()
    """the sclera centre's evidence, averaged"""
    still: Averaged = Averaged()
    """the tracked eyeball centre's evidence as far as it is proven, averaged"""
    proof: Proof | None = None
    """how far the tracked eyeball centre is proven (with it)"""


def track_ambiguity(state: AmbiguityState | None, candidates: Candidates, sclera_center_px: tuple[float, float] | None,
                    K: FloatArray, a_px: float, t_s: float, p: AmbiguityParams,
                    T_world_cam: FloatArray | None = None, axis_px: float | None = None,
                    learn: bool = True) -> tuple[Choice, AmbiguityState]:
    """Resolve the two-fold ambiguity over time: a sequential test between the two solution tracks.

    Each frame's candidates are matched to the two tracks by their implied eyeball centres (in the world frame,
    ``T_world_cam`` the camera's pose in it at the frame's time; default: the camera's frame), each predicted at
    its track's rate: the two tracks meet in a frontal view, after which the true eyeball centre stays put and
    the mirror solution's keeps moving. Where the matching is unclear (the centres within about two
    ``eyeball_sigma_mm``) the carried log-odds fade in proportion, and the tracked eyeball centre decides.
    The sclera centre adds evidence to the log-odds of the tracks: ``(d_1^2 - d_0^2) / (2 sigma^2)`` with
    ``d_i`` its pixel distance to each candidate's projected eyeball centre and ``sigma = sclera_sigma_frac *
    a_px``, weighted by ``min(1, (spread / 2 sigma)^2)`` (the spread between the two projected eyeball centres:
    near frontal views a biased box would otherwise add up to a flip) and clipped to ``evidence_clip``; it is
    used only where it can tell the candidates apart (as in :func:`choose_solution`). The tracked eyeball
    centre adds the same kind of evidence in mm (``eyeball_sigma_mm`` and the centre's own variance, clipped to
    ``eyeball_evidence_clip``). With no history the first frame decides as :func:`choose_solution` does without
    a previous normal.

    ``Choice.rule`` is "sclera" when this frame's sclera agrees with the decision and outweighs the eyeball
    centre's evidence, "continuity" when the track's history carries it, "none" when nothing decides
    (candidate 0; with history but no evidence yet, the track taken before); ``margin = tanh(c / 2)`` (the
    posterior's 2p - 1) with ``c`` the certainty for the pick (:class:`AmbiguityParams`; 0 where it does not back
    the pick).
    """
    T = np.eye(4) if T_world_cam is None else T_world_cam
    cam_eyeballs = tuple(implied_eyeball_center(c.center, c.normal, p.eyeball_radius_mm, p.iris_radius_mm)
                         for c in candidates)
    eyeballs = tuple(to_world(T, e) for e in cam_eyeballs)
    separation = angle_between_deg(candidates[0].normal, candidates[1].normal)
    prior, followed = 0.0, None  # followed: the candidate on the track taken last time
    sclera_avg, still_avg, proof = Averaged(), Averaged(), None
    predicted: tuple[FloatArray, FloatArray] | None = None  # where each candidate's track expected its centre
    ball: Eyeball | None = None
    rates = (np.zeros(3), np.zeros(3))
    dt = 0.0 if state is None else t_s - state.t_s
    # a frame stamped like the last one (a camera that repeats its exposure time) or a little before it (out of
    # order) continues the history: only a gap longer than ``timeout_s`` forgets it
    if state is not None and -p.timeout_s <= dt <= p.timeout_s:
        a, b = (e + r * dt for e, r in zip(state.eyeballs, state.rates, strict=True))  # constant-rate prediction
        same = float(np.linalg.norm(eyeballs[0] - a) + np.linalg.norm(eyeballs[1] - b))
        swap = float(np.linalg.norm(eyeballs[0] - b) + np.linalg.norm(eyeballs[1] - a))
        order = (0, 1) if same <= swap else (1, 0)  # the state's track that each candidate continues
        predicted = ((a, b)[order[0]], (a, b)[order[1]])
        # near a frontal view the two tracks are too close to tell apart: what the log-odds knew about which is
        # which fades with how clearly this frame's matching is decided
        trust = min(1.0, abs(same - swap) / (2.0 * p.eyeball_sigma_mm))
        prior = trust * (state.log_odds if order[0] == 0 else -state.log_odds)
        sclera_avg = state.sclera.flipped(order[0] != 0, trust)
        still_avg = state.still.flipped(order[0] != 0, trust)
        followed = order.index(state.chosen)
        if dt > 1e-4:
            r0, r1 = (0.5 * state.rates[k] + 0.5 * (e - state.eyeballs[k]) / dt
                      for e, k in zip(eyeballs, order, strict=True))
            rates = (r0, r1)
        else:
            rates = (state.rates[order[0]], state.rates[order[1]])
    if state is not None and state.eyeball is not None and abs(t_s - state.eyeball.t_s) <= p.ball.memory_s:
        ball = state.eyeball.at(t_s, p.ball)  # it outlives the tracks' history: the eyeball stays put
        proof = state.proof
    axis = p.ball.axis_sigma_px if axis_px is None else axis_px
    # a candidate's centre is known to its normal's error times the eyeball depth: the less sure of the two counts
    centre_var = max(p.depth_mm * normal_sigma(c.normal, c.center, a_px, axis) for c in candidates) ** 2
    still = 0.0  # evidence from the eyeball centre staying where it was
    if ball is not None:
        e0, e1 = (float(np.sum((e - ball.center) ** 2)) for e in eyeballs)
        if proof is not None and learn:
            proof = proof.step(eyeballs, min(e0, e1), p.proof_sigma_mm**2 + centre_var + ball.var, p)
        raw = (e1 - e0) / (2.0 * (p.eyeball_sigma_mm**2 + ball.var))
        still = float(np.clip(raw, -p.eyeball_evidence_clip, p.eyeball_evidence_clip))
        bound = 0.0 if proof is None else proof.earned
        still_avg = still_avg.add(float(np.clip(raw, -bound, bound)), p.memory)
    else:
        still_avg = Averaged()  # no tracked centre (forgotten, or none yet): it has no say
    evidence = 0.0
    seen = _sclera_distances(cam_eyeballs, separation, sclera_center_px, K, p.frontal_deg, p.min_separation_px)
    if seen is not None:
        d0, d1, spread = seen
        sigma = max(p.sclera_sigma_frac * a_px, 1.0)
        # a sclera box's error persists from frame to frame, so it must not add up where it is as large as the
        # candidates' separation: weight by how well the separation clears two sigmas
        weight = min(1.0, (spread / (2.0 * sigma)) ** 2)
        llr = weight * (d1 * d1 - d0 * d0) / 2.0
        evidence = float(np.clip(llr / (sigma * sigma), -p.evidence_clip, p.evidence_clip))
        # how sure it makes the pick: its error with the box's own bias in (which no number of frames averages out)
        biased = sigma * sigma + (p.sclera_bias_frac * a_px) ** 2
        sclera_avg = sclera_avg.add(float(np.clip(llr / biased, -p.certainty_clip, p.certainty_clip)), p.memory)
    new = evidence + still
    log_odds = float(np.clip((p.memory * prior if new else prior) + new, -p.max_log_odds, p.max_log_odds))
    against = 0.0  # the proof gone the other way: the true centre is where the other candidate was
    if ball is not None and proof is not None and proof.test.mean < -p.proof_deadzone:
        d0, d1 = (float(np.sum((e - proof.other) ** 2)) for e in eyeballs)
        against = min(p.certainty_clip, -proof.test.mean - p.proof_deadzone) * (1.0 if d0 <= d1 else -1.0)
    certainty = float(np.clip(sclera_avg.mean + still_avg.mean + against, -p.max_log_odds, p.max_log_odds))
    if certainty * log_odds < 0.0 and abs(certainty) > p.evidence_clip:
        # surer than any sclera box, and against the pick: the pick was the mirror's, and what the sclera said is
        # disproven with it
        log_odds, sclera_avg = certainty, Averaged()
    undecided = followed if followed is not None else 0
    index = undecided if log_odds == 0.0 else (0 if log_odds > 0.0 else 1)
    if evidence and (evidence > 0) == (index == 0) and abs(evidence) >= abs(still):
        rule: Rule = "sclera"
    elif followed is not None:
        rule = "continuity"
    else:
        rule = "none"
    sure = certainty if index == 0 else -certainty  # a pick the certainty does not back is a coin flip
    choice = Choice(candidates[index], index, rule, math.tanh(max(0.0, sure) / 2.0), separation)
    step = None if predicted is None else float(np.linalg.norm(eyeballs[index] - predicted[index]))
    sample = _eyeball_sample(candidates, eyeballs, index, log_odds, a_px, axis, t_s, p, step) if learn else None
    updated = update_eyeball(ball, sample, t_s, p.ball)
    if updated is not None and (ball is None or not _agrees(ball, updated, p.ball)):
        # a new tracked centre (or one started anew): the other candidate's centre is where the true one would be
        # if this one is the mirror's; proven only as far as the old one's proof showed the true centre here
        inherited = 0.0
        if proof is not None and float(np.linalg.norm(updated.center - proof.other)) <= p.eyeball_update_apart_mm:
            inherited = float(np.clip(-proof.test.mean - p.proof_deadzone, 0.0, p.certainty_clip))
        proof = Proof(eyeballs[1 - index], earned=inherited)
        still_avg = Averaged()
    return choice, AmbiguityState(t_s, (eyeballs[0], eyeballs[1]), log_odds, index, rates, updated, sclera_avg,
                                  still_avg, proof)


def _eyeball_sample(candidates: Candidates, eyeballs: Sequence[FloatArray], index: int, log_odds: float, a_px: float,
                    axis_px: float, t_s: float, p: AmbiguityParams, step_mm: float | None) -> Eyeball | None:
    """What this frame teaches the tracked eyeball centre: the chosen candidate's centre, with its variance (the
    normal's error times the depth, and the iris centre's error), when the choice is sure
    (``eyeball_update_log_odds``) and the view oblique (the two candidates' centres at least
    ``eyeball_update_apart_mm`` apart), and steady: the chosen centre ``step_mm`` from where its track predicted
    it, at most ``eyeball_update_step_mm`` or two of its sigmas (None: no track yet, nothing learnt). Not from
    frontal views: there the pick is decided by the tracked centre itself, and its samples would pull it after its
    own error; not from a frame whose centre jumped (a lid closing or opening over the limbus, a mis-fit): one such
    sample with a small variance moves the centre by a large part of its error."""
    if step_mm is None or abs(log_odds) < p.eyeball_update_log_odds or \
            float(np.linalg.norm(eyeballs[0] - eyeballs[1])) < p.eyeball_update_apart_mm:
        return None
    chosen = candidates[index]
    var = (p.depth_mm * normal_sigma(chosen.normal, chosen.center, a_px, axis_px)) ** 2 + p.ball.center_sigma_mm**2
    if step_mm > max(p.eyeball_update_step_mm, 2.0 * math.sqrt(var)):
        return None
    return Eyeball(eyeballs[index], var, t_s)


def _project(p: FloatArray, K: FloatArray) -> FloatArray:
    q = K @ p
    return np.asarray(q[:2] / q[2], dtype=np.float64)


# --------------------------------------------------------------------------- temporal filter


@dataclass(frozen=True)
class FilterParams:
    """One-Euro filter settings (Casiez et al. 2012) for the centre (mm) and the normal.

    The smoothed value lags a steady ramp by ``1 / (2 pi cutoff)`` seconds, at most
    ``1 / (2 pi min_cutoff_hz)`` (31.8 ms, under one frame at 30 Hz, for 5 Hz); ``beta_*`` raise the
    cutoff with speed (per mm/s for the centre, per rad/s for the normal) so fast motion lags less.
    """

    min_cutoff_hz: float = 5.0
    beta_center: float = 0.05
    beta_normal: float = 1.0
    d_cutoff_hz: float = 1.0
    reset_gap_s: float = 0.1
    reset_jump_mm: float = 5.0
    reset_jump_deg: float = 20.0


@dataclass(frozen=True)
class EuroState:
    t_s: float
    x: FloatArray
    dx: FloatArray


@dataclass(frozen=True)
class PoseFilterState:
    center: EuroState
    normal: EuroState

    @property
    def unit_normal(self) -> FloatArray:
        return np.asarray(self.normal.x / np.linalg.norm(self.normal.x), dtype=np.float64)


def _alpha(cutoff_hz: float, dt_s: float) -> float:
    tau = 1.0 / (2.0 * math.pi * cutoff_hz)
    return 1.0 / (1.0 + tau / dt_s)


def one_euro_step(state: EuroState, x: FloatArray, t_s: float, min_cutoff_hz: float, beta: float,
                  d_cutoff_hz: float) -> EuroState:
    """One step of a vector One-Euro filter (``t_s`` must be after ``state.t_s``)."""
    dt = t_s - state.t_s
    a_d = _alpha(d_cutoff_hz, dt)
    dx = a_d * (x - state.x) / dt + (1.0 - a_d) * state.dx
    a = _alpha(min_cutoff_hz + beta * float(np.linalg.norm(dx)), dt)
    return EuroState(t_s, a * x + (1.0 - a) * state.x, dx)


def filter_pose(
    state: PoseFilterState | None, center: FloatArray, normal: FloatArray, t_s: float, p: FilterParams
) -> tuple[PoseFilterState, bool]:
    """Smooth (centre, normal); returns the new state and whether the filter was (re)started.

    Restarts when there is no state, time did not advance, the gap exceeds ``reset_gap_s`` (loss),
    or the measurement jumped more than ``reset_jump_mm`` / ``reset_jump_deg`` from the estimate.
    """
    center = np.asarray(center, dtype=np.float64)
    normal = np.asarray(normal, dtype=np.float64)
    if state is None or _must_reset(state, center, normal, t_s, p):
        zero = np.zeros(3)
        return PoseFilterState(EuroState(t_s, center, zero), EuroState(t_s, normal, zero)), True
    c = one_euro_step(state.center, center, t_s, p.min_cutoff_hz, p.beta_center, p.d_cutoff_hz)
    n = one_euro_step(state.normal, normal, t_s, p.min_cutoff_hz, p.beta_normal, p.d_cutoff_hz)
    return PoseFilterState(c, EuroState(n.t_s, n.x / np.linalg.norm(n.x), n.dx)), False


def predict_pose(state: PoseFilterState, t_s: float) -> CirclePose:
    """The filter's constant-velocity extrapolation of (centre, normal) to time ``t_s``."""
    dt = t_s - state.center.t_s
    n = state.normal.x + state.normal.dx * dt
    return CirclePose(center=state.center.x + state.center.dx * dt, normal=n / np.linalg.norm(n))


def _must_reset(state: PoseFilterState, center: FloatArray, normal: FloatArray, t_s: float, p: FilterParams) -> bool:
    dt = t_s - state.center.t_s
    return (
        not 0.0 < dt <= p.reset_gap_s
        or float(np.linalg.norm(center - state.center.x)) > p.reset_jump_mm
        or angle_between_deg(normal, state.unit_normal) > p.reset_jump_deg
    )


# --------------------------------------------------------------------------- confidence


def pick_matters(choice: Choice, frontal_deg: float, ellipse_noise_deg: float) -> bool:
    """Whether taking the wrong one of the two candidates would matter: their normals differ by at least
    ``max(frontal_deg, 3 ellipse_noise_deg)`` (closer, a wrong pick costs no more than the ellipse normal's own
    expected error)."""
    return choice.separation_deg >= max(frontal_deg, 3.0 * ellipse_noise_deg)


def pose_confidence(
    fit_confidence: float,
    choice: Choice,
    frontal_deg: float,
    jump_mm: float | None,
    jump_deg: float | None,
    consistency_mm: float,
    consistency_deg: float,
    noise_deg: float = 0.0,
    ellipse_noise_deg: float = 0.0,
) -> float:
    """Confidence in [0, 1] = fit x ambiguity x temporal consistency.

    - fit: the fit stage's confidence (clipped to [0, 1], NaN -> 0);
    - ambiguity: 1 when the candidates are within ``max(frontal_deg, 3 ellipse_noise_deg)`` (a wrong pick costs
      less than that, or no more than the ellipse normal's own expected error), else ``0.5 + 0.5 * margin``
      (0.5 = a coin flip);
    - temporal: ``exp(-(jump_mm / consistency_mm)^2 / 2 - (jump_deg / c_deg)^2 / 2)`` with
      ``c_deg = hypot(consistency_deg, 2 noise_deg)``, from the raw measurement's distance to the predicted pose
      (:func:`predict_pose`), so steady motion and the reported normal's expected error ``noise_deg`` are not
      penalised; 1 without history (``None``).
    """
    fit = min(1.0, max(0.0, fit_confidence)) if math.isfinite(fit_confidence) else 0.0
    ambiguity = 0.5 + 0.5 * choice.margin if pick_matters(choice, frontal_deg, ellipse_noise_deg) else 1.0
    temporal = temporal_consistency(jump_mm, jump_deg, consistency_mm, consistency_deg, noise_deg)
    return float(min(1.0, max(0.0, fit * ambiguity * temporal)))


def temporal_consistency(jump_mm: float | None, jump_deg: float | None, consistency_mm: float,
                         consistency_deg: float, noise_deg: float = 0.0) -> float:
    """The temporal factor of :func:`pose_confidence`: ``exp(-(jump_mm / consistency_mm)^2 / 2 - (jump_deg /
    c_deg)^2 / 2)``, ``c_deg = hypot(consistency_deg, 2 noise_deg)``; 1 without history (``None``)."""
    if jump_mm is None or jump_deg is None:
        return 1.0
    c_deg = math.hypot(consistency_deg, 2.0 * noise_deg)
    return math.exp(-0.5 * (jump_mm / consistency_mm) ** 2 - 0.5 * (jump_deg / c_deg) ** 2)

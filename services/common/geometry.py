"""Shared image geometry: the one place where ellipse conventions are fixed.

Conventions (docs/ARCHITECTURE.md §7):
- image coordinates: pixels, x right, y down, origin at the top-left pixel's centre
  (OpenCV convention);
- an ellipse is ``(cx, cy, a, b, angle_deg)`` with semi-axes ``a >= b > 0`` in pixels and
  ``angle_deg`` the angle of the major axis from the image x axis, measured towards +y
  (i.e. ``atan2(dy, dx)`` of the major axis direction in pixel coordinates), in [0, 180);
- a conic is a symmetric 3x3 matrix ``C`` with ``[u, v, 1] C [u, v, 1]^T = 0`` on the curve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class Ellipse(NamedTuple):
    cx: float
    cy: float
    a: float
    b: float
    angle_deg: float


def normalize_ellipse(cx: float, cy: float, ax1: float, ax2: float, angle_deg: float) -> Ellipse:
    """Return the canonical form: semi-axes a >= b and the major axis' angle in [0, 180).

    ``ax1`` is the semi-axis along ``angle_deg``, ``ax2`` the one perpendicular to it.
    """
    a, b, ang = float(ax1), float(ax2), float(angle_deg)
    if b > a:
        a, b = b, a
        ang += 90.0
    ang = ang % 180.0
    if ang >= 180.0 - 1e-12:
        ang = 0.0
    return Ellipse(float(cx), float(cy), a, b, ang)


def half_extents(e: Ellipse) -> tuple[float, float]:
    """Half the ellipse's horizontal and vertical extents (its axis-aligned box's half width and height)."""
    t = math.radians(e.angle_deg)
    return math.hypot(e.a * math.cos(t), e.b * math.sin(t)), math.hypot(e.a * math.sin(t), e.b * math.cos(t))


def ellipse_from_cv(rect: tuple[tuple[float, float], tuple[float, float], float]) -> Ellipse:
    """Normalize an OpenCV ``RotatedRect`` from ``fitEllipse*``: ((cx, cy), (w, h), angle).

    OpenCV reports full axis lengths ``(w, h)`` where ``w`` lies along ``angle``; which of the
    two is the major axis varies by function and version, so normalize here and nowhere else.
    """
    (cx, cy), (w, h), ang = rect
    return normalize_ellipse(cx, cy, w / 2.0, h / 2.0, ang)


def ellipse_to_conic(e: Ellipse) -> FloatArray:
    """Symmetric 3x3 conic matrix of an ellipse, scaled so that C[2,2] is negative-definite-free
    (normalized to unit Frobenius norm)."""
    t = math.radians(e.angle_deg)
    c, s = math.cos(t), math.sin(t)
    a2, b2 = e.a * e.a, e.b * e.b
    A = c * c / a2 + s * s / b2
    B = c * s * (1.0 / a2 - 1.0 / b2)
    Cc = s * s / a2 + c * c / b2
    x0, y0 = e.cx, e.cy
    D = -(A * x0 + B * y0)
    E = -(B * x0 + Cc * y0)
    F = A * x0 * x0 + 2 * B * x0 * y0 + Cc * y0 * y0 - 1.0
    M = np.array([[A, B, D], [B, Cc, E], [D, E, F]], dtype=np.float64)
    return M / np.linalg.norm(M)


def conic_to_ellipse(C: FloatArray) -> Ellipse:
    """Inverse of :func:`ellipse_to_conic`; raises ValueError if C is not a real ellipse."""
    C = np.asarray(C, dtype=np.float64)
    C = (C + C.T) / 2.0
    A, B, Cc = C[0, 0], C[0, 1], C[1, 1]
    D, E, F = C[0, 2], C[1, 2], C[2, 2]
    M = np.array([[A, B], [B, Cc]])
    det = float(np.linalg.det(M))
    if det <= 0:
        raise ValueError("conic is not an ellipse (det of quadratic part <= 0)")
    centre = np.linalg.solve(M, -np.array([D, E]))
    x0, y0 = float(centre[0]), float(centre[1])
    k = -(A * x0 * x0 + 2 * B * x0 * y0 + Cc * y0 * y0 + 2 * D * x0 + 2 * E * y0 + F)
    evals, evecs = np.linalg.eigh(M / k)
    if np.any(evals <= 0):
        raise ValueError("conic is not a real ellipse")
    # smallest eigenvalue <-> major axis
    i_major = int(np.argmin(evals))
    a = 1.0 / math.sqrt(evals[i_major])
    b = 1.0 / math.sqrt(evals[1 - i_major])
    v = evecs[:, i_major]
    ang = math.degrees(math.atan2(v[1], v[0]))
    return normalize_ellipse(x0, y0, a, b, ang)


def ellipse_points(e: Ellipse, n: int = 64) -> FloatArray:
    """``n`` points on the ellipse, shape (n, 2)."""
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    th = math.radians(e.angle_deg)
    c, s = math.cos(th), math.sin(th)
    x = e.a * np.cos(t)
    y = e.b * np.sin(t)
    return np.stack([e.cx + c * x - s * y, e.cy + s * x + c * y], axis=1)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics (OpenCV model). ``dist`` is OpenCV's plumb_bob/rational vector."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> FloatArray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, pts_mm: FloatArray) -> FloatArray:
        """Project camera-frame points (N, 3) to pixels (N, 2), ignoring distortion."""
        p = np.atleast_2d(np.asarray(pts_mm, dtype=np.float64))
        return np.stack([self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy], axis=1)


def project_circle_conic(K: FloatArray, center: FloatArray, normal: FloatArray, radius: float) -> FloatArray:
    """Image conic of a 3D circle (camera frame, no distortion).

    Uses the cone through the camera centre and the circle: with an orthonormal basis
    (u, v) of the circle's plane, points are X = c + r (cos t u + sin t v); the plane
    homography H = K [u v c] maps (cos t, sin t, 1/r)-scaled coordinates to the image.
    """
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, helper)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    H = K @ np.column_stack([radius * u, radius * v, np.asarray(center, dtype=np.float64)])
    # unit circle in plane coords: x^2 + y^2 - 1 = 0  ->  Q = diag(1, 1, -1)
    Hi = np.linalg.inv(H)
    C = Hi.T @ np.diag([1.0, 1.0, -1.0]) @ Hi
    return C / np.linalg.norm(C)


def angle_between_deg(a: FloatArray, b: FloatArray) -> float:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))

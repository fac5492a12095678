"""Synthetic renderer: the analytic truth, checked by independent computations (cv2.projectPoints)."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from services.common.geometry import Intrinsics
from services.common.transforms import rot_x, rot_y
from services.sim.appearance import ideal_appearance
from services.sim.model import EyeState
from services.sim.render import render

FACING = np.array([0.0, 0.0, -1.0])
CAM = Intrinsics(width=640, height=480, fx=1400.0, fy=1400.0, cx=319.5, cy=239.5)
WIDE = Intrinsics(width=640, height=360, fx=466.7, fy=466.7, cx=319.5, cy=179.5)

# (camera, eyeball centre mm, gaze): frontal, oblique, off-axis + oblique, close and wide
POSES = [
    (CAM, (0.0, 0.0, 110.45), FACING),
    (CAM, (0.0, 0.0, 110.45), rot_y(30.0) @ rot_x(30.0) @ FACING),
    (CAM, (6.0, -4.0, 115.0), rot_y(-40.0) @ rot_x(10.0) @ FACING),
    (WIDE, (9.0, 5.0, 60.45), rot_y(25.0) @ rot_x(-20.0) @ FACING),
]


def _truth(cam: Intrinsics, center: tuple[float, float, float], gaze: np.ndarray):  # type: ignore[no-untyped-def]
    eye = EyeState(np.array(center), gaze)
    return eye, render(cam, np.eye(4), eye, ideal_appearance(), np.random.default_rng(0))[1]


def _project(cam: Intrinsics, pts: np.ndarray) -> np.ndarray:
    img, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, np.zeros(5))
    return img.reshape(-1, 2)


@pytest.mark.parametrize(("cam", "center", "gaze"), POSES)
def test_limbus_points_lie_on_the_reported_ellipse(cam: Intrinsics, center: tuple, gaze: np.ndarray) -> None:
    eye, t = _truth(cam, center, gaze)
    n = np.asarray(t.normal)
    c = np.asarray(t.center_mm)
    u = np.cross(n, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    s = np.linspace(0.0, 2.0 * math.pi, 360, endpoint=False)[:, None]
    pts3 = c + eye.iris_radius_mm * (np.cos(s) * u + np.sin(s) * v)
    p = _project(cam, pts3)
    e = t.iris
    th = math.radians(e.angle_deg)
    dx, dy = p[:, 0] - e.cx, p[:, 1] - e.cy
    xr, yr = dx * math.cos(th) + dy * math.sin(th), -dx * math.sin(th) + dy * math.cos(th)
    radius = np.sqrt((xr / e.a) ** 2 + (yr / e.b) ** 2)
    assert np.max(np.abs(radius - 1.0)) * e.a < 1e-6  # px
    assert e.a >= e.b > 0 and 0.0 <= e.angle_deg < 180.0


@pytest.mark.parametrize(("cam", "center", "gaze"), POSES)
def test_iris_center_px_is_the_projection_of_center_mm(cam: Intrinsics, center: tuple, gaze: np.ndarray) -> None:
    _, t = _truth(cam, center, gaze)
    uv = _project(cam, np.asarray(t.center_mm))[0]
    assert np.allclose(uv, t.iris_center_px, atol=1e-9)


def test_iris_center_px_differs_from_the_ellipse_centre_under_perspective() -> None:
    _, t = _truth(*POSES[1])
    assert math.hypot(t.iris.cx - t.iris_center_px[0], t.iris.cy - t.iris_center_px[1]) > 0.5


@pytest.mark.parametrize(("cam", "center", "gaze"), POSES)
def test_pose_truth_is_consistent(cam: Intrinsics, center: tuple, gaze: np.ndarray) -> None:
    eye, t = _truth(cam, center, gaze)
    n, c, e = np.asarray(t.normal), np.asarray(t.center_mm), np.asarray(t.eyeball_center_mm)
    assert abs(np.linalg.norm(n) - 1.0) < 1e-12
    assert np.allclose(e, center, atol=1e-12)
    assert np.allclose(c, e + math.sqrt(12.0**2 - 5.9**2) * n, atol=1e-9)
    assert float(n @ (-c / np.linalg.norm(c))) > 0.5  # facing the camera
    assert t.iris_radius_mm == eye.iris_radius_mm == 5.9


def test_render_line_has_exactly_the_design_schema() -> None:
    _, t = _truth(*POSES[2])
    line = json.loads(t.to_json())
    assert list(line) == ["frame", "iris", "iris_center_px", "center_mm", "normal", "eyeball_center_mm",
                          "iris_radius_mm"]
    assert line["frame"] == 0 and isinstance(line["frame"], int)
    assert list(line["iris"]) == ["cx", "cy", "a", "b", "angle_deg"]
    assert [len(line[k]) for k in ("iris_center_px", "center_mm", "normal", "eyeball_center_mm")] == [2, 3, 3, 3]
    assert line["iris"]["a"] == t.iris.a and line["normal"] == list(t.normal)
    assert "\n" not in t.to_json()

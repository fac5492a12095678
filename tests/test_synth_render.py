"""Synthetic renderer: the pixels agree with the truth to sub-pixel accuracy; frames, lids, distractors, errors."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from services.common.geometry import Intrinsics
from services.common.transforms import look_at, rot_x, rot_y, rot_z, transform
from services.sim.appearance import Bar, Disc, Lids, ideal_appearance
from services.sim.errors import SynthError
from services.sim.model import EyeState
from services.sim.render import render
from services.sim.scenes import get_scene

FACING = np.array([0.0, 0.0, -1.0])
# the paper's 1080p focal length on a smaller image: same pixels per mm at the eye, faster to render
CAM = Intrinsics(width=640, height=480, fx=1400.0, fy=1400.0, cx=319.5, cy=239.5)
D = math.sqrt(12.0**2 - 5.9**2)
IRIS, SCLERA = 60.0, 200.0
LEVEL = (IRIS + SCLERA) / 2.0


def limbus_points(gray: np.ndarray) -> np.ndarray:
    """Sub-pixel points where the image crosses the iris/sclera mid level, along rows and columns."""
    pts = []
    for axis in (1, 0):
        a = np.moveaxis(gray, axis, 1)
        lo, hi = a[:, :-1], a[:, 1:]
        m = (lo - LEVEL) * (hi - LEVEL) < 0
        r, c = np.nonzero(m)
        t = (LEVEL - lo[m]) / (hi[m] - lo[m])
        xy = np.stack([c + t, r.astype(float)], 1)
        pts.append(xy if axis == 1 else xy[:, ::-1])
    return np.vstack(pts)


def fit_ellipse(p: np.ndarray) -> tuple[float, float, float, float]:
    """Least-squares conic through the points: centre (cx, cy) and semi-axes (a >= b). Independent of geometry.py."""
    m, s = p.mean(0), p.std()
    x, y = (p[:, 0] - m[0]) / s, (p[:, 1] - m[1]) / s
    A, B, C, Dd, E, F = np.linalg.svd(np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], 1))[2][-1]
    Q = np.array([[A, B / 2], [B / 2, C]])
    c = np.linalg.solve(Q, -np.array([Dd, E]) / 2)
    k = -(c @ Q @ c + Dd * c[0] + E * c[1] + F)
    ev = np.linalg.eigvalsh(Q / k)
    return c[0] * s + m[0], c[1] * s + m[1], s / math.sqrt(ev.min()), s / math.sqrt(ev.max())


POSES = [
    ((0.0, 0.0, 100.0 + D), rot_y(30.0) @ FACING),
    ((0.0, 0.0, 100.0 + D), rot_y(-20.0) @ rot_x(30.0) @ FACING),
    ((4.0, -3.0, 95.0 + D), rot_y(45.0) @ rot_x(-10.0) @ FACING),
]


@pytest.mark.parametrize(("center", "gaze"), POSES)
def test_rendered_limbus_is_the_truth_ellipse_to_a_twentieth_of_a_pixel(center: tuple, gaze: np.ndarray) -> None:
    img, t = render(CAM, np.eye(4), EyeState(np.array(center), gaze), ideal_appearance(IRIS, SCLERA),
                    np.random.default_rng(0))
    e = t.iris
    x0, y0 = int(e.cx - e.a - 4), int(e.cy - e.a - 4)
    gray = img[y0 : int(e.cy + e.a + 5), x0 : int(e.cx + e.a + 5), 1].astype(np.float64)
    cx, cy, a, b = fit_ellipse(limbus_points(gray) + [x0, y0])
    assert math.hypot(cx - e.cx, cy - e.cy) < 0.05
    assert abs(a - e.a) < 0.05 and abs(b - e.b) < 0.05
    # and it is the ellipse centre, not the projected iris centre, that the pixels show
    assert math.hypot(cx - t.iris_center_px[0], cy - t.iris_center_px[1]) > 0.5


def test_boxes_and_sclera_centre_match_the_projected_silhouette_and_limbus() -> None:
    center, gaze = np.array([5.0, 3.0, 100.0 + D]), rot_y(25.0) @ rot_x(10.0) @ FACING
    _, t = render(CAM, np.eye(4), EyeState(center, gaze), ideal_appearance(), np.random.default_rng(0))
    # the eyeball's outline is the projection of its rim circle (tangent points of the rays from the camera)
    R = 12.0
    dist = np.linalg.norm(center)
    rim_c, rim_r = center * (1.0 - R * R / dist**2), R * math.sqrt(1.0 - R * R / dist**2)
    u = np.cross(center, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(center / dist, u)
    s = np.linspace(0.0, 2.0 * math.pi, 720, endpoint=False)[:, None]
    rim, _ = cv2.projectPoints((rim_c + rim_r * (np.cos(s) * u + np.sin(s) * v)).reshape(-1, 1, 3), np.zeros(3),
                               np.zeros(3), CAM.K, np.zeros(5))
    rim = rim.reshape(-1, 2)
    sx, sy, _, _ = fit_ellipse(rim)
    assert t.sclera_center_px is not None and math.hypot(t.sclera_center_px[0] - sx, t.sclera_center_px[1] - sy) < 0.05
    assert t.sclera_box is not None and t.iris_box is not None
    assert np.allclose(t.sclera_box, [*rim.min(0), *rim.max(0)], atol=0.6)
    lim = t.iris
    th = np.linspace(0.0, 2.0 * math.pi, 3600)
    ca, sa = math.cos(math.radians(lim.angle_deg)), math.sin(math.radians(lim.angle_deg))
    ex = lim.cx + lim.a * np.cos(th) * ca - lim.b * np.sin(th) * sa
    ey = lim.cy + lim.a * np.cos(th) * sa + lim.b * np.sin(th) * ca
    assert np.allclose(t.iris_box, [ex.min(), ey.min(), ex.max(), ey.max()], atol=0.6)
    assert t.iris_visible_fraction == pytest.approx(1.0, abs=0.01)


def test_eyelids_cover_the_top_and_bottom_of_the_limbus() -> None:
    lids = Lids(half_width_deg=50.0, upper_deg=20.0, lower_deg=18.0)
    eye = EyeState(np.array([0.0, 0.0, 80.0 + D]), FACING)
    img, t = render(CAM, np.eye(4), eye, ideal_appearance(lids=lids, backdrop=230.0), np.random.default_rng(0))
    open_, _ = render(CAM, np.eye(4), eye, ideal_appearance(), np.random.default_rng(0))
    e = t.iris
    assert 0.5 < t.iris_visible_fraction < 0.95
    assert t.iris_box is not None and t.iris_box[1] > e.cy - e.a + 5 and t.iris_box[3] < e.cy + e.a - 5
    assert t.sclera_box is not None and t.sclera_box[3] - t.sclera_box[1] < 0.6 * (t.sclera_box[2] - t.sclera_box[0])
    top = (round(e.cy - e.a + 3), round(e.cx))  # inside the limbus, under the upper lid
    assert open_[top][1] < 80 and img[top][1] > 150  # iris without lids, skin with them
    assert t.sclera_center_px is not None and abs(t.sclera_center_px[0] - e.cx) < 1.0


def test_distractors_surround_the_iris_but_never_cover_it() -> None:
    scene = get_scene("distractors720")
    spec = scene.spec(40)
    bare = replace(spec.appearance, discs=(), bars=())
    img, t = render(spec.camera, spec.T_cam_world, spec.eye, spec.appearance, np.random.default_rng(3))
    ref, _ = render(spec.camera, spec.T_cam_world, spec.eye, bare, np.random.default_rng(3))
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    e = t.iris
    near_iris = np.hypot(xx - e.cx, yy - e.cy) < e.a + 2.0
    assert np.array_equal(img[near_iris], ref[near_iris])
    changed = np.any(img != ref, axis=2)
    assert changed.sum() > 20000  # the discs and bars are there
    sx0, sy0, sx1, sy1 = t.sclera_box  # type: ignore[misc]
    assert changed[int(sy0) : int(sy1), int(sx0) : int(sx1)].sum() > 500  # a bar crosses the eyeball


def test_moving_the_whole_world_changes_nothing() -> None:
    """Camera pose and eye live in one world frame: the same rigid motion applied to both is invisible."""
    scene = get_scene("paper360")
    spec = scene.spec(100)
    T_cam_world = look_at(np.array([30.0, -20.0, -10.0]), spec.eye.eyeball_center_mm)
    G = transform(rot_z(20.0) @ rot_x(-35.0), np.array([100.0, -50.0, 20.0]))
    e = spec.eye
    moved = replace(e, eyeball_center_mm=G[:3, :3] @ e.eyeball_center_mm + G[:3, 3], gaze=G[:3, :3] @ e.gaze,
                    head_rotation=G[:3, :3] @ e.head_rotation)
    a, ta = render(spec.camera, T_cam_world, e, spec.appearance, np.random.default_rng(1))
    b, tb = render(spec.camera, T_cam_world @ np.linalg.inv(G), moved, spec.appearance, np.random.default_rng(1))
    assert np.allclose(ta.center_mm, tb.center_mm, atol=1e-9) and np.allclose(ta.normal, tb.normal, atol=1e-12)
    assert np.allclose(ta.iris[:4], tb.iris[:4], atol=1e-7)
    assert np.mean(np.abs(a.astype(int) - b.astype(int))) < 0.05


def test_look_at_points_the_optical_axis_at_the_target() -> None:
    target = np.array([10.0, 5.0, 200.0])
    T = look_at(np.array([-40.0, 30.0, 0.0]), target)
    p = T[:3, :3] @ target + T[:3, 3]
    assert np.allclose(p[:2], 0.0, atol=1e-9) and p[2] > 0
    up = T[:3, :3] @ np.array([0.0, -1.0, 0.0])
    assert up[1] < 0  # world up appears upwards in the image


def test_same_seed_same_bytes_and_noise_follows_the_seed() -> None:
    spec = get_scene("paper360").spec(7)
    args = (spec.camera, spec.T_cam_world, spec.eye, spec.appearance)
    a, _ = render(*args, np.random.default_rng(5))
    b, _ = render(*args, np.random.default_rng(5))
    c, _ = render(*args, np.random.default_rng(6))
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != c.tobytes()
    assert np.abs(a.astype(int) - c.astype(int)).mean() < 3.0  # only the sensor noise differs


def test_bad_input_is_refused_with_a_clear_error() -> None:
    app = ideal_appearance()
    rng = np.random.default_rng(0)
    with pytest.raises(SynthError, match="in front"):
        render(CAM, np.eye(4), EyeState(np.array([0.0, 0.0, -50.0]), FACING), app, rng)
    with pytest.raises(SynthError, match="dist"):
        render(replace(CAM, dist=(0.1, 0.0, 0.0, 0.0, 0.0)), np.eye(4), EyeState(np.array([0.0, 0.0, 100.0]),
                                                                                FACING), app, rng)
    with pytest.raises(SynthError, match="pupil_radius_mm"):
        EyeState(np.array([0.0, 0.0, 100.0]), FACING, pupil_radius_mm=7.0)
    with pytest.raises(SynthError, match="gaze"):
        EyeState(np.array([0.0, 0.0, 100.0]), np.zeros(3))
    with pytest.raises(SynthError, match="jpeg_quality"):
        ideal_appearance(jpeg_quality=0)
    with pytest.raises(SynthError, match="T_cam_world"):
        render(CAM, np.eye(3), EyeState(np.array([0.0, 0.0, 100.0]), FACING), app, rng)
    with pytest.raises(SynthError, match="radius_px"):
        Disc((0.0, 0.0), -1.0)
    with pytest.raises(SynthError, match="half_width_px"):
        Bar((0.0, 0.0), (1.0, 1.0), 0.0)

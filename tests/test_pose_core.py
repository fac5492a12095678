"""Pose geometry against analytic ground truth (pye3d style: metric errors with explicit tolerances).

Truth is made by projecting 3D circles with ``services.common.geometry.project_circle_conic``
(a plane homography, independent of the solver's cone eigen-decomposition).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from services.common.geometry import (
    Ellipse,
    FloatArray,
    Intrinsics,
    angle_between_deg,
    conic_to_ellipse,
    ellipse_points,
    project_circle_conic,
)
from services.pose.config import PoseConfig
from services.pose.core import (
    AmbiguityParams,
    AmbiguityState,
    Candidates,
    Choice,
    CirclePose,
    EyeballParams,
    FilterParams,
    PoseError,
    PoseFilterState,
    choose_solution,
    circle_poses_from_conic,
    exact_pose,
    filter_pose,
    fit_conic,
    implied_eyeball_center,
    paper_pose,
    pose_confidence,
    track_ambiguity,
    undistort_ellipse,
)

cv2.setNumThreads(1)

R_IRIS = 5.9
R_EYE = 12.0
DEPTH = math.sqrt(R_EYE**2 - R_IRIS**2)
CAM_1080 = Intrinsics(1920, 1080, 1400.0, 1400.0, 959.5, 539.5)
CAM_360 = Intrinsics(640, 360, 1400.0 / 3, 1400.0 / 3, 319.5, 179.5)
CAMERAS = {"1920x1080": CAM_1080, "640x360": CAM_360}


def tilted_normal(tilt_deg: float, azimuth_deg: float) -> FloatArray:
    """Unit normal ``tilt_deg`` away from (0, 0, -1) (facing the camera) towards azimuth in the image."""
    t, p = math.radians(tilt_deg), math.radians(azimuth_deg)
    return np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), -math.cos(t)])


def point_at_pixel(cam: Intrinsics, u: float, v: float, z_mm: float) -> FloatArray:
    return np.array([(u - cam.cx) / cam.fx * z_mm, (v - cam.cy) / cam.fy * z_mm, z_mm])


def image_of(cam: Intrinsics, center: FloatArray, normal: FloatArray) -> Ellipse:
    return conic_to_ellipse(project_circle_conic(cam.K, center, normal, R_IRIS))


def best_match(cands: Candidates, normal: FloatArray) -> tuple[int, CirclePose]:
    i = int(np.argmin([angle_between_deg(c.normal, normal) for c in cands]))
    return i, cands[i]


def grid(cam: Intrinsics, max_view_deg: float = 80.0) -> list[tuple[FloatArray, FloatArray]]:
    """Centres from the principal point to the image corners at two depths, normals up to 60° off
    the optical axis; views where the iris would be seen at more than ``max_view_deg`` from its
    normal (edge-on or from behind) are left out."""
    us = (0.0, cam.width * 0.25, cam.cx, cam.width - 1.0)
    vs = (0.0, cam.cy, cam.height - 1.0)
    cases = []
    for u, v, z, tilt, az in itertools.product(us, vs, (100.0, 209.0), (0, 10, 30, 45, 60), range(0, 360, 45)):
        c = point_at_pixel(cam, u, v, z)
        n = tilted_normal(tilt, az)
        if angle_between_deg(n, -c) <= max_view_deg:
            cases.append((c, n))
    return cases


# --------------------------------------------------------------------------- exact solver


@pytest.mark.parametrize("cam_name", CAMERAS)
def test_exact_recovers_centre_and_normal_on_noiseless_conics(cam_name: str) -> None:
    cam = CAMERAS[cam_name]
    cases = grid(cam)
    assert len(cases) > 180  # the filter above leaves most of the grid
    worst_c = worst_n = 0.0
    for c, n in cases:
        _, best = best_match(circle_poses_from_conic(project_circle_conic(cam.K, c, n, R_IRIS), cam.K, R_IRIS), n)
        worst_c = max(worst_c, float(np.linalg.norm(best.center - c)))
        worst_n = max(worst_n, angle_between_deg(best.normal, n))
    assert worst_c < 1e-6, f"centre error {worst_c} mm"
    assert worst_n < 1e-5, f"normal error {worst_n} deg"


@pytest.mark.parametrize("cam_name", CAMERAS)
def test_exact_both_candidates_reproject_to_the_conic_and_face_the_camera(cam_name: str) -> None:
    cam = CAMERAS[cam_name]
    for c, n in grid(cam)[::7]:
        C = project_circle_conic(cam.K, c, n, R_IRIS)
        for cand in circle_poses_from_conic(C, cam.K, R_IRIS):
            assert cand.center[2] > 0
            assert float(cand.normal @ cand.center) < 0  # normal points to the camera side
            assert abs(np.linalg.norm(cand.normal) - 1.0) < 1e-12
            C2 = project_circle_conic(cam.K, cand.center, cand.normal, R_IRIS)
            assert min(np.abs(C2 - C).max(), np.abs(C2 + C).max()) < 1e-9


def test_exact_ellipse_path_matches_conic_path() -> None:
    cam = CAM_1080
    for c, n in grid(cam)[::5]:
        _, best = best_match(exact_pose(image_of(cam, c, n), cam.K, R_IRIS), n)
        assert np.linalg.norm(best.center - c) < 1e-6
        assert angle_between_deg(best.normal, n) < 1e-5


def test_exact_frontal_degenerate_case_gives_two_equal_solutions() -> None:
    cam = CAM_1080
    c = point_at_pixel(cam, cam.cx, cam.cy, 100.0)
    a, b = exact_pose(image_of(cam, c, np.array([0.0, 0.0, -1.0])), cam.K, R_IRIS)
    for cand in (a, b):
        assert np.linalg.norm(cand.center - c) < 1e-6
        assert angle_between_deg(cand.normal, np.array([0.0, 0.0, -1.0])) < 1e-5
    assert angle_between_deg(a.normal, b.normal) < 1e-5


def test_exact_rejects_a_conic_that_is_not_an_ellipse() -> None:
    hyperbola = np.diag([1.0, -1.0, -1.0])
    with pytest.raises(PoseError, match="not the image of a real ellipse"):
        circle_poses_from_conic(hyperbola, CAM_1080.K, R_IRIS)
    with pytest.raises(PoseError, match="radius"):
        circle_poses_from_conic(np.diag([1.0, 1.0, -1.0]), CAM_1080.K, 0.0)


def test_depth_scales_with_the_radius() -> None:
    cam = CAM_1080
    c, n = point_at_pixel(cam, 1300.0, 200.0, 150.0), tilted_normal(30, 120)
    e = image_of(cam, c, n)
    _, half = best_match(exact_pose(e, cam.K, R_IRIS / 2), n)
    assert np.linalg.norm(half.center - c / 2) < 1e-6
    assert angle_between_deg(half.normal, n) < 1e-5


# --------------------------------------------------------------------------- undistortion


def test_undistort_ellipse_recovers_the_pinhole_ellipse() -> None:
    cam = CAM_1080
    D = np.array([-0.25, 0.08, 0.001, -0.0015, 0.0])
    c, n = point_at_pixel(cam, 1500.0, 850.0, 100.0), tilted_normal(30, 200)
    truth = image_of(cam, c, n)
    # what a camera with distortion D shows: the rim points, distorted, and an ellipse fitted to them
    rim = ellipse_points(truth, 360)
    norm = np.column_stack([(rim[:, 0] - cam.cx) / cam.fx, (rim[:, 1] - cam.cy) / cam.fy, np.ones(len(rim))])
    raw, _ = cv2.projectPoints(norm, np.zeros(3), np.zeros(3), cam.K, D)
    seen = conic_to_ellipse(fit_conic(np.asarray(raw, dtype=np.float64).reshape(-1, 2)))
    assert abs(seen.cx - truth.cx) > 20  # the distortion is strong here
    fixed = undistort_ellipse(seen, cam.K, D)
    assert max(abs(fixed.cx - truth.cx), abs(fixed.cy - truth.cy)) < 0.05
    assert max(abs(fixed.a - truth.a), abs(fixed.b - truth.b)) < 0.05
    _, best = best_match(exact_pose(fixed, cam.K, R_IRIS), n)
    assert angle_between_deg(best.normal, n) < 0.2
    assert np.linalg.norm(best.center - c) < 0.1


def test_undistort_without_distortion_is_identity() -> None:
    e = Ellipse(700.25, 300.5, 80.0, 55.0, 33.0)
    out = undistort_ellipse(e, CAM_1080.K, np.zeros(5))
    assert np.allclose(out, e, atol=1e-7)


# --------------------------------------------------------------------------- the paper's formulas


def test_paper_matches_exact_for_a_centred_eye_at_small_angles() -> None:
    cam = CAM_1080
    c = point_at_pixel(cam, cam.cx, cam.cy, 100.0)
    worst_n = worst_c = 0.0
    for tilt, az in itertools.product((0, 2, 5, 10), range(0, 360, 30)):
        n = tilted_normal(tilt, az)
        _, p = best_match(paper_pose(image_of(cam, c, n), cam.K, R_IRIS), n)
        worst_n = max(worst_n, angle_between_deg(p.normal, n))
        worst_c = max(worst_c, float(np.linalg.norm(p.center - c)))
    # measured: 0.017 deg, 0.060 mm (the ellipse centre is not the image of the circle's centre)
    assert worst_n < 0.05, f"normal {worst_n} deg"
    assert worst_c < 0.1, f"centre {worst_c} mm"


def test_paper_frame_conversion_sign_conventions() -> None:
    """Facing the camera gives (0, 0, -1); the tilt goes the right way; off-centre positions keep
    their side (the paper's x is mirrored)."""
    cam = CAM_1080
    c = point_at_pixel(cam, cam.cx, cam.cy, 100.0)
    for cand in paper_pose(image_of(cam, c, np.array([0.0, 0.0, -1.0])), cam.K, R_IRIS):
        assert angle_between_deg(cand.normal, np.array([0.0, 0.0, -1.0])) < 1e-6
    n = tilted_normal(20, 0)  # tilted towards +x
    i, p = best_match(paper_pose(image_of(cam, c, n), cam.K, R_IRIS), n)
    assert angle_between_deg(p.normal, n) < 0.15
    mirrored = paper_pose(image_of(cam, c, n), cam.K, R_IRIS)[1 - i]
    assert angle_between_deg(mirrored.normal, np.array([-n[0], -n[1], n[2]])) < 0.15
    off = point_at_pixel(cam, 1700.0, 200.0, 100.0)
    p_off = paper_pose(image_of(cam, off, tilted_normal(10, 0)), cam.K, R_IRIS)[0]
    assert p_off.center[0] > 40 and p_off.center[1] < -20


def test_paper_correction_helps_off_centre_but_exact_is_far_better() -> None:
    cam = CAM_1080
    paper_errs, exact_errs = [], []
    for u, v in ((1500.0, cam.cy), (cam.cx, 950.0), (1800.0, 1000.0), (150.0, 100.0)):
        c = point_at_pixel(cam, u, v, 100.0)
        for tilt, az in itertools.product((0, 15, 30), range(0, 360, 60)):
            n = tilted_normal(tilt, az)
            e = image_of(cam, c, n)
            paper_errs.append(angle_between_deg(best_match(paper_pose(e, cam.K, R_IRIS), n)[1].normal, n))
            exact_errs.append(angle_between_deg(best_match(exact_pose(e, cam.K, R_IRIS), n)[1].normal, n))
    # measured: paper mean 16.4 deg, max 34.4 deg (a circle parallel to the image plane is seen as a
    # circle, which the weak-perspective correction then tilts by gamma); exact 0 within rounding
    assert np.mean(paper_errs) > 5.0
    assert max(exact_errs) < 1e-5
    assert np.mean(paper_errs) > 1e5 * max(max(exact_errs), 1e-10)


def test_paper_rejects_bad_ellipse() -> None:
    with pytest.raises(PoseError):
        paper_pose(Ellipse(10, 10, 5.0, 6.0, 0.0), CAM_1080.K, R_IRIS)


# --------------------------------------------------------------------------- ambiguity


def test_implied_eyeball_center_depth() -> None:
    c = np.array([1.0, 2.0, 100.0])
    eb = implied_eyeball_center(c, np.array([0.0, 0.0, -1.0]), R_EYE, R_IRIS)
    assert np.allclose(eb, [1.0, 2.0, 100.0 + 10.4494], atol=1e-4)
    with pytest.raises(PoseError):
        implied_eyeball_center(c, np.array([0.0, 0.0, -1.0]), 5.0, R_IRIS)


@pytest.mark.parametrize(("cam_name", "min_margin"), [("1920x1080", 0.6), ("640x360", 0.3)])
def test_sclera_rule_picks_the_true_solution_with_pixel_noise(cam_name: str, min_margin: float) -> None:
    """Sclera centre = projected eyeball centre ±5 px; measured smallest margins 0.78 / 0.44."""
    cam = CAMERAS[cam_name]
    rng = np.random.default_rng(7)
    cases = [(c, n) for c, n in grid(cam, max_view_deg=70.0) if angle_between_deg(n, np.array([0.0, 0.0, -1.0])) >= 30]
    assert len(cases) > 100
    for c, n in cases:
        cands = exact_pose(image_of(cam, c, n), cam.K, R_IRIS)
        truth_i, _ = best_match(cands, n)
        eyeball_px = cam.project(c - DEPTH * n)[0]
        sclera = eyeball_px + rng.uniform(-5.0, 5.0, 2)
        ch = choose_solution(cands, (float(sclera[0]), float(sclera[1])), cam.K, previous_normal=-n)
        assert ch.rule == "sclera"
        assert ch.index == truth_i, (c, n)
        assert min_margin < ch.margin <= 1.0


def test_sclera_rule_overrides_a_wrong_previous_normal() -> None:
    cam = CAM_1080
    c, n = point_at_pixel(cam, 1200.0, 400.0, 120.0), tilted_normal(25, 60)
    cands = exact_pose(image_of(cam, c, n), cam.K, R_IRIS)
    truth_i, _ = best_match(cands, n)
    eyeball_px = cam.project(c - DEPTH * n)[0]
    ch = choose_solution(cands, (float(eyeball_px[0]), float(eyeball_px[1])), cam.K, cands[1 - truth_i].normal)
    assert (ch.rule, ch.index) == ("sclera", truth_i)
    assert ch.margin > 0.99


def test_continuity_decides_near_frontal() -> None:
    """Seen nearly along its normal, the two candidates are within frontal_deg: a (misleading)
    sclera centre is ignored and the candidate closest to the previous normal is taken."""
    cam = CAM_1080
    c = point_at_pixel(cam, 1100.0, 500.0, 100.0)
    facing = -c / np.linalg.norm(c)  # towards the camera centre, off the optical axis
    previous = rotation_y(1.0) @ facing
    for k in range(20):
        n = rotation_x(0.05 * k) @ rotation_y(1.0 + 0.03 * k) @ facing
        cands = exact_pose(image_of(cam, c, n), cam.K, R_IRIS)
        wrong_i = 1 - best_match(cands, n)[0]
        bogus = cam.project(cands[wrong_i].center - DEPTH * cands[wrong_i].normal)[0]
        ch = choose_solution(cands, (float(bogus[0]), float(bogus[1])), cam.K, previous)
        assert ch.rule == "continuity"
        assert ch.separation_deg < 5.0
        assert angle_between_deg(ch.pose.normal, n) < 1e-5
        previous = ch.pose.normal


def test_no_sclera_uses_continuity_then_none() -> None:
    cam = CAM_1080
    c, n = point_at_pixel(cam, 800.0, 300.0, 100.0), tilted_normal(35, 250)
    cands = exact_pose(image_of(cam, c, n), cam.K, R_IRIS)
    truth_i, _ = best_match(cands, n)
    ch = choose_solution(cands, None, cam.K, tilted_normal(33, 245))
    assert (ch.rule, ch.index) == ("continuity", truth_i)
    assert ch.margin > 0.8
    ch = choose_solution(cands, None, cam.K, None)
    assert (ch.rule, ch.index, ch.margin) == ("none", 0, 0.0)
    assert ch.separation_deg > 60


# --------------------------------------------------------------------------- noise sensitivity


def perturbed(e: Ellipse, rng: np.random.Generator, sigma_px: float) -> Ellipse:
    d = rng.normal(0.0, sigma_px, 5)
    a, b = e.a + d[2], min(e.b + d[3], e.a + d[2])
    return Ellipse(e.cx + d[0], e.cy + d[1], a, b, e.angle_deg + math.degrees(d[4] / e.a))


@pytest.mark.parametrize(("cam_name", "bound_mean", "bound_p95"), [("1920x1080", 0.2, 0.45), ("640x360", 0.6, 1.3)])
def test_noise_sensitivity_of_the_exact_normal(cam_name: str, bound_mean: float, bound_p95: float) -> None:
    """0.1 px Gaussian noise on (cx, cy, a, b) and 0.1 px at the rim on the angle, at the paper's
    protocol geometry (iris 100 mm away, eye turned 30° about x and -30..30° about y).
    Measured: 1080p mean 0.12°, p95 0.27°; 360p mean 0.37°, p95 0.81°."""
    cam = CAMERAS[cam_name]
    rng = np.random.default_rng(3)
    eyeball = np.array([0.0, 0.0, 100.0 + DEPTH])
    errs = []
    for ay in range(-30, 31, 10):
        n = rotation_y(ay) @ tilted_normal(30, 90)
        c = eyeball + DEPTH * n
        e0 = image_of(cam, c, n)
        sclera_px = cam.project(eyeball)[0]
        for _ in range(60):
            ch = choose_solution(exact_pose(perturbed(e0, rng, 0.1), cam.K, R_IRIS),
                                 (float(sclera_px[0]), float(sclera_px[1])), cam.K, None)
            errs.append(angle_between_deg(ch.pose.normal, n))
    assert np.mean(errs) < bound_mean
    assert np.percentile(errs, 95) < bound_p95


def rotation_y(deg: float) -> FloatArray:
    t = math.radians(deg)
    return np.array([[math.cos(t), 0.0, math.sin(t)], [0.0, 1.0, 0.0], [-math.sin(t), 0.0, math.cos(t)]])


def rotation_x(deg: float) -> FloatArray:
    t = math.radians(deg)
    return np.array([[1.0, 0.0, 0.0], [0.0, math.cos(t), -math.sin(t)], [0.0, math.sin(t), math.cos(t)]])


def test_protocol_geometry_matches_the_paper_ground_truth_table() -> None:
    """The paper's table: 30° about x, then -30° about y gives (0.433, 0.5, -0.75)."""
    n = rotation_y(-30) @ tilted_normal(30, 90)
    assert np.allclose(n, [0.433, 0.5, -0.75], atol=1e-3)


# --------------------------------------------------------------------------- temporal filter


def filtered_track(centers: FloatArray, normals: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """Run the filter over a sequence; returns its (centre, unit normal) outputs."""
    state: PoseFilterState | None = None
    out_c, out_n = [], []
    for k, (c, n) in enumerate(zip(centers, normals, strict=True)):
        state, _ = filter_pose(state, c, n, k * dt, FilterParams())
        out_c.append(state.center.x)
        out_n.append(state.unit_normal)
    return np.array(out_c), np.array(out_n)


@pytest.mark.parametrize("speed_mm_s", [1.0, 30.0, 300.0])
def test_filter_lags_a_ramp_by_at_most_one_frame(speed_mm_s: float) -> None:
    dt = 1.0 / 30.0
    v = speed_mm_s * np.array([0.8, -0.6, 0.0])
    truth = np.array([0.0, 0.0, 100.0]) + v * (np.arange(90) * dt)[:, None]
    out_c, out_n = filtered_track(truth, np.tile([0.0, 0.0, -1.0], (90, 1)), dt)
    lag_s = np.linalg.norm(truth - out_c, axis=1)[30:] / speed_mm_s
    assert lag_s.max() <= dt  # slow drift lags most: 1 / (2 pi 5 Hz) = 31.8 ms < 33.3 ms
    assert np.allclose(out_n, [0.0, 0.0, -1.0])


def test_filter_reduces_jitter_and_keeps_unit_normals() -> None:
    rng = np.random.default_rng(11)
    n0, c0 = tilted_normal(20, 30), np.array([5.0, -3.0, 100.0])
    centers = c0 + rng.normal(0.0, 0.1, (300, 3))
    normals = n0 + rng.normal(0.0, 0.005, (300, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    out_c, out_n = filtered_track(centers, normals, 1.0 / 30.0)
    assert np.allclose(np.linalg.norm(out_n, axis=1), 1.0, atol=1e-12)

    def mean_errors(cs: FloatArray, ns: FloatArray) -> tuple[float, float]:
        return (float(np.linalg.norm(cs[10:] - c0, axis=1).mean()),
                float(np.mean([angle_between_deg(n, n0) for n in ns[10:]])))

    raw, out = mean_errors(centers, normals), mean_errors(out_c, out_n)
    assert out[0] < 0.8 * raw[0] and out[1] < 0.8 * raw[1], (raw, out)


@pytest.mark.parametrize(
    ("dc", "dn_deg", "dt", "restarted"),
    [(0.5, 1.0, 1 / 30, False), (8.0, 0.0, 1 / 30, True), (0.0, 30.0, 1 / 30, True), (0.0, 0.0, 0.5, True),
     (0.0, 0.0, 0.0, True), (0.0, 0.0, -0.1, True)],
)
def test_filter_resets_on_jumps_gaps_and_time_going_back(dc: float, dn_deg: float, dt: float, restarted: bool) -> None:
    p = FilterParams()
    c0, n0 = np.array([0.0, 0.0, 100.0]), tilted_normal(10, 0)
    state, first = filter_pose(None, c0, n0, 1.0, p)
    assert first
    c1, n1 = c0 + np.array([dc, 0.0, 0.0]), tilted_normal(10 + dn_deg, 0)
    state, again = filter_pose(state, c1, n1, 1.0 + dt, p)
    assert again is restarted
    if restarted:  # a restart outputs the measurement itself
        assert np.allclose(state.center.x, c1) and angle_between_deg(state.unit_normal, n1) < 1e-9
    else:
        assert 0 < float(np.linalg.norm(state.center.x - c0)) < dc


# --------------------------------------------------------------------------- confidence


def _choice(separation_deg: float, margin: float) -> Choice:
    pose = CirclePose(np.array([0.0, 0.0, 100.0]), np.array([0.0, 0.0, -1.0]))
    return Choice(pose, 0, "sclera", margin, separation_deg)


def test_confidence_combines_fit_ambiguity_and_consistency() -> None:
    conf = pose_confidence
    assert conf(0.9, _choice(40.0, 1.0), 5.0, None, None, 2.0, 5.0) == pytest.approx(0.9)
    assert conf(0.9, _choice(40.0, 0.0), 5.0, None, None, 2.0, 5.0) == pytest.approx(0.45)
    assert conf(0.9, _choice(2.0, 0.0), 5.0, None, None, 2.0, 5.0) == pytest.approx(0.9)  # frontal
    assert conf(1.0, _choice(40.0, 1.0), 5.0, 2.0, 0.0, 2.0, 5.0) == pytest.approx(math.exp(-0.5))
    assert conf(1.0, _choice(40.0, 1.0), 5.0, 0.0, 25.0, 2.0, 5.0) < 1e-5
    for fit in (-1.0, 2.0, float("nan")):
        assert 0.0 <= conf(fit, _choice(40.0, 0.5), 5.0, 1.0, 1.0, 2.0, 5.0) <= 1.0
    assert conf(float("nan"), _choice(40.0, 1.0), 5.0, None, None, 2.0, 5.0) == 0.0


# --------------------------------------------------------------------------- ambiguity over time


def sweep_through_frontal(cam: Intrinsics, frames: int, sclera_error_px: float, toward_wrong: bool,
                          start_wrong_frames: int = 0, seed: int = 0, distance_mm: float = 100.0,
                          ellipse_noise_px: float = 0.0) -> list[tuple[float, float, str]]:
    """The eye (fixed eyeball centre) turning -30..+30 deg about y at 30 frames/s; the sclera centre is the
    projected eyeball centre moved by ``sclera_error_px`` towards the wrong candidate's (``toward_wrong``) or in
    a random direction, and for the first ``start_wrong_frames`` frames exactly at the wrong one's.
    Returns (tilt deg, error deg, rule) per frame."""
    rng = np.random.default_rng(seed)
    eyeball = point_at_pixel(cam, cam.cx + 120.0 * cam.width / 1920, cam.cy - 60.0 * cam.width / 1920,
                             distance_mm + DEPTH)
    params, state = AmbiguityParams(), None
    out = []
    for i in range(frames):
        yaw = -30.0 + 60.0 * i / (frames - 1)
        los = -eyeball / np.linalg.norm(eyeball)
        n = rotation_y(yaw) @ los
        c = eyeball + DEPTH * n
        e = perturbed(image_of(cam, c, n), rng, ellipse_noise_px) if ellipse_noise_px else image_of(cam, c, n)
        cands = exact_pose(e, cam.K, R_IRIS)
        truth_i, _ = best_match(cands, n)
        px = [cam.project(k.center - DEPTH * k.normal)[0] for k in cands]
        if i < start_wrong_frames:
            sclera = px[1 - truth_i]
        else:
            d = px[1 - truth_i] - px[truth_i]
            u = d / np.linalg.norm(d) if toward_wrong and np.linalg.norm(d) > 1e-9 else rng.normal(size=2)
            sclera = px[truth_i] + sclera_error_px * u / np.linalg.norm(u)
        ch, state = track_ambiguity(state, cands, (float(sclera[0]), float(sclera[1])), cam.K, e.a, i / 30.0, params)
        out.append((abs(yaw), angle_between_deg(ch.pose.normal, n), ch.rule))
    return out


def test_tracks_hold_through_frontal_with_a_biased_sclera_box() -> None:
    """A sclera centre off by 0.3 iris radii, always towards the wrong solution: one frame alone picks wrong
    below ~10 deg of tilt (the test's own check), the tracked eyeball centre and the history keep it right."""
    cam = CAM_1080
    rows = sweep_through_frontal(cam, 300, sclera_error_px=0.3 * 80.0, toward_wrong=True)
    assert max(err for _, err, _ in rows) < 1e-3
    assert sweep_single_frame_errors(cam, 0.3 * 80.0) > 10  # the per-frame rule alone flips on these frames


def sweep_single_frame_errors(cam: Intrinsics, sclera_error_px: float) -> int:
    eyeball = point_at_pixel(cam, cam.cx + 120.0, cam.cy - 60.0, 100.0 + DEPTH)
    wrong = 0
    for i in range(300):
        n = rotation_y(-30.0 + 60.0 * i / 299) @ (-eyeball / np.linalg.norm(eyeball))
        cands = exact_pose(image_of(cam, eyeball + DEPTH * n, n), cam.K, R_IRIS)
        truth_i, _ = best_match(cands, n)
        px = [cam.project(k.center - DEPTH * k.normal)[0] for k in cands]
        d = px[1 - truth_i] - px[truth_i]
        if np.linalg.norm(d) < 1e-9:
            continue
        s = px[truth_i] + sclera_error_px * d / np.linalg.norm(d)
        ch = choose_solution(cands, (float(s[0]), float(s[1])), cam.K, None)
        wrong += angle_between_deg(ch.pose.normal, n) > 1.0
    return wrong


def test_a_wrong_start_is_corrected_by_a_consistent_sclera() -> None:
    """The first 5 frames' sclera centre sits on the wrong solution's eyeball (the tracks lock onto it); from
    then on an honest sclera (5 px noise) overturns the start within a few frames, despite the eyeball
    centre's history, whose evidence is clipped lower."""
    rows = sweep_through_frontal(CAM_1080, 300, sclera_error_px=5.0, toward_wrong=False, start_wrong_frames=5)
    assert all(err > 10.0 for _, err, _ in rows[:5])
    wrong_after = [i for i, (_, err, _) in enumerate(rows) if i >= 5 and err > 1e-3]
    assert wrong_after and max(wrong_after) <= 12, wrong_after
    assert {rule for _, _, rule in rows[30:]} <= {"sclera", "continuity"}


def test_ambiguity_history_expires() -> None:
    cam = CAM_1080
    c, n = point_at_pixel(cam, 800.0, 300.0, 100.0), tilted_normal(35, 250)
    e = image_of(cam, c, n)
    cands = exact_pose(e, cam.K, R_IRIS)
    truth_i, _ = best_match(cands, n)
    s = cam.project(c - DEPTH * n)[0]
    ch, state = track_ambiguity(None, cands, (float(s[0]), float(s[1])), cam.K, e.a, 0.0, AmbiguityParams())
    assert (ch.rule, ch.index) == ("sclera", truth_i) and isinstance(state, AmbiguityState)
    assert state.eyeball is None  # one frame: no track to be steady on yet, nothing learnt
    ch, state = track_ambiguity(state, cands, None, cam.K, e.a, 0.1, AmbiguityParams())
    assert (ch.rule, ch.index) == ("continuity", truth_i) and state.eyeball is not None  # a steady sure frame
    # past timeout_s the tracks' history is gone, but the tracked eyeball centre outlives it (memory_s: a blink)
    ch, _ = track_ambiguity(state, cands, None, cam.K, e.a, 0.7, AmbiguityParams())
    # it still picks; but a centre learnt from one still view is proven by nothing: the pick is a coin flip
    assert (ch.rule, ch.index) == ("none", truth_i) and ch.margin == 0.0
    ch, _ = track_ambiguity(state, cands, None, cam.K, e.a, 6.1, AmbiguityParams())  # > memory_s too
    assert (ch.rule, ch.index, ch.margin) == ("none", 0, 0.0)


def turning_eye(yaws: list[float], sclera: str, start_wrong_frames: int = 0,
                sclera_frames: int | None = None) -> list[tuple[float, float, AmbiguityState]]:
    """The eye (fixed eyeball centre, 100 mm away, 1080p) at the given yaws about y, one frame each at 30
    frames/s. ``sclera``: "true" (the sclera centre on the true projected eyeball centre), "drape" (three quarters
    of the way to the mirror solution's, as a drape over part of the rendered surgical eye put the detector's box),
    or "none"; the first ``start_wrong_frames`` frames have it exactly on the mirror's, and after
    ``sclera_frames`` frames there is none. Returns (gaze error deg, margin, state) per frame."""
    cam = CAM_1080
    eyeball = point_at_pixel(cam, cam.cx + 120.0, cam.cy - 60.0, 100.0 + DEPTH)
    los = -eyeball / np.linalg.norm(eyeball)
    params, state = AmbiguityParams(), None
    out = []
    for i, yaw in enumerate(yaws):
        n = rotation_y(yaw) @ los
        e = image_of(cam, eyeball + DEPTH * n, n)
        cands = exact_pose(e, cam.K, R_IRIS)
        truth_i, _ = best_match(cands, n)
        px = [cam.project(k.center - DEPTH * k.normal)[0] for k in cands]
        s: tuple[float, float] | None = None
        if i < start_wrong_frames:
            s = (float(px[1 - truth_i][0]), float(px[1 - truth_i][1]))
        elif sclera != "none" and (sclera_frames is None or i < sclera_frames):
            q = px[truth_i] if sclera == "true" else px[truth_i] + 0.75 * (px[1 - truth_i] - px[truth_i])
            s = (float(q[0]), float(q[1]))
        ch, state = track_ambiguity(state, cands, s, cam.K, e.a, i / 30.0, params)
        out.append((angle_between_deg(ch.pose.normal, n), ch.margin, state))
    return out


@pytest.mark.parametrize("sclera", ["true", "drape"])
def test_a_still_eye_is_no_surer_than_one_frame_of_its_sclera(sclera: str) -> None:
    """A still eye under a still camera, 15 deg oblique, for 3 s: its sclera box says the same every frame, right
    or wrong. When each frame's evidence was summed, the rendered surgical view (a drape puts the detector's box
    past the midpoint, towards the mirror solution's eyeball centre) was tracked 28 deg off in all its 300 frames,
    299 of them at confidence 0.8 or more: enough for the arm to take the eye. Now the pick still follows the box
    (and the decision's log-odds still saturate), but how sure it is stays what one frame of the box says, its
    persistent bias counted: right, a pick; the drape's, a coin flip (published untracked, below 0.5)."""
    rows = turning_eye([15.0] * 90, sclera)
    first = rows[0][1]
    assert all(abs(m - first) < 1e-9 for _, m, _ in rows)
    assert abs(rows[-1][2].log_odds) == AmbiguityParams().max_log_odds
    if sclera == "true":
        assert all(err < 1e-3 for err, _, _ in rows) and first > PoseConfig().min_ambiguity_margin
    else:
        assert all(err > 20.0 for err, _, _ in rows) and first < PoseConfig().min_ambiguity_margin


def test_turning_proves_the_tracked_centre() -> None:
    """The eye held at 25 deg, then turning to 10 deg: the true candidate's centre stays on the tracked one while
    the mirror's moves off where it was learnt. That proof adds up (the pick becomes surer than the sclera alone
    made it), and it carries the pick once the sclera is gone (a drape over the whole eye region)."""
    yaws = [25.0] * 10 + [25.0 - 15.0 * k / 29 for k in range(30)] + [10.0] * 20
    rows = turning_eye(yaws, "true")
    assert all(err < 1e-3 for err, _, _ in rows)
    proof = rows[-1][2].proof
    assert proof is not None and proof.earned > 4.0
    assert min(m for _, m, _ in rows[30:]) > rows[0][1] + 0.03  # 0.93 from one frame of the sclera
    unseen = turning_eye(yaws + [10.0 - 5.0 * k / 14 for k in range(15)], "true", sclera_frames=40)
    assert all(err < 1e-3 for err, _, _ in unseen) and min(m for _, m, _ in unseen[40:]) > 0.9
    # the same without the turn: nothing proves the centre, and without the sclera the pick stays as sure as the
    # sclera made it
    still = turning_eye([25.0] * 40, "true", sclera_frames=20)
    assert all(abs(m - still[0][1]) < 1e-9 for _, m, _ in still)


def test_a_centre_learnt_from_a_wrong_box_is_disproven_by_turning() -> None:
    """The first 10 frames' sclera sits on the mirror's eyeball centre: the tracks and the tracked centre lock onto
    it. Then the eye turns with no sclera seen: the true centre stays where the other candidate was, so the proof
    goes against the tracked centre. The wrong pick is never surer than one frame of the box made it, then a coin
    flip, and once the proof outweighs any sclera box the pick turns to the true gaze, sure of it."""
    yaws = [25.0] * 10 + [25.0 - 15.0 * k / 29 for k in range(30)]
    rows = turning_eye(yaws, "none", start_wrong_frames=10)
    assert all(err > 20.0 for err, _, _ in rows[:10])
    wrong = [i for i, (err, _, _) in enumerate(rows) if err > 1.0]
    assert max(rows[i][1] for i in wrong) <= rows[0][1] + 1e-9
    assert any(rows[i][1] == 0.0 for i in wrong)  # a coin flip before it turns
    assert max(wrong) < 25 and all(err < 1e-3 for err, _, _ in rows[max(wrong) + 1:])
    assert rows[-1][1] > 0.9


@pytest.mark.parametrize("frames", [24, 40])
def test_fast_frontal_crossing_keeps_the_true_track(frames: int) -> None:
    """The paper360 geometry (iris 50 mm away, 640x360), -30..+30 deg in 24 or 40 frames (75 or 45 deg/s at
    30 Hz), 0.05 px of noise on the ellipse: the two tracks' eyeball centres meet in the frontal view, where the
    noise makes them jitter by about their separation, and the mirror's then moves away 1 mm a frame. Matching
    them at their own rates, fading what the log-odds knew while they are too close, and keeping the tracked
    eyeball centre still meanwhile, keeps the true one (the last positions alone swapped them after the
    crossing on most of these sweeps)."""
    for seed in range(10):
        rows = sweep_through_frontal(CAM_360, frames, sclera_error_px=2.0, toward_wrong=False, seed=seed,
                                     distance_mm=50.0, ellipse_noise_px=0.05)
        assert max(err for _, err, _ in rows) < 5.0, (seed, [round(err, 1) for _, err, _ in rows])


def test_a_frame_whose_centre_jumped_teaches_the_tracked_eyeball_nothing() -> None:
    """A lid opening over the limbus gives one flattened, confident-looking ellipse: its implied eyeball centre
    jumps from where the track had it. It must not move the tracked centre (one sample with a small variance
    moved it 0.76 mm in the closed loop: a steady 4-5 deg gaze error after a blink); steady frames keep teaching."""
    cam = CAM_1080
    c, n = point_at_pixel(cam, 800.0, 300.0, 100.0), tilted_normal(25, 200)
    sclera = cam.project(c - DEPTH * n)[0]
    s = (float(sclera[0]), float(sclera[1]))
    # a centre whose variance grows fast (a moving head), so the gate alone lets the jumped sample in
    p = AmbiguityParams(ball=EyeballParams(process_mm2_s=3.0))
    state = None
    for k in range(10):
        cands = exact_pose(image_of(cam, c, n), cam.K, R_IRIS)
        _, state = track_ambiguity(state, cands, s, cam.K, 60.0, 0.033 * k, p)
    assert state is not None and state.eyeball is not None
    before = state.eyeball
    assert float(np.linalg.norm(before.center - (c - DEPTH * n))) < 0.05
    bad_n = tilted_normal(35, 200)  # the same centre, 10 deg more tilted: the eyeball 1.8 mm off
    cands = exact_pose(image_of(cam, c, bad_n), cam.K, R_IRIS)
    _, unsteady = track_ambiguity(state, cands, s, cam.K, 60.0, 0.33, replace(p, eyeball_update_step_mm=100.0))
    assert unsteady.eyeball is not None and float(np.linalg.norm(unsteady.eyeball.center - before.center)) > 0.3
    _, state = track_ambiguity(state, cands, s, cam.K, 60.0, 0.33, p)
    assert state.eyeball is not None and np.allclose(state.eyeball.center, before.center)
    after = state.eyeball
    assert after.var > before.var  # nothing learnt, only the process noise
    # once the track is steady again (its rate after the jump fades within a few frames) it learns again
    for k in range(10):
        cands = exact_pose(image_of(cam, c, n), cam.K, R_IRIS)
        _, state = track_ambiguity(state, cands, s, cam.K, 60.0, 0.4 + 0.033 * k, p)
    assert state.eyeball is not None and state.eyeball.var < after.var  # unlearnt, it would have grown by 1 mm^2

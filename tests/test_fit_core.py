"""services.fit.core against the synthetic renderer's exact limbus truth (pye3d style: metric
errors against ground truth, explicit tolerances).

Frames come from ``services.sim`` (its named scenes, or one of them with the appearance changed).
The iris box handed to the fit is the truth's visible-iris box moved and resized by up to 10 %,
and the crop follows detect's rule (iris box grown by 35 %, cut to the sclera box), so the fit
sees what it will see behind the detector.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import cv2
import msgspec
import numpy as np
import pytest
from numpy.typing import NDArray

from services.common.geometry import Ellipse
from services.fit.config import FitConfig
from services.fit.core import (
    BoxPx,
    FitInputError,
    FitResult,
    dark_sides,
    fit_iris,
    grown_boxes,
    plain_fit,
    pupil_boxes,
)
from services.sim.appearance import IRIS_COLORS, Light, Look, ShadowBand
from services.sim.scenes import Scene, get_scene
from services.sim.truth import Truth

cv2.setNumThreads(1)

CFG = FitConfig()
LOST_PX = 30.0  # the paper's definition of a lost frame


@dataclass(frozen=True)
class Shot:
    """A rendered frame as the fit stage receives it, with its truth."""

    crop: NDArray[np.uint8]
    offset: tuple[int, int]
    iris_box: BoxPx
    sclera_box: BoxPx | None
    truth: Truth


def detect_crop(size: tuple[int, int], iris: BoxPx, sclera: BoxPx | None, margin: float = 0.35) -> tuple[int, ...]:
    """Detect's eye-region rule: the iris box grown by ``margin``, cut to the sclera box but never
    into the iris box, clipped to the ``size = (w, h)`` image."""
    w, h = size
    iw, ih = iris[2] - iris[0], iris[3] - iris[1]
    x0, y0, x1, y1 = iris[0] - margin * iw, iris[1] - margin * ih, iris[2] + margin * iw, iris[3] + margin * ih
    if sclera is not None:
        x0, y0 = min(max(x0, sclera[0]), iris[0]), min(max(y0, sclera[1]), iris[1])
        x1, y1 = max(min(x1, sclera[2]), iris[2]), max(min(y1, sclera[3]), iris[3])
    return max(0, math.floor(x0)), max(0, math.floor(y0)), min(w, math.ceil(x1)), min(h, math.ceil(y1))


def jittered(box: BoxPx, rng: np.random.Generator, frac: float) -> BoxPx:
    """``box`` moved by up to ``frac`` of its size and resized by up to ``frac``."""
    w, h = box[2] - box[0], box[3] - box[1]
    jx, jy, js = rng.uniform(-frac, frac, 3)
    return (box[0] + jx * w - js * w / 2, box[1] + jy * h - js * h / 2,
            box[2] + jx * w + js * w / 2, box[3] + jy * h + js * h / 2)


def shoot(img: NDArray[np.uint8], truth: Truth, iris_box: BoxPx) -> Shot:
    """Cut the crop detect would send for ``iris_box``."""
    h, w = img.shape[:2]
    x0, y0, x1, y1 = detect_crop((w, h), iris_box, truth.sclera_box)
    return Shot(np.ascontiguousarray(img[y0:y1, x0:x1]), (x0, y0), iris_box, truth.sclera_box, truth)


def shots(scene: Scene, n: int, jitter: float = 0.1, seed: int = 0) -> list[Shot]:
    """``n`` frames spread over the scene's sweep, each with a jittered box."""
    rng = np.random.default_rng(seed)
    out = []
    for i in np.linspace(0, scene.frames - 1, n).round().astype(int):
        img, truth = scene.render(int(i))
        assert truth.iris_box is not None
        out.append(shoot(img, truth, jittered(truth.iris_box, rng, jitter)))
    return out


def fit(s: Shot, cfg: FitConfig = CFG) -> FitResult:
    return fit_iris(s.crop, s.offset, s.iris_box, s.sclera_box, cfg)


def centre_error(e: Ellipse | None, truth: Truth) -> float:
    return math.inf if e is None else math.hypot(e.cx - truth.iris.cx, e.cy - truth.iris.cy)


def errors(results: list[FitResult], frames: list[Shot]) -> NDArray[np.float64]:
    pairs = zip(results, frames, strict=True)
    return np.array([centre_error(r.ellipse if r.found else None, s.truth) for r, s in pairs])


def with_appearance(scene: Scene, **changes: Any) -> Scene:
    """``scene`` with its appearance changed in every frame."""
    base = scene.appearance
    return dataclasses.replace(scene, appearance=lambda tex, t, cam: dataclasses.replace(base(tex, t, cam), **changes))


@pytest.fixture(scope="module")
def paper1080() -> list[Shot]:
    return shots(get_scene("paper1080"), 16)


@pytest.fixture(scope="module")
def paper360() -> list[Shot]:
    return shots(get_scene("paper360"), 16)


# ------------------------------------------------------------------------------- accuracy


@pytest.mark.parametrize(("name", "mean_px", "max_px"), [("paper1080", 0.05, 0.12), ("paper360", 0.1, 0.3)])
def test_paper_protocol_accuracy(name: str, mean_px: float, max_px: float, request: pytest.FixtureRequest) -> None:
    """The paper reports 0.119 px (1080p) and 0.749 px (360p) mean centre error; the targets are
    those, and the fit must be well inside them, with no frame lost."""
    frames: list[Shot] = request.getfixturevalue(name)
    results = [fit(s) for s in frames]
    err = errors(results, frames)
    assert all(r.found for r in results)
    assert err.mean() <= mean_px and err.max() <= max_px, err.round(3)
    for r, s in zip(results, frames, strict=True):
        e, t = r.ellipse, s.truth.iris
        assert e is not None
        assert abs(e.a - t.a) <= 0.3 and abs(e.b - t.b) <= 0.3, (e, t)
        assert r.residual_px < 0.5 and r.inliers >= 0.8 * CFG.rays and 0.5 < r.confidence <= 1.0


def test_axes_and_angle_of_a_tilted_iris() -> None:
    """tilt1080: the eye turned 30 deg about x, then swept about y: b/a down to ~0.75, any angle."""
    frames = shots(get_scene("tilt1080"), 8)
    for s in frames:
        r = fit(s)
        e, t = r.ellipse, s.truth.iris
        assert r.found and e is not None
        assert centre_error(e, s.truth) <= 0.1
        assert abs(e.a - t.a) <= 0.3 and abs(e.b - t.b) <= 0.3
        turn = abs((e.angle_deg - t.angle_deg + 90.0) % 180.0 - 90.0)
        assert turn <= 1.0, (e, t)


def test_box_off_by_ten_percent(paper1080: list[Shot]) -> None:
    """The detector's box may be 10 % off in size and position: same fit to 0.05 px."""
    s = paper1080[5]
    assert s.truth.iris_box is not None
    x0, y0, x1, y1 = s.truth.iris_box
    w, h = x1 - x0, y1 - y0
    img, _ = get_scene("paper1080").render(s.truth.frame)
    for dx, dy, ds in [(0.1, 0, 0), (-0.1, 0, 0), (0, 0.1, 0), (0, -0.1, 0), (0, 0, 0.1), (0, 0, -0.1),
                       (0.1, 0.1, -0.1), (-0.1, -0.1, 0.1)]:
        box = (x0 + dx * w - ds * w / 2, y0 + dy * h - ds * h / 2, x1 + dx * w + ds * w / 2, y1 + dy * h + ds * h / 2)
        assert centre_error(fit(shoot(img, s.truth, box)).ellipse, s.truth) <= 0.05, (dx, dy, ds)


def test_deterministic(paper360: list[Shot]) -> None:
    """Same input, same numbers (inproc and pipeline modes must agree)."""
    assert fit(paper360[3]) == fit(paper360[3])


# ----------------------------------------------------------------------------- robustness


def test_plain_fit_baseline_works_without_a_strong_shadow(paper1080: list[Shot]) -> None:
    """The baseline is a fair one: on the paper protocol it finds the iris to about a pixel."""
    plain = np.array([centre_error(plain_fit(s.crop, s.offset, s.iris_box), s.truth) for s in paper1080])
    assert np.median(plain) <= 0.5 and np.all(plain <= 2.0), plain.round(2)


def test_shadow_sweep_plain_fit_loses_frames_refined_fit_does_not() -> None:
    """shadow1080: a dark (75 %), sharp-edged band sweeps across the eye and back. The plain
    threshold-and-contour fit loses frames (> 30 px off); the fit loses none and stays sub-pixel."""
    frames = shots(get_scene("shadow1080"), 24, seed=3)
    plain = np.array([centre_error(plain_fit(s.crop, s.offset, s.iris_box), s.truth) for s in frames])
    err = errors([fit(s) for s in frames], frames)
    assert np.sum(plain > LOST_PX) >= 2, plain.round(1)
    assert np.all(err <= 0.15), err.round(3)
    assert err.mean() <= 0.05


def test_local_shadow_edge_across_the_limbus() -> None:
    """A narrow hard-edged shadow whose edge runs through the iris centre at 1080p."""
    scene = with_appearance(get_scene("paper1080"), shadows=(
        ShadowBand(angle_deg=80.0, offset_px=40.0, width_px=140.0, softness_px=4.0, depth=0.7),))
    frames = shots(scene, 6, seed=4)
    err = errors([fit(s) for s in frames], frames)
    assert np.all(err <= 0.15), err.round(3)


def test_eyelids_cover_the_limbus() -> None:
    """eyelids720: lids hide the top and bottom of the limbus (only 55-77 % of the iris shows,
    the crop is cut to the lid opening). With the whiteness weights (the renderer's skin is coloured, its sclera
    white): no frame lost; near frontal sub-pixel."""
    scene = get_scene("eyelids720")
    frames = shots(scene, 16, seed=5)
    cfg = msgspec.structs.replace(CFG, whiteness_weight=True)
    results = [fit(s, cfg) for s in frames]
    err = errors(results, frames)
    assert all(r.found for r in results)
    # min_size_ratio 0.7 turns down the smaller contours lid margins make (0.55, needed by the first, looser
    # detector, let one of these 16 frames lock onto one at 35 px)
    assert np.all(err < 15.0), err.round(2)
    assert np.median(err) <= 2.5, err.round(2)
    frontal = [e for e, s in zip(err, frames, strict=True) if s.truth.iris_visible_fraction >= 0.74]
    assert frontal and np.median(frontal) <= 0.5, err.round(2)


def test_eyelids_without_whiteness_weights_the_default() -> None:
    """The default leaves colour out (on real photos and surgery it removed more limbus edges than lid edges):
    on the renderer's lids that costs accuracy at the strongest tilts -- measured 2 of 16 lost to the confidence
    gate (1-3 over RANSAC seeds; 256 hypotheses pick the lid-and-limbus consensus a little more often than 64 did,
    and the real training split's limbi a good deal more often), 2 off by 20-32 px -- while near-frontal frames
    stay sub-pixel. A known cost, bounded here. The box widened to one side (``box_extend``, for real detector
    boxes that miss a side of the iris: 27 against 21 of 40 such boxes on real photos) costs one more of these 16
    (the strongest tilt: a fit already of the wrong shape widens to one over the lid's shadow)."""
    frames = shots(get_scene("eyelids720"), 16, seed=5)
    results = [fit(s) for s in frames]
    err = errors(results, frames)
    assert sum(not r.found for r in results) <= 2
    assert np.sum(err[np.isfinite(err)] > 15.0) <= 3, err.round(2)
    frontal = [e for e, s in zip(err, frames, strict=True) if s.truth.iris_visible_fraction >= 0.74]
    assert frontal and np.median(frontal) <= 0.5, err.round(2)


def test_eye_off_the_optical_axis() -> None:
    """offcentre1080: the eye 44 mm off the axis, gaze in a figure of eight up to 40 deg. The eye
    prior (weak perspective) must not reject these well-seen irises."""
    frames = shots(get_scene("offcentre1080"), 8, seed=12)
    results = [fit(s) for s in frames]
    err = errors(results, frames)
    assert all(r.found for r in results) and np.all(err <= 0.15), err.round(3)


def test_misplaced_sclera_box_costs_confidence_not_the_fit() -> None:
    """A sclera box far from the eye: the lid-covered iris is fitted without the eye prior, at
    half the confidence."""
    img, truth = get_scene("eyelids720").render(150)
    assert truth.iris_box is not None and truth.sclera_box is not None
    good = shoot(img, truth, truth.iris_box)
    sb = truth.sclera_box
    wrong = dataclasses.replace(good, sclera_box=(sb[0] + 150.0, sb[1] - 60.0, sb[2] + 150.0, sb[3] - 60.0))
    ok, off = fit(good), fit(wrong)
    assert ok.found and off.found
    assert centre_error(off.ellipse, truth) <= 1.0 and centre_error(ok.ellipse, truth) <= 0.5
    assert off.confidence <= 0.5 * ok.confidence + 0.05


def test_dark_iris_is_not_confused_with_the_pupil() -> None:
    """darkiris720: an iris hardly darker than the pupil, dim noisy light, a pupil that dilates."""
    frames = shots(get_scene("darkiris720"), 8, seed=6)
    results = [fit(s) for s in frames]
    err = errors(results, frames)
    assert np.all(err <= 0.1), err.round(3)
    for r, s in zip(results, frames, strict=True):
        assert r.ellipse is not None and abs(r.ellipse.a - s.truth.iris.a) <= 0.5


def test_light_iris_does_not_lock_onto_the_pupil() -> None:
    """A light blue iris: the pupil edge is the strongest edge inside the box; the fit must
    return the limbus (its size, not the pupil's)."""
    scene = dataclasses.replace(get_scene("paper360"), look=Look(iris_color=IRIS_COLORS["light_blue"]))
    frames = shots(scene, 6, seed=7)
    for s in frames:
        r = fit(s)
        assert r.ellipse is not None and abs(r.ellipse.a - s.truth.iris.a) <= 0.5
        assert centre_error(r.ellipse, s.truth) <= 0.1


def test_highlight_on_the_iris() -> None:
    """A large, saturated corneal highlight on the iris next to the limbus (light 50 deg off axis)."""
    glare = Light(direction=(math.sin(math.radians(50.0)), 0.0, -math.cos(math.radians(50.0))), intensity=0.5,
                  specular=255.0, spec_width=0.08)
    scene = with_appearance(get_scene("paper1080"), lights=(Light(), glare))
    frames = shots(scene, 6, seed=8)
    err = errors([fit(s) for s in frames], frames)
    assert np.all(err <= 0.15), err.round(3)


def test_warm_light_with_a_highlight_beside_the_limbus() -> None:
    """yaw40_960 around frame 85 of 300: warm white balance makes the sclera cream, and a saturated corneal
    highlight sits just outside the limbus. Balancing the whiteness on the highlight (white whatever the light)
    made the whole sclera look coloured and every edge lost its weight; it is balanced on unclipped samples."""
    scene = get_scene("yaw40_960")
    for i in (80, 85, 90):
        img, truth = scene.render(i, 300)
        assert truth.iris_box is not None
        r = fit(shoot(img, truth, truth.iris_box))
        assert r.found and centre_error(r.ellipse, truth) < 0.5, (i, r)


def test_blur_and_noise() -> None:
    """640x360 with a 2.5 px blur and heavy read noise."""
    scene = with_appearance(get_scene("paper360"), blur_sigma_px=2.5, noise_sigma=6.0)
    frames = shots(scene, 6, seed=9)
    err = errors([fit(s) for s in frames], frames)
    assert np.all(err <= 0.3), err.round(3)


def test_mono_crop() -> None:
    """A mono8 crop (no colour, so no whiteness weights) of the paper protocol."""
    frames = shots(get_scene("paper360"), 6, seed=10)
    for s in frames:
        mono = np.asarray(cv2.cvtColor(s.crop, cv2.COLOR_BGR2GRAY), dtype=np.uint8)
        r = fit_iris(mono, s.offset, s.iris_box, s.sclera_box, CFG)
        assert centre_error(r.ellipse, s.truth) <= 0.1


def test_no_iris_in_the_box_is_not_found(paper360: list[Shot]) -> None:
    """A box on bare sclera/drape: not found, with a reason, no ellipse claimed as found."""
    s = paper360[8]
    img, _ = get_scene("paper360").render(s.truth.frame)
    box = (20.0, 20.0, 90.0, 90.0)
    r = fit_iris(np.ascontiguousarray(img[0:120, 0:120]), (0, 0), box, None, CFG)
    assert not r.found and r.reason and r.confidence == 0.0


def test_eyeball_silhouette_is_not_taken_for_the_iris() -> None:
    """A detector box around the whole eyeball on a bright, over-exposed backdrop: the silhouette's rim (bright
    sclera inside, a dark contact shadow then white outside) has a strong dark->bright edge all round; the
    interior-contrast check turns it down, so the fit finds the iris or nothing -- never the eyeball."""
    scene = get_scene("glare720")
    for i in (0, 3, 6):
        img, truth = scene.render(i, 100)
        assert truth.sclera_box is not None
        x0, y0, x1, y1 = truth.sclera_box
        box = (x0 - 4.0, y0 - 4.0, x1 + 4.0, y1 + 4.0)  # as loose as the detector's worst boxes
        r = fit(shoot(img, truth, box))
        if r.found:
            assert centre_error(r.ellipse, truth) < 3.0, (i, r)
        else:
            assert r.reason == "bright_inside" and r.confidence == 0.0, (i, r)
        without = fit(shoot(img, truth, box), msgspec.structs.replace(CFG, interior_contrast=-1.0))
        assert without.found and without.ellipse is not None and without.ellipse.a > 1.5 * truth.iris.a, (i, without)


# ------------------------------------------------------------------------------ sclera centre


def test_sclera_centre_is_the_visible_eye_centre() -> None:
    """The sclera centre is the visible eye's centre (the centroid of sclera and iris inside the
    lid opening), not pulled towards the iris, which is up to ~75 px from it at 30 deg."""
    for name, tol in (("paper1080", 1.0), ("eyelids720", 4.0)):
        scene = get_scene(name)
        for i in (0, 75, 150, 225, 299):
            img, truth = scene.render(i)
            assert truth.iris_box is not None and truth.sclera_center_px is not None
            r = fit(shoot(img, truth, truth.iris_box))
            assert r.sclera_center is not None
            assert math.dist(r.sclera_center, truth.sclera_center_px) <= tol, (name, i, r.sclera_center)


def test_no_sclera_box_no_sclera_centre(paper360: list[Shot]) -> None:
    s = paper360[2]
    r = fit_iris(s.crop, s.offset, s.iris_box, None, CFG)
    assert r.sclera_center is None and centre_error(r.ellipse, s.truth) <= 0.1


# ------------------------------------------------------------------------------ input checks


def test_bad_inputs_raise_fit_input_error_with_reason(paper360: list[Shot]) -> None:
    s = paper360[0]
    h, w = s.crop.shape[:2]
    ox, oy = s.offset
    cases: list[tuple[object, BoxPx, str]] = [
        (s.crop.astype(np.float32), s.iris_box, "bad_crop"),
        (s.crop[:, :, :2], s.iris_box, "bad_crop"),
        (s.crop[:4, :4], s.iris_box, "crop_too_small"),
        (s.crop, (math.nan, oy, ox + 10.0, oy + 10.0), "bad_box"),
        (s.crop, (ox + 20.0, oy + 20.0, ox + 10.0, oy + 30.0), "bad_box"),
        (s.crop, (ox - 50.0, oy, ox - 10.0, oy + 40.0), "box_outside_crop"),
        (s.crop, (ox, oy, ox + w + 40.0, oy + h + 40.0), "crop_too_small"),
        (s.crop, (ox + 5.0, oy + 5.0, ox + 8.0, oy + 8.0), "box_too_small"),
    ]
    for crop, box, reason in cases:
        with pytest.raises(FitInputError) as info:
            fit_iris(crop, s.offset, box, s.sclera_box, CFG)  # type: ignore[arg-type]
        assert info.value.reason == reason, (box, info.value)


def test_the_larger_limbus_is_looked_for_in_the_box_grown_and_widened_to_either_side() -> None:
    cfg = msgspec.structs.replace(FitConfig(), box_grow=1.2, box_extend=0.5)
    box = (100.0, 50.0, 200.0, 110.0)  # 100 x 60
    grown, left, right = grown_boxes(box, (400, 600), cfg, tracked=False)
    assert grown == pytest.approx((90.0, 44.0, 210.0, 116.0))  # about its centre
    assert left == pytest.approx((50.0, 44.0, 200.0, 116.0))  # half its width to the left, grown up and down alike
    assert right == pytest.approx((100.0, 44.0, 250.0, 116.0))
    # a track leads the fit: only its start is refitted, in the box grown about its centre
    assert grown_boxes(box, (400, 600), cfg, tracked=True) == [grown]
    # cut to the image
    assert grown_boxes((5.0, 5.0, 105.0, 65.0), (70, 600), cfg, tracked=False)[1] == pytest.approx(
        (0.0, 0.0, 105.0, 69.0))
    assert len(grown_boxes(box, (400, 600), msgspec.structs.replace(cfg, box_grow=1.0), tracked=False)) == 2
    assert grown_boxes(box, (400, 600), msgspec.structs.replace(cfg, box_extend=0.0), tracked=False) == [grown]


def test_a_box_that_may_hold_a_pupil_is_grown_about_its_centre_and_only_then() -> None:
    cfg = msgspec.structs.replace(FitConfig(), pupil_box_grow=(2.0, 3.0), pupil_box_eye_ratio=3.4)
    box = (100.0, 50.0, 120.0, 66.0)  # 20 x 16: grown as a square of its longer side
    eye = (40.0, 40.0, 180.0, 80.0)  # the eye opening 7 times as wide: a pupil's box, perhaps
    assert pupil_boxes(box, eye, (400, 600), cfg) == [pytest.approx((90.0, 38.0, 130.0, 78.0)),
                                                      pytest.approx((80.0, 28.0, 140.0, 88.0))]
    assert pupil_boxes(box, (40.0, 40.0, 108.0, 80.0), (400, 600), cfg) == []  # 3.4 times: an iris' box
    assert pupil_boxes(box, None, (400, 600), cfg) == []  # no eye opening to judge it by
    assert pupil_boxes(box, eye, (400, 600), msgspec.structs.replace(cfg, pupil_box_grow=())) == []  # off
    assert pupil_boxes(box, eye, (60, 125), cfg)[1] == pytest.approx((80.0, 28.0, 124.0, 59.0))  # cut to the image


def test_a_boundary_inside_the_iris_has_iris_beyond_it_on_the_side_it_leaves_out() -> None:
    img = np.full((200, 300), 210, np.uint8)  # sclera
    cv2.circle(img, (150, 100), 50, 70, -1)  # the iris
    cv2.circle(img, (150, 100), 15, 10, -1)  # the pupil
    assert dark_sides(img, Ellipse(150, 100, 50, 50, 0), 0.3) == (False, False)  # the limbus: sclera both sides
    # one side on the limbus, the other inside the iris: iris beyond its left side, sclera beyond its right
    assert dark_sides(img, Ellipse(165, 100, 35, 35, 0), 0.3) == (True, False)
    assert dark_sides(img, Ellipse(135, 100, 35, 35, 0), 0.3) == (False, True)
    assert dark_sides(img, Ellipse(150, 100, 50, 50, 0), 0.0) == (True, True)  # 0: both, always
    assert dark_sides(img, Ellipse(20, 100, 60, 60, 0), 0.3) == (True, True)  # one side outside the image


def test_config_defaults_validate_and_bad_fields_are_named() -> None:
    FitConfig().validate()
    for field, value in [("k", 0.0), ("k", 3.0), ("rays", 4), ("search_frac", 1.5), ("min_inlier_fraction", 2.0),
                         ("min_size_ratio", -1.0), ("max_size_ratio", 0.5), ("blur_sigma_px", math.nan),
                         ("whiteness_range", (0.9, 0.7)), ("search_shrink", 0.0), ("min_inliers", 500),
                         ("box_grow", 0.8), ("box_grow_min_ratio", 0.9), ("box_grow_darkness", math.nan),
                         ("box_extend", -0.1), ("box_extend", 1.5), ("box_extend_side_darkness", 2.0),
                         ("upright_ratio", 0.5), ("upright_ratio", -1.0), ("pupil_box_grow", (2.0, 0.9)),
                         ("pupil_box_grow", (math.inf,)), ("pupil_box_eye_ratio", 0.0),
                         ("pupil_box_centre_frac", -0.1), ("pupil_box_min_eye_ratio", math.nan),
                         ("pupil_box_darkness", 1.5)]:
        with pytest.raises(ValueError, match=field):
            msgspec.structs.replace(FitConfig(), **{field: value}).validate()
    with pytest.raises(msgspec.ValidationError):
        msgspec.convert({"k": 0.9, "no_such_setting": 1}, FitConfig)


# ----------------------------------------------------------------------------------- timing


def test_a_video_frame_refines_only_from_its_track_and_a_still_frame_a_few_starts(
        paper1080: list[Shot], paper360: list[Shot], monkeypatch: pytest.MonkeyPatch) -> None:
    """The cost of a fit, counted in refinements (each is the bulk of a fit's time; ``irisnav bench pipeline`` times
    them: fit p50 8.9 ms at 1080p, detect's crop included): a video frame refines the track's prediction alone and
    stops there (no other start, no grown box to search again); a still frame (or a new track) tries the paper's
    coarse ellipse and the box's and looks for a larger limbus in the grown and the widened boxes."""
    import services.fit.core as fit_core

    calls: list[bool] = []
    refine = fit_core._refine

    def counted(*args: Any, **kwargs: Any) -> Any:
        calls.append(True)
        return refine(*args, **kwargs)

    monkeypatch.setattr(fit_core, "_refine", counted)
    for frames in (paper1080, paper360):
        still, video = [], []
        for s in frames:
            calls.clear()
            first = fit(s)
            still.append(len(calls))
            assert first.found and first.ellipse is not None
            calls.clear()
            again = fit_iris(s.crop, s.offset, s.iris_box, s.sclera_box, CFG, first.ellipse, first.confidence)
            video.append(len(calls))
            assert again.found
        assert max(video) <= 2, video  # the track's start, in the box and at most in the grown box
        assert float(np.median(video)) == 1, video
        assert 2 <= float(np.median(still)) <= 4, still  # 2-3 now

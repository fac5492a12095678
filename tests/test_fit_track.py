"""The fit stage over a video (the track: smoothing, the jump gate, confirmation, expiry) and the pupil checks
that keep a pupil boxed as the iris from being tracked."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import cv2
import msgspec
import numpy as np
import pytest

from schemas import Box, Crop, Header, IrisFit, Regions
from services.common.geometry import Ellipse
from services.fit import core as fit_core
from services.fit.config import FitConfig
from services.fit.core import (
    FitResult,
    _Candidate,
    components_ellipse,
    edge_shift,
    ellipse_components,
    ellipse_points,
    eye_size_agreement,
    fading_best,
    fit_iris,
    nan_median,
    pupil_likeness,
    shifted_start,
    to_mono,
    track_agrees,
    track_predict,
    track_reference,
    track_start,
    track_update,
)
from services.fit.node import FitNode
from tests.test_fit_real import eye_image, truth

CFG = FitConfig()
BoxT = tuple[float, float, float, float]


def _regions(img: np.ndarray, iris: BoxT, stamp_ns: int, sclera: BoxT | None = None, seq: int = 0) -> Regions:
    boxes = [Box(label="iris", class_id=0, score=0.9, x0=iris[0], y0=iris[1], x1=iris[2], y1=iris[3])]
    if sclera is not None:
        boxes.append(Box(label="sclera", class_id=1, score=0.9, x0=sclera[0], y0=sclera[1], x1=sclera[2],
                         y1=sclera[3]))
    return Regions(header=Header(seq=seq, stamp_ns=stamp_ns, frame_id="camera"), image_width=img.shape[1],
                   image_height=img.shape[0], boxes=tuple(boxes),
                   crop=Crop(x0=0, y0=0, width=img.shape[1], height=img.shape[0], encoding="bgr8",
                             data=np.ascontiguousarray(img).tobytes()))


def _feed(node: FitNode, img: np.ndarray, iris: BoxT, t_s: float, seq: int = 0) -> IrisFit:
    (topic, msg), = node.handle("regions", _regions(img, iris, round(t_s * 1e9), seq=seq), 0)
    assert topic == "iris" and isinstance(msg, IrisFit)
    return msg


def _box_at(cx: float, cy: float = 120.0, r: float = 50.0) -> BoxT:
    return (cx - r, cy - r, cx + r, cy + r)


# ------------------------------------------------------------------------------------ the filter


def test_ellipse_components_round_trip_through_the_angle_wrap() -> None:
    for e in [Ellipse(10.0, 20.0, 50.0, 40.0, 0.0), Ellipse(10.0, 20.0, 50.0, 40.0, 179.5),
              Ellipse(-3.0, 7.0, 30.0, 12.0, 93.0), Ellipse(1.0, 2.0, 25.0, 25.0, 0.0)]:
        back = components_ellipse(ellipse_components(e))
        assert back.cx == pytest.approx(e.cx) and back.cy == pytest.approx(e.cy)
        assert back.a == pytest.approx(e.a, abs=1e-5) and back.b == pytest.approx(e.b, abs=1e-5)
        if e.a > e.b:
            assert math.cos(math.radians(2 * (back.angle_deg - e.angle_deg))) == pytest.approx(1.0)
    # 1 and 179 deg are 2 deg apart: their components are close, so the filter averages them to about 0 deg
    near = [ellipse_components(Ellipse(0.0, 0.0, 50.0, 40.0, a)) for a in (1.0, 179.0)]
    mean = components_ellipse((near[0] + near[1]) / 2.0)
    assert min(mean.angle_deg, 180.0 - mean.angle_deg) < 0.1 and mean.a - mean.b == pytest.approx(10.0, abs=0.01)


def _jitter(xs: list[float]) -> float:
    return float(np.median(np.abs(np.diff(xs))))


def test_scattered_fits_of_a_still_eye_are_smoothed() -> None:
    """A partly hidden real limbus: fits scattering by 8 px (centre) and 5 px (axes) about a still eye at 25 Hz.
    The track is several times steadier than the fits and nearer the truth."""
    rng = np.random.default_rng(3)
    true = Ellipse(900.0, 220.0, 240.0, 205.0, 7.0)
    track = None
    raw, out = [], []
    for i in range(200):
        t = i / 25.0
        e = Ellipse(true.cx + rng.normal(0, 8), true.cy + rng.normal(0, 8), true.a + rng.normal(0, 5),
                    true.b + rng.normal(0, 5), true.angle_deg + rng.normal(0, 2))
        track = track_start(e, t) if track is None else track_update(track, e, t, CFG)
        raw.append(e)
        out.append(track.ellipse)
    assert _jitter([e.cx for e in out]) < 0.1 * _jitter([e.cx for e in raw])
    assert _jitter([e.cx for e in out]) < 0.5 and _jitter([e.cy for e in out]) < 0.5
    err_raw = np.mean([math.hypot(e.cx - true.cx, e.cy - true.cy) for e in raw[50:]])
    err_out = np.mean([math.hypot(e.cx - true.cx, e.cy - true.cy) for e in out[50:]])
    assert err_out < 0.3 * err_raw
    assert abs(np.mean([e.a for e in out[50:]]) - true.a) < 1.0 and abs(np.mean([e.b for e in out[50:]]) - true.b) < 1.0


def test_clean_fits_of_a_moving_eye_pass_through_without_lag() -> None:
    """A render's fits (0.01 px noise) of an eye moving at 15 px/s at 30 Hz: reported as measured (the paper's
    protocol asks for hundredths of a pixel); then speeding up at 80 px/s^2 (a radius per s^2): the track keeps
    within half a percent of the radius."""
    rng = np.random.default_rng(4)
    track = None
    errs = []
    for i in range(90):
        t = i / 30.0
        cx = 1000.0 - 15.0 * t - (40.0 * (t - 2.0) ** 2 if t > 2.0 else 0.0)
        e = Ellipse(cx + rng.normal(0, 0.01), 540.0 + rng.normal(0, 0.01), 82.0, 80.0, 0.0)
        track = track_start(e, t) if track is None else track_update(track, e, t, CFG)
        errs.append(abs(track.ellipse.cx - cx))
    assert max(errs[:60]) < 0.03 and max(errs) < 0.4, np.round(errs, 3)
    assert track is not None
    pred = track_predict(track, track.t_s + 1 / 30.0, CFG)
    # the next frame's search starts well within the gate (0.15 a) of where the eye will be
    assert abs(pred.cx - (1000.0 - 15.0 * 3.0 - 40.0)) < 0.05 * 82.0


def test_the_gate_scales_with_the_iris_and_the_tracks_scatter() -> None:
    ref = Ellipse(100.0, 100.0, 50.0, 45.0, 0.0)
    assert track_agrees(Ellipse(106.0, 100.0, 50.0, 45.0, 0.0), ref, CFG)  # 0.12 of a
    assert not track_agrees(Ellipse(110.0, 100.0, 50.0, 45.0, 0.0), ref, CFG)  # 0.2 of a
    assert track_agrees(Ellipse(110.0, 100.0, 50.0, 45.0, 0.0), ref, CFG, spread_px=3.0)  # 4 sigmas = 12 px
    assert not track_agrees(Ellipse(100.0, 100.0, 60.0, 54.0, 0.0), ref, CFG)  # 20 % larger


# ---------------------------------------------------------------------------------- the node's track


def test_a_one_frame_jump_is_lost_not_tracked_until_confirmed() -> None:
    """An unsure fit away from the track (an instrument's edge, or the eye's jump) is not found; the track goes on
    where it was; two fits in a row at the new place confirm it."""
    cfg = msgspec.structs.replace(CFG, track_jump_confidence=1.0)  # every jump needs confirming
    node = FitNode(cfg)
    here, there = eye_image(160.0), eye_image(200.0)
    t = 0.0
    for i in range(4):
        assert _feed(node, here, _box_at(160.0), t, i).found
        t += 0.04
    jump = _feed(node, there, _box_at(200.0), t)
    assert not jump.found and jump.reason == "unconfirmed_jump" and jump.confidence > 0.5
    back = _feed(node, here, _box_at(160.0), t + 0.04)
    assert back.found and back.iris is not None and abs(back.iris.cx - truth(160.0).cx) < 0.5
    first = _feed(node, there, _box_at(200.0), t + 0.08)
    second = _feed(node, there, _box_at(200.0), t + 0.12)
    assert not first.found and second.found and second.iris is not None
    assert abs(second.iris.cx - truth(200.0).cx) < 0.5
    assert node.counters["not_found.unconfirmed_jump"] == 2 and node.counters["track.jumped"] == 1


def test_a_fit_that_changed_size_needs_confirming_however_confident() -> None:
    """An iris keeps its size from frame to frame (its major axis is its distance's): a confident fit 30 % smaller
    than the track (a pupil or a lid's arc in a blink) is lost for a frame, and taken once the next agrees."""
    node = FitNode(CFG)
    for i in range(3):
        assert _feed(node, eye_image(160.0), _box_at(160.0), i / 30.0, i).found
    small = eye_image(160.0, r=35.0)
    first = _feed(node, small, _box_at(160.0, r=35.0), 3 / 30.0, 3)
    assert first.confidence >= CFG.track_jump_confidence  # it would have been taken at once before
    assert not first.found and first.reason == "unconfirmed_jump"
    second = _feed(node, small, _box_at(160.0, r=35.0), 4 / 30.0, 4)
    assert second.found and second.iris is not None and abs(second.iris.a - 35.0) < 1.0
    assert node.counters["track.jumped"] == 1
    # without the size rule the same confident fit is reported at once
    loose = FitNode(msgspec.structs.replace(CFG, track_size_jump=0.0))
    for i in range(3):
        _feed(loose, eye_image(160.0), _box_at(160.0), i / 30.0, i)
    assert _feed(loose, small, _box_at(160.0, r=35.0), 3 / 30.0, 3).found


def test_the_fit_reports_the_share_of_the_limbus_it_saw() -> None:
    node = FitNode(CFG)
    full = _feed(node, eye_image(160.0), _box_at(160.0), 0.0)
    assert full.found and full.support == pytest.approx(full.inliers / CFG.rays) and full.support > 0.9
    hidden = _feed(FitNode(CFG), eye_image(160.0, lids=True), _box_at(160.0), 0.0)
    assert hidden.found and hidden.support < full.support - 0.1  # the lids hide its top and bottom
    lost = _feed(FitNode(CFG), np.full((240, 320, 3), 200, np.uint8), _box_at(160.0), 0.0)
    assert not lost.found and lost.support == 0.0


def test_a_confident_jump_is_followed_at_once() -> None:
    """A clear view's fit (a render, a saccade seen well) is its own confirmation: no frame is lost."""
    node = FitNode(CFG)
    for i in range(3):
        assert _feed(node, eye_image(160.0), _box_at(160.0), i / 30.0, i).found
    jump = _feed(node, eye_image(205.0), _box_at(205.0), 3 / 30.0, 3)
    assert jump.confidence >= CFG.track_jump_confidence
    assert jump.found and jump.iris is not None and abs(jump.iris.cx - truth(205.0).cx) < 0.5


def test_after_a_gap_the_next_fit_starts_a_new_track() -> None:
    cfg = msgspec.structs.replace(CFG, track_jump_confidence=1.0)
    node = FitNode(cfg)
    assert _feed(node, eye_image(160.0), _box_at(160.0), 0.0).found
    late = _feed(node, eye_image(200.0), _box_at(200.0), cfg.track_max_age_s + 0.05)
    assert late.found and late.iris is not None and abs(late.iris.cx - truth(200.0).cx) < 0.5
    assert node.counters["track.started"] == 2


def test_a_still_image_gives_a_still_track() -> None:
    """The track's prediction refitted on the same image, lids over the limbus: the centre stays put to a fiftieth
    of a pixel; the minor axis, which the lids leave least determined, settles within 2 % (towards the truth)."""
    node = FitNode(CFG)
    img, box = eye_image(160.0, lids=True), _box_at(160.0)
    fits = [_feed(node, img, box, i / 30.0, i) for i in range(8)]
    assert all(f.found and f.iris is not None for f in fits)
    cxs = [f.iris.cx for f in fits if f.iris is not None]
    bs = [f.iris.b for f in fits if f.iris is not None]
    assert max(cxs) - min(cxs) < 0.05 and abs(cxs[-1] - truth(160.0).cx) < 0.3, cxs
    assert max(bs) - min(bs) < 1.0 and all(abs(b - truth(160.0).b) < 1.5 for b in bs), bs


# ------------------------------------------------------------------------------- the pupil checks


def test_eye_size_agreement_turns_down_fits_far_narrower_than_the_eye() -> None:
    e = Ellipse(160.0, 120.0, 50.0, 45.0, 0.0)
    assert eye_size_agreement(e, None, CFG) == 1.0
    assert eye_size_agreement(e, (0.0, 60.0, 300.0, 180.0), CFG) == 1.0  # 3 iris diameters
    assert eye_size_agreement(Ellipse(160.0, 120.0, 20.0, 19.0, 0.0), (0.0, 60.0, 300.0, 180.0), CFG) < 1e-6
    assert 0.05 < eye_size_agreement(Ellipse(160.0, 120.0, 35.0, 33.0, 0.0), (0.0, 60.0, 300.0, 180.0), CFG) < 0.2
    off = msgspec.structs.replace(CFG, eye_width_ratio=0.0)
    assert eye_size_agreement(Ellipse(160.0, 120.0, 20.0, 19.0, 0.0), (0.0, 60.0, 300.0, 180.0), off) == 1.0


def test_a_ring_inside_a_ring_is_a_pupil() -> None:
    mono = to_mono(eye_image())
    t = truth()
    pupil = Ellipse(t.cx, t.cy, 0.4 * t.a, 0.4 * t.b, 0.0)
    assert pupil_likeness(mono, pupil, None, CFG) > 0.9
    assert pupil_likeness(mono, t, None, CFG) == 0.0  # sclera beyond the limbus: no ring


def test_a_pupil_boxed_as_the_iris_gives_the_limbus_around_it_or_is_lost() -> None:
    """The detector boxes a dark iris's pupil (the real "james" photos): the pupil fills its box and is well
    supported, but it is 7 times narrower than the eye and the limbus rings it. In the box grown about it
    (``pupil_box_grow``) the fit finds that limbus; without those boxes the pupil is lost, not tracked."""
    img = eye_image()
    t = truth()
    sclera = (20.0, 50.0, 300.0, 190.0)
    pupil_box = (t.cx - 20.0, t.cy - 20.0, t.cx + 20.0, t.cy + 20.0)
    res = fit_iris(img, (0, 0), pupil_box, sclera, msgspec.structs.replace(CFG, pupil_box_grow=()))
    assert not res.found and res.confidence < CFG.min_confidence
    assert res.ellipse is not None and res.ellipse.a < 25.0  # it was the pupil
    around = fit_iris(img, (0, 0), pupil_box, sclera, CFG)
    assert around.found and around.ellipse is not None
    assert math.hypot(around.ellipse.cx - t.cx, around.ellipse.cy - t.cy) < 0.5
    assert abs(around.ellipse.a - t.a) < 0.5 and abs(around.ellipse.b - t.b) < 0.5
    right = fit_iris(img, (0, 0), _box_at(160.0), sclera, CFG)
    assert right.found and right.confidence > 0.5 and right.ellipse is not None
    assert math.hypot(right.ellipse.cx - t.cx, right.ellipse.cy - t.cy) < 0.5


def test_nan_median_is_numpys() -> None:
    rng = np.random.default_rng(0)
    v = rng.normal(size=(6, 9, 5))
    v[rng.random(v.shape) < 0.3] = np.nan
    v[0, :, 0] = np.nan
    with np.errstate(all="ignore"), pytest.warns(RuntimeWarning):
        want = np.nanmedian(v, axis=1)
    np.testing.assert_allclose(nan_median(v, axis=1), want, equal_nan=True)


@pytest.mark.parametrize(("field", "value"), [
    ("track_gate_frac", 0.0), ("track_gate_sigmas", -1.0), ("track_size_gate", math.nan), ("track_size_jump", -0.1),
    ("track_jump_confidence", 1.5), ("track_confirm_frames", 0), ("track_accel_frac", 0.0),
    ("track_walk_frac", -0.1), ("track_rate_decay_s", 0.0), ("track_noise_frames", 0), ("track_search_frac", 1.0),
    ("track_keep", 0.0), ("track_keep_memory_s", -1.0), ("track_clear_support", -0.1), ("track_max_age_s", -1.0),
    ("track_shift_majority", -0.1), ("track_shift_majority", math.nan),
    ("eye_width_ratio", -1.0),
    ("eye_width_sigma", 0.0),
    ("pupil_ring_range", (0.3, 0.1)), ("pupil_ring_share", math.inf),
])
def test_track_and_pupil_settings_are_validated_by_name(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        msgspec.structs.replace(CFG, **{field: value}).validate()


def test_fading_best_halves_over_its_memory() -> None:
    assert fading_best(0.8, 1.0, 1.5, 0.5) == pytest.approx(0.4)
    assert fading_best(0.8, 1.0, 2.0, 0.5) == pytest.approx(0.2)
    assert fading_best(0.8, 1.0, 0.5, 0.5) == pytest.approx(0.8)  # never above the value (a clock that went back)
    assert fading_best(0.8, 1.0, 9.0, 0.0) == 0.8  # no memory: as it is


def test_track_reference_keeps_the_better_of_the_new_fit_and_the_faded_best() -> None:
    assert track_reference((0.8, 1.0), 0.3, 1.5, CFG) == (pytest.approx(0.4), 1.5)  # 0.8 halved over 0.5 s
    assert track_reference((0.8, 1.0), 0.6, 1.5, CFG) == (0.6, 1.5)
    last = msgspec.structs.replace(CFG, track_keep_memory_s=0.0)
    assert track_reference((0.8, 1.0), 0.3, 1.01, last) == (0.3, 1.01)  # no memory: the new fit's


def test_the_track_is_held_to_its_recent_best_not_its_last_fit() -> None:
    """A lid over the limbus lowers one fit's confidence; the next frame's track must still reach track_keep of the
    clear view's (faded over track_keep_memory_s), so a squashed fit cannot lower the bar for the ones after it."""
    node = FitNode(CFG)
    for i in range(3):
        clear = _feed(node, eye_image(160.0), _box_at(160.0), i / 30.0, i)
    hidden = _feed(node, eye_image(160.0, lids=True), _box_at(160.0), 3 / 30.0, 3)
    assert clear.found and hidden.found and hidden.confidence < clear.confidence - 0.05
    t = 3 / 30.0
    assert node._reference(t) == pytest.approx(clear.confidence * 0.5 ** ((1 / 30.0) / CFG.track_keep_memory_s),
                                               rel=1e-6)
    assert node._reference(t + CFG.track_keep_memory_s) == pytest.approx(node._reference(t) / 2)
    last_only = FitNode(msgspec.structs.replace(CFG, track_keep_memory_s=0.0))
    for i in range(3):
        _feed(last_only, eye_image(160.0), _box_at(160.0), i / 30.0, i)
    again = _feed(last_only, eye_image(160.0, lids=True), _box_at(160.0), t, 3)
    assert last_only._reference(t + 1.0) == pytest.approx(again.confidence)


def test_a_clear_view_is_followed_at_once_after_the_eye_stopped_and_starts_again() -> None:
    """A saccade, a stop, the next saccade, at 15 fps: the stop puts the deceleration into the recent fits' scatter,
    which then reads as noise; clear fits are still reported where they are (their centre's noise is their own
    precision), where the scatter alone smoothed them by up to 2.3 px (measured)."""
    xs = [200.0, 188.0, 176.0, 166.0, 162.0, 162.0, 162.0, 162.0, 157.0]

    def worst_error(cfg: FitConfig) -> float:
        node = FitNode(cfg)
        worst = 0.0
        for i, x in enumerate(xs):
            out = _feed(node, eye_image(x), _box_at(x), i / 15.0, i)
            assert out.found and out.iris is not None and out.support >= CFG.track_clear_support
            worst = max(worst, abs(out.iris.cx - truth(x).cx))
        return worst

    assert worst_error(CFG) < 0.1
    assert worst_error(msgspec.structs.replace(CFG, track_clear_support=1.1)) > 1.0  # the scatter alone: a lag


# ------------------------------------------------------------------------- a start the eye has left


def _arc(e: Ellipse, deg0: float, deg1: float, n: int = 60) -> np.ndarray:
    return ellipse_points(e, np.radians(np.linspace(deg0, deg1, n)))


def test_edge_shift_recovers_the_move_and_ignores_edges_beyond_its_reach() -> None:
    start = Ellipse(100.0, 80.0, 40.0, 34.0, 20.0)
    moved = Ellipse(106.0, 77.0, 40.0, 34.0, 20.0)
    pts = _arc(moved, -60.0, 240.0)  # the limbus less its lower arc (a lid)
    t = edge_shift(start, pts, reach_px=10.0)
    assert np.allclose(t, (6.0, -3.0), atol=0.15), t
    # a lid's straight edge 25 px off, beyond the reach, changes nothing
    lid = np.column_stack((np.linspace(60.0, 140.0, 30), np.full(30, 130.0)))
    t_lid = edge_shift(start, np.vstack((pts, lid)), reach_px=10.0)
    assert np.allclose(t_lid, t, atol=0.05), t_lid
    assert np.allclose(edge_shift(moved, pts, reach_px=10.0), 0.0, atol=1e-6)


def test_a_start_on_its_edges_is_left_as_it_was_whatever_else_is_in_the_window() -> None:
    e = Ellipse(100.0, 80.0, 40.0, 34.0, 0.0)
    pts = _arc(e, 0.0, 360.0, 96)
    # a third of the rays found a pupil's border 6 px inside instead (an eye corner hiding the limbus there)
    inner = _arc(Ellipse(100.0, 80.0, 34.0, 28.0, 0.0), 120.0, 240.0, 32)
    mixed = np.vstack((pts[(np.arange(96) < 32) | (np.arange(96) >= 64)], inner))
    assert shifted_start(e, pts, half=8.0, threshold=1.0, majority=0.6) == e
    assert shifted_start(e, mixed, half=8.0, threshold=1.0, majority=0.6) == e
    moved = Ellipse(107.0, 80.0, 40.0, 34.0, 0.0)
    out = shifted_start(e, _arc(moved, 0.0, 360.0, 96), half=8.0, threshold=1.0, majority=0.6)
    assert abs(out.cx - 107.0) < 0.1 and abs(out.cy - 80.0) < 0.1 and (out.a, out.b) == (e.a, e.b)


SACCADE = Path(__file__).parent / "data" / "closedloop" / "saccade_frame.json"


def _saccade_frame() -> tuple[np.ndarray, dict[str, Any]]:
    meta = json.loads(SACCADE.read_text())
    img = cv2.imread(str(SACCADE.with_suffix(".png")))
    assert img is not None, SACCADE.with_suffix(".png")
    return img, meta


def _fit_saccade(cfg: FitConfig, tracked: list[_Candidate]) -> tuple[FitResult, Ellipse]:
    """The recorded saccade frame fitted from the still eye's track, recording the track's own candidates."""
    img, meta = _saccade_frame()
    original = fit_core._refine

    def refine(*args: Any, **kwargs: Any) -> tuple[_Candidate | None, str]:
        cand, reason = original(*args, **kwargs)
        if kwargs.get("tracked") or (len(args) > 8 and args[8]):
            assert cand is not None
            tracked.append(cand)
        return cand, reason

    e = meta["prediction"]
    ox, oy = meta["crop_origin"]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(fit_core, "_refine", refine)
        result = fit_iris(img, (ox, oy), tuple(meta["iris_box"]), tuple(meta["sclera_box"]), cfg,
                          previous=Ellipse(e["cx"], e["cy"], e["a"], e["b"], e["angle_deg"]),
                          previous_confidence=meta["track_reference_confidence"], box_score=meta["iris_score"])
    t = meta["truth"]
    # the candidates are in the crop's pixels
    return result, Ellipse(t["cx"] - ox, t["cy"] - oy, t["a"], t["b"], t["angle_deg"])


def test_a_saccade_from_a_still_eye_is_fitted_where_it_is_from_the_track_itself() -> None:
    """A closed-loop run's frame: the eye moved 5.6 px since the still track's last fit (two frames, 60 ms). The
    track's geometric fit could not reach its edges (its weights vanish 2 px off) and stopped 1.9 px short (the
    pose then 2-3 deg off); moved onto them first, the track's own fit is where the eye is, sure enough to be kept
    without trying the other starts."""
    tracked: list[_Candidate] = []
    result, truth_crop = _fit_saccade(CFG, tracked)
    assert len(tracked) == 1
    c = tracked[0].ellipse
    assert math.hypot(c.cx - truth_crop.cx, c.cy - truth_crop.cy) < 0.1
    assert result.found and result.confidence >= CFG.track_keep * 0.96

    short: list[_Candidate] = []
    _fit_saccade(msgspec.structs.replace(CFG, track_shift_majority=0.0), short)
    c = short[0].ellipse
    assert math.hypot(c.cx - truth_crop.cx, c.cy - truth_crop.cy) > 1.0


def test_a_track_found_less_sure_than_before_lets_the_other_starts_compete() -> None:
    """Without the shift the track's fit of that frame is well supported (all 96 rays) but less sure than the track
    was (0.79 against 0.85 x 0.96): the other starts must get their chance, and beat it (the coarse start: 0.96).
    A well-supported track used to end the search there, and its 1.9 px short fit was reported."""
    tracked: list[_Candidate] = []
    result, truth_crop = _fit_saccade(msgspec.structs.replace(CFG, track_shift_majority=0.0), tracked)
    assert tracked and tracked[0].score(1.0) >= 0.6 * CFG.rays
    assert result.found and result.ellipse is not None
    img, meta = _saccade_frame()
    ox, oy = meta["crop_origin"]
    e = result.ellipse
    assert math.hypot(e.cx - ox - truth_crop.cx, e.cy - oy - truth_crop.cy) < 0.1

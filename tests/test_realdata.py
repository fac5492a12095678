"""Annotation files, the found/IoU rules, and the annotation helper's corrections (pure parts)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from irisnav.annotate import fit_points, refine
from irisnav.annotate import main as annotate_main
from irisnav.evalreal import figures, score_eye
from irisnav.realdata import (
    Entry,
    box_of_ellipse,
    ellipse_iou,
    is_found,
    load_annotations,
    visible_iris_box,
)
from schemas import EllipseMsg, EyePose, Header
from services.common.errors import BadInput
from services.common.geometry import Ellipse

REAL = Path(__file__).parent / "data" / "real"


def test_found_rule_is_the_designs() -> None:
    truth = Ellipse(100, 100, 40, 36, 10)  # mean radius 38
    assert is_found(Ellipse(100 + 0.24 * 38, 100, 40, 36, 10), truth)
    assert not is_found(Ellipse(100 + 0.26 * 38, 100, 40, 36, 10), truth)
    assert is_found(Ellipse(100, 100, 40 * 1.14, 36 * 1.14, 10), truth)
    assert not is_found(Ellipse(100, 100, 40 * 1.16, 36 * 1.16, 10), truth)
    assert not is_found(None, truth)


def test_iou_of_ellipses() -> None:
    e = Ellipse(50, 60, 30, 20, 30)
    assert ellipse_iou(e, e) == pytest.approx(1.0, abs=1e-3)
    half = Ellipse(50, 60, 30 / math.sqrt(2), 20 / math.sqrt(2), 30)  # half the area, inside
    assert ellipse_iou(e, half) == pytest.approx(0.5, abs=0.02)
    assert ellipse_iou(e, Ellipse(500, 600, 30, 20, 30)) == 0.0


def test_visible_iris_box_is_clipped_by_the_eye_region_and_image() -> None:
    e = Ellipse(50, 50, 20, 20, 0)
    assert box_of_ellipse(e) == pytest.approx((30, 30, 70, 70))
    assert visible_iris_box(e, (0, 38, 100, 64), (100, 100)) == pytest.approx((30, 38, 70, 64))
    assert visible_iris_box(e, None, (60, 100)) == pytest.approx((30, 30, 59.5, 70))


def test_bad_annotation_files_name_file_and_field(tmp_path: Path) -> None:
    f = tmp_path / "a.json"
    with pytest.raises(BadInput, match="does not exist"):
        load_annotations(f)
    f.write_text("{")
    with pytest.raises(BadInput, match=str(f)):
        load_annotations(f)
    f.write_text(json.dumps({"version": 1, "entries": [{"image": "x.png", "limbus": {"cx": 1, "cy": 2, "a": 3}}]}))
    with pytest.raises(BadInput, match=r"entries\[0\]\.limbus: missing b, angle_deg"):
        load_annotations(f)
    f.write_text(json.dumps({"version": 1, "entries": [{"image": "x.png", "split": "test"}]}))
    with pytest.raises(BadInput, match="split must be one of"):
        load_annotations(f)
    f.write_text(json.dumps({"version": 1, "entries": [{"image": "x.png", "colour": 1}]}))
    with pytest.raises(BadInput, match="unknown field"):
        load_annotations(f)


def test_fit_points_recovers_ellipse_and_circle() -> None:
    e = Ellipse(120.0, 80.0, 40.0, 30.0, 25.0)
    t = np.linspace(0, 2 * math.pi, 9, endpoint=False)
    th = math.radians(e.angle_deg)
    pts = [(e.cx + e.a * math.cos(u) * math.cos(th) - e.b * math.sin(u) * math.sin(th),
            e.cy + e.a * math.cos(u) * math.sin(th) + e.b * math.sin(u) * math.cos(th)) for u in t]
    got = fit_points(pts)
    assert got.cx == pytest.approx(e.cx, abs=0.05) and got.a == pytest.approx(e.a, abs=0.05)
    assert got.b == pytest.approx(e.b, abs=0.05) and got.angle_deg == pytest.approx(e.angle_deg, abs=0.2)
    circle = fit_points([(10, 0), (0, 10), (-10, 0)])
    assert (circle.cx, circle.cy, circle.a) == pytest.approx((0, 0, 10), abs=1e-6)


def _disc_image(cx: float, cy: float, r: float) -> np.ndarray:
    img = np.full((200, 240, 3), 220, np.uint8)
    big = np.full((800, 960, 3), 220, np.uint8)
    cv2.circle(big, (round(cx * 4), round(cy * 4)), round(r * 4), (60, 70, 90), -1, cv2.LINE_AA)
    cv2.circle(big, (round(cx * 4), round(cy * 4)), round(r * 0.4 * 4), (10, 10, 10), -1, cv2.LINE_AA)  # pupil
    img = cv2.resize(big, (240, 200), interpolation=cv2.INTER_AREA)
    return img


def test_refine_snaps_to_the_limbus_not_the_pupil() -> None:
    img = _disc_image(118.3, 96.6, 41.0)
    start = Ellipse(115.0, 99.0, 38.0, 36.0, 0.0)
    got, n = refine(img, start, [(0.0, 360.0)])
    assert n > 100
    assert math.hypot(got.cx - 118.3 + 0.375, got.cy - 96.6 + 0.375) < 0.5  # 4x area resize shifts 3/8 px
    assert (got.a + got.b) / 2 == pytest.approx(41.0, abs=0.5)


def test_annotate_cli_corrects_accepts_and_draws(tmp_path: Path) -> None:
    img = tmp_path / "eye1_l.png"
    cv2.imwrite(str(img), _disc_image(100.0, 90.0, 40.0))
    out = tmp_path / "ann.json"
    assert annotate_main([str(img), "--out", str(out), "--no-propose"]) == 0
    ann = load_annotations(out)
    assert ann.entries[0].limbus is None and not ann.entries[0].checked and ann.entries[0].group == "eye"
    assert annotate_main([str(img), "--out", str(out), "--points", "eye1_l.png=60,90 140,90 100,50 100,130",
                          "--eye-box", "eye1_l.png=40,60,170,120", "--uncertainty", "eye1_l.png=1.5",
                          "--split", "eye1_l.png=val"]) == 0
    assert not load_annotations(out).entries[0].checked
    # accepting in the call that corrects is refused: the new overlay must be looked at first
    assert annotate_main([str(img), "--out", str(out), "--ellipse", "eye1_l.png=100,90,40,40,0",
                          "--accept", "eye1_l.png"]) == 2
    assert annotate_main(["--out", str(out), "--accept", "eye1_l.png"]) == 0
    e = load_annotations(out).entries[0]
    assert e.checked and e.split == "val" and e.uncertainty_px == 1.5 and e.limbus is not None
    assert e.limbus.a == pytest.approx(40, abs=0.01)
    assert e.iris_box == pytest.approx((60, 60, 140, 120), abs=0.1)  # clipped by the eye box
    assert (tmp_path / "ann.overlays" / "eye1_l.png").exists()
    # a correction un-checks: it must be looked at again
    assert annotate_main([str(img), "--out", str(out), "--ellipse", "eye1_l.png=100,90,41,40,0"]) == 0
    assert not load_annotations(out).entries[0].checked
    assert annotate_main(["--out", str(out), "--accept", "nope.png"]) == 2


@pytest.mark.parametrize("name", ["photos.json", "surgery.json"])
def test_shipped_annotations_are_complete_and_looked_at(name: str) -> None:
    ann = load_annotations(REAL / name)
    assert ann.entries and all(e.checked for e in ann.entries)
    assert {e.split for e in ann.entries} == {"train", "val"}
    groups = {s: {e.group for e in ann.entries if e.split == s} for s in ("train", "val")}
    assert not groups["train"] & groups["val"]  # split by person / by block, never by image
    for e in ann.entries:
        assert e.limbus is None or 0.4 < e.limbus.b / e.limbus.a <= 1.0
        assert ann.resolve(e.image).exists(), e.image


def test_eval_figures_count_found_precision_errors_and_jitter() -> None:
    from irisnav.evalreal import Scored, figures
    from irisnav.realdata import Entry

    truth = Ellipse(100, 100, 40, 40, 0)
    entries = [Entry(image=f"f{i}.png", limbus=truth, checked=True) for i in range(5)]
    entries.append(Entry(image="nolimbus.png", limbus=None, checked=True))
    scored = [
        Scored(entries[0], True, Ellipse(101, 100, 40, 40, 0), 0.9),  # found, 1 px
        Scored(entries[1], True, Ellipse(103, 104, 41, 41, 0), 0.8),  # found, 5 px
        Scored(entries[2], True, Ellipse(130, 100, 40, 40, 0), 0.4),  # tracked but wrong: 30 px > 0.25 r
        Scored(entries[3], False, Ellipse(100, 100, 40, 40, 0), 0.01),  # right but not tracked (lost)
        Scored(entries[4], False, None, 0.0),  # nothing
        Scored(entries[5], True, Ellipse(50, 50, 10, 10, 0), 0.3),  # tracked where no limbus shows
    ]
    f = figures(scored, moves=[0.2, 0.4, 10.0])
    assert (f["images"], f["with_limbus"], f["tracked"], f["found"]) == (6, 5, 4, 2)
    assert f["found_rate"] == pytest.approx(2 / 5) and f["precision"] == pytest.approx(2 / 4)
    assert f["tracked_without_limbus"] == 1
    assert f["centre_err_px"]["median"] == pytest.approx(5.0)  # of 1, 5, 30 (tracked, with a limbus)
    assert f["jitter_px"]["median"] == pytest.approx(0.4)
    assert f["confidence"]["right"]["n"] == 3 and f["confidence"]["right"]["min"] == pytest.approx(0.01)
    assert f["confidence"]["wrong"]["max"] == pytest.approx(0.4)
    # the arm follows a tracked pose of confidence >= 0.5 and starts following one >= 0.8: 0.9 and 0.8
    assert (f["arm_follows"], f["arm_acquires"]) == (2, 2)


def test_eval_real_scores_the_iris_of_a_pose_whose_gaze_alone_is_in_doubt() -> None:
    """eval --real scores the limbus: an iris found but whose two gazes nothing tells apart (untracked.ambiguous),
    or whose gaze the tracked eyeball centre contradicts (untracked.gaze_disagree), neither of which the arm gets,
    counts as tracked and is counted apart; a pose lost for another reason does not."""
    limbus = Ellipse(100.0, 80.0, 30.0, 28.0, 10.0)
    entry = Entry(image="a.png", limbus=limbus, checked=True)
    iris = EllipseMsg(cx=101.0, cy=80.0, a=30.0, b=28.0, angle_deg=10.0)
    header = Header(seq=0, stamp_ns=1, frame_id="cam0")
    ambiguous = EyePose(header=header, tracked=False, iris=iris, untracked_reason="ambiguous", confidence=0.9)
    lost = EyePose(header=header, tracked=False, iris=iris, untracked_reason="low_confidence")
    disagree = EyePose(header=header, tracked=False, iris=iris, untracked_reason="gaze_disagree", confidence=0.9)
    a, b, c = score_eye(entry, ambiguous), score_eye(entry, lost), score_eye(entry, disagree)
    assert a.tracked and a.gaze_in_doubt and a.found
    assert not b.tracked and not b.gaze_in_doubt and not b.found and b.right
    assert c.tracked and c.gaze_in_doubt and c.found  # the tracked eyeball centre contradicts its gaze, not its iris
    f = figures([a, b, c])
    assert (f["tracked"], f["gaze_in_doubt"], f["found"]) == (2, 2, 2)
    assert f["arm_follows"] == 0  # nor is such a pose sent to the arm, however sure its fit
    with pytest.raises(ValueError, match="untracked_reason"):
        EyePose(header=header, tracked=True, center_mm=(0.0, 0.0, 100.0), normal=(0.0, 0.0, -1.0),
                untracked_reason="ambiguous").validate()


def test_the_pose_centre_is_projected_through_the_camera_matrix() -> None:
    from irisnav.evalreal import _projected
    from services.common.geometry import Intrinsics

    K = Intrinsics(640, 480, 1000.0, 1000.0, 320.0, 240.0)
    eye = EyePose(header=Header(seq=0, stamp_ns=0), tracked=True, center_mm=(10.0, -5.0, 100.0),
                  normal=(0.0, 0.0, -1.0), confidence=0.9)
    u, v = _projected(eye, K) or (math.nan, math.nan)
    assert (u, v) == pytest.approx((420.0, 190.0))
    assert _projected(eye, None) is None
    behind = EyePose(header=Header(seq=0, stamp_ns=0), tracked=True, center_mm=(0.0, 0.0, -1.0),
                     normal=(0.0, 0.0, -1.0), confidence=0.9)
    assert _projected(behind, K) is None

"""``irisnav eval --real --view``: the annotated images as other cameras see them (mono, NIR-like red, more pixels,
a close-up), their annotations following the pixels, and clear errors for a bad view."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from irisnav.evalreal import evaluate_real, seed_spread
from irisnav.evaluate import main
from irisnav.realdata import Entry, View, ellipse_mask, parse_view
from services.common.errors import BadInput
from services.common.geometry import Ellipse


def _eye(shape: tuple[int, int] = (120, 160)) -> tuple[np.ndarray, Entry]:
    """A dark disc (the iris) on a light ground, drawn at 8x and reduced, and its entry."""
    h, w = shape
    lim = Ellipse(70.3, 55.6, 24.0, 20.0, 30.0)
    big = np.full((h * 8, w * 8, 3), (200, 210, 230), np.uint8)
    cv2.ellipse(big, ((lim.cx * 8 + 3.5, lim.cy * 8 + 3.5), (lim.a * 16, lim.b * 16), lim.angle_deg), (40, 60, 90),
                -1, cv2.LINE_AA)
    img = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
    return img, Entry(image="eye.png", limbus=lim, iris_box=(40.0, 30.0, 100.0, 80.0), eye_box=(10.0, 20.0, 150.0,
                                                                                                90.0),
                      uncertainty_px=1.0, checked=True)


def _dark_centroid(img: np.ndarray) -> tuple[float, float, float]:
    """Centroid (x, y) and area of the dark pixels."""
    grey = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    m = cv2.moments((grey < 130).astype(np.uint8), binaryImage=True)
    return m["m10"] / m["m00"], m["m01"] / m["m00"], m["m00"]


@pytest.mark.parametrize("text", ["enlarge=3", "enlarge=2.5", "close=0.7", "close=0.3"])
def test_scaled_views_move_the_annotation_with_the_pixels(text: str) -> None:
    img, entry = _eye()
    out, moved = parse_view(text).apply(img, entry)
    assert moved.limbus is not None and entry.limbus is not None
    cx, cy, area = _dark_centroid(out)
    lim = moved.limbus
    assert math.hypot(cx - lim.cx, cy - lim.cy) < 0.02 * lim.a
    assert area == pytest.approx(math.pi * lim.a * lim.b, rel=0.03)
    s = lim.a / entry.limbus.a
    assert moved.uncertainty_px == pytest.approx(entry.uncertainty_px * s)
    assert moved.iris_box is not None and entry.iris_box is not None
    assert moved.iris_box[2] - moved.iris_box[0] == pytest.approx(s * (entry.iris_box[2] - entry.iris_box[0]))
    if text.startswith("close"):
        assert out.shape[:2] == (480, 640)
        assert 2 * lim.a == pytest.approx(float(text.split("=")[1]) * 480)
        assert (lim.cx, lim.cy) == pytest.approx((320.0, 240.0))
    else:
        assert out.shape[:2] == (round(120 * s), round(160 * s))


@pytest.mark.parametrize("text,angle", [("mirror", -30.0), ("turn", 30.0), ("quarter", 120.0)])
def test_flipped_and_turned_views_move_the_annotation_with_the_pixels(text: str, angle: float) -> None:
    """The tilted disc, mirrored or turned, lies where its mapped ellipse says (its tilt mirrored or turned too);
    the boxes stay ordered (x0 < x1) and hold the same pixels."""
    img, entry = _eye()
    out, moved = parse_view(text).apply(img, entry)
    assert out.shape == (img.shape if text != "quarter" else (160, 120, 3)) and moved.limbus is not None
    grey = cv2.cvtColor(out, cv2.COLOR_BGR2GRAY) < 130
    drawn = ellipse_mask(moved.limbus, grey.shape) > 0
    assert (grey & drawn).sum() / (grey | drawn).sum() > 0.95
    assert moved.limbus.angle_deg % 180 == pytest.approx(angle % 180)
    for before, after in ((entry.iris_box, moved.iris_box), (entry.eye_box, moved.eye_box)):
        assert before is not None and after is not None and after[0] < after[2] and after[1] < after[3]
        if text == "quarter":  # (x, y) -> (119 - y, x)
            assert after == pytest.approx((119 - before[3], before[0], 119 - before[1], before[2]))
        else:
            assert after[2] - after[0] == pytest.approx(before[2] - before[0])
            assert after[0] == pytest.approx(159 - before[2])


def test_mono_views_are_single_channel_and_keep_the_annotation() -> None:
    img, entry = _eye()
    mono, same = View("mono").apply(img, entry)
    red, same_red = View("red").apply(img, entry)
    assert mono.ndim == 2 and red.ndim == 2 and same == entry and same_red == entry
    assert np.array_equal(red, img[:, :, 2])
    assert View("mono").apply(mono, entry)[0] is mono  # already mono: as it is


def test_red_reflex_view_lights_the_pupil_inside_the_limbus_only() -> None:
    img, entry = _eye()
    out, same = parse_view("reflex=0.5").apply(img, entry)
    assert same == entry and out.shape == img.shape and parse_view("reflex=0.5").name == "reflex=0.5"
    assert entry.limbus is not None
    pupil = ellipse_mask(Ellipse(entry.limbus.cx, entry.limbus.cy, 0.4 * entry.limbus.a, 0.4 * entry.limbus.b,
                                 entry.limbus.angle_deg), img.shape[:2]) > 0
    outside = ellipse_mask(Ellipse(entry.limbus.cx, entry.limbus.cy, 0.6 * entry.limbus.a, 0.6 * entry.limbus.b,
                                   entry.limbus.angle_deg), img.shape[:2]) == 0
    assert out[pupil][:, 2].mean() > 200 and out[pupil][:, 0].mean() < 60  # orange-red: bright red, little blue
    assert np.array_equal(out[outside], img[outside])  # the iris ring and everything beyond as they were
    mono = View("mono").apply(img, entry)[0]
    lit = View("reflex", 0.5).apply(mono, entry)[0]
    assert lit.ndim == 2 and lit[pupil].mean() > mono[pupil].mean() + 40


@pytest.mark.parametrize("text,words", [("fisheye", "unknown view"), ("enlarge=1", "(1, 8]"),
                                        ("enlarge=x", "needs a number"), ("close=0", "(0, 0.95]"),
                                        ("reflex=0.9", "(0, 0.8]"),
                                        ("mono=2", "takes no value")])
def test_bad_views_are_named(text: str, words: str) -> None:
    with pytest.raises(BadInput, match=re.escape(words)):
        parse_view(text)


def test_close_up_needs_a_limbus_and_photos(tmp_path: Path) -> None:
    img, entry = _eye()
    with pytest.raises(BadInput, match="eye.png"):
        View("close", 0.7).apply(img, Entry(image="eye.png"))
    cv2.imwrite(str(tmp_path / "frame_000.png"), img)
    ann = {"version": 1, "sequences": {"clip": {"frames": "frame_*.png", "fps": 25.0, "focal_scale": 1.0}},
           "entries": [{**entry.to_json(), "image": "frame_000.png", "sequence": "clip", "frame": 0}]}
    (tmp_path / "seq.json").write_text(json.dumps(ann))
    with pytest.raises(BadInput, match="photos only"):
        evaluate_real(tmp_path / "seq.json", None, ["train"], progress=False, view=View("close", 0.7))


def test_eval_real_reports_each_view_in_its_own_rows(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    img, entry = _eye()
    cv2.imwrite(str(tmp_path / "eye.png"), img)
    (tmp_path / "photos.json").write_text(json.dumps({"version": 1, "sequences": {}, "entries": [entry.to_json()]}))
    out = tmp_path / "out.json"
    args = ["--real", str(tmp_path / "photos.json"), "--split", "train", "--json", str(out)]
    assert main([*args, "--view", "as-is", "--view", "mono", "--view", "enlarge=2"]) == 0
    figs = json.loads(out.read_text())["real"]["photos.json"]
    assert set(figs) == {"photos/train", "photos/train@mono", "photos/train@enlarge=2"}
    assert all(f["images"] == 1 for f in figs.values())
    printed = capsys.readouterr().out
    assert f"overlay sheet: {tmp_path / 'photos.sheet.png'}" in printed
    for name in ("mono", "enlarge=2"):
        assert f"overlay sheet ({name})" in printed
    for sheet in ("photos.sheet.png", "photos.sheet.mono.png", "photos.sheet.enlarge2.png"):
        assert (tmp_path / sheet).exists()
    # the close-up's sheet shows the close-up: the disc in the middle of its tile (not the photo in a corner)
    assert main([*args, "--view", "close=0.7"]) == 0
    tile = cv2.imread(str(tmp_path / "photos.sheet.close0.7.png"))[:180, :260]  # the first tile, above its label
    cx, cy, _ = _dark_centroid(tile)
    assert abs(cx - 130) < 15 and abs(cy - 97) < 15, (cx, cy)
    assert main([*args, "--view", "sideways"]) == 2
    assert "sideways" in capsys.readouterr().err
    # --sheet names the sheet; with several files each gets its own, named after the file
    (tmp_path / "more.json").write_text((tmp_path / "photos.json").read_text())
    assert main([*args, "--sheet", str(tmp_path / "one.png")]) == 0
    assert (tmp_path / "one.png").exists()
    assert main([*args, "--real", str(tmp_path / "more.json"), "--sheet", str(tmp_path / "s.png"),
                 "--view", "as-is", "--view", "mono"]) == 0
    for sheet in ("s.photos.png", "s.more.png", "s.photos.mono.png", "s.more.mono.png"):
        assert (tmp_path / sheet).exists(), sheet


def test_eval_real_reports_the_spread_over_ransac_seeds(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    img, entry = _eye()
    cv2.imwrite(str(tmp_path / "eye.png"), img)
    (tmp_path / "photos.json").write_text(json.dumps({"version": 1, "sequences": {}, "entries": [entry.to_json()]}))
    out = tmp_path / "out.json"
    args = ["--real", str(tmp_path / "photos.json"), "--split", "train", "--json", str(out), "--view", "as-is",
            "--view", "mono", "--fit-set", "seed=4"]
    assert main([*args, "--seeds", "3"]) == 0
    doc = json.loads(out.read_text())
    spread = doc["seed_spread"]["photos.json"]
    assert set(spread) == {"photos/train", "photos/train@mono"}
    for name, s in spread.items():
        assert s["seeds"] == [4, 5, 6] and s["images"] == 1
        assert len(s["found"]) == len(s["wrong"]) == 3
        assert s["found"][0] == doc["real"]["photos.json"][name]["found"]  # the first seed is the run reported
        assert s["wrong"][0] == doc["real"]["photos.json"][name]["tracked"] - s["found"][0]
        assert all(f >= 0 and w >= 0 and f + w <= 1 for f, w in zip(s["found"], s["wrong"], strict=True))
    printed = capsys.readouterr().out
    assert "over RANSAC seeds 4, 5, 6" in printed and "found per seed" in printed
    assert main([*args[:4], "--seeds", "0"]) == 2
    assert "--seeds 0" in capsys.readouterr().err
    assert main(args) == 0 and "seed_spread" not in json.loads(out.read_text())  # one seed: as before


def test_seed_spread_counts_found_and_wrong_per_seed() -> None:
    def row(found: int, tracked: int) -> dict[str, int]:
        return {"images": 16, "found": found, "tracked": tracked}

    runs = [{"photos/val": row(12, 13), "clip/sequence": {"frames": 9}},
            {"photos/val": row(11, 14), "clip/sequence": {"frames": 9}}]
    assert seed_spread(runs, [0, 1]) == {"photos/val": {"images": 16, "seeds": [0, 1], "found": [12, 11],
                                                        "wrong": [1, 3], "found_mean": 11.5, "wrong_mean": 2.0}}

"""Training for the real domain: warm start from an exported model, and samples made from annotated real
images (boxes that follow the limbus through scale, rotation and placement). The warm start from an exported
model needs torch: tests/training/."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from irisnav.realdata import visible_iris_box
from irisnav.training.real import RealEye, RealSampler, feather, load_real_eyes, place, real_sample, recolour_iris
from services.common.geometry import Ellipse


def _eye(img_w: int = 200, img_h: int = 150) -> RealEye:
    img = np.full((img_h, img_w, 3), 215, np.uint8)
    lim = Ellipse(100.0, 75.0, 30.0, 28.0, 20.0)
    cv2.ellipse(img, ((lim.cx, lim.cy), (2 * lim.a, 2 * lim.b), lim.angle_deg), (70, 60, 50), -1)
    return RealEye(img, lim, (40.0, 50.0, 160.0, 100.0), "toy.json", feather(img.shape))


def test_placed_limbus_follows_the_pixels() -> None:
    eye = _eye()
    plain = RealEye(np.full_like(eye.image, 215), eye.limbus, eye.eye_box, eye.source, eye.mask)
    checked = 0
    for seed in range(12):
        img, lim, box = place(np.random.default_rng(seed), eye, 320)
        ref, _, _ = place(np.random.default_rng(seed), plain, 320)  # same draw without the disc
        assert lim is not None and box is not None
        # the disc's centroid in the new frame is where the placed ellipse says
        mask = (np.abs(img.astype(int) - ref.astype(int)).max(axis=2) > 60).astype(np.uint8)
        if mask.sum() < 50 or not (5 < lim.cx < img.shape[1] - 5 and 5 < lim.cy < img.shape[0] - 5):
            continue
        m = cv2.moments(mask, binaryImage=True)
        inside = (lim.cx - lim.a > 0 and lim.cy - lim.a > 0 and lim.cx + lim.a < img.shape[1]
                  and lim.cy + lim.a < img.shape[0])
        if inside:
            assert math.hypot(m["m10"] / m["m00"] - lim.cx, m["m01"] / m["m00"] - lim.cy) < 0.05 * lim.a + 1.0
            assert math.sqrt(mask.sum() / math.pi) == pytest.approx(math.sqrt(lim.a * lim.b), rel=0.08)
            checked += 1
    assert checked >= 6


def test_real_samples_have_boxes_inside_the_frame_and_iris_inside_eye() -> None:
    eyes = [_eye()]
    rng = np.random.default_rng(3)
    n_iris = 0
    for _ in range(40):
        img, boxes = real_sample(rng, eyes, 320)
        h, w = img.shape[:2]
        assert img.dtype == np.uint8 and img.ndim == 3 and 320 <= max(h, w) <= 450
        for _c, x0, y0, x1, y1 in boxes:
            assert 0 <= x0 < x1 <= w + 1e-6 and 0 <= y0 < y1 <= h + 1e-6
        iris = [b for b in boxes if b[0] == 0]
        eye = [b for b in boxes if b[0] == 1]
        n_iris += len(iris)
        if iris and eye:
            assert iris[0][1] >= eye[0][1] - 1e-6 and iris[0][3] <= eye[0][3] + 1e-6
    assert n_iris >= 30


def test_real_sampler_names_its_data() -> None:
    a, b = RealSampler([_eye()]), RealSampler([_eye(210)])
    assert a.__qualname__ != b.__qualname__ and a.__qualname__ == RealSampler([_eye()]).__qualname__
    img, boxes = a(np.random.default_rng(0), 320)
    assert img.ndim == 3 and boxes


def test_load_real_eyes_takes_checked_entries_of_the_split_only(tmp_path: Path) -> None:
    img = tmp_path / "a_l.png"
    cv2.imwrite(str(img), _eye().image)
    lim = {"cx": 100, "cy": 75, "a": 30, "b": 28, "angle_deg": 20}
    entries = [{"image": "a_l.png", "limbus": lim, "split": "train", "checked": True},
               {"image": "a_l.png", "limbus": lim, "split": "val", "checked": True},
               {"image": "a_l.png", "limbus": lim, "split": "train", "checked": False}]
    f = tmp_path / "ann.json"
    f.write_text(json.dumps({"version": 1, "entries": entries}))
    assert len(load_real_eyes([f], "train")) == 1 and len(load_real_eyes([f], "val")) == 1
    assert visible_iris_box(Ellipse(100, 75, 30, 28, 0), None, (200, 150))[0] == pytest.approx(70)


def test_recolour_iris_changes_the_iris_only_and_mostly_darkens_it() -> None:
    eye = _eye()
    lim = eye.limbus
    assert lim is not None
    inside = np.zeros(eye.image.shape[:2], np.uint8)
    cv2.ellipse(inside, ((lim.cx, lim.cy), (2 * lim.a - 6, 2 * lim.b - 6), lim.angle_deg), 1, -1)
    outside = np.zeros_like(inside)
    cv2.ellipse(outside, ((lim.cx, lim.cy), (2 * lim.a + 20, 2 * lim.b + 20), lim.angle_deg), 1, -1)
    darker = 0
    for seed in range(20):
        img = eye.image.copy()
        recolour_iris(np.random.default_rng(seed), img, lim)
        assert np.array_equal(img[outside == 0], eye.image[outside == 0])  # skin and sclera untouched
        change = img[inside == 1].astype(float).mean() - eye.image[inside == 1].astype(float).mean()
        assert change != 0.0
        darker += change < 0
    assert darker >= 12  # three in four draws are a dark brown

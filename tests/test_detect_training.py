"""irisnav.training without torch: metrics, the data set and augmentation (the loss, the assignment and a
few-step smoke train + ONNX export are in tests/training/, run by `make test-train`)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from irisnav.training.data import (
    NO_AUGMENT,
    Augment,
    augment,
    load_set,
    quarter_turns,
    render_set,
    to_square,
)
from irisnav.training.evaluate import average_precision, evaluate
from services.detect.core import Detection


def toy_sample(rng: np.random.Generator, size: int) -> tuple[np.ndarray, list[tuple[int, float, float, float, float]]]:
    """A grey frame with a white 'eye' ellipse and a dark 'iris' disc; a quarter of frames have no eye."""
    img = np.full((size, size * 3 // 4, 3), int(rng.integers(60, 160)), np.uint8)
    if rng.random() < 0.25:
        return img, []
    h, w = img.shape[:2]
    r = int(rng.uniform(0.06, 0.12) * w)
    cx, cy = int(rng.uniform(0.35, 0.65) * w), int(rng.uniform(0.35, 0.65) * h)
    ax, ay = int(2.2 * r), int(1.3 * r)
    cv2.ellipse(img, (cx, cy), (ax, ay), 0, 0, 360, (230, 230, 230), -1)
    cv2.circle(img, (cx, cy), r, (30, 40, 60), -1)
    return img, [(0, cx - r - 0.5, cy - r - 0.5, cx + r + 0.5, cy + r + 0.5),
                 (1, cx - ax - 0.5, cy - ay - 0.5, cx + ax + 0.5, cy + ay + 0.5)]


def test_average_precision_cases() -> None:
    gts = [[(0, 0.0, 0.0, 10.0, 10.0)], [(0, 20.0, 20.0, 30.0, 30.0)]]
    perfect = [[Detection(0, 0.9, 0, 0, 10, 10)], [Detection(0, 0.8, 20, 20, 30, 30)]]
    assert average_precision(perfect, gts, 0, 0.5) == pytest.approx(1.0)
    half = [[Detection(0, 0.9, 0, 0, 10, 10)], []]
    assert average_precision(half, gts, 0, 0.5) == pytest.approx(51 / 101)  # recall 0.5: 51 of 101 points
    shifted = [[Detection(0, 0.9, 2, 0, 12, 10)], [Detection(0, 0.8, 20, 20, 30, 30)]]  # IoU 8/12
    assert average_precision(shifted, gts, 0, 0.5) == pytest.approx(1.0)
    # at 0.7 the first (higher-scored) box is a false positive: precision 0.5 up to recall 0.5
    assert average_precision(shifted, gts, 0, 0.7) == pytest.approx(0.5 * 51 / 101)
    assert np.isnan(average_precision(perfect, gts, 1, 0.5))


def test_evaluate_centre_error_crop_and_false_eyes() -> None:
    gts = [[(0, 100.0, 100.0, 140.0, 140.0), (1, 60.0, 90.0, 180.0, 150.0)], []]
    preds = [[Detection(0, 0.9, 103, 100, 143, 140), Detection(1, 0.9, 60, 90, 180, 150)],
             [Detection(1, 0.4, 0, 0, 50, 50)]]
    m = evaluate(preds, gts, [(320, 240), (320, 240)], {0: "iris", 1: "sclera"})
    assert m.center_error_px["median"] == pytest.approx(3.0)
    assert m.center_error_rel["median"] == pytest.approx(3.0 / 40)
    assert m.iris_found == 1.0 and m.crop_holds_iris == 1.0 and m.false_eye_rate == 1.0


def test_augment_moves_boxes_with_the_pixels() -> None:
    img = np.zeros((96, 96, 3), np.uint8)
    img[30:50, 40:70] = 255
    boxes = np.array([[0, 40, 30, 70, 50]], np.float32)
    rng = np.random.default_rng(3)
    for _ in range(20):
        out, b = augment(img, boxes, rng, Augment(gain=0.0, gamma=(1.0, 1.0), min_visible=0.99))
        if not len(b):
            continue  # pushed (partly) out of the image: dropped
        ys, xs = np.nonzero(out[:, :, 0] > 127)
        assert b[0, 1:].tolist() == pytest.approx([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], abs=1.0)
    same, b = augment(img, boxes, rng, NO_AUGMENT)
    assert np.array_equal(same, img) and np.array_equal(b, boxes)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_quarter_turns_move_boxes_with_the_pixels(k: int) -> None:
    img = np.zeros((96, 96, 3), np.uint8)
    img[30:50, 40:70] = 255
    out, b = quarter_turns(img, np.array([[1, 40, 30, 70, 50]], np.float32), k)
    ys, xs = np.nonzero(out[:, :, 0] > 127)
    assert b[0].tolist() == [1, xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
    assert (b[0, 3] - b[0, 1], b[0, 4] - b[0, 2]) == ((30, 20) if k == 2 else (20, 30))


def test_augment_turns_a_share_of_the_images() -> None:
    img = np.zeros((96, 96, 3), np.uint8)
    img[30:50, 40:70] = 255
    boxes = np.array([[0, 40, 30, 70, 50]], np.float32)
    rng = np.random.default_rng(5)
    aug = replace(NO_AUGMENT, turn=0.5)
    tall = 0
    for _ in range(200):
        out, b = augment(img, boxes, rng, aug)
        ys, xs = np.nonzero(out[:, :, 0] > 127)
        assert b[0, 1:].tolist() == [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
        tall += bool(b[0, 4] - b[0, 2] > b[0, 3] - b[0, 1])
    assert 40 < tall < 95  # a quarter or three-quarter turn: 2/3 of the turned half


def test_render_set_writes_once_and_reuses(tmp_path: Path) -> None:
    ds = render_set(tmp_path / "set", 12, 64, seed=5, fn=toy_sample, workers=1)
    assert ds.images.shape == (12, 64, 64, 3)
    stamp = (tmp_path / "set" / "images.npy").stat().st_mtime_ns
    again = render_set(tmp_path / "set", 12, 64, seed=5, fn=toy_sample, workers=1)
    assert (tmp_path / "set" / "images.npy").stat().st_mtime_ns == stamp
    assert np.array_equal(np.asarray(again.images), np.asarray(load_set(tmp_path / "set").images))
    img, boxes = toy_sample(np.random.default_rng([5, 3]), 64)
    sq, b = to_square(img, boxes, 64)
    assert np.array_equal(np.asarray(ds.images[3]), sq) and np.array_equal(ds.labels(3), b)



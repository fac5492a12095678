"""Synthetic renderer: domain-randomized detector samples and their labels."""

from __future__ import annotations

import numpy as np
import pytest

from services.sim.errors import SynthError
from services.sim.training import IRIS_CLASS, SCLERA_CLASS, box_to_yolo, random_training_sample


def test_samples_are_varied_images_with_boxes_inside_them() -> None:
    rng = np.random.default_rng(11)
    shapes, n_iris, n_sclera = set(), 0, 0
    for _ in range(12):
        img, labels = random_training_sample(rng, 480)
        h, w = img.shape[:2]
        assert img.dtype == np.uint8 and img.shape[2] == 3
        assert 0.74 * 480 <= max(w, h) <= 1.26 * 480
        shapes.add((w, h))
        boxes = {cls: (x0, y0, x1, y1) for cls, x0, y0, x1, y1 in labels}
        assert len(boxes) == len(labels) and set(boxes) <= {IRIS_CLASS, SCLERA_CLASS}
        for x0, y0, x1, y1 in boxes.values():
            assert -0.5 <= x0 < x1 <= w - 0.5 and -0.5 <= y0 < y1 <= h - 0.5
        if IRIS_CLASS in boxes:
            assert SCLERA_CLASS in boxes  # the visible iris lies in the visible eye region
            ib, sb = boxes[IRIS_CLASS], boxes[SCLERA_CLASS]
            assert sb[0] <= ib[0] + 0.51 and sb[1] <= ib[1] + 0.51 and ib[2] <= sb[2] + 0.51 and ib[3] <= sb[3] + 0.51
        n_iris += IRIS_CLASS in boxes
        n_sclera += SCLERA_CLASS in boxes
    assert len(shapes) >= 6 and n_iris >= 6 and n_sclera >= 8


def test_some_samples_have_no_eye_and_no_labels() -> None:
    rng = np.random.default_rng(2)
    empty = [labels for labels in (random_training_sample(rng, 160)[1] for _ in range(60)) if not labels]
    assert 1 <= len(empty) <= 20


def test_samples_are_deterministic() -> None:
    a = random_training_sample(np.random.default_rng(7), 320)
    b = random_training_sample(np.random.default_rng(7), 320)
    assert a[0].tobytes() == b[0].tobytes() and a[1] == b[1]
    with pytest.raises(SynthError, match="size_hint"):
        random_training_sample(np.random.default_rng(7), 10)


def test_box_to_yolo_normalizes_to_image_edges() -> None:
    assert box_to_yolo((-0.5, -0.5, 639.5, 479.5), 640, 480) == pytest.approx((0.5, 0.5, 1.0, 1.0))
    assert box_to_yolo((9.5, 19.5, 29.5, 59.5), 640, 480) == pytest.approx((20 / 640, 40 / 480, 20 / 640, 40 / 480))

"""The detector's training randomizer (irisnav.training.randomize): varied frames with their boxes inside them,
frames with no eye, the same frames from the same seed. Its three domains and their mix: test_synth_domains.py."""

from __future__ import annotations

import numpy as np
import pytest

from irisnav.training import randomize
from services.sim.errors import SynthError

IRIS, SCLERA = 0, 1


def test_frames_are_varied_images_with_their_boxes_inside_them() -> None:
    shapes, n_iris, n_sclera = set(), 0, 0
    for i in range(12):
        img, labels = randomize.random_eye_frame(np.random.default_rng([21, i]), 480)
        h, w = img.shape[:2]
        assert img.dtype == np.uint8 and img.shape[2] == 3
        assert 480 <= max(w, h) <= 1.4 * 480 + 1
        shapes.add((w, h))
        boxes = {cls: (x0, y0, x1, y1) for cls, x0, y0, x1, y1 in labels}
        assert len(boxes) == len(labels) and set(boxes) <= {IRIS, SCLERA}
        for x0, y0, x1, y1 in boxes.values():
            assert -0.5 <= x0 < x1 <= w - 0.5 and -0.5 <= y0 < y1 <= h - 0.5
        if IRIS in boxes:
            assert SCLERA in boxes  # the visible iris lies in the visible eye region
            ib, sb = boxes[IRIS], boxes[SCLERA]
            assert sb[0] <= ib[0] + 0.51 and sb[1] <= ib[1] + 0.51 and ib[2] <= sb[2] + 0.51 and ib[3] <= sb[3] + 0.51
        n_iris += IRIS in boxes
        n_sclera += SCLERA in boxes
    assert len(shapes) >= 6 and n_iris >= 6 and n_sclera >= 8


def test_some_visible_frames_have_no_eye_and_no_boxes() -> None:
    empty = [i for i in range(60) if not randomize.random_visible_frame(np.random.default_rng([2, i]), 160)[1]]
    assert 1 <= len(empty) <= 12  # about 7 %


def test_frames_are_deterministic_and_unknown_domains_refused() -> None:
    a = randomize.random_eye_frame(np.random.default_rng(7), 320)
    b = randomize.random_eye_frame(np.random.default_rng(7), 320)
    assert a[0].tobytes() == b[0].tobytes() and a[1] == b[1]
    with pytest.raises(SynthError, match="unknown domain 'xray'"):
        randomize.random_domain_frame(np.random.default_rng(7), 320, "xray")

"""A live camera that freezes (the same picture again and again, with fresh stamps) must not keep the pipeline
going: an eye pose fixed in the moving camera's frame is a target that walks away with the camera. Capture stops
publishing a live camera's frames once they repeat, and resumes when the picture changes; replays and still
images repeat frames by design and are never held back."""

from __future__ import annotations

import numpy as np
import pytest

from services.capture.config import CaptureConfig
from services.capture.node import CaptureNode


def _noisy(rng: np.random.Generator) -> np.ndarray:
    return rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)


def _published(node: CaptureNode, frames: list[np.ndarray]) -> list[bool]:
    return [any(t == "image" for t, _ in node.frame(f, i)) for i, f in enumerate(frames)]


def test_a_frozen_live_camera_is_held_back_until_its_picture_changes() -> None:
    rng = np.random.default_rng(0)
    node = CaptureNode(CaptureConfig(source="camera:0", frozen_after_frames=5), None)
    live = [_noisy(rng) for _ in range(10)]
    assert all(_published(node, live))  # a sensor's noise: every frame is new
    stuck = live[-1]
    out = _published(node, [stuck.copy() for _ in range(12)])
    # the frame itself, then 4 repeats still go out; from the 5th repeat on nothing does
    assert out == [True] * 4 + [False] * 8
    assert node.counters["frozen"] == 8
    assert _published(node, [_noisy(rng), _noisy(rng)]) == [True, True]  # the picture changes: published again


def test_replays_still_images_and_the_check_turned_off_are_never_held_back() -> None:
    still = np.full((120, 160, 3), 128, np.uint8)
    for cfg in (CaptureConfig(source="images:x", frozen_after_frames=5),
                CaptureConfig(source="video:clip.mp4", frozen_after_frames=5),
                CaptureConfig(source="camera:0", frozen_after_frames=0)):
        node = CaptureNode(cfg, None)
        assert all(_published(node, [still] * 30)), cfg.source
        assert node.counters["frozen"] == 0


def test_a_negative_frozen_after_frames_is_refused_naming_it() -> None:
    with pytest.raises(ValueError, match="frozen_after_frames"):
        CaptureConfig(source="camera:0", frozen_after_frames=-1).validate()

"""A mono camera (NIR or grayscale) end to end: capture sends mono8, detect keeps the crop mono, fit finds the
limbus without any colour assumption, raw and JPEG transports alike."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from irisnav.inproc import InprocGraph, Stage
from schemas import CompressedImage, IrisFit, RawImage, Regions
from services.capture.config import CaptureConfig
from services.capture.node import CaptureNode, is_gray
from services.common.calibration import calibration_of
from services.common.images import compressed_is_mono, compressed_size, is_mono
from services.detect.config import DetectConfig
from services.detect.node import DetectNode, open_detector
from services.fit.config import FitConfig
from services.fit.node import FitNode
from services.sim import get_scene


def _gray_frame(i: int = 0) -> tuple[np.ndarray, object]:
    scene = get_scene("paper360")
    img, truth = scene.render(i, 300)
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), truth


def test_compressed_headers_tell_mono_from_colour() -> None:
    g, _ = _gray_frame()
    for ext, fmt in ((".jpg", "jpeg"), (".png", "png")):
        mono = cv2.imencode(ext, g)[1].tobytes()
        colour = cv2.imencode(ext, cv2.cvtColor(g, cv2.COLOR_GRAY2BGR))[1].tobytes()
        assert compressed_is_mono(mono, fmt) and not compressed_is_mono(colour, fmt)
        assert compressed_size(mono, fmt) == (g.shape[1], g.shape[0])


def test_is_gray_tells_equal_channels_from_colour() -> None:
    g, _ = _gray_frame()
    assert is_gray(cv2.cvtColor(g, cv2.COLOR_GRAY2BGR))
    assert not is_gray(get_scene("paper360").render(0, 300)[0])


@pytest.mark.parametrize("fmt,three", [("auto", True), ("auto", False), ("mono8", True), ("bgr8", False)])
def test_capture_pixel_format(fmt: str, three: bool) -> None:
    g, _ = _gray_frame()
    frame = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR) if three else g
    node = CaptureNode(CaptureConfig(source="images:x", pixel_format=fmt), None)  # type: ignore[arg-type]
    (_, msg), = node.frame(frame, 0)
    assert isinstance(msg, RawImage)
    assert msg.encoding == ("bgr8" if fmt == "bgr8" else "mono8")


@pytest.mark.parametrize("transport", ["raw", "jpeg"])
def test_mono_frames_go_through_detect_and_fit_as_mono(transport: str) -> None:
    scene = get_scene("paper360")
    cam = scene.camera
    cal = calibration_of(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    capture = CaptureNode(CaptureConfig(source="images:x", transport=transport), cal)  # type: ignore[arg-type]
    det_cfg = DetectConfig()
    graph = InprocGraph([
        Stage("detect", DetectNode(det_cfg, open_detector(det_cfg)), frozenset({"image", "camera_info"})),
        Stage("fit", FitNode(FitConfig()), frozenset({"regions"})),
    ])
    errors = []
    for i in (0, 60, 120):
        g, truth = _gray_frame(i)
        out = graph.feed(capture.frame(cv2.cvtColor(g, cv2.COLOR_GRAY2BGR), i * 33_000_000))
        image = next(m for t, m in out if t == "image")
        assert isinstance(image, RawImage | CompressedImage) and is_mono(image)
        if isinstance(image, CompressedImage):
            assert compressed_is_mono(image.data, "jpeg")
            assert compressed_size(image.data, "jpeg") == (cam.width, cam.height)
        regions = next(m for t, m in out if t == "regions")
        assert isinstance(regions, Regions) and regions.crop is not None and regions.crop.encoding == "mono8"
        fit = next(m for t, m in out if t == "iris")
        assert isinstance(fit, IrisFit) and fit.found and fit.iris is not None
        errors.append(math.hypot(fit.iris.cx - truth.iris.cx, fit.iris.cy - truth.iris.cy))  # type: ignore[attr-defined]
    assert max(errors) < 1.0, errors

"""services.detect.node.DetectNode: frames in, one Regions per frame out; bad frames counted and logged."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import cv2
import msgspec
import numpy as np
import pytest
from numpy.typing import NDArray

from schemas import CameraCalibration, CompressedImage, Header, RawImage, Regions
from services.detect.config import SHIPPED_MODEL, DetectConfig
from services.detect.core import Detection, Detector
from services.detect.node import DetectNode
from tests.nodeutil import only_message
from tests.test_detect_onnx import const_model, yolov8_output

HEADER = Header(seq=7, stamp_ns=123, frame_id="cam0")


class FakeDetector:
    names = {0: "iris", 1: "sclera"}
    iris_id, sclera_id = 0, 1

    def __init__(self, dets: list[Detection] | Exception) -> None:
        self.dets = dets
        self.seen: list[tuple[int, ...]] = []

    def detect(self, bgr: NDArray[np.uint8]) -> list[Detection]:
        self.seen.append(bgr.shape)
        if isinstance(self.dets, Exception):
            raise self.dets
        return list(self.dets)


EYE = [Detection(1, 0.9, 200, 150, 440, 260), Detection(0, 0.95, 280, 160, 360, 240),
       Detection(0, 0.97, 10, 10, 50, 50)]  # the last: a dark disc outside the eye, scored highest


def frame(w: int = 640, h: int = 480) -> NDArray[np.uint8]:
    rng = np.random.default_rng(1)
    return rng.integers(0, 255, (h, w, 3), dtype=np.uint8)


def raw(img: NDArray[np.uint8]) -> RawImage:
    if img.ndim == 2:
        return RawImage(header=HEADER, width=img.shape[1], height=img.shape[0], encoding="mono8", step=img.shape[1],
                        data=memoryview(img.tobytes()))
    return RawImage(header=HEADER, width=img.shape[1], height=img.shape[0], encoding="bgr8", step=img.shape[1] * 3,
                    data=memoryview(img.tobytes()))


def only_regions(out: Sequence[tuple[str, object]]) -> Regions:
    return only_message(out, "regions", Regions)


def test_raw_frame_gives_consistent_boxes_and_the_crop_pixels() -> None:
    node = DetectNode(DetectConfig(crop_margin=0.25), FakeDetector(EYE))
    img = frame()
    r = only_regions(node.handle("image", raw(img), 0))
    assert r.header == HEADER and (r.image_width, r.image_height) == (640, 480)
    assert [(b.label, b.score) for b in r.boxes] == [("iris", 0.95), ("sclera", 0.9)]
    c = r.crop
    assert c is not None and (c.x0, c.y0, c.width, c.height) == (260, 150, 120, 110)  # 80 px iris +- 20, cut at sclera
    got = np.frombuffer(c.data, np.uint8).reshape(c.height, c.width, 3)
    assert np.array_equal(got, img[150:260, 260:380])
    assert node.counters["published.regions"] == 1 and node.counters["found.iris"] == 1


def test_keep_all_publishes_the_other_boxes_after_the_chosen_pair() -> None:
    node = DetectNode(DetectConfig(keep_all=True), FakeDetector(EYE))
    r = only_regions(node.handle("image", raw(frame()), 0))
    assert [b.score for b in r.boxes] == [0.95, 0.9, 0.97]


def test_no_detection_still_publishes_empty_regions() -> None:
    node = DetectNode(DetectConfig(), FakeDetector([]))
    r = only_regions(node.handle("image", raw(frame()), 0))
    assert r.boxes == () and r.crop is None
    assert node.counters["found.none"] == 1


def test_mono_and_jpeg_frames_are_converted_to_bgr_for_the_model_and_mono_stays_mono_in_the_crop() -> None:
    fake = FakeDetector(EYE)
    node = DetectNode(DetectConfig(), fake)
    gray = frame()[:, :, 0].copy()
    r = only_regions(node.handle("image", raw(gray), 0))
    assert r.crop is not None and r.crop.encoding == "mono8"
    assert np.array_equal(np.frombuffer(r.crop.data, np.uint8).reshape(r.crop.height, r.crop.width),
                          gray[r.crop.y0: r.crop.y0 + r.crop.height, r.crop.x0: r.crop.x0 + r.crop.width])
    ok, jpg = cv2.imencode(".jpg", frame())
    assert ok
    only_regions(node.handle("image", CompressedImage(header=HEADER, format="jpeg", data=jpg.tobytes()), 0))
    assert fake.seen == [(480, 640, 3), (480, 640, 3)]


def test_frame_of_the_wrong_size_is_a_counted_rejection(caplog: pytest.LogCaptureFixture) -> None:
    node = DetectNode(DetectConfig(), FakeDetector(EYE))
    cal = CameraCalibration(header=HEADER, width=1920, height=1080, K=(1000.0, 0, 960, 0, 1000.0, 540, 0, 0, 1))
    assert node.handle("camera_info", cal, 0) == []
    with caplog.at_level(logging.WARNING, logger="irisnav.detect"):
        assert node.handle("image", raw(frame()), 0) == []
    assert node.counters["rejected.size_mismatch"] == 1
    assert "640x480 but camera_info says 1920x1080" in caplog.text
    only_regions(node.handle("image", raw(frame(1920, 1080)), 0))


def test_bytes_not_matching_the_stated_size_and_bad_jpeg_are_rejected(caplog: pytest.LogCaptureFixture) -> None:
    node = DetectNode(DetectConfig(), FakeDetector(EYE))
    short = msgspec.structs.replace(raw(frame()), data=memoryview(b"\0" * 100))  # built without validation
    with caplog.at_level(logging.WARNING, logger="irisnav.detect"):
        assert node.handle("image", short, 0) == []
        assert node.handle("image", CompressedImage(header=HEADER, format="jpeg", data=b"garbage"), 0) == []
        assert node.handle("arm/state", unrelated_msg(), 0) == []
    assert node.counters["rejected.bad_size"] == 1 and node.counters["rejected.bad_image"] == 1
    assert node.counters["rejected.unexpected"] == 1
    assert "100 bytes, expected step*height = 1920*480" in caplog.text
    assert "jpeg data (7 bytes) does not decode" in caplog.text


def unrelated_msg() -> Regions:
    return Regions(header=HEADER, image_width=1, image_height=1)


def test_a_failing_detector_is_counted_not_raised() -> None:
    node = DetectNode(DetectConfig(), FakeDetector(RuntimeError("onnxruntime exploded")))
    assert node.handle("image", raw(frame()), 0) == []
    assert node.counters["rejected.inference"] == 1


def test_node_with_a_real_onnx_model(tmp_path: Path) -> None:
    # 640x480 -> 320x240 content, pad_y 40: input (160, 160) is frame (320, 240)
    path = const_model(tmp_path / "m.onnx", yolov8_output([(0, 0.9, 160, 160, 30, 30), (1, 0.8, 160, 160, 90, 40)]))
    node = DetectNode(DetectConfig(), Detector(path))
    r = only_regions(node.handle("image", raw(frame()), 0))
    assert [b.label for b in r.boxes] == ["iris", "sclera"]
    # published in pixel-centre coordinates: the centre of the 640x480 frame is (319.5, 239.5)
    assert ((r.boxes[0].x0 + r.boxes[0].x1) / 2, (r.boxes[0].y0 + r.boxes[0].y1) / 2) == pytest.approx((319.5, 239.5))


def test_config_validation_and_default_model_location() -> None:
    assert DetectConfig().model_path() == SHIPPED_MODEL
    assert SHIPPED_MODEL.parent.name == "models" and SHIPPED_MODEL.parent.parent.name == "detect"
    for bad, field in ((DetectConfig(conf_threshold=1.5), "conf_threshold"),
                       (DetectConfig(iou_threshold=0.0), "iou_threshold"),
                       (DetectConfig(intra_op_threads=0), "intra_op_threads"),
                       (DetectConfig(crop_margin=-1.0), "crop_margin"),
                       (DetectConfig(default_imgsz=100), "default_imgsz")):
        with pytest.raises(ValueError, match=field):
            bad.validate()
    with pytest.raises(msgspec.ValidationError, match="unknown"):
        msgspec.convert({"conf": 0.3}, DetectConfig)

"""The detect stage as a state machine: frames in, one Regions (boxes + eye crop) out per frame."""

from __future__ import annotations

import collections
import logging
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from schemas import Box, CameraCalibration, CompressedImage, Crop, Message, RawImage, Regions
from services.common.images import BadFrame, image_to_bgr, is_mono
from services.detect.config import DetectConfig
from services.detect.core import (
    Detection,
    Detector,
    choose_eye,
    crop_margin,
    eye_region_crop,
    shifted,
    zoom_window,
)

log = logging.getLogger("irisnav.detect")

Outputs = list[tuple[str, Message]]


class FrameDetector(Protocol):
    names: dict[int, str]
    iris_id: int
    sclera_id: int

    def detect(self, bgr: NDArray[np.uint8]) -> list[Detection]: ...


def open_detector(config: DetectConfig) -> Detector:
    """The onnxruntime detector the config names (ModelError, a ValueError, if it cannot be used)."""
    return Detector(config.model_path(), conf=config.conf_threshold, iou=config.iou_threshold,
                    intra_op_threads=config.intra_op_threads, max_det=config.max_detections,
                    default_imgsz=config.default_imgsz)


def to_box(d: Detection, names: dict[int, str]) -> Box:
    """A published box, in the project's pixel convention (pixel centres at integers, geometry.py): the
    model's boxes have pixel i spanning [i, i+1) (as Ultralytics'), so shift by half a pixel."""
    return Box(label=names.get(d.class_id, str(d.class_id)), class_id=d.class_id, score=d.score,
               x0=d.x0 - 0.5, y0=d.y0 - 0.5, x1=d.x1 - 0.5, y1=d.y1 - 0.5)


class DetectNode:
    """Handles ``camera_info`` (remembers the frame size) and ``image`` (-> ``regions``)."""

    def __init__(self, config: DetectConfig, detector: FrameDetector) -> None:
        config.validate()
        self.config = config
        self.detector = detector
        self.counters: collections.Counter[str] = collections.Counter()
        self.expected_size: tuple[int, int] | None = None

    def handle(self, topic: str, msg: Message, now_ns: int) -> Outputs:
        self.counters[f"received.{topic}"] += 1
        if topic == "camera_info" and isinstance(msg, CameraCalibration):
            self.expected_size = (msg.width, msg.height)
            return []
        if topic == "image" and isinstance(msg, RawImage | CompressedImage):
            return self._frame(msg)
        return self._reject("unexpected", f"{type(msg).__name__} on topic {topic!r} is not handled by detect")

    def _reject(self, reason: str, text: str) -> Outputs:
        self.counters[f"rejected.{reason}"] += 1
        log.warning("rejected (%s): %s", reason, text)
        return []

    def _frame(self, msg: RawImage | CompressedImage) -> Outputs:
        try:
            img = image_to_bgr(msg, self.expected_size)
            self._check_size(msg, img)
        except BadFrame as exc:
            return self._reject(exc.reason, str(exc))
        try:
            dets = self._zoomed(img, self.detector.detect(img))
        except Exception as exc:  # a model failure must not take the stage down; counted and logged
            return self._reject("inference", f"frame seq {msg.header.seq}: detector failed: {exc}")
        regions = self._regions(msg, img, dets)
        self.counters["published.regions"] += 1
        found = any(b.class_id == self.detector.iris_id for b in regions.boxes)
        self.counters["found.iris" if found else "found.none"] += 1
        return [("regions", regions)]

    def _zoomed(self, img: NDArray[np.uint8], dets: list[Detection]) -> list[Detection]:
        """With a small eye (or one whose iris was missed), detect again in a window around it; its boxes
        replace the eye's if they include an iris."""
        cfg, d = self.config, self.detector
        imgsz = getattr(d, "imgsz", None)  # the model's (h, w) input; a detector without one is not zoomed
        if not cfg.zoom or imgsz is None:
            return dets
        iris, sclera = choose_eye(dets, d.iris_id, d.sclera_id)
        h, w = img.shape[:2]
        win = zoom_window((w, h), imgsz, iris, sclera, cfg.zoom_min_iris_px, cfg.zoom_window)
        if win is None:
            return dets
        x0, y0, x1, y1 = win
        near = shifted(d.detect(np.ascontiguousarray(img[y0:y1, x0:x1])), x0, y0)
        z_iris, z_sclera = choose_eye(near, d.iris_id, d.sclera_id)
        if z_iris is None:
            self.counters["zoom.no_iris"] += 1
            return dets
        self.counters["zoom.found"] += 1
        return [x for x in (z_iris, z_sclera) if x is not None] + [x for x in dets if x not in (iris, sclera)]

    def _check_size(self, msg: RawImage | CompressedImage, img: NDArray[np.uint8]) -> None:
        size = (img.shape[1], img.shape[0])
        if self.expected_size is not None and size != self.expected_size:
            w, h = self.expected_size
            raise BadFrame("size_mismatch", f"frame seq {msg.header.seq} is {size[0]}x{size[1]} but camera_info "
                                            f"says {w}x{h}")

    def _regions(self, msg: RawImage | CompressedImage, img: NDArray[np.uint8], dets: list[Detection]) -> Regions:
        d = self.detector
        iris, sclera = choose_eye(dets, d.iris_id, d.sclera_id)
        chosen = [x for x in (iris, sclera) if x is not None]
        if self.config.keep_all:
            chosen += [x for x in dets if x not in chosen]
        h, w = img.shape[:2]
        cfg = self.config
        margin = crop_margin(iris, sclera, cfg.crop_margin, cfg.pupil_crop_margin, cfg.pupil_crop_eye_ratio)
        rect = eye_region_crop((w, h), iris, sclera, margin)
        crop = None
        if rect is not None:
            x0, y0, x1, y1 = rect
            # a mono camera's crop stays mono (fit makes no colour assumption then)
            mono = is_mono(msg)
            pixels = np.ascontiguousarray(img[y0:y1, x0:x1, 0] if mono else img[y0:y1, x0:x1])
            crop = Crop(x0=x0, y0=y0, width=x1 - x0, height=y1 - y0, encoding="mono8" if mono else "bgr8",
                        data=pixels.tobytes())
        return Regions(header=msg.header, image_width=w, image_height=h,
                       boxes=tuple(to_box(x, d.names) for x in chosen), crop=crop)

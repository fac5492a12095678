"""Settings of the detect stage."""

from __future__ import annotations

import math
from pathlib import Path

import msgspec

from services.common.anatomy import EYE_OPENING_MAX_IRIS_RATIO
from services.common.settings import check_numbers

SHIPPED_MODEL = Path(__file__).resolve().parent / "models" / "irisnav_yolo.onnx"


class DetectConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """``model`` empty means the shipped model (found next to this package, not in the working directory)."""

    model: str = ""
    conf_threshold: float = 0.15
    iou_threshold: float = 0.5
    intra_op_threads: int = 1
    max_detections: int = 100
    crop_margin: float = 0.5
    """the crop sent to fit: the iris box grown by this x its size on each side (cut to the eye-region box). On
    eyes it was not trained on the detector's iris box often misses a side of the iris (on the real validation
    photos its width is 0.91 of the annotated box's, median, 0.42 at p10): 0.35 left the limbus of such an iris at
    or beyond the crop's edge, where fit could not find it"""
    pupil_crop_margin: float = 1.5
    """... and by this when the iris box may hold the pupil (the eye-region box is more than pupil_crop_eye_ratio
    times as wide: a dark-brown iris' pupil is the crisper dark blob, and a detector that has not seen such eyes
    boxes it): the limbus around it can be 3.4 times the box (fit looks for it there)"""
    pupil_crop_eye_ratio: float = EYE_OPENING_MAX_IRIS_RATIO
    keep_all: bool = False
    default_imgsz: int = 640
    zoom: bool = True
    """detect again, closer, around an eye whose iris is missing or small (see core.zoom_window)"""
    zoom_min_iris_px: float = 20.0
    zoom_window: float = 1.8

    def model_path(self) -> Path:
        return Path(self.model).expanduser() if self.model else SHIPPED_MODEL

    def validate(self) -> None:
        def bad(field: str, why: str) -> ValueError:
            return ValueError(f"detect config {field}={getattr(self, field)!r}: {why}")

        check_numbers(self, ("conf_threshold", "iou_threshold"), lambda v: 0.0 < v < 1.0,
                      "detect config {name}={value!r}: must lie in (0, 1)")
        if not 1 <= self.intra_op_threads <= 64:
            raise bad("intra_op_threads", "must be 1..64")
        if self.max_detections < 1:
            raise bad("max_detections", "must be >= 1")
        if not (math.isfinite(self.crop_margin) and 0.0 <= self.crop_margin <= 5.0):
            raise bad("crop_margin", "must lie in [0, 5] (a fraction of the iris box size)")
        if not (math.isfinite(self.pupil_crop_margin) and 0.0 <= self.pupil_crop_margin <= 5.0):
            raise bad("pupil_crop_margin", "must lie in [0, 5] (a fraction of the iris box size)")
        if not (math.isfinite(self.pupil_crop_eye_ratio) and self.pupil_crop_eye_ratio > 0.0):
            raise bad("pupil_crop_eye_ratio", "must be a positive number (eye-region box widths per iris box width)")
        if not (math.isfinite(self.zoom_min_iris_px) and self.zoom_min_iris_px > 0):
            raise bad("zoom_min_iris_px", "must be a positive number (input pixels)")
        if not (math.isfinite(self.zoom_window) and 1.0 <= self.zoom_window <= 4.0):
            raise bad("zoom_window", "must lie in [1, 4] (times the eye box's longer side)")
        if self.default_imgsz < 32 or self.default_imgsz % 32:
            raise bad("default_imgsz", "must be a multiple of 32, >= 32")

"""The capture stage as a state machine: frames in, stamped image (and camera_info) messages out."""

from __future__ import annotations

import collections

import cv2
import msgspec
import numpy as np

from schemas import CameraCalibration, Header, Message
from services.capture.config import CaptureConfig
from services.common.images import Frame, frame_to_jpeg, frame_to_raw


def is_gray(frame: Frame) -> bool:
    """Three equal channels (up to JPEG-like rounding: at most 2 levels apart on 99.9 % of a sample)."""
    sample = frame[:: max(1, frame.shape[0] // 64), :: max(1, frame.shape[1] // 64)].astype(np.int16)
    spread = sample.max(axis=2) - sample.min(axis=2)
    return bool(np.mean(spread > 2) < 1e-3)


class CaptureNode:
    def __init__(self, config: CaptureConfig, calibration: CameraCalibration | None) -> None:
        self.config = config
        self.calibration = calibration
        self.seq = 0
        self.counters: collections.Counter[str] = collections.Counter()
        self._mono: bool | None = None if config.pixel_format == "auto" else config.pixel_format == "mono8"

    def _pixels(self, frame: Frame) -> Frame:
        """The frame in the configured pixel format (mono decided on the first frame for "auto")."""
        if self._mono is None:
            self._mono = frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] == 3 and is_gray(frame))
        if self._mono and frame.ndim == 3:
            return np.asarray(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), dtype=np.uint8)
        if not self._mono and frame.ndim == 2:
            return np.asarray(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
        return frame

    def frame(self, frame: Frame, stamp_ns: int) -> list[tuple[str, Message]]:
        """Number the frame, stamp it, and emit camera_info first (on frame 0 and every N frames)."""
        frame = self._pixels(frame)
        header = Header(seq=self.seq, stamp_ns=stamp_ns, frame_id=self.config.frame_id)
        out: list[tuple[str, Message]] = []
        if self.calibration is not None and self.seq % self.config.camera_info_every == 0:
            h, w = frame.shape[:2]
            if (w, h) != (self.calibration.width, self.calibration.height):
                self.counters["calibration_size_mismatch"] += 1
            out.append(("camera_info", msgspec.structs.replace(self.calibration, header=header)))
        if self.config.transport == "jpeg":
            out.append(("image", frame_to_jpeg(frame, header, self.config.jpeg_quality)))
        else:
            out.append(("image", frame_to_raw(frame, header)))
        self.seq += 1
        self.counters["frames"] += 1
        return out

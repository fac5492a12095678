"""The capture stage as a state machine: frames in, stamped image (and camera_info) messages out."""

from __future__ import annotations

import collections

import msgspec

from schemas import CameraCalibration, Header, Message
from services.capture.config import CaptureConfig
from services.common.images import Frame, frame_to_jpeg, frame_to_raw


class CaptureNode:
    def __init__(self, config: CaptureConfig, calibration: CameraCalibration | None) -> None:
        self.config = config
        self.calibration = calibration
        self.seq = 0
        self.counters: collections.Counter[str] = collections.Counter()

    def frame(self, frame: Frame, stamp_ns: int) -> list[tuple[str, Message]]:
        """Number the frame, stamp it, and emit camera_info first (on frame 0 and every N frames)."""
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

"""The capture stage as a state machine: frames in, stamped image (and camera_info) messages out."""

from __future__ import annotations

import collections
import logging

import cv2
import msgspec
import numpy as np

from schemas import CameraCalibration, Header, Message
from services.capture.config import CaptureConfig
from services.common.images import Frame, frame_to_jpeg, frame_to_raw

log = logging.getLogger("irisnav.capture")

#: sources whose frames come from a sensor (each one new, with its own noise)
LIVE_PREFIX = "camera:"


def frame_sample(frame: Frame) -> Frame:
    """Every 4th pixel of every 4th row: a live sensor's noise changes it from frame to frame."""
    return np.ascontiguousarray(frame[::4, ::4])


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
        self._check_frozen = config.frozen_after_frames > 0 and config.source.startswith(LIVE_PREFIX)
        self._last_sample: Frame | None = None
        self._repeats = 0  # frames in a row identical to the one before

    def frozen(self, frame: Frame) -> bool:
        """Whether a live camera has now repeated its frame ``frozen_after_frames`` times in a row (see
        :class:`CaptureConfig`); compared on a sample of the pixels (:func:`frame_sample`)."""
        if not self._check_frozen:
            return False
        n = self.config.frozen_after_frames
        was = self._repeats >= n
        sample = frame_sample(frame)
        last = self._last_sample
        same = last is not None and last.shape == sample.shape and bool(np.array_equal(last, sample))
        self._repeats = self._repeats + 1 if same else 0
        self._last_sample = sample
        now = self._repeats >= n
        if now and not was:
            log.warning("capture: %d identical frames in a row from %s: the camera has frozen; not publishing "
                        "until the picture changes", n + 1, self.config.source)
        elif was and not now:
            log.warning("capture: the picture from %s changes again; publishing", self.config.source)
        return now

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
        """Number the frame, stamp it, and emit camera_info first (on frame 0 and every N frames); nothing for the
        frames of a frozen live camera (:meth:`frozen`)."""
        if self.frozen(frame):  # before any work on it
            self.counters["frozen"] += 1
            return []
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

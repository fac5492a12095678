"""Camera frames and calibration (field names after Foxglove's RawImage, CompressedImage,
CameraCalibration)."""

from __future__ import annotations

import math
from typing import Literal

import msgspec

from schemas.base import Message, register

PixelEncoding = Literal["bgr8", "mono8"]
CHANNELS: dict[str, int] = {"bgr8": 3, "mono8": 1}


@register
class RawImage(Message, frozen=True, kw_only=True):
    SCHEMA = "RawImage"
    width: int
    height: int
    encoding: PixelEncoding
    step: int
    #: decoded as a zero-copy view of the received payload (a 1080p frame is 6 MB)
    data: memoryview

    def validate(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size {self.width}x{self.height} is not positive")
        if self.step < self.width * CHANNELS[self.encoding]:
            raise ValueError(f"step {self.step} too small for {self.width} px of {self.encoding}")
        if len(self.data) != self.step * self.height:
            raise ValueError(f"data has {len(self.data)} bytes, expected step*height = {self.step * self.height}")


@register
class CompressedImage(Message, frozen=True, kw_only=True):
    SCHEMA = "CompressedImage"
    format: Literal["jpeg", "png"]
    data: bytes

    def validate(self) -> None:
        if not self.data:
            raise ValueError("compressed image has no data")


@register
class CameraCalibration(Message, frozen=True, kw_only=True):
    SCHEMA = "CameraCalibration"
    width: int
    height: int
    distortion_model: str = "plumb_bob"
    D: tuple[float, ...] = ()
    K: tuple[float, ...] = msgspec.field(default=())
    R: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    P: tuple[float, ...] = ()

    def validate(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"calibration size {self.width}x{self.height} is not positive")
        if len(self.K) != 9:
            raise ValueError(f"K has {len(self.K)} values, expected 9")
        if not all(math.isfinite(v) for v in (*self.K, *self.D, *self.R, *self.P)):
            raise ValueError("calibration has a non-finite value")
        if self.K[0] <= 0 or self.K[4] <= 0:
            raise ValueError(f"focal lengths fx={self.K[0]}, fy={self.K[4]} must be positive")

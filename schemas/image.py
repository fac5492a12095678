"""Camera frames and calibration (field names after Foxglove's RawImage, CompressedImage,
CameraCalibration)."""

from __future__ import annotations

from typing import Literal

import msgspec

from schemas.base import Message, check_finite, check_name, register

PixelEncoding = Literal["bgr8", "mono8"]
CHANNELS: dict[str, int] = {"bgr8": 3, "mono8": 1}
#: the largest image side any message may claim (an 8K sensor is 7680 px wide)
MAX_SIDE = 8192
#: the largest compressed frame (a 4K JPEG at quality 100 is ~10 MB)
MAX_COMPRESSED_BYTES = 32 << 20
#: distortion coefficients: OpenCV's models have 4, 5, 8, 12 or 14
MAX_DISTORTION = 14


def check_size(what: str, width: int, height: int) -> None:
    if not (0 < width <= MAX_SIDE and 0 < height <= MAX_SIDE):
        raise ValueError(f"{what} size {width}x{height} is not within 1..{MAX_SIDE} px")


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
        check_size("image", self.width, self.height)
        if self.step < self.width * CHANNELS[self.encoding] or self.step > 4 * MAX_SIDE:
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
        if len(self.data) > MAX_COMPRESSED_BYTES:
            raise ValueError(f"compressed image has {len(self.data)} bytes (at most {MAX_COMPRESSED_BYTES})")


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
        check_size("calibration", self.width, self.height)
        check_name("distortion_model", self.distortion_model, allow_empty=True)
        if len(self.K) != 9:
            raise ValueError(f"K has {len(self.K)} values, expected 9")
        if len(self.R) != 9:
            raise ValueError(f"R has {len(self.R)} values, expected 9")
        if len(self.P) not in (0, 12):
            raise ValueError(f"P has {len(self.P)} values, expected 12 (or none)")
        if len(self.D) > MAX_DISTORTION:
            raise ValueError(f"D has {len(self.D)} values (at most {MAX_DISTORTION})")
        check_finite("calibration", *self.K, *self.D, *self.R, *self.P)
        if self.K[0] <= 0 or self.K[4] <= 0:
            raise ValueError(f"focal lengths fx={self.K[0]}, fy={self.K[4]} must be positive")

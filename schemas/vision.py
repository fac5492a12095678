"""Detector regions and the fitted iris ellipse."""

from __future__ import annotations

from typing import Literal

import msgspec

from schemas.base import Message, check_finite, check_name, register
from schemas.image import CHANNELS, PixelEncoding, check_size

#: the most boxes one Regions message may carry (the detector keeps at most max_detections, default 100)
MAX_BOXES = 300


class Box(msgspec.Struct, frozen=True):
    """An axis-aligned detection in full-frame pixels (x0, y0 top-left; x1, y1 bottom-right)."""

    label: str
    class_id: int
    score: float
    x0: float
    y0: float
    x1: float
    y1: float

    def validate(self) -> None:
        check_name("box label", self.label)
        check_finite(f"box {self.label}", self.score, self.x0, self.y0, self.x1, self.y1)
        if not (self.x1 > self.x0 and self.y1 > self.y0):
            raise ValueError(f"box {self.label} is empty: ({self.x0}, {self.y0})-({self.x1}, {self.y1})")
        if not 0.0 <= self.score <= 1.0:
            raise ValueError(f"box {self.label} score {self.score} is outside [0, 1]")


class Crop(msgspec.Struct, frozen=True):
    """Raw pixels of a rectangle of the frame whose top-left is (x0, y0) in full-frame pixels."""

    x0: int
    y0: int
    width: int
    height: int
    encoding: PixelEncoding
    data: bytes

    def validate(self) -> None:
        check_size("crop", self.width, self.height)
        expected = self.width * self.height * CHANNELS[self.encoding]
        if len(self.data) != expected:
            raise ValueError(f"crop has {len(self.data)} bytes, expected {expected}")


@register
class Regions(Message, frozen=True, kw_only=True):
    """What detect found in one frame: boxes (best first per class) and the eye-region crop."""

    SCHEMA = "Regions"
    image_width: int
    image_height: int
    boxes: tuple[Box, ...] = ()
    crop: Crop | None = None
    skipped: int = 0

    def validate(self) -> None:
        check_size("regions image", self.image_width, self.image_height)
        if len(self.boxes) > MAX_BOXES:
            raise ValueError(f"regions has {len(self.boxes)} boxes (at most {MAX_BOXES})")
        for b in self.boxes:
            b.validate()
        if self.crop is not None:
            self.crop.validate()
            c = self.crop
            if c.x0 < 0 or c.y0 < 0 or c.x0 + c.width > self.image_width or c.y0 + c.height > self.image_height:
                raise ValueError("crop lies outside the image")


class EllipseMsg(msgspec.Struct, frozen=True):
    """Ellipse in full-frame pixels: semi-axes a >= b > 0, major axis angle in [0, 180) deg."""

    cx: float
    cy: float
    a: float
    b: float
    angle_deg: float

    def validate(self) -> None:
        check_finite("ellipse", self.cx, self.cy, self.a, self.b, self.angle_deg)
        if not (self.a >= self.b > 0):
            raise ValueError(f"ellipse semi-axes a={self.a}, b={self.b} must satisfy a >= b > 0")
        if not 0.0 <= self.angle_deg < 180.0:
            raise ValueError(f"ellipse angle {self.angle_deg} is outside [0, 180)")


@register
class IrisFit(Message, frozen=True, kw_only=True):
    """The fit stage's result: the iris ellipse (or why none), quality, and the sclera centre."""

    SCHEMA = "IrisFit"
    found: bool
    iris: EllipseMsg | None = None
    sclera_center_px: tuple[float, float] | None = None
    inliers: int = 0
    residual_px: float = 0.0
    confidence: float = 0.0
    reason: str = ""
    skipped: int = 0
    support: float = 0.0
    """the share of the fit's edge rays around the ellipse that found an inlier edge (0..1): how much of the
    limbus it saw (lids, a blink, instruments hide the rest, whose shape is then extrapolated); 0: not reported"""

    def validate(self) -> None:
        if self.found and self.iris is None:
            raise ValueError("found fit has no iris ellipse")
        if self.iris is not None:
            self.iris.validate()
        if self.sclera_center_px is not None:
            check_finite("sclera_center_px", *self.sclera_center_px)
        check_finite("fit quality", self.residual_px, self.confidence, self.support)
        if not 0.0 <= self.support <= 1.0:
            raise ValueError(f"support {self.support} is outside [0, 1]")
        check_name("fit reason", self.reason, allow_empty=True)
        if not 0.0 <= self.confidence <= 1.0:
            raise ValueError(f"confidence {self.confidence} is outside [0, 1]")


FitMethod = Literal["exact", "paper"]

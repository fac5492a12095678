"""The eye pose: 3D iris centre and gaze normal in the camera frame (OpenCV axes, mm)."""

from __future__ import annotations

import math
from typing import Literal

from schemas.base import Message, check_finite, check_unit, register
from schemas.vision import EllipseMsg

Vec3 = tuple[float, float, float]


@register
class EyePose(Message, frozen=True, kw_only=True):
    """``normal`` points out of the eye through the pupil: facing the camera is ~(0, 0, -1)."""

    SCHEMA = "EyePose"
    tracked: bool
    center_mm: Vec3 | None = None
    normal: Vec3 | None = None
    eyeball_center_mm: Vec3 | None = None
    confidence: float = 0.0
    iris: EllipseMsg | None = None
    sclera_center_px: tuple[float, float] | None = None
    method: Literal["exact", "paper"] = "exact"
    ambiguity: Literal["sclera", "continuity", "none"] = "none"
    skipped: int = 0
    #: the normal's expected error (deg, one sigma): large head-on from the ellipse alone, small once the tracked
    #: eyeball centre takes part (``confidence`` is how likely the pose is right, this how precise it is)
    gaze_sigma_deg: float | None = None
    #: why the pose is not tracked (the pose stage's ``untracked.<reason>``: ``not_found``, ``low_confidence``,
    #: ``ambiguous`` -- the iris is found but nothing tells its two gazes apart -- ...); empty when tracked or not said
    untracked_reason: str = ""

    def validate(self) -> None:
        if self.tracked and self.untracked_reason:
            raise ValueError(f"a tracked eye pose has an untracked_reason ({self.untracked_reason!r})")
        if self.gaze_sigma_deg is not None and not (math.isfinite(self.gaze_sigma_deg) and self.gaze_sigma_deg >= 0):
            raise ValueError(f"gaze_sigma_deg {self.gaze_sigma_deg} is not a finite non-negative angle")
        if self.tracked and (self.center_mm is None or self.normal is None):
            raise ValueError("tracked eye pose needs center_mm and normal")
        if self.center_mm is not None:
            check_finite("center_mm", *self.center_mm)
            if self.center_mm[2] <= 0:
                raise ValueError(f"center_mm z={self.center_mm[2]} is not in front of the camera")
        if self.normal is not None:
            check_unit("normal", self.normal)
        if self.eyeball_center_mm is not None:
            check_finite("eyeball_center_mm", *self.eyeball_center_mm)
        if self.sclera_center_px is not None:
            check_finite("sclera_center_px", *self.sclera_center_px)
        if self.iris is not None:
            self.iris.validate()
        if not (math.isfinite(self.confidence) and 0.0 <= self.confidence <= 1.0):
            raise ValueError(f"confidence {self.confidence} is outside [0, 1]")


@register
class EyeTruth(Message, frozen=True, kw_only=True):
    """Ground truth of a synthetic frame (published by capture's synthetic source only), in the same
    frame and conventions as EyePose; ``iris`` is the exact limbus ellipse."""

    SCHEMA = "EyeTruth"
    iris: EllipseMsg
    iris_center_px: tuple[float, float]
    center_mm: Vec3
    normal: Vec3
    eyeball_center_mm: Vec3
    iris_radius_mm: float

    def validate(self) -> None:
        self.iris.validate()
        check_unit("normal", self.normal)
        check_finite("truth", *self.iris_center_px, *self.center_mm, *self.eyeball_center_mm)
        if not (math.isfinite(self.iris_radius_mm) and self.iris_radius_mm > 0):
            raise ValueError(f"iris_radius_mm {self.iris_radius_mm} must be positive")

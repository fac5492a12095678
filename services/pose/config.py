"""Settings of the pose stage (defaults work for the paper's setup)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal

import msgspec

from services.pose.core import AmbiguityParams, FilterParams


class PoseConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Pose stage settings.

    - ``method``: "exact" perspective circle pose, or the paper's weak-perspective "paper" formulas.
    - ``iris_radius_mm`` / ``eyeball_radius_mm``: eye model; the eyeball centre lies
      ``sqrt(R^2 - r^2)`` behind the iris centre.
    - ``frontal_deg`` / ``min_separation_px``: below these (angle between the two candidate normals,
      pixel distance between their projected eyeball centres) the sclera cannot tell the candidates
      apart and the solution tracks' history and the tracked eyeball centre decide.
    - ``continuity_timeout_s``: the solution tracks and the filter are forgotten after this long without a pose.
    - ``sclera_sigma_frac`` / ``ambiguity_evidence_clip`` / ``ambiguity_memory``: the sequential test between
      the two solution tracks (see ``core.track_ambiguity``): the sclera centre's uncertainty as a fraction of
      the ellipse's semi-major axis, the most log-odds one frame's sclera can add, and the log-odds kept per
      frame with new evidence.
    - ``filter_*``: One-Euro smoothing of centre and normal (see ``core.FilterParams``); lag is at
      most ``1 / (2 pi filter_min_cutoff_hz)`` s (31.8 ms for 5 Hz: under one frame at 30 Hz).
    - ``consistency_mm`` / ``consistency_deg``: the frame-to-frame change (raw measurement against the
      previous estimate) that lowers the temporal part of the confidence to ``exp(-1/2)``.
    - ``undistort``: map the ellipse and sclera centre through the calibration's distortion first
      (turn off if the fit stage already publishes undistorted pixels).
    - ``min_minor_px`` / ``max_tilt_deg`` / ``max_outside_px``: input sanity limits: smallest usable
      minor semi-axis, most oblique view (``arccos(b / a)``), and how far beyond the image border the
      ellipse may lie (the ellipse's centre may be at most ``a + max_outside_px`` outside).
    """

    method: Literal["exact", "paper"] = "exact"
    iris_radius_mm: float = 5.9
    eyeball_radius_mm: float = 12.0
    frontal_deg: float = 5.0
    min_separation_px: float = 4.0
    continuity_timeout_s: float = 0.5
    sclera_sigma_frac: float = 0.25
    ambiguity_evidence_clip: float = 2.0
    ambiguity_memory: float = 0.9
    filter_enabled: bool = True
    filter_min_cutoff_hz: float = 5.0
    filter_beta_center: float = 0.05
    filter_beta_normal: float = 1.0
    filter_d_cutoff_hz: float = 1.0
    filter_reset_gap_s: float = 0.1
    filter_reset_jump_mm: float = 5.0
    filter_reset_jump_deg: float = 20.0
    consistency_mm: float = 2.0
    consistency_deg: float = 5.0
    undistort: bool = True
    min_minor_px: float = 2.0
    max_tilt_deg: float = 80.0
    max_outside_px: float = 0.0

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        if self.method not in ("exact", "paper"):
            raise ValueError(f"method: {self.method!r} is not 'exact' or 'paper'")
        positive = (
            "iris_radius_mm", "frontal_deg", "continuity_timeout_s", "filter_min_cutoff_hz",
            "filter_d_cutoff_hz", "filter_reset_gap_s", "filter_reset_jump_mm", "filter_reset_jump_deg",
            "consistency_mm", "consistency_deg", "min_minor_px",
        )
        for name in positive:
            _check(name, getattr(self, name), lambda v: v > 0, "must be positive")
        for name in ("min_separation_px", "filter_beta_center", "filter_beta_normal", "max_outside_px"):
            _check(name, getattr(self, name), lambda v: v >= 0, "must be >= 0")
        _check("eyeball_radius_mm", self.eyeball_radius_mm, lambda v: v > self.iris_radius_mm,
               f"must exceed iris_radius_mm={self.iris_radius_mm}")
        _check("max_tilt_deg", self.max_tilt_deg, lambda v: 0 < v < 90, "must be in (0, 90)")
        _check("sclera_sigma_frac", self.sclera_sigma_frac, lambda v: v > 0, "must be positive")
        _check("ambiguity_evidence_clip", self.ambiguity_evidence_clip, lambda v: v > 0, "must be positive")
        _check("ambiguity_memory", self.ambiguity_memory, lambda v: 0 < v <= 1, "must be in (0, 1]")

    def ambiguity_params(self) -> AmbiguityParams:
        return AmbiguityParams(
            eyeball_radius_mm=self.eyeball_radius_mm, iris_radius_mm=self.iris_radius_mm,
            frontal_deg=self.frontal_deg, min_separation_px=self.min_separation_px,
            sclera_sigma_frac=self.sclera_sigma_frac, evidence_clip=self.ambiguity_evidence_clip,
            memory=self.ambiguity_memory, timeout_s=self.continuity_timeout_s,
        )

    def filter_params(self) -> FilterParams:
        return FilterParams(
            min_cutoff_hz=self.filter_min_cutoff_hz,
            beta_center=self.filter_beta_center,
            beta_normal=self.filter_beta_normal,
            d_cutoff_hz=self.filter_d_cutoff_hz,
            reset_gap_s=self.filter_reset_gap_s,
            reset_jump_mm=self.filter_reset_jump_mm,
            reset_jump_deg=self.filter_reset_jump_deg,
        )


def _check(name: str, value: float, ok: Callable[[float], bool], what: str) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and ok(value)):
        raise ValueError(f"{name}: {value!r} {what}")

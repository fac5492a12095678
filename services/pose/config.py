"""Settings of the pose stage (defaults work for the paper's setup)."""

from __future__ import annotations

from typing import Literal

import msgspec

from services.common.anatomy import EYEBALL_RADIUS_MM, IRIS_RADIUS_MM
from services.common.settings import check_number, check_numbers
from services.pose.core import AmbiguityParams, EyeballParams, FilterParams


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
    - ``sclera_bias_frac``: how far a sclera box's centre may be off for as long as the view holds (a fraction
      of the semi-major axis; lids, a drape, the detector's own bias): it bounds how sure the box alone makes the
      pick (see ``core.AmbiguityParams``), never how the pick is made.
    - ``filter_*``: One-Euro smoothing of centre and normal (see ``core.FilterParams``); lag is at
      most ``1 / (2 pi filter_min_cutoff_hz)`` s (31.8 ms for 5 Hz: under one frame at 30 Hz).
    - ``consistency_mm`` / ``consistency_deg``: the frame-to-frame change (raw measurement against the
      previous estimate) that lowers the temporal part of the confidence to ``exp(-1/2)``.
    - ``camera_pose_max_gap_ms``: the camera's pose in the robot base at a frame's time comes from ``arm/state``
      (interpolated between reports at most this far apart, or the nearest this near); the eyeball centre is
      tracked in the base frame, where it stays put while the arm moves the camera (in the camera's own frame
      when no arm reports: a fixed camera). A change between the two frames restarts the history.
    - ``eyeball_update_apart_mm`` / ``eyeball_update_step_mm`` / ``eyeball_process_mm2_s``: the tracked eyeball
      centre learns from sure choices in oblique views (the two candidates' centres at least
      ``eyeball_update_apart_mm`` apart; not frontal ones, where it decides the pick itself) whose chosen centre
      stayed within ``eyeball_update_step_mm`` (or two of its sigmas) of where its track predicted it (not from a
      lid closing or opening over the limbus), from a fit that saw at least ``eyeball_update_min_support`` of the
      limbus the recent fits saw (``support_memory_s``; a fit that does not report it counts as seeing all: one
      frame of a lid reopening, its normal 5 deg off and its edges well fitted, moved the centre 0.17 mm in a
      closed-loop run and held the gaze 1 deg off for the 28 s of fixation after it), and not within
      ``eyeball_update_settle_s`` of such a fit or of one that missed the limbus (the lid biases the fits for a
      frame or two beyond those it visibly cuts: one that saw 98 % of the limbus, its minor axis 0.5 px short,
      moved the centre 0.27 mm; ``core.limbus_settled``); its variance grows by
      ``eyeball_process_mm2_s`` per second unobserved (0.001: 0.25 mm in a minute, a head on a rest; 0.005 let
      the centre's direction loosen to the frontal normal's error in the closed loop's 50 s fixations, and the
      fusion then followed a lid's mis-fit 5-7 deg; a head that does move is caught by ``disagree_forget_s``).
    - ``gaze_fusion`` / ``ellipse_axis_sigma_px`` / ``iris_center_sigma_mm`` / ``gaze_gate_sigmas`` /
      ``gaze_gate_floor_deg``: the reported normal fuses the ellipse's normal (its expected error follows from how
      well the fit knows the ellipse's axes: from its residual and inlier count, at least
      ``ellipse_axis_floor_px``, or ``ellipse_axis_sigma_px`` when it does not say; largest head-on, see
      ``core.normal_sigma``; divided by the share of the limbus the fit saw, against the most the recent fits
      saw (their reference decays towards each new fit's over ``support_memory_s``), to the power
      ``ellipse_support_power``: a blink's lid half over the limbus leaves its shape extrapolated, and one such
      frame taught the tracked centre enough to hold the closed loop's gaze 3 deg off for 15 s; a limbus always
      seen in part, lids over a still eye, is biased alike in every frame and keeps its weight) with the
      direction from the tracked eyeball centre to the iris centre (error from the centre's variance and
      ``iris_center_sigma_mm``), when they agree within ``gaze_gate_sigmas`` combined sigmas plus
      ``gaze_gate_floor_deg`` (see ``core.fuse_gaze``); the pose reports the result's expected error as
      ``gaze_sigma_deg``; a disagreement halves the confidence.
    - ``untrack_unresolved``: where the two disagree and the ellipse's normal is the less sure of them (near
      frontal views: the first frame a lid touches the limbus squashes the ellipse by under a pixel and tilts its
      normal by 5-10 deg), the pose is published untracked (``untracked.gaze_disagree``) rather than the normal
      alone: nothing says which of the two is wrong. So too where the normal is the surer but also jumped from the
      recent poses (their temporal consistency, see ``consistency_mm``, under ``disagree_jump_consistency``): a
      lid reopening over the limbus cuts the fit to a 25-45 deg tilt for a frame, well seen and wrong. A lid's or
      an instrument's mis-fits disagree for a frame or two; when they keep disagreeing for ``disagree_forget_s``
      (a moved head, at a frontal view, where the centre cannot learn anew) the tracked centre is the stale one:
      it is forgotten (``gaze.centre_forgotten``) and the normal alone is reported until a new centre is learnt.
      From oblique views the centre starts anew sooner, from the views that agree with each other (a quarter of a
      second after a 12 mm jump).
    - ``centre_bias_memory_s`` / ``centre_bias_sigmas``: each frame within the fusion's gate agrees with the
      centre, but near frontal views that gate is wide (a frontal normal is known to 3-7 deg): a centre that is off
      (learnt from a wrong pick) would pull every fused gaze towards it for good. So the normals' differences from
      the centre's direction over the fused frames are averaged (inverse-variance, fading over
      ``centre_bias_memory_s``); where their mean exceeds ``centre_bias_sigmas`` times what the averaged noise, the
      centre's own error and ``gaze_gate_floor_deg`` explain, the centre is forgotten (``gaze.centre_biased``,
      ``gaze.centre_forgotten``). A right centre's differences average out. The oblique views that taught the centre
      weigh most, so a centre 1.5 mm off is found out once they have faded, about 3 s into frontal views.
    - ``min_confidence``: a pose less sure than this (fit x ambiguity x consistency x gaze agreement) is published
      untracked (``untracked.low_confidence``). 0.01 by default: a pose next to no surer than a guess is not
      reported as tracked (a photo's pupil whose fit changed between two of its frames, at 3e-46; a blink's
      half-closed lid picking the mirror gaze at 0.002; over the real images in every view, both splits, 7
      wrong poses of 43 lost against 5 right ones of 524). Higher is not the place: the fit's own gate is
      calibrated on real images, and the product's other factors fall on real fits that are right (0.05 lost
      15 right ones, 0.1 lost 22 of 25 right surgery frames); the arm applies its own ``min_confidence``.
    - ``min_ambiguity_margin``: a pick of the two candidates less sure than this (``Choice.margin``, 0 = a coin
      flip, 0.5 = 3 to 1) is published untracked (``untracked.ambiguous``) where the other pick would move the
      reported gaze by ``max(frontal_deg, 3 gaze_sigma_deg)`` or more (``core.other_pick_deg``): with a static eye
      and camera nothing but the sclera box tells the two gazes apart, and lids or the eye opening's aperture can
      put its centre between the two candidates' (lost rather than a coin flip the arm would follow).
    - ``undistort``: map the ellipse and sclera centre through the calibration's distortion first
      (turn off if the fit stage already publishes undistorted pixels).
    - ``min_minor_px`` / ``max_tilt_deg`` / ``max_outside_px``: input sanity limits: smallest usable
      minor semi-axis, most oblique view (``arccos(b / a)``), and how far beyond the image border the
      ellipse may lie (the ellipse's centre may be at most ``a + max_outside_px`` outside).
    """

    method: Literal["exact", "paper"] = "exact"
    iris_radius_mm: float = IRIS_RADIUS_MM
    eyeball_radius_mm: float = EYEBALL_RADIUS_MM
    frontal_deg: float = 5.0
    min_separation_px: float = 4.0
    continuity_timeout_s: float = 0.5
    sclera_sigma_frac: float = 0.25
    sclera_bias_frac: float = 0.5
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
    min_confidence: float = 0.01
    untrack_unresolved: bool = True
    disagree_forget_s: float = 1.0
    disagree_jump_consistency: float = 0.5
    centre_bias_memory_s: float = 2.0
    centre_bias_sigmas: float = 4.0
    min_ambiguity_margin: float = 0.5
    camera_pose_max_gap_ms: float = 100.0
    eyeball_update_apart_mm: float = 2.0
    eyeball_update_step_mm: float = 1.0
    eyeball_update_min_support: float = 0.9
    eyeball_update_settle_s: float = 0.25
    eyeball_process_mm2_s: float = 0.001
    gaze_fusion: bool = True
    ellipse_axis_sigma_px: float = 0.2
    ellipse_axis_floor_px: float = 0.2
    ellipse_support_power: float = 2.0
    support_memory_s: float = 1.0
    iris_center_sigma_mm: float = 0.05
    gaze_gate_sigmas: float = 4.0
    gaze_gate_floor_deg: float = 1.0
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
            "consistency_mm", "consistency_deg", "min_minor_px", "camera_pose_max_gap_ms", "ellipse_axis_sigma_px",
            "ellipse_axis_floor_px",
            "iris_center_sigma_mm", "gaze_gate_sigmas", "disagree_forget_s", "centre_bias_memory_s",
            "centre_bias_sigmas",
        )
        check_numbers(self, positive, lambda v: v > 0, "{name}: {value!r} must be positive")
        check_numbers(self, ("min_separation_px", "filter_beta_center", "filter_beta_normal", "max_outside_px",
                             "eyeball_update_apart_mm", "eyeball_update_step_mm", "eyeball_process_mm2_s",
                             "gaze_gate_floor_deg", "ellipse_support_power", "support_memory_s",
                             "eyeball_update_settle_s", "sclera_bias_frac"),
                      lambda v: v >= 0, "{name}: {value!r} must be >= 0")
        check_number("eyeball_radius_mm", self.eyeball_radius_mm, lambda v: v > self.iris_radius_mm,
                     f"{{name}}: {{value!r}} must exceed iris_radius_mm={self.iris_radius_mm}")
        check_number("max_tilt_deg", self.max_tilt_deg, lambda v: 0 < v < 90, "{name}: {value!r} must be in (0, 90)")
        check_numbers(self, ("sclera_sigma_frac", "ambiguity_evidence_clip"), lambda v: v > 0,
                      "{name}: {value!r} must be positive")
        check_number("disagree_jump_consistency", self.disagree_jump_consistency, lambda v: 0 <= v <= 1,
                     "{name}: {value!r} must be in [0, 1] (0: only the sigmas decide)")
        check_number("eyeball_update_min_support", self.eyeball_update_min_support, lambda v: 0 <= v <= 1,
                     "{name}: {value!r} must be in [0, 1] (0: every share of the limbus teaches the centre)")
        check_number("ambiguity_memory", self.ambiguity_memory, lambda v: 0 < v <= 1,
                     "{name}: {value!r} must be in (0, 1]")
        check_number("min_ambiguity_margin", self.min_ambiguity_margin, lambda v: 0 <= v <= 1,
                     "{name}: {value!r} must be in [0, 1]")

    def ambiguity_params(self) -> AmbiguityParams:
        return AmbiguityParams(
            eyeball_radius_mm=self.eyeball_radius_mm, iris_radius_mm=self.iris_radius_mm,
            frontal_deg=self.frontal_deg, min_separation_px=self.min_separation_px,
            sclera_sigma_frac=self.sclera_sigma_frac, sclera_bias_frac=self.sclera_bias_frac,
            evidence_clip=self.ambiguity_evidence_clip,
            memory=self.ambiguity_memory, timeout_s=self.continuity_timeout_s,
            eyeball_update_apart_mm=self.eyeball_update_apart_mm,
            eyeball_update_step_mm=self.eyeball_update_step_mm, ball=self.eyeball_params(),
        )

    def eyeball_params(self) -> EyeballParams:
        return EyeballParams(
            process_mm2_s=self.eyeball_process_mm2_s, axis_sigma_px=self.ellipse_axis_sigma_px,
            axis_floor_px=self.ellipse_axis_floor_px, support_power=self.ellipse_support_power,
            center_sigma_mm=self.iris_center_sigma_mm, gate_sigmas=self.gaze_gate_sigmas,
            gate_floor_deg=self.gaze_gate_floor_deg,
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

"""Settings of the fit stage; the defaults work on the project's renders and the paper's protocols."""

from __future__ import annotations

import math

import msgspec

from services.common.anatomy import EYE_OPENING_MAX_IRIS_RATIO


class FitConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """The paper's coarse step, the sub-pixel limbus refinement, the eye prior, acceptance.

    ``*_frac`` lengths are fractions of the expected iris radius, half the iris box's longer
    side, so the same settings serve 640x360 and 1920x1080.
    """

    # coarse step (the paper): thd = mean(region) * k in the iris box grown by box_margin
    k: float = 0.95
    box_margin: float = 0.25
    """fraction of the box size added on every side of the iris box (threshold region, and how
    far outside the box the iris centre may be)"""
    coarse_ransac_iterations: int = 24
    coarse_ransac_threshold_frac: float = 0.04

    adaptive_channel: bool = True
    """colour crops: fit in the channel where the sclera beside the iris is brightest against it (else the
    darkest channel)"""
    max_working_radius_px: float = 100.0
    """an iris box larger than this (half its longer side) is fitted on the crop scaled down to it (0 = never)"""

    # limbus search (an extra start for the refinement): the circle with the largest mean radial rise
    limbus_search: bool = True
    search_centres: int = 9
    """centres tried per axis (a square grid)"""
    search_centre_frac: float = 0.3
    """how far from the box centre the centres reach, as a fraction of the expected radius"""

    # refinement: edges along normals of the current ellipse
    rays: int = 96
    refine_iterations: int = 2
    search_frac: float = 0.35
    """half-width of the first search window along each normal"""
    search_shrink: float = 0.25
    """each further search window is this fraction of the one before"""
    search_min_px: float = 3.0
    """narrowest search half-width"""
    sample_step_px: float = 0.5
    blur_sigma_px: float = 1.0
    min_contrast: float = 0.06
    """least dark->bright rise across an edge, relative to its bright side (shadow-invariant)"""
    contrast_span_px: float = 2.0
    """the rise is taken between the points this far inside and outside the edge"""
    whiteness_weight: bool = False
    """weight the edges of colour crops by how white their outer side is (sclera, not skin). Off by default:
    on the real training photos and surgery frames it removed more limbus edges (shadowed, warm-lit or
    reddish scleras) than lid edges, which the lid band and the box agreement now keep out"""
    whiteness_floor: float = 0.0
    """the least weight of an edge however coloured its outer side: real scleras in shadow, under a warm or a
    microscope's light are seldom white, so colour only prefers edges, it does not remove them"""
    whiteness_range: tuple[float, float] = (0.7, 0.9)
    """whiteness (min/max colour channel, balanced on the sclera) mapped to weights 0..1"""
    straight_ratio: float = 0.15
    """edges on a straight run (an instrument's or a drape's edge, a glasses' rim) are left out: a run of rays
    spanning straight_span_frac of the radius whose edges lie closer than this fraction of the ellipse's own sagitta
    to a line (0 = off; see ``core.straight_edges``). A knife's edge with 0.3 px of noise: about 0.1. 0.3 also took
    curved lid margins out, and with them the only edges that held the fit on the renderer's NIR eye corner (23 more
    gaze flips of 300 on nir384); on the real surgery training frames 0.15 and 0.3 took the knife's edge out alike"""
    straight_span_frac: float = 0.9
    straight_min_px: float = 1.5
    """... the ellipse's own RMS sagitta over such a run must be at least this (px), or noise could pass for
    straightness"""
    ransac_iterations: int = 256
    """hypotheses of the first search's RANSAC (64 left one real fit in ten to the luck of the draw: on the real
    training split over 8 seeds 256 gave 827 right / 57 wrong fits against 801 / 68, and no slower)"""
    inlier_threshold_px: float = 1.0
    inlier_threshold_frac: float = 0.012
    """inlier distance: max(inlier_threshold_px, inlier_threshold_frac * radius)"""
    lm_iterations: int = 12
    """most geometric (Levenberg-Marquardt) steps on the last search; it stops once the centre
    and axes move less than 0.001 px"""
    edge_noise_floor_px: float = 0.1
    """least edge noise assumed when weighing the edges against the eye prior"""
    seed: int = 0
    """RANSAC's random seed: the same frame always gives the same fit"""

    # eye prior: the iris centre lies eye_depth_ratio * a * sin(tilt) from the eyeball centre
    # (the sclera box's centre) along the ellipse's minor axis, with cos(tilt) = b / a
    eye_prior: bool = True
    eye_depth_ratio: float = 1.75
    """limbus-plane depth over iris radius (about 10.4 mm / 5.9 mm)"""
    eye_sigma_frac: float = 0.15
    """uncertainty of that centre as a fraction of a (sclera box error, anatomy, perspective)"""
    eye_gate: float = 3.0
    """fits more than eye_gate sigmas from the prior are rejected (RANSAC hypotheses: twice that)"""
    lid_margin_frac: float = 0.08
    """edges within this fraction of the expected radius of the eye opening's top or bottom (the sclera box) are
    lid margins, lashes or drape edges, not the limbus: left out (0 = off)"""
    eye_gate_support: float = 0.6
    """the gate applies only to fits whose support is below this fraction of the rays"""

    # video: a track of the iris over the frames of a stream
    track_max_age_s: float = 0.25
    """the track lives this long without a fit (its prediction starts the next frame's search); after that the
    next fit starts a new track"""
    track_search_frac: float = 0.2
    """the track's prediction is refined (geometric fit, no RANSAC, no eye prior: the track took it in) on edges
    within this fraction of the expected radius of it; if that fit stays within the gate below and its confidence
    is at least track_keep x the track's reference (see track_keep_memory_s), it is taken without trying the other
    starts (other edges would only make the fit jump between them)"""
    track_shift_majority: float = 0.6
    """the prediction is first moved onto its edges (``core.shifted_start``) when they lie beyond the geometric
    fit's reach of it (its weights vanish two inlier thresholds off), the move brings in half as many again and
    the moved start meets at least this share of them (0 = off): a saccade's first frames, 4-10 px from a still
    eye's track, were fitted 2-3 px short (a closed-loop run: 9 frames, gaze errors up to 3.4 deg); a real surgical
    view's instruments and swabs would pull a start onto 0.4-0.55 of them (it then followed a swab's edge)"""
    track_keep: float = 0.85
    """... otherwise it competes with the other starts, which must beat it by 1 / track_keep"""
    track_keep_memory_s: float = 0.5
    """the confidence the track is held to (track_keep x it) is the best of its recent fits', fading to half over
    this time, not the last fit's alone: a lid's or a saccade's squashed fit that a frame took at a lower confidence
    would otherwise lower the bar for the next, and a closed-loop run kept such a fit (support 0.74, b 5 px short,
    a 17 deg gaze error) for five frames of a still eye while the other starts held the limbus at 0.96. 0: the
    last fit's"""
    track_gate_frac: float = 0.15
    """a fit is the tracked iris when its centre is within this fraction of the track's major semi-axis of the
    track's prediction (a partly hidden real limbus scatters by up to 0.1 from frame to frame; a 20 deg turn of
    the eye moves it by about 0.7)"""
    track_gate_sigmas: float = 4.0
    """... or within this many times the track's expected scatter of a fit's centre, if that is more (the
    scattered fits of a partly hidden limbus)"""
    track_size_gate: float = 0.15
    """... and its mean semi-axis within this fraction of the track's"""
    track_jump_confidence: float = 0.5
    """a fit that jumps from a recent track (an eye's jump, or an instrument's edge) is reported at once if its
    confidence is at least this (a clear view: renders 0.8-1, real photos 0.4-0.8); otherwise it is not found
    until track_confirm_frames consecutive fits agree with it (lost rather than wrong)"""
    track_confirm_frames: int = 2
    track_size_jump: float = 0.15
    """... and a jump whose major semi-axis differs from the track's by more than this fraction needs that
    confirmation however confident it is (0: off): the major axis changes only with the eye's distance"""
    track_smoothing: bool = True
    """report the track's filtered ellipse (a Kalman filter whose measurement noise is the fits' own frame-to-frame
    scatter: renders' fits pass through, a partly hidden limbus's is smoothed); False: the fits as they are (the
    gate and the confirmation still apply)"""
    track_accel_frac: float = 0.02
    """the filter's process noise: the eye's acceleration, in mean semi-axes per s^2 (against the fits' scatter:
    how much a steady track trusts a new fit)"""
    track_walk_frac: float = 0.008
    """... and a random walk of each component, in mean semi-axes per sqrt(s) (0.12 px per frame for an 80 px
    iris at 30 Hz): fits that scatter much less than that are reported as they are"""
    track_snap_sigmas: float = 3.0
    """a fit of at least track_jump_confidence further than this many times its expected spread from the track's
    prediction is reported as it is (and the track moves there): a clear view of an eye that sped up is not
    smoothed into a lag"""
    track_clear_support: float = 0.9
    """a fit that saw at least this share of the limbus (its inliers over the rays: a clear view, as renders give;
    the real surgical frames' fits see 0.34-0.76 of it, median 0.53; the real photos' 0.71-0.98, median 0.82, but
    a still photo's track has nothing to smooth) and of at least track_jump_confidence
    has its own centre precision (residual_px x sqrt(2 / inliers)) as its centre's noise, in the filter and in that
    test, where it is less than the recent fits' scatter: that scatter is their third differences, which an eye
    stopping after a saccade fills for track_noise_frames frames, and in a closed-loop run the next saccade's first
    frame, fitted right at 0.96, was smoothed 6 px back (a 4.7 deg gaze error); above 1: the scatter alone"""
    track_rate_decay_s: float = 0.3
    """the filter's rate of the centre decays with this time constant (an eye moves and stops, and a rate read
    from scattered fits must not carry the track away); the shape has no rate"""
    track_noise_frames: int = 9
    """the fits' scatter is the median over this many of their last third differences"""

    # acceptance
    min_confidence: float = 0.05
    """fits below this confidence (edge support x box agreement x the pupil checks below) are not found: lost
    rather than wrong"""
    box_tolerance: float = 0.12
    """box agreement: relative differences of size and centre (in box widths) that cost nothing: the box's own error"""
    box_sigma: float = 0.08
    """box agreement: spread of the differences beyond the tolerance"""
    interior_contrast: float = 0.06
    """least median (outside - inside) / outside of the image just outside (1.1-1.25) and inside (0.75-0.9 of
    the way from the centre) the inlier edges: the iris is darker than the sclera around it, even over-exposed;
    an eyeball's silhouette is not"""
    eye_width_ratio: float = EYE_OPENING_MAX_IRIS_RATIO
    """pupil check: an eye opening (the sclera box's width) up to this many iris diameters wide costs nothing
    (adult eyes: 2.2-3; the real training split: at most 3.3); wider ones lower the confidence (0 = off)"""
    eye_width_sigma: float = 0.4
    """the Gaussian fall-off beyond eye_width_ratio (a fit 4.6 times narrower than the eye keeps 1 % of its
    confidence: a pupil)"""
    pupil_ring_range: tuple[float, float] = (0.25, 0.45)
    """pupil check: the rise (relative to its bright side, median over the lateral rays) of a concentric
    boundary 1.3-3 times the fit's size that costs nothing / all of the confidence (the limbus around a pupil:
    0.3-0.8 on renders; beyond a limbus, at most 0.2 on the training split and renders, but real eye openings
    brighten beyond a shadowed sclera and glasses' rims ring the eye: a margin above that)"""
    pupil_ring_share: float = 0.6
    """that boundary counts only if its rise is at least this share of the fit's own"""
    box_score_range: tuple[float, float] = (0.15, 0.4)
    """the detector's score of the iris box that costs all of the confidence / nothing (see
    ``core.detection_agreement``; low == high turns it off)"""
    upright_ratio: float = 1.15
    """an eye opening (the sclera box) more than this times taller than wide has its lids left and right (a camera
    that sees the eye on its side: a temporal approach under a microscope mounted for a superior one, an eye camera
    mounted turned, the closed loop's camera, which sees its rendered eye so), and the fit runs on the crop
    transposed, as if the eye were upright (0: never)"""
    turned_eye_prior: bool = False
    """... with the eye prior (``eye_prior``) there too: off, as measured (the real surgery view turned a quarter:
    33 of 34 training frames right against 27 of 28 and a centre error median of 4.5 against 34 px; the closed
    loop's blink script, replayed from a run whose camera saw the eye on its side: gaze error mean 0.26 against
    0.69 deg, a blink's partial fit having pulled the tracked eyeball centre); upright views keep it"""
    box_grow: float = 1.3
    """a still frame's (or a new track's) fit is tried again in the detector's box grown by this about its centre,
    and that fit is taken if it is a wider boundary around the first (``core._larger_limbus``; 1 = off)"""
    box_extend: float = 0.35
    """... and in the detector's box widened by this x its width to the left, then to the right (and grown by
    box_grow up and down): a box beside a highlight or around the darker part of an iris misses one side of it,
    which a box grown about its centre does not reach (0 = only the grown box)"""
    box_extend_side_darkness: float = 0.3
    """... to a side only where just outside the first fit the image is darker than on its other side by this share
    of the step from the iris inside it (``core.dark_sides``: the iris going on beyond a boundary inside it; 0 = to
    both sides always). It halves the cost on a still frame, where each of these fits is another fit"""
    box_grow_keep: float = 0.5
    """... and at least this share of the first fit's confidence: a boundary inside the limbus is often the crisper
    edge (the limbus of a light iris against a bright sclera, softer; a grey view), so the larger fit may be less
    well supported and still be the limbus, which what lies between the two (box_grow_darkness) tells"""
    box_grow_min_ratio: float = 1.1
    """... and its horizontal extent at least this times the first fit's (lids hide the top and bottom, never a side)"""
    box_grow_darkness: float = 0.5
    """... and what lies between the two at least this dark (``core.annulus_darkness``: 1 as dark as the iris inside
    the first, 0 as bright as what is outside the second)"""
    pupil_box_grow: tuple[float, ...] = (2.0, 2.7, 3.4)
    """a box that may hold the pupil rather than the iris (the eye opening, the sclera box, is more than
    ``pupil_box_eye_ratio`` times as wide: a dark-brown iris' pupil is the crisper dark blob, and a detector that has
    not seen such eyes boxes it) is tried again grown by each of these about its centre (a pupil is 0.2-0.7 of the
    iris), and that fit is taken with the checks of ``box_grow`` and those below (empty: never). The real validation
    photos: 3 of a dark-brown-eyed person's 4 found against 1"""
    pupil_box_eye_ratio: float = EYE_OPENING_MAX_IRIS_RATIO
    """... (see services.common.anatomy; detect's crop is wider then: DetectConfig.pupil_crop_margin)"""
    pupil_box_centre_frac: float = 0.25
    """... and a fit whose centre is within this share of its mean radius from the first fit's (a pupil lies near the
    iris' centre: 0.1-0.17 of the radius on the real photos, lids shifting the limbus fit)"""
    pupil_box_min_eye_ratio: float = 1.5
    """... and a fit at least this many times narrower than the eye opening (the sclera box; the real photos'
    annotated irises: 2.1-3.3): a larger boundary found around a limbus is the eye opening itself"""
    pupil_box_darkness: float = 0.25
    """... with this least darkness of what lies between (``box_grow_darkness``'s measure, against the dark inside
    of a pupil: a dark-brown iris between pupil and limbus measures 0.4, sclera beyond a limbus below 0)"""
    min_inliers: int = 16
    min_inlier_fraction: float = 0.2
    """least (whiteness-weighted) inlier support as a fraction of the rays"""
    min_size_ratio: float = 0.7
    max_size_ratio: float = 1.5
    """the major semi-axis must lie in [min_size_ratio, max_size_ratio] x the expected radius
    (more than 1 when lids hide part of the iris from the box; under 1 when the detector's box is loose, as
    under a strong shadow: 0.7 keeps those and turns down the smaller contours that lid margins make)"""
    min_axis_ratio: float = 0.4
    """least minor/major semi-axis ratio (0.4: a 66 deg gaze)"""

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        positive = {
            "k": self.k, "coarse_ransac_threshold_frac": self.coarse_ransac_threshold_frac,
            "search_frac": self.search_frac, "search_min_px": self.search_min_px,
            "sample_step_px": self.sample_step_px, "contrast_span_px": self.contrast_span_px,
            "inlier_threshold_px": self.inlier_threshold_px, "edge_noise_floor_px": self.edge_noise_floor_px,
            "eye_depth_ratio": self.eye_depth_ratio, "eye_sigma_frac": self.eye_sigma_frac,
            "eye_gate": self.eye_gate, "min_size_ratio": self.min_size_ratio, "min_axis_ratio": self.min_axis_ratio,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value}")
        non_negative = {"box_margin": self.box_margin,
                        "straight_ratio": self.straight_ratio, "straight_min_px": self.straight_min_px,
                        "blur_sigma_px": self.blur_sigma_px,
                        "min_contrast": self.min_contrast, "inlier_threshold_frac": self.inlier_threshold_frac,
                        "track_shift_majority": self.track_shift_majority}
        for name, value in non_negative.items():
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        counts = {"coarse_ransac_iterations": (self.coarse_ransac_iterations, 1), "rays": (self.rays, 12),
                  "refine_iterations": (self.refine_iterations, 1), "ransac_iterations": (self.ransac_iterations, 1),
                  "lm_iterations": (self.lm_iterations, 1), "min_inliers": (self.min_inliers, 5)}
        for name, (count, low) in counts.items():
            if count < low:
                raise ValueError(f"{name} must be >= {low}, got {count}")
        checks = [
            ("k", self.k <= 2.0, "must be <= 2 (a threshold above twice the mean keeps everything)"),
            ("search_frac", self.search_frac < 1.0, "must be < 1"),
            ("search_shrink", 0.0 < self.search_shrink <= 1.0, "must be in (0, 1]"),
            ("whiteness_range", 0.0 <= self.whiteness_range[0] < self.whiteness_range[1] <= 1.0,
             "must be (low, high) with 0 <= low < high <= 1"),
            ("straight_span_frac", math.isfinite(self.straight_span_frac) and 0.0 < self.straight_span_frac <= 2.0,
             "must be in (0, 2] (a chord of the ellipse, in mean semi-axes)"),
            ("min_inliers", self.min_inliers <= self.rays, f"must be <= rays ({self.rays})"),
            ("min_inlier_fraction", 0.0 <= self.min_inlier_fraction <= 1.0, "must be in [0, 1]"),
            ("eye_gate_support", 0.0 <= self.eye_gate_support <= 1.0, "must be in [0, 1]"),
            ("max_size_ratio", self.max_size_ratio > self.min_size_ratio,
             f"must exceed min_size_ratio ({self.min_size_ratio})"),
            ("min_axis_ratio", self.min_axis_ratio <= 1.0, "must be <= 1"),
            ("track_max_age_s", math.isfinite(self.track_max_age_s) and self.track_max_age_s >= 0.0,
             "must be a finite number of seconds >= 0"),
            ("track_gate_frac", math.isfinite(self.track_gate_frac) and self.track_gate_frac > 0.0,
             "must be a positive finite number"),
            ("track_search_frac", math.isfinite(self.track_search_frac) and 0.0 < self.track_search_frac < 1.0,
             "must be in (0, 1)"),
            ("track_keep", math.isfinite(self.track_keep) and 0.0 < self.track_keep <= 1.0, "must be in (0, 1]"),
            ("track_keep_memory_s", math.isfinite(self.track_keep_memory_s) and self.track_keep_memory_s >= 0.0,
             "must be >= 0 (0: the last fit's confidence)"),
            ("box_grow", math.isfinite(self.box_grow) and 1.0 <= self.box_grow <= 3.0,
             "must be in [1, 3] (1: the fit is not tried in a grown box)"),
            ("box_extend", math.isfinite(self.box_extend) and 0.0 <= self.box_extend <= 1.0,
             "must be in [0, 1] (0: the box is not widened to one side)"),
            ("box_extend_side_darkness", math.isfinite(self.box_extend_side_darkness)
             and 0.0 <= self.box_extend_side_darkness <= 1.0, "must be in [0, 1]"),
            ("box_grow_keep", math.isfinite(self.box_grow_keep) and 0.0 <= self.box_grow_keep <= 2.0,
             "must be in [0, 2]"),
            ("box_grow_min_ratio", math.isfinite(self.box_grow_min_ratio) and self.box_grow_min_ratio >= 1.0,
             "must be a finite number >= 1"),
            ("box_grow_darkness", math.isfinite(self.box_grow_darkness) and self.box_grow_darkness <= 1.0,
             "must be a finite number <= 1"),
            ("pupil_box_grow", all(math.isfinite(g) and 1.0 < g <= 4.0 for g in self.pupil_box_grow),
             "must be factors in (1, 4] (empty: off)"),
            ("pupil_box_eye_ratio", math.isfinite(self.pupil_box_eye_ratio) and self.pupil_box_eye_ratio > 0.0,
             "must be a positive finite number"),
            ("pupil_box_centre_frac", math.isfinite(self.pupil_box_centre_frac) and self.pupil_box_centre_frac > 0.0,
             "must be a positive finite number"),
            ("pupil_box_min_eye_ratio", math.isfinite(self.pupil_box_min_eye_ratio)
             and self.pupil_box_min_eye_ratio >= 0.0, "must be a finite number >= 0 (0: off)"),
            ("pupil_box_darkness", math.isfinite(self.pupil_box_darkness) and self.pupil_box_darkness <= 1.0,
             "must be a finite number <= 1"),
            ("upright_ratio", math.isfinite(self.upright_ratio) and (self.upright_ratio == 0.0
                                                                     or self.upright_ratio >= 1.0),
             "must be 0 (off) or >= 1 (an eye opening that much taller than wide is fitted transposed)"),
            ("track_gate_sigmas", math.isfinite(self.track_gate_sigmas) and self.track_gate_sigmas >= 0.0,
             "must be a finite number >= 0"),
            ("track_size_gate", math.isfinite(self.track_size_gate) and self.track_size_gate > 0.0,
             "must be a positive finite number"),
            ("track_size_jump", math.isfinite(self.track_size_jump) and self.track_size_jump >= 0.0,
             "must be a finite number >= 0 (0: off)"),
            ("track_jump_confidence", math.isfinite(self.track_jump_confidence)
             and 0.0 <= self.track_jump_confidence <= 1.0, "must be in [0, 1] (0: every jump is reported at once)"),
            ("track_confirm_frames", self.track_confirm_frames >= 1, "must be >= 1 (1: no confirmation)"),
            ("track_accel_frac", math.isfinite(self.track_accel_frac) and self.track_accel_frac > 0.0,
             "must be a positive finite number"),
            ("track_walk_frac", math.isfinite(self.track_walk_frac) and self.track_walk_frac >= 0.0,
             "must be a finite number >= 0"),
            ("track_clear_support", math.isfinite(self.track_clear_support) and self.track_clear_support >= 0.0,
             "must be >= 0 (above 1: never)"),
            ("track_snap_sigmas", math.isfinite(self.track_snap_sigmas) and self.track_snap_sigmas > 0.0,
             "must be a positive finite number"),
            ("track_rate_decay_s", math.isfinite(self.track_rate_decay_s) and self.track_rate_decay_s > 0.0,
             "must be a positive finite number of seconds"),
            ("track_noise_frames", self.track_noise_frames >= 3, "must be >= 3"),
            ("eye_width_ratio", math.isfinite(self.eye_width_ratio) and self.eye_width_ratio >= 0.0,
             "must be a finite number >= 0 (0 turns the check off)"),
            ("eye_width_sigma", math.isfinite(self.eye_width_sigma) and self.eye_width_sigma > 0.0,
             "must be a positive finite number"),
            ("pupil_ring_range", all(math.isfinite(v) for v in self.pupil_ring_range)
             and 0.0 <= self.pupil_ring_range[0] <= self.pupil_ring_range[1],
             "must be (low, high) with 0 <= low <= high (low == high turns the check off)"),
            ("box_score_range", all(math.isfinite(v) for v in self.box_score_range)
             and 0.0 <= self.box_score_range[0] <= self.box_score_range[1] <= 1.0,
             "must be (low, high) with 0 <= low <= high <= 1 (low == high turns it off)"),
            ("pupil_ring_share", math.isfinite(self.pupil_ring_share) and self.pupil_ring_share >= 0.0,
             "must be a finite number >= 0"),
            ("interior_contrast", math.isfinite(self.interior_contrast) and -1.0 <= self.interior_contrast < 1.0,
             "must be in [-1, 1) (-1 turns the check off)"),
        ]
        for name, ok, why in checks:
            if not ok:
                raise ValueError(f"{name} {why}, got {getattr(self, name)}")

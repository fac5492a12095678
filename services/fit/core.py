"""Iris (limbus) ellipse fit inside the detector's iris box: pure numpy + OpenCV.

1. The paper's coarse step (Sec. III-A): binarize the region with the adaptive threshold
   ``thd = mean(region) * k``, take the edges (contours) of the dark blobs, their convex hulls,
   the largest hull, and fit an ellipse to its vertices with RANSAC.
2. A sub-pixel refinement of the limbus. Intensity profiles are sampled along normals of the
   current ellipse; on each, the strongest dark->bright (iris->sclera) transition is located to a
   fraction of a pixel (gradient peak of the smoothed image, parabolic interpolation) and kept if
   its rise is large relative to its own bright side -- a per-ray, shadow-invariant contrast
   test. Each edge point is weighted by how white the image is just outside it (the sclera is
   white; lid skin, drapes and iris fibres are coloured), which keeps eyelid margins out. A
   RANSAC over the edge points (hypotheses limited to what the boxes allow) rejects eyelids,
   highlights and shadow edges and a direct fit of its inliers follows; the search is repeated
   in a narrower window and ends with a geometric (Levenberg-Marquardt, Tukey-weighted) fit.
3. An eye prior in that geometric fit: the iris centre lies ``D a sin(tilt)`` from the eyeball
   centre (taken as the sclera box's centre) along the minor axis, ``cos(tilt) = b / a``. With
   the limbus seen all round the edges outweigh it completely; when lids leave one short arc it
   supplies what the arc cannot, and such weakly supported fits must agree with it (a fit
   along lid margins does not). If nothing is found with it, the fit is retried without it at
   half the confidence (the sclera box may be wrong).

The refinement starts from a video's track, the coarse ellipse, the ellipse inscribed in the box and,
when none of those is well supported, an integro-differential limbus search; the better-supported result that
fills the detector's box wins (box agreement also scales the confidence, and a fit under ``min_confidence``
is reported as not found: lost rather than wrong). Search windows are sized from the box, so the pupil edge
(well inside the limbus) is not searched; edges outside the eye opening's band (lid margins, drape edges) are
left out; a large iris is fitted at a working scale. The working image is the darkest colour channel, in which
the sclera stays bright while the iris and the skin darken, unless another channel shows the iris clearly
darker against the sclera beside it (a blue iris on a reddish sclera: red). The whiteness weights of step 2
are a setting, off by default: real scleras in shadow, warm or microscope light are seldom white.

A detector's box around an eye it has not seen is often too small, and the fit in it takes a boundary inside the
limbus: the fit is tried again in the box grown ``box_grow`` times, and widened by ``box_extend`` of its width to the
side where the iris goes on beyond the first fit (:func:`dark_sides`: a box that misses one side of the iris), and
such a fit is taken when it is a wider boundary
around the first, with at least ``box_grow_keep`` of its confidence and iris between the two
(:func:`annulus_darkness`). An eye opening taller than wide (``upright_ratio``: a camera that sees the eye on its
side) is fitted on the crop transposed, as the upright eye, and without the eye prior (``turned_eye_prior``).

A pupil boxed as the iris (a dark iris in a dark photo; a dilated pupil) fits its box and its edge well: the
confidence falls with its size against the eye opening (:func:`eye_size_agreement`) and with the larger
concentric boundary around it (:func:`pupil_likeness`), so it is lost rather than tracked.

A video's fits are tracked by the node with the pure functions at the end (:class:`Track`): a Kalman filter whose
measurement noise is the fits' own scatter (renders pass through, a partly hidden limbus is smoothed), a gate
that tells a jump from scatter, and the track's prediction as the next frame's first start.

Coordinates returned are full-frame pixels, origin at the top-left pixel's centre.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, replace

import cv2
import msgspec
import numpy as np
from numpy.typing import NDArray

from services.common.geometry import Ellipse, conic_to_ellipse, ellipse_from_cv, half_extents, normalize_ellipse
from services.fit.config import FitConfig

FloatArray = NDArray[np.float64]
Image = NDArray[np.uint8]
BoxPx = tuple[float, float, float, float]
"""An axis-aligned box ``(x0, y0, x1, y1)`` in pixels."""


class FitInputError(ValueError):
    """The crop or the iris box cannot be used; ``reason`` is a short, countable label."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class FitResult:
    """The iris ellipse (full-frame px; also set when found is False but a rejected fit exists),
    inlier count, RMS inlier distance, confidence in [0, 1], sclera centre, and why not found."""

    found: bool
    ellipse: Ellipse | None = None
    inliers: int = 0
    residual_px: float = 0.0
    confidence: float = 0.0
    sclera_center: tuple[float, float] | None = None
    reason: str = ""


# -------------------------------------------------------------------------------------- public API


def fit_iris(crop: Image, offset: tuple[int, int], iris_box: BoxPx, sclera_box: BoxPx | None,
             config: FitConfig, previous: Ellipse | None = None, previous_confidence: float = 0.0,
             box_score: float = 1.0) -> FitResult:
    """Fit the limbus ellipse inside ``iris_box``.

    ``crop`` is the eye-region image (HxW mono or HxWx3 BGR, uint8) whose top-left pixel is at
    ``offset = (x0, y0)`` in the full frame; the boxes are full-frame ``(x0, y0, x1, y1)``.
    The sclera centre is the sclera box's centre: the detector boxes the visible eye (sclera and
    iris inside the lid opening), so it does not follow the iris as the eye turns. Raises
    :class:`FitInputError` if the crop or the iris box is unusable. ``previous`` (full-frame), a video's
    track's prediction, is refined first, on the edges near it (``track_search_frac``; geometric fit, no RANSAC):
    if that fit stays where the track is expected and its confidence is at least ``track_keep`` x
    ``previous_confidence`` (the track's reference: its recent best, faded), it is taken without trying the other
    starts; otherwise it competes with them, which must beat it by ``1 / track_keep``. ``box_score`` is the
    detector's score of the iris box: a box it is unsure of lowers the confidence (:func:`detection_agreement`).
    """
    mono = to_mono(crop)
    ox, oy = offset
    box = _box_in_crop(iris_box, mono.shape, ox, oy)
    if config.adaptive_channel and crop.ndim == 3 and crop.shape[2] == 3:
        mono = working_channel(crop, mono, box)
    sclera = None if sclera_box is None else (sclera_box[0] - ox, sclera_box[1] - oy,
                                              sclera_box[2] - ox, sclera_box[3] - oy)
    prev = None if previous is None else Ellipse(previous.cx - ox, previous.cy - oy, previous.a, previous.b,
                                                 previous.angle_deg)
    turned = sclera is not None and config.upright_ratio > 0 and (
        sclera[3] - sclera[1] > config.upright_ratio * (sclera[2] - sclera[0]))
    if turned:
        # an eye opening taller than wide (a camera on its side, a temporal approach): the fit's lid band, lateral
        # sectors and box agreement expect lids above and below, so it runs on the crop transposed (x <-> y)
        assert sclera is not None
        mono, crop = np.ascontiguousarray(mono.T), np.ascontiguousarray(np.swapaxes(crop, 0, 1))
        box, sclera = _transposed_box(box), _transposed_box(sclera)
        prev = None if prev is None else transposed(prev)
        if not config.turned_eye_prior:
            config = msgspec.structs.replace(config, eye_prior=False)
    fit = _fit_box(mono, crop, box, sclera, config, prev, previous_confidence)
    if config.box_grow > 1.0 or config.box_extend > 0.0 or config.pupil_box_grow:
        fit = _larger_limbus(fit, mono, crop, box, sclera, config, prev, previous_confidence)
    if turned and fit.ellipse is not None:
        fit = replace(fit, ellipse=transposed(fit.ellipse))
    if fit.found:
        fit = replace(fit, confidence=fit.confidence * detection_agreement(box_score, config))
        if fit.confidence < config.min_confidence:  # the one gate, on the confidence with every factor in
            fit = replace(fit, found=False, reason="low_confidence")  # lost rather than wrong
    centre = None if sclera_box is None else ((sclera_box[0] + sclera_box[2]) / 2.0,
                                              (sclera_box[1] + sclera_box[3]) / 2.0)
    e = fit.ellipse
    return replace(fit, ellipse=None if e is None else Ellipse(e.cx + ox, e.cy + oy, e.a, e.b, e.angle_deg),
                   sclera_center=centre)


def transposed(e: Ellipse) -> Ellipse:
    """``e`` in the image transposed (x <-> y: a mirror about the diagonal)."""
    return normalize_ellipse(e.cy, e.cx, e.a, e.b, 90.0 - e.angle_deg)


def _transposed_box(b: BoxPx) -> BoxPx:
    return b[1], b[0], b[3], b[2]


def _fit_box(mono: Image, crop: Image, box: BoxPx, sclera: BoxPx | None, cfg: FitConfig,
             previous: Ellipse | None, previous_confidence: float, track_only: bool = False) -> FitResult:
    """The fit in ``box`` (crop pixels), at a working scale if the box is large; ``track_only``: from ``previous``
    alone (no other starts)."""
    radius = max(box[2] - box[0], box[3] - box[1]) / 2.0
    scale = cfg.max_working_radius_px / radius if cfg.max_working_radius_px > 0 else 1.0
    if scale < 1.0:
        # a large iris (a close-up, a surgical microscope) is fitted at a working scale: the refinement's
        # pixel-sized settings (blur, contrast span, sample step) suit irises of up to this radius
        return _fit_scaled(mono, crop, box, sclera, cfg, previous, scale, previous_confidence, track_only)
    return _fit_in_crop(mono, crop, box, sclera, cfg, previous, previous_confidence, track_only)


def _larger_limbus(fit: FitResult, mono: Image, crop: Image, box: BoxPx, sclera: BoxPx | None,
                   cfg: FitConfig, previous: Ellipse | None, previous_confidence: float) -> FitResult:
    """The fit in a larger box (:func:`grown_boxes`: ``box`` grown about its centre, widened to one side; and
    :func:`pupil_boxes` if ``box`` may hold a pupil), when it finds a wider boundary around ``fit`` with iris between
    the two, and at least ``box_grow_keep`` x its confidence: the limbus is the outermost iris edge. Of several such
    fits, the most confident. Around a pupil the limbus must be concentric with it and narrower than the eye opening.

    A detector's box around an eye it has not seen is often too small -- a part of the iris beside a highlight,
    the pupil and the iris around it -- and the fit in it takes a boundary inside the limbus (one side on the
    limbus, the other in the iris), which agrees with that box better than the limbus does."""
    if not fit.found or fit.ellipse is None:
        return fit
    e = fit.ellipse
    tracked = previous is not None
    re = (e.a + e.b) / 2.0
    if previous is not None and half_extents(previous)[0] < cfg.box_grow_min_ratio * half_extents(e)[0]:
        return fit  # the track is no larger boundary: its fit in the grown box is the first fit again
    best = fit
    # the widened boxes are for a new track only: the side to widen to is measured only then
    sides = (False, False) if tracked or cfg.box_extend <= 0 else dark_sides(mono, e, cfg.box_extend_side_darkness)
    pupil = pupil_boxes(box, sclera, mono.shape, cfg)
    for grown in grown_boxes(box, mono.shape, cfg, tracked, sides) + pupil:
        # with a track, only its start: the track is the larger boundary if it was taken a frame ago, and otherwise
        # the fit in the grown box would search all over again on every frame of a video
        alt = _fit_box(mono, crop, grown, sclera, cfg, previous, previous_confidence, track_only=tracked)
        if not alt.found or alt.ellipse is None or alt.confidence < cfg.box_grow_keep * fit.confidence:
            continue
        g = alt.ellipse
        rg = (g.a + g.b) / 2.0
        if half_extents(g)[0] < cfg.box_grow_min_ratio * half_extents(e)[0] or math.hypot(
                g.cx - e.cx, g.cy - e.cy) > (rg - re + 0.2 * rg):
            # the same boundary, a smaller one, one beside it rather than around it, or one only taller (lids and
            # lashes above and below the iris: a too-small box leaves out a side of the iris, which lids never hide)
            continue
        around_pupil = grown in pupil
        if around_pupil and (math.hypot(g.cx - e.cx, g.cy - e.cy) > cfg.pupil_box_centre_frac * rg or (
                sclera is not None and sclera[2] - sclera[0] < cfg.pupil_box_min_eye_ratio * 2 * half_extents(g)[0])):
            continue  # not around the pupil (which sits near the iris' centre), or the eye opening itself
        # between a pupil and the limbus lies iris, which a dark pupil makes look only half as dark
        if annulus_darkness(mono, e, g) < (cfg.pupil_box_darkness if around_pupil else cfg.box_grow_darkness):
            continue  # what lies between them is not iris: the larger one runs over sclera, an instrument
        if best is fit or alt.confidence > best.confidence:
            best = alt
    return best


def pupil_boxes(box: BoxPx, sclera: BoxPx | None, shape: tuple[int, ...], cfg: FitConfig) -> list[BoxPx]:
    """The boxes a limbus around a boxed pupil is looked for in: ``box`` grown by each of ``pupil_box_grow`` about
    its centre, cut to the image; only where the box may hold a pupil: the eye opening (``sclera``) is more than
    ``pupil_box_eye_ratio`` times as wide as it (an iris is at most about 3 times narrower than the eye opening).
    With a track too (only its start is refined in them: cheap): the detector boxes that pupil on every frame."""
    bw = box[2] - box[0]
    if not cfg.pupil_box_grow or sclera is None or sclera[2] - sclera[0] <= cfg.pupil_box_eye_ratio * bw:
        return []
    cx, cy = (box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0
    half = max(bw, box[3] - box[1]) / 2.0
    h, w = shape[:2]
    return [(max(cx - g * half, 0.0), max(cy - g * half, 0.0), min(cx + g * half, w - 1.0), min(cy + g * half, h - 1.0))
            for g in cfg.pupil_box_grow]


def grown_boxes(box: BoxPx, shape: tuple[int, ...], cfg: FitConfig, tracked: bool,
                sides: tuple[bool, bool] = (True, True)) -> list[BoxPx]:
    """The boxes a larger limbus is looked for in: ``box`` grown by ``box_grow`` about its centre, then (unless a
    track leads the fit) widened by ``box_extend`` of its width to the left and to the right (``sides``: which of
    the two): a detector's box beside a highlight or around the darker half of an iris misses one side of it.
    Cut to the image."""
    cx, cy = (box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0
    bw, bh = box[2] - box[0], box[3] - box[1]
    hw, hh = cfg.box_grow * bw / 2.0, cfg.box_grow * bh / 2.0
    h, w = shape[:2]
    out = [(cx - hw, cy - hh, cx + hw, cy + hh)] if cfg.box_grow > 1.0 else []
    if cfg.box_extend > 0 and not tracked:
        dy = (cfg.box_grow - 1.0) * bh / 2.0
        if sides[0]:
            out.append((box[0] - cfg.box_extend * bw, box[1] - dy, box[2], box[3] + dy))
        if sides[1]:
            out.append((box[0], box[1] - dy, box[2] + cfg.box_extend * bw, box[3] + dy))
    return [(max(b[0], 0.0), max(b[1], 0.0), min(b[2], w - 1.0), min(b[3], h - 1.0)) for b in out]


def dark_sides(mono: Image, e: Ellipse, least: float) -> tuple[bool, bool]:
    """Whether just outside ``e`` (1.05-1.25 of it), on its left and on its right (+-40 degrees of the horizontal),
    the image is darker than on the other side by at least ``least`` of the step from the iris just inside (0.75-0.95)
    to the brighter side: the iris going on beyond a boundary inside it, where the limbus (sclera beyond, on both
    sides) would not. (True, True) -- try both -- if either side cannot be measured (outside the crop), or if
    ``least`` <= 0."""
    if least <= 0:
        return True, True
    vals, _ = ray_samples(mono, e, np.array([0.75, 0.85, 0.95, 1.05, 1.15, 1.25]),
                          np.concatenate([np.linspace(140.0, 220.0, 9), np.linspace(-40.0, 40.0, 9)]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        inside = float(np.nanmedian(vals[:3]))
        out = [float(np.nanmedian(vals[3:, :9])), float(np.nanmedian(vals[3:, 9:]))]
    if not all(math.isfinite(x) for x in (inside, *out)):
        return True, True
    step = max(out) - inside
    if step <= 0:
        return True, True
    return out[0] <= out[1] - least * step, out[1] <= out[0] - least * step


def ray_samples(mono: Image, e: Ellipse, scales: FloatArray, deg: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The image along rays from ``e``'s centre in the image directions ``deg`` (degrees: 0 to the right, 90 down;
    image directions, not the ellipse's parametric angle), at ``scales`` times the ellipse: (values, their rows),
    both ``len(scales) x len(deg)``; NaN outside the image."""
    t = np.radians(deg)
    th = math.radians(e.angle_deg)
    c, s = math.cos(th), math.sin(th)
    ux0, uy0 = np.cos(t), np.sin(t)
    norm = np.hypot((c * ux0 + s * uy0) / e.a, (-s * ux0 + c * uy0) / e.b)  # the ellipse's point in each direction
    xs = (e.cx + np.outer(scales, ux0 / norm)).astype(np.float32)
    ys = (e.cy + np.outer(scales, uy0 / norm)).astype(np.float32)
    vals = cv2.remap(mono.astype(np.float32), xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=math.nan).astype(np.float64)
    return vals, ys.astype(np.float64)


def annulus_darkness(mono: Image, inner: Ellipse, outer: Ellipse) -> float:
    """Where the image between ``inner`` and ``outer`` (crop px) lies between the iris just inside ``inner`` (0.75-0.95
    of it) and what is just outside ``outer`` (1.05-1.25 of it), by medians: 1 as dark as that iris, 0 as bright as
    that outside (below 0 brighter still; 0 if either is empty). Between a boundary inside the iris and the limbus
    there is iris; between the limbus and a larger boundary, sclera, an instrument or a drape."""
    def mask(e: Ellipse, f: float) -> NDArray[np.uint8]:
        m = np.zeros(mono.shape[:2], np.uint8)
        cv2.ellipse(m, ((e.cx, e.cy), (2 * f * e.a, 2 * f * e.b), e.angle_deg), 255, -1)
        return m

    def median(m: NDArray[np.bool_]) -> float:
        return float(np.median(mono[m])) if m.any() else math.nan

    o1 = mask(outer, 1.0) > 0
    iris = median((mask(inner, 0.95) > 0) & (mask(inner, 0.75) == 0))
    between = median(o1 & (mask(inner, 1.0) == 0))
    outside = median((mask(outer, 1.25) > 0) & ~o1)
    if not all(math.isfinite(v) for v in (iris, between, outside)) or outside - iris <= 0:
        return 0.0
    return (outside - between) / (outside - iris)


def _fit_scaled(mono: Image, crop: Image, box: BoxPx, sclera: BoxPx | None, cfg: FitConfig,
                previous: Ellipse | None, scale: float, previous_confidence: float = 0.0,
                track_only: bool = False) -> FitResult:
    """The fit on the crop resized by ``scale`` (< 1), its ellipse mapped back to crop pixels (pixel centres at
    integers in both: x_small = (x + 0.5) * scale - 0.5)."""
    h, w = mono.shape[:2]
    size = (max(8, round(w * scale)), max(8, round(h * scale)))
    sx, sy = size[0] / w, size[1] / h

    def down_box(b: BoxPx) -> BoxPx:
        return ((b[0] + 0.5) * sx - 0.5, (b[1] + 0.5) * sy - 0.5, (b[2] + 0.5) * sx - 0.5, (b[3] + 0.5) * sy - 0.5)

    small_mono = np.asarray(cv2.resize(mono, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)
    # the colour pixels serve only the whiteness weights
    small_crop = small_mono if crop.ndim == 2 or crop.shape[2] == 1 or not cfg.whiteness_weight else np.asarray(
        cv2.resize(crop, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)
    prev = None if previous is None else Ellipse((previous.cx + 0.5) * sx - 0.5, (previous.cy + 0.5) * sy - 0.5,
                                                 previous.a * sx, previous.b * sy, previous.angle_deg)
    fit = _fit_in_crop(small_mono, small_crop, down_box(box), None if sclera is None else down_box(sclera), cfg, prev,
                       previous_confidence, track_only)
    e = fit.ellipse
    if e is None:
        return fit
    # sx and sy differ by under a pixel's worth: the axes scale back by their mean
    k = 2.0 / (sx + sy)
    return replace(fit, ellipse=Ellipse((e.cx + 0.5) / sx - 0.5, (e.cy + 0.5) / sy - 0.5, e.a * k, e.b * k,
                                        e.angle_deg), residual_px=fit.residual_px * k)


def plain_fit(crop: Image, offset: tuple[int, int], iris_box: BoxPx, k: float = 0.95,
              margin: float = 0.25) -> Ellipse | None:
    """Baseline for comparison: ``thd = mean * k`` threshold, the largest dark contour, one
    least-squares ellipse through all its points (no hulls, RANSAC or refinement)."""
    mono = to_mono(crop)
    box = _box_in_crop(iris_box, mono.shape, offset[0], offset[1])
    x0, y0, _, _ = region = _grow(box, margin, mono.shape)
    contours = _dark_contours(mono, region, k)
    if not contours:
        return None
    largest = max(contours, key=cv2.contourArea)
    if len(largest) < 5:
        return None
    (cx, cy), (w, h), angle = cv2.fitEllipse(largest)
    e = ellipse_from_cv(((cx, cy), (w, h), angle))
    return Ellipse(e.cx + x0 + offset[0], e.cy + y0 + offset[1], e.a, e.b, e.angle_deg)


def to_mono(crop: Image) -> Image:
    """The working image: a mono crop as is, a BGR crop's darkest channel (per pixel).

    FitInputError unless ``crop`` is an HxW, HxWx1 or HxWx3 uint8 array of at least 8x8 px."""
    if not isinstance(crop, np.ndarray) or crop.dtype != np.uint8:
        raise FitInputError("bad_crop", "crop must be a uint8 numpy array")
    if crop.ndim == 3 and crop.shape[2] == 3:
        crop = np.asarray(cv2.min(cv2.min(crop[:, :, 0], crop[:, :, 1]), crop[:, :, 2]), dtype=np.uint8)
    elif crop.ndim == 3 and crop.shape[2] == 1:
        crop = crop[:, :, 0]
    if crop.ndim != 2:
        raise FitInputError("bad_crop", f"crop must be HxW or HxWx3, got shape {crop.shape}")
    if crop.shape[0] < 8 or crop.shape[1] < 8:
        raise FitInputError("crop_too_small", f"crop of {crop.shape[1]}x{crop.shape[0]} px is too small")
    return np.ascontiguousarray(crop)


def working_channel(crop: Image, darkest: Image, box: BoxPx) -> Image:
    """Of the darkest channel (the default) and the three colour channels, the one in which the ring just
    outside the box's inscribed circle (the sclera beside the iris) is brightest against the ring inside it
    (the iris), relative to the outside: the red channel for a blue iris on a reddish sclera, the darkest one
    for a brown iris on a white sclera. Only the lateral sectors count (lids cover the top and bottom); another
    channel must be clearly (0.02) better than the darkest."""
    cx, cy = (box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0
    r = max(box[2] - box[0], box[3] - box[1]) / 2.0
    t = np.radians(np.concatenate([np.linspace(-35, 35, 15), np.linspace(145, 215, 15)]))
    radii = np.array([0.65, 0.75, 0.85, 1.12, 1.22, 1.32]) * r
    xs = (cx + np.outer(radii, np.cos(t))).astype(np.float32)
    ys = (cy + np.outer(radii, np.sin(t))).astype(np.float32)
    h, w = darkest.shape[:2]
    inside = ((xs >= 0) & (xs <= w - 1) & (ys >= 0) & (ys <= h - 1))
    if not inside[:3].any() or not inside[3:].any():
        return darkest
    bgr = cv2.remap(crop, xs, ys, cv2.INTER_LINEAR).astype(np.float64)  # 6 x 30 x 3
    dark = cv2.remap(darkest, xs, ys, cv2.INTER_LINEAR).astype(np.float64)[:, :, None]
    v = np.concatenate([dark, bgr], axis=2)  # channel 0: darkest, 1-3: B, G, R
    i = np.array([np.median(v[:3][inside[:3]][:, c]) for c in range(4)])
    o = np.array([np.median(v[3:][inside[3:]][:, c]) for c in range(4)])
    score = (o - i) / np.maximum(o, 32.0)
    best = int(np.argmax(score))
    if best == 0 or score[best] < score[0] + 0.02:
        return darkest
    return np.ascontiguousarray(crop[:, :, best - 1])


# ------------------------------------------------------------------------------------ input checks


def _box_in_crop(box: BoxPx, shape: tuple[int, ...], ox: float, oy: float) -> BoxPx:
    """The iris box in crop pixels; FitInputError if it is malformed or not inside the crop."""
    if len(box) != 4 or not all(math.isfinite(v) for v in box):
        raise FitInputError("bad_box", f"iris box {box} is not 4 finite numbers")
    x0, y0, x1, y1 = box[0] - ox, box[1] - oy, box[2] - ox, box[3] - oy
    if not (x1 > x0 and y1 > y0):
        raise FitInputError("bad_box", f"iris box {box} is empty")
    h, w = shape[0], shape[1]
    if x1 - x0 > w + 1 or y1 - y0 > h + 1:
        raise FitInputError("crop_too_small", f"crop of {w}x{h} px is smaller than the iris box {box}")
    if x0 < -1 or y0 < -1 or x1 > w + 1 or y1 > h + 1:
        raise FitInputError("box_outside_crop",
                            f"iris box {box} is not inside the {w}x{h} px crop at ({ox}, {oy})")
    if x1 - x0 < 6 or y1 - y0 < 6:
        raise FitInputError("box_too_small", f"iris box {box} is smaller than 6 px")
    return x0, y0, x1, y1


def _grow(box: BoxPx, margin: float, shape: tuple[int, ...]) -> tuple[int, int, int, int]:
    """Integer bounds (end-exclusive) of ``box`` grown by ``margin`` x its size on every side,
    clipped to an image of ``shape``."""
    mx, my = margin * (box[2] - box[0]), margin * (box[3] - box[1])
    return (max(int(math.floor(box[0] - mx)), 0), max(int(math.floor(box[1] - my)), 0),
            min(int(math.ceil(box[2] + mx)) + 1, shape[1]), min(int(math.ceil(box[3] + my)) + 1, shape[0]))


# --------------------------------------------------------------------------------- what is allowed


@dataclass(frozen=True)
class _Prior:
    """What the boxes allow: a centre region, a range of major semi-axes, a least minor/major
    ratio, and (with ``eye``, the eyeball centre's image) where the iris centre should be."""

    x0: float
    y0: float
    x1: float
    y1: float
    a_min: float
    a_max: float
    min_axis_ratio: float
    eye: tuple[float, float] | None
    depth_ratio: float
    eye_sigma_frac: float
    eye_gate: float
    lid_band: tuple[float, float] | None = None
    """edge points must lie between these rows (crop px): the eye opening less a margin, where lid margins,
    lashes and drape edges make dark->bright edges that are not the limbus"""

    @staticmethod
    def from_boxes(box: BoxPx, sclera: BoxPx | None, radius: float, cfg: FitConfig) -> _Prior:
        mx, my = cfg.box_margin * (box[2] - box[0]), cfg.box_margin * (box[3] - box[1])
        eye = None
        if sclera is not None and cfg.eye_prior:
            eye = ((sclera[0] + sclera[2]) / 2.0, (sclera[1] + sclera[3]) / 2.0)
        band = None
        if sclera is not None and cfg.lid_margin_frac > 0:
            m = cfg.lid_margin_frac * radius
            if sclera[3] - sclera[1] > 2 * m + 0.5 * radius:
                band = (sclera[1] + m, sclera[3] - m)
        return _Prior(box[0] - mx, box[1] - my, box[2] + mx, box[3] + my, cfg.min_size_ratio * radius,
                      cfg.max_size_ratio * radius, cfg.min_axis_ratio, eye, cfg.eye_depth_ratio,
                      cfg.eye_sigma_frac, cfg.eye_gate, band)

    def rejection(self, e: Ellipse, eye: bool = True) -> str:
        """Why ``e`` cannot be the boxed iris ("" if it can); the eye prior counts if ``eye``."""
        if not self.a_min <= e.a <= self.a_max:
            return "implausible_size"
        if e.b < self.min_axis_ratio * e.a:
            return "implausible_shape"
        if not (self.x0 <= e.cx <= self.x1 and self.y0 <= e.cy <= self.y1):
            return "outside_box"
        minor = np.array([math.radians(e.angle_deg + 90.0)])
        if eye and not self.near_eye(np.array([e.cx]), np.array([e.cy]), np.array([e.a]), np.array([e.b]), minor)[0]:
            return "off_eye_prior"
        return ""

    def admits(self, cx: FloatArray, cy: FloatArray, a: FloatArray, b: FloatArray,
               minor_rad: FloatArray) -> NDArray[np.bool_]:
        """Vectorized :meth:`rejection` == "" (NaN parameters are not admitted)."""
        with np.errstate(invalid="ignore"):
            ok = ((a >= self.a_min) & (a <= self.a_max) & (b >= self.min_axis_ratio * a)
                  & (cx >= self.x0) & (cx <= self.x1) & (cy >= self.y0) & (cy <= self.y1))
        return ok & self.near_eye(cx, cy, a, b, minor_rad, 2.0 * self.eye_gate)

    def near_eye(self, cx: FloatArray, cy: FloatArray, a: FloatArray, b: FloatArray, minor_rad: FloatArray,
                 gate: float | None = None) -> NDArray[np.bool_]:
        """Within ``gate`` (default ``eye_gate``) sigmas of the eye prior; all True without an eye."""
        if self.eye is None:
            return np.ones(len(cx), dtype=bool)
        with np.errstate(invalid="ignore"):
            dx, dy = self.eye_offset(cx, cy, a, b, minor_rad)
            return np.hypot(dx, dy) <= (self.eye_gate if gate is None else gate) * self.eye_sigma_frac * a

    def eye_offset(self, cx: FloatArray, cy: FloatArray, a: FloatArray, b: FloatArray,
                   minor_rad: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Ellipse centres minus where the eye prior puts them (px); needs ``eye``."""
        assert self.eye is not None
        ox, oy = cx - self.eye[0], cy - self.eye[1]
        mx, my = np.cos(minor_rad), np.sin(minor_rad)
        sin_tilt = np.sqrt(np.clip(1.0 - (b / a) ** 2, 0.0, 1.0))
        reach = np.where(ox * mx + oy * my < 0, -1.0, 1.0) * self.depth_ratio * a * sin_tilt
        return ox - reach * mx, oy - reach * my


@dataclass(frozen=True)
class _Patch:
    """The smoothed working image around the iris, its colour pixels (None for a mono crop or
    with whiteness weighting off), and its top-left corner in crop pixels."""

    img: NDArray[np.float32]
    bgr: Image | None
    x0: int
    y0: int


@dataclass(frozen=True)
class _Candidate:
    ellipse: Ellipse
    inliers: int
    residual_px: float
    support: float
    """sum of the inliers' whiteness weights"""

    def score(self, threshold_px: float) -> float:
        return self.support * (1.0 - 0.5 * min(self.residual_px / threshold_px, 1.0))


# ------------------------------------------------------------------------------------ the fit


def _fit_in_crop(mono: Image, crop: Image, box: BoxPx, sclera: BoxPx | None, cfg: FitConfig,
                 previous: Ellipse | None = None, previous_confidence: float = 0.0,
                 track_only: bool = False) -> FitResult:
    """The fit in crop pixels (sclera centre not set)."""
    radius = max(box[2] - box[0], box[3] - box[1]) / 2.0
    sx0, sy0, sx1, sy1 = _grow(box, cfg.search_frac + 0.2, mono.shape)
    img = mono[sy0:sy1, sx0:sx1].astype(np.float32)
    if cfg.blur_sigma_px > 0:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), cfg.blur_sigma_px), dtype=np.float32)
    bgr = crop[sy0:sy1, sx0:sx1] if crop.ndim == 3 and crop.shape[2] == 3 and cfg.whiteness_weight else None
    patch = _Patch(img, bgr, sx0, sy0)
    prior = _Prior.from_boxes(box, sclera, radius, cfg)
    fit = _fit_with(prior, mono, patch, box, radius, cfg, previous, previous_confidence, track_only)
    if not fit.found and (prior.eye is not None or prior.lid_band is not None):
        # the sclera box may be wrong; a fit that disagrees with it (its centre, its lid band) is worth half as much
        retry = _fit_with(replace(prior, eye=None, lid_band=None), mono, patch, box, radius, cfg, previous,
                          previous_confidence, track_only)
        fit = replace(retry, confidence=0.5 * retry.confidence) if retry.found else fit
    if fit.found and fit.ellipse is not None:
        # a pupil boxed as the iris (a dark iris, a dilated pupil) fills its box and is well supported: what gives
        # it away is its size against the eye opening, or the larger boundary around it (the limbus)
        fit = replace(fit, confidence=fit.confidence * eye_size_agreement(fit.ellipse, sclera, cfg)
                      * (1.0 - pupil_likeness(mono, fit.ellipse, prior.lid_band, cfg)))
    return fit


def detection_agreement(score: float, cfg: FitConfig) -> float:
    """In [0, 1]: the detector's score of the iris box mapped from ``box_score_range`` to 0..1 (1 above it, and
    always 1 when the range is empty). A box the detector is unsure of makes no sure iris however well an ellipse
    fits in it: on real surgical views without the eye, a speculum's wire loop over the drape, boxed at 0.2-0.3,
    held a well-supported ellipse (confidence 0.1: tracked); real irises score 0.43-0.92, rendered ones 0.4-0.93
    (a far eye's, found by the zoom pass, down to 0.15)."""
    lo, hi = cfg.box_score_range
    if hi <= lo:
        return 1.0
    return float(np.clip((score - lo) / (hi - lo), 0.0, 1.0))


def eye_size_agreement(e: Ellipse, sclera: BoxPx | None, cfg: FitConfig) -> float:
    """In (0, 1]: 1 unless the eye opening (the sclera box's width) is more than ``eye_width_ratio`` iris
    diameters (``2 a``) wide, then a Gaussian fall-off of width ``eye_width_sigma`` (in those ratios).

    An adult eye opening is 2.2-3 iris diameters wide (about 28 mm against 11.8 mm), a pupil 0.2-0.7 of the
    iris: a fit 4-6 times narrower than the eye is a pupil (or a glint, a fold) in a box the detector put on it.
    A sclera box cut by the image's border (a close-up) is narrower, never wider: it costs nothing."""
    if sclera is None or cfg.eye_width_ratio <= 0 or e.a <= 0:
        return 1.0
    ratio = (sclera[2] - sclera[0]) / (2.0 * max(e.a, e.b))
    over = max(ratio - cfg.eye_width_ratio, 0.0) / cfg.eye_width_sigma
    return math.exp(-0.5 * over * over)


def pupil_likeness(mono: Image, e: Ellipse, band: tuple[float, float] | None, cfg: FitConfig) -> float:
    """In [0, 1]: how clearly a larger dark->bright boundary surrounds ``e`` (crop px) concentrically, as the
    limbus surrounds the pupil.

    Rays through the ellipse scaled by 0.9-3 (its shape, its centre) in the two lateral sectors (the lids cover
    the top and bottom; rows outside ``band`` are left out); the rise of each ray across +-0.1 of the scale,
    relative to its bright side, is taken by the median over each sector's rays and the weaker sector (both sides
    must rise, as :func:`limbus_search`). Beyond 1.3 x (clear of the candidate's own edge) the strongest such ring
    must be at least ``pupil_ring_share`` of the candidate's own rise; its strength then maps
    ``pupil_ring_range`` to 0..1. A limbus has sclera and then lid or skin beyond it: darker, not a ring."""
    lo, hi = cfg.pupil_ring_range
    if hi <= lo:
        return 0.0
    scales = np.arange(0.9, 3.0 + 1e-9, 0.025)
    deg = np.concatenate([np.linspace(-40.0, 40.0, 17), np.linspace(140.0, 220.0, 17)])
    vals, ys = ray_samples(mono, e, scales, deg)
    if band is not None:
        vals[(ys < band[0]) | (ys > band[1])] = math.nan
    d = 4  # +-0.1 of the scale
    rise = np.full(vals.shape, math.nan)
    rise[d:-d] = (vals[2 * d:] - vals[:-2 * d]) / np.maximum(vals[2 * d:], 32.0)
    left = deg > 90.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        sides = [np.where(np.isfinite(rise[:, m]).sum(axis=1) >= 5, nan_median(rise[:, m], axis=1), math.nan)
                 for m in (left, ~left)]
    ring = np.fmin(sides[0], sides[1])  # NaN when either side has too few rays
    own = ring[int(np.argmin(np.abs(scales - 1.0)))]
    outer = ring[scales >= 1.3]
    if not np.isfinite(outer).any():
        return 0.0
    best = float(np.nanmax(outer))
    if math.isfinite(own) and best < cfg.pupil_ring_share * own:
        return 0.0
    return float(np.clip((best - lo) / (hi - lo), 0.0, 1.0))


def _fit_with(prior: _Prior, mono: Image, patch: _Patch, box: BoxPx, radius: float, cfg: FitConfig,
              previous: Ellipse | None = None, previous_confidence: float = 0.0,
              track_only: bool = False) -> FitResult:
    threshold = max(cfg.inlier_threshold_px, cfg.inlier_threshold_frac * radius)

    # the track's start draws its own random numbers: the other starts' fits do not depend on whether it ran
    track_rng = np.random.default_rng([cfg.seed, 1])
    rng = np.random.default_rng(cfg.seed)

    def starts() -> Iterator[Ellipse]:
        """The paper's coarse ellipse, the box's inscribed ellipse, then (only if neither gave a well-supported
        fit: the loop below stops at one) the limbus search's circle; a video's track comes first."""
        if previous is not None and not prior.rejection(previous, eye=False):
            yield previous
        if track_only:
            return
        coarse = _coarse_ellipse(mono, box, radius, prior, cfg, rng)
        if coarse is not None and not prior.rejection(coarse, eye=False):
            yield coarse
        yield Ellipse((box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0, (box[2] - box[0]) / 2.0,
                      (box[3] - box[1]) / 2.0, 0.0)
        if cfg.limbus_search:
            found = limbus_search(patch.img, box, radius, (patch.x0, patch.y0), cfg)
            if found is not None and not prior.rejection(found, eye=False):
                yield found

    best: _Candidate | None = None
    reason = "no_edges"
    rejected: _Candidate | None = None
    least = max(cfg.min_inliers, cfg.min_inlier_fraction * cfg.rays)
    best_rank = 0.0
    for start in starts():
        tracked = start is previous
        # a video's track is searched for close to where it is expected: the edges it followed, not others
        search = cfg.track_search_frac if tracked else cfg.search_frac
        cand, reason = _refine(patch, start, radius, threshold, prior, cfg, track_rng if tracked else rng, search,
                               tracked)
        if cand is not None and not reason:
            # a fit seen nearly all round needs no eye prior (which is only weak perspective)
            reason = prior.rejection(cand.ellipse, eye=cand.support < cfg.eye_gate_support * cfg.rays)
        if cand is None or reason:
            rejected = rejected or cand
            continue
        rank = cand.score(threshold) * box_agreement(cand.ellipse, box, cfg)
        if tracked:
            assert previous is not None
            if not track_agrees(cand.ellipse, previous, cfg):
                continue  # it wandered off from where the track is expected: it is no evidence for it (or against)
            if cand.support >= least and min(rank / cfg.rays, 1.0) >= max(
                    cfg.min_confidence, cfg.track_keep * previous_confidence):
                best = cand  # the track, found where it was expected: other starts would only make it jump about
                break
            rank /= cfg.track_keep  # found, but less sure than before: the others must do clearly better
        # the better-supported candidate that fills the box wins (a pupil, lid or instrument edge does not)
        if best is None or rank > best_rank:
            best, best_rank = cand, rank
        if not tracked and best.score(threshold) >= 0.6 * cfg.rays:
            break  # (a track found less sure than before is not enough: the other starts must get their chance)
    if best is not None and best.support < least:
        rejected, best, reason = best, None, "too_few_inliers"
    if best is None:
        e = None if rejected is None else rejected.ellipse
        return FitResult(found=False, ellipse=e, reason=reason)
    support = min(best.score(threshold) / cfg.rays, 1.0)
    confidence = support * box_agreement(best.ellipse, box, cfg)
    return FitResult(found=True, ellipse=best.ellipse, inliers=best.inliers, residual_px=best.residual_px,
                     confidence=confidence)


def box_agreement(e: Ellipse, box: BoxPx, cfg: FitConfig) -> float:
    """How well the ellipse fills the detector's iris box, in (0, 1]: its horizontal extent and centre against the
    box's (lids rarely hide the sides; the detector boxes the iris under instruments), and its vertical extent
    at least the box's (lids clip the box, never the ellipse). Differences within the box's own error
    (``box_tolerance``) cost nothing; a fit to a pupil, a lid fold or an instrument's edge is smaller than the
    box or off its centre."""
    hx, hy = half_extents(e)
    bw, bh = (box[2] - box[0]) / 2.0, (box[3] - box[1]) / 2.0
    tol = cfg.box_tolerance

    def beyond(x: float) -> float:
        return max(abs(x) - tol, 0.0) / cfg.box_sigma

    width = beyond(hx / bw - 1.0)
    height = beyond(min(hy / bh - 1.0, 0.0))
    centre = beyond(0.5 * (e.cx - (box[0] + box[2]) / 2.0) / bw)  # in box widths, as the size terms
    return math.exp(-0.5 * (width * width + height * height + centre * centre))


# ------------------------------------------------------------------ limbus search (integro-differential)


def limbus_search(img: NDArray[np.float32], box: BoxPx, radius: float, origin: tuple[int, int],
                  cfg: FitConfig) -> Ellipse | None:
    """The circle (crop px) around which the mean dark->bright radial step is largest (Daugman's
    integro-differential operator), over centres near the box's and radii of 0.65-1.35 x ``radius``.

    The mean runs over the lateral and lower sectors (the upper lid hides the top of most limbi) and uses
    the median over angles within each sector, so glints, lashes and instruments crossing a few rays do not
    move it; a limbus is a long, continuous edge, which a pupil edge (far inside) or a lid fold is not."""
    ox, oy = origin
    cx0, cy0 = (box[0] + box[2]) / 2.0 - ox, (box[1] + box[3]) / 2.0 - oy
    n_c = cfg.search_centres
    span = cfg.search_centre_frac * radius
    offs = np.linspace(-span, span, n_c)
    gx, gy = np.meshgrid(cx0 + offs, cy0 + offs)
    cxs, cys = gx.ravel(), gy.ravel()
    sectors = [(-50.0, 50.0), (130.0, 230.0), (60.0, 120.0)]
    thetas = np.concatenate([np.radians(np.linspace(lo, hi, 24)) for lo, hi in sectors])
    sector_of = np.repeat(np.arange(len(sectors)), 24)
    rho = np.linspace(0.65, 1.35, 36) * radius
    xs = cxs[:, None, None] + rho[None, None, :] * np.cos(thetas)[None, :, None]
    ys = cys[:, None, None] + rho[None, None, :] * np.sin(thetas)[None, :, None]
    v = cv2.remap(img, xs.reshape(-1, len(rho)).astype(np.float32), ys.reshape(-1, len(rho)).astype(np.float32),
                  cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=math.nan)
    v = v.reshape(len(cxs), len(thetas), len(rho)).astype(np.float64)
    step = np.full(v.shape, np.nan)
    step[:, :, 2:-2] = (v[:, :, 4:] + v[:, :, 3:-1]) - (v[:, :, 1:-3] + v[:, :, :-4])  # rise across ~2 bins
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        per_sector = np.stack([nan_median(step[:, sector_of == k, :], axis=1) for k in range(len(sectors))], 1)
        # the two lateral sectors must both rise: take the weaker of them, plus half the lower one
        score = np.minimum(per_sector[:, 0], per_sector[:, 1]) + 0.5 * np.nan_to_num(per_sector[:, 2], nan=0.0)
    score = np.where(np.isfinite(score), score, -np.inf)
    k = int(np.argmax(score))
    i, j = divmod(k, len(rho))
    if not np.isfinite(score[i, j]) or score[i, j] <= 0:
        return None
    return Ellipse(float(cxs[i]) + ox, float(cys[i]) + oy, float(rho[j]), float(rho[j]), 0.0)


def nan_median(v: FloatArray, axis: int) -> FloatArray:
    """The median along ``axis`` of the finite values (NaN where there are none): ``np.nanmedian`` without its
    masked arrays (ten times faster on the small arrays here)."""
    srt = np.sort(v, axis=axis)  # NaN sorts last
    n = np.isfinite(v).sum(axis=axis, keepdims=True)
    lo = np.take_along_axis(srt, np.maximum((n - 1) // 2, 0), axis=axis)
    hi = np.take_along_axis(srt, np.maximum(n // 2, 0), axis=axis)
    out = np.squeeze(0.5 * (lo + hi), axis=axis)
    return np.where(np.squeeze(n, axis=axis) > 0, out, math.nan)


# -------------------------------------------------------------------------- coarse step (the paper)


def _dark_contours(mono: Image, region: tuple[int, int, int, int], k: float) -> list[NDArray[np.int32]]:
    """Edges of the dark blobs in ``region`` of ``mono`` after the adaptive threshold
    ``thd = mean(region) * k`` (region coordinates)."""
    x0, y0, x1, y1 = region
    sub = mono[y0:y1, x0:x1]
    binary = (sub < float(sub.mean()) * k).astype(np.uint8)
    binary = np.asarray(cv2.morphologyEx(binary, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)), dtype=np.uint8)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return [np.asarray(c, dtype=np.int32) for c in contours]


def _coarse_ellipse(mono: Image, box: BoxPx, radius: float, prior: _Prior, cfg: FitConfig,
                    rng: np.random.Generator) -> Ellipse | None:
    """Largest convex hull of the dark blobs' edges, RANSAC ellipse on its vertices (crop px)."""
    region = _grow(box, cfg.box_margin, mono.shape)
    contours = _dark_contours(mono, region, cfg.k)
    if not contours:
        return None
    hull = max((cv2.convexHull(c) for c in contours), key=cv2.contourArea)
    pts = hull.reshape(-1, 2).astype(np.float64) + region[:2]
    if len(pts) < 6:
        return None
    ones = np.ones(len(pts))
    inliers = _ransac_conic(pts, ones, cfg.coarse_ransac_threshold_frac * radius, cfg.coarse_ransac_iterations,
                            prior, rng)
    if inliers is None or inliers.sum() < 6:
        return None
    return _conic_ellipse(_fit_conic(pts[inliers], ones[inliers]))


# ---------------------------------------------------------------------------- sub-pixel refinement


def _refine(patch: _Patch, start: Ellipse, radius: float, threshold: float, prior: _Prior, cfg: FitConfig,
            rng: np.random.Generator, search_frac: float | None = None,
            tracked: bool = False) -> tuple[_Candidate | None, str]:
    """Edge points along the normals of the current ellipse, then: on the first (widest) search
    RANSAC and a direct fit of its inliers; on the last, the geometric fit with the eye prior;
    in between, Tukey-weighted direct fits. Each window is ``search_shrink`` x the last, the first
    ``search_frac`` (default ``cfg.search_frac``) x ``radius``. A ``tracked`` start (a video's track, close
    to the limbus already) takes the geometric fit from the start (no RANSAC to pick other edges, so a still
    image refitted from its own fit gives that fit again) and up to two more searches until it settles."""
    e = start
    pts, wts = np.empty((0, 2)), np.empty(0)
    frac = cfg.search_frac if search_frac is None else search_frac
    # a tracked start refits until it settles (the eye may have moved by most of the first window)
    for it in range(cfg.refine_iterations + (2 if tracked else 0)):
        half = max(cfg.search_min_px, frac * radius * cfg.search_shrink**it)
        pts, wts, rays = _edge_points(patch, e, half, cfg)
        if prior.lid_band is not None:
            inside = (pts[:, 1] >= prior.lid_band[0]) & (pts[:, 1] <= prior.lid_band[1])
            pts, wts, rays = pts[inside], wts[inside], rays[inside]
        if cfg.straight_ratio > 0:
            curved = ~straight_edges(pts, rays, e, cfg)
            pts, wts = pts[curved], wts[curved]
        if len(pts) < cfg.min_inliers:
            return None, "too_few_edges"
        if tracked:
            if it == 0 and cfg.track_shift_majority > 0:
                # an eye that moved faster than the track predicts (a saccade's first frames) leaves its edges
                # beyond the geometric fit's reach (its weights vanish 2 thresholds off): the start shifts first
                e = shifted_start(e, pts, half, threshold, cfg.track_shift_majority)
            # no eye prior: the track's fit took it in already, and refitting it again and again on fresh edges
            # would walk the fit towards it (a still image's track drifting)
            fitted = _lm_fit(e, pts, wts, threshold, replace(prior, eye=None), cfg)
        elif it == 0:
            inliers = _ransac_conic(pts, wts, threshold, cfg.ransac_iterations, prior, rng)
            if inliers is None or inliers.sum() < cfg.min_inliers:
                return None, "no_consensus"
            fitted = _conic_ellipse(_fit_conic(pts[inliers], wts[inliers]))
            if it == cfg.refine_iterations - 1 and fitted is not None:
                fitted = _lm_fit(fitted, pts, wts, threshold, prior, cfg)
        elif it == cfg.refine_iterations - 1:
            fitted = _lm_fit(e, pts, wts, threshold, prior, cfg)
        else:
            fitted = _tukey_refit(e, pts, wts, threshold)
        if fitted is None:
            return None, "no_ellipse"
        moved = max(abs(fitted.cx - e.cx), abs(fitted.cy - e.cy), abs(fitted.a - e.a), abs(fitted.b - e.b))
        e = fitted
        if tracked and it >= cfg.refine_iterations - 1 and moved < 0.25 * cfg.search_min_px:
            break
    d = np.abs(_signed_distances(_params(e), pts)[0])
    inl = (d < threshold) & (wts > 0.5)
    if inl.sum() < 5:
        return None, "too_few_inliers"
    cand = _Candidate(e, int(inl.sum()), float(np.sqrt(np.mean(d[inl] ** 2))), float(wts[d < threshold].sum()))
    if _interior_contrast(patch, e, pts[inl]) < cfg.interior_contrast:
        return cand, "bright_inside"
    return cand, ""


def edge_shift(e: Ellipse, pts: FloatArray, reach_px: float, iterations: int = 6) -> FloatArray:
    """The translation (px, x and y) that best moves ``e`` onto the edge points ``pts``: each point's signed
    distance from ``e`` along ``e``'s normal there, fitted by Tukey-weighted least squares of scale ``reach_px``
    (points farther off count for nothing: other edges in the search window)."""
    d = _signed_distances(_params(e), pts)[0]
    th = math.radians(e.angle_deg)
    c, s = math.cos(th), math.sin(th)
    dx, dy = pts[:, 0] - e.cx, pts[:, 1] - e.cy
    u, v = c * dx + s * dy, -s * dx + c * dy
    gu, gv = u / (e.a * e.a), v / (e.b * e.b)  # the implicit function's gradient (ellipse frame): the outward normal
    norm = np.maximum(np.hypot(gu, gv), 1e-12)
    n = np.column_stack(((c * gu - s * gv) / norm, (s * gu + c * gv) / norm))
    t = np.zeros(2)
    for _ in range(iterations):
        r = (d - n @ t) / reach_px
        w = np.where(np.abs(r) < 1.0, (1.0 - r * r) ** 2, 0.0)
        if np.count_nonzero(w) < 5:
            return np.zeros(2)
        H = (n * w[:, None]).T @ n
        if np.linalg.cond(H) > 1e6:  # the edges' normals all alike (a short arc): no translation they pin down
            return np.zeros(2)
        t = np.linalg.solve(H, (n * w[:, None]).T @ d)
    return t


def shifted_start(e: Ellipse, pts: FloatArray, half: float, threshold: float, majority: float) -> Ellipse:
    """``e`` moved by :func:`edge_shift` (reach: the search window ``half``) when that moves it by more than
    ``threshold`` and brings half as many edge points again within the geometric fit's reach (``2 threshold``)
    as ``e`` has, and at least the share ``majority`` of them: an eye that moved, its limbus clear (a closed loop's
    saccade: all of them; a NIR eye camera's limbus half under the lids: 0.6-0.8). ``e`` itself otherwise: a still
    or steadily followed eye, whose edges ``e`` already meets, is left as it was, and so is a start that the
    move would put on some of the edges only (a real surgical view's instruments and swabs: 0.4-0.55 of them,
    and the fit then followed a swab's edge)."""
    t = edge_shift(e, pts, max(half, 2.0 * threshold))
    if float(np.hypot(t[0], t[1])) <= threshold:
        return e
    moved = Ellipse(e.cx + float(t[0]), e.cy + float(t[1]), e.a, e.b, e.angle_deg)
    near = np.count_nonzero(np.abs(_signed_distances(np.vstack([_params(e), _params(moved)]), pts)) < 2.0 * threshold,
                            axis=1)
    return moved if near[1] >= max(1.5 * near[0] + 5, majority * len(pts)) else e


def _interior_contrast(patch: _Patch, e: Ellipse, edges: FloatArray) -> float:
    """Median, over the inlier edge points, of how much darker the image is inside the ellipse (the mean at
    0.75, 0.83 and 0.9 of the way from the centre to the edge point: iris stroma, clear of the pupil) than
    outside it (at 1.1, 1.17 and 1.25 of the way: sclera), relative to the outside: 0.1-0.8 for a limbus. An
    eyeball's silhouette, a lid margin or a shadow's edge has sclera or skin on both sides (about 0 or less),
    however strong its own local edge is. A ratio, so a shadow over both sides does not change it. Rays
    reaching outside the patch are left out (-1 if none are left)."""
    if len(edges) == 0:
        return -1.0
    c = np.array([e.cx - patch.x0, e.cy - patch.y0])
    rel = edges - np.array([patch.x0, patch.y0]) - c
    scales = (0.75, 0.83, 0.9, 1.1, 1.17, 1.25)
    pts = np.concatenate([c + f * rel for f in scales]).astype(np.float32)
    v = cv2.remap(patch.img, pts[:, :1], pts[:, 1:], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                  borderValue=math.nan).reshape(len(scales), -1).astype(np.float64)
    inside, outside = v[:3].mean(axis=0), v[3:].mean(axis=0)
    ok = np.isfinite(inside) & np.isfinite(outside)
    if not ok.any():
        return -1.0
    return float(np.median((outside[ok] - inside[ok]) / np.maximum(outside[ok], 32.0)))


def _edge_points(patch: _Patch, e: Ellipse, half: float,
                 cfg: FitConfig) -> tuple[FloatArray, FloatArray, NDArray[np.intp]]:
    """Sub-pixel dark->bright (inside->outside) edge points along ``cfg.rays`` normals of ``e``
    (crop pixels, at most one per ray), their whiteness weights and their rays' indices (in order).

    On each profile the strongest rising gradient within ``half`` px of ``e`` is taken and located
    to a fraction of a sample by a parabola through the gradient's peak; it is kept if the rise
    over +-``contrast_span_px`` is at least ``min_contrast`` of the bright side (a ratio, so a
    shadow darkening both sides does not change the test)."""
    t = np.linspace(0.0, 2.0 * math.pi, cfg.rays, endpoint=False)
    ct, st = np.cos(t), np.sin(t)
    th = math.radians(e.angle_deg)
    c, s = math.cos(th), math.sin(th)
    px = (e.cx - patch.x0) + (c * e.a) * ct - (s * e.b) * st
    py = (e.cy - patch.y0) + (s * e.a) * ct + (c * e.b) * st
    nlx, nly = e.b * ct, e.a * st
    inv = 1.0 / np.hypot(nlx, nly)
    nx, ny = (c * nlx - s * nly) * inv, (s * nlx + c * nly) * inv

    step = cfg.sample_step_px
    m = max(2, int(round(cfg.contrast_span_px / step)))
    n_half = max(int(half / step), m + 2)
    offs = np.arange(-n_half, n_half + 1) * step
    xs = (px[:, None] + np.outer(nx, offs)).astype(np.float32)
    ys = (py[:, None] + np.outer(ny, offs)).astype(np.float32)
    # samples reaching outside the patch come back NaN and are never chosen
    prof = cv2.remap(patch.img, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=math.nan)
    grad = prof[:, 2:] - prof[:, :-2]  # grad[:, j] is at sample j + 1
    cand = grad[:, m - 1 : prof.shape[1] - 1 - m]  # samples m .. L-1-m, where both contrast ends exist
    k = np.argmax(np.where(np.isnan(cand), -np.inf, cand), axis=1) + m
    rows = np.arange(cfg.rays)
    g0, gm, gp = grad[rows, k - 1], grad[rows, k - 2], grad[rows, k]
    bright, dark = prof[rows, k + m], prof[rows, k - m]
    # a bright side below 32 DN counts as 32, so that noise in black areas makes no edge
    ok = (g0 > 0) & (bright - dark >= cfg.min_contrast * np.maximum(bright, 32.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.clip(0.5 * (gm - gp) / (gm - 2.0 * g0 + gp), -0.5, 0.5)
    ok &= np.isfinite(delta)
    pos = (k - n_half + delta) * step
    ex, ey = px[ok] + nx[ok] * pos[ok], py[ok] + ny[ok] * pos[ok]
    wts = np.ones(len(ex)) if patch.bgr is None else _outer_whiteness(patch.bgr, ex, ey, nx[ok], ny[ok], cfg)
    return np.column_stack((ex + patch.x0, ey + patch.y0)), wts, np.flatnonzero(ok)


def ellipse_points(e: Ellipse, t: FloatArray) -> FloatArray:
    """The points of ``e`` at parametric angles ``t`` (rad), as rows (x, y)."""
    th = math.radians(e.angle_deg)
    c, s = math.cos(th), math.sin(th)
    ct, st = np.cos(t), np.sin(t)
    return np.column_stack((e.cx + c * e.a * ct - s * e.b * st, e.cy + s * e.a * ct + c * e.b * st))


def _line_rms(p: FloatArray, have: NDArray[np.bool_]) -> FloatArray:
    """RMS distance of each window's points (``p``: windows x samples x 2, ``have`` the samples present) from
    their own best line (the smaller eigenvalue of their covariance)."""
    return _line_fit(p, have)[0]


def _line_fit(p: FloatArray, have: NDArray[np.bool_]) -> tuple[FloatArray, FloatArray]:
    """:func:`_line_rms`, and each sample's distance from its window's line."""
    n = have.sum(axis=1)
    w = have.astype(np.float64)
    m = (p * w[..., None]).sum(axis=1) / np.maximum(n, 1)[:, None]
    d = (p - m[:, None, :]) * w[..., None]
    sxx, syy, sxy = (d[..., 0] ** 2).sum(axis=1), (d[..., 1] ** 2).sum(axis=1), (d[..., 0] * d[..., 1]).sum(axis=1)
    small = 0.5 * (sxx + syy) - np.sqrt(0.25 * (sxx - syy) ** 2 + sxy**2)
    # the line's normal: the covariance's eigenvector of the smaller eigenvalue
    nx, ny = sxy, small - sxx
    flat = np.hypot(nx, ny) < 1e-12  # already diagonal: the normal is an axis
    nx, ny = np.where(flat, np.where(sxx <= syy, 1.0, 0.0), nx), np.where(flat, np.where(sxx <= syy, 0.0, 1.0), ny)
    norm = np.hypot(nx, ny)
    dist = np.abs(d[..., 0] * (nx / norm)[:, None] + d[..., 1] * (ny / norm)[:, None])
    return np.asarray(np.sqrt(np.maximum(small, 0.0) / np.maximum(n, 1)), dtype=np.float64), dist


def straight_edges(pts: FloatArray, rays: NDArray[np.intp], e: Ellipse, cfg: FitConfig) -> NDArray[np.bool_]:
    """Which edge points (``rays``: the index of each one's ray of ``cfg.rays`` around ``e``) lie on a straight
    run: an instrument's or a drape's edge, a glasses' rim, a lid margin as straight as those; never the limbus.

    Windows of consecutive rays whose ellipse points span a chord of ``straight_span_frac`` of ``e``'s mean
    semi-axis, with at least three quarters of their rays' edges found, are compared with a straight line: where the
    edges' RMS distance from their own best line is under ``straight_ratio`` of the ellipse's own over the same rays
    (its sagitta; at least ``straight_min_px``, so that edge noise cannot pass for straightness), the window's
    edges are straight. A limbus arc bends as the ellipse does; a straight edge that the ellipse was bent to meet
    does not."""
    out = np.zeros(len(pts), dtype=bool)
    # the most any window's sagitta can be: where the ellipse bends most (radius of curvature b^2 / a), an arc's
    # points lie 0.3 x its sagitta c^2 / 8R from their line (RMS); below straight_min_px nothing can be told
    chord = cfg.straight_span_frac * 0.5 * (e.a + e.b)
    if 0.3 * chord * chord * e.a / (8.0 * max(e.b * e.b, 1e-9)) < cfg.straight_min_px:
        return out
    n_rays = cfg.rays
    span = int(math.ceil(2.0 * math.asin(min(1.0, 0.5 * cfg.straight_span_frac)) / (2.0 * math.pi / n_rays)))
    if span < 4 or len(pts) < 0.75 * (span + 1):
        return out
    index = np.full(n_rays, -1)
    index[rays] = np.arange(len(pts))
    ks = (np.arange(n_rays)[:, None] + np.arange(span + 1)[None, :]) % n_rays  # windows x samples
    have = index[ks] >= 0
    full = have.sum(axis=1) >= 0.75 * (span + 1)
    if not full.any():
        return out
    ks, have = ks[full], have[full]
    own = ellipse_points(e, ks.reshape(-1) * (2.0 * math.pi / n_rays)).reshape(len(ks), span + 1, 2)
    got = pts[np.where(have, index[ks], 0)]
    # a stray edge or two on the run (a glint on the blade, an iris crypt) must not hide it: the edges farther than
    # three times the RMS from the line are left out of the window and the line fitted again (twice left out more of
    # the renderer's curved lid margins too: 5 more gaze flips of 300 on nir384)
    rms, dist = _line_fit(got, have)
    on = have & (dist <= 3.0 * rms[:, None])
    on &= (on.sum(axis=1) >= 0.75 * (span + 1))[:, None]
    sagitta = _line_rms(own, on)
    straight = on.any(axis=1) & (sagitta >= cfg.straight_min_px) & (_line_rms(got, on) < cfg.straight_ratio * sagitta)
    out[index[ks[straight]][on[straight]]] = True
    return out


def _outer_whiteness(bgr: Image, ex: FloatArray, ey: FloatArray, nx: FloatArray, ny: FloatArray,
                     cfg: FitConfig) -> FloatArray:
    """Weights in [0, 1] from how white the image is just outside each edge point (patch px).

    Whiteness is the min/max ratio of the colour channels, after balancing them on the brightest unclipped
    outside samples (most likely sclera), so neither a shadow nor a colour cast changes it."""
    outs = (cfg.contrast_span_px + 1.0, cfg.contrast_span_px + 3.0)
    xs = np.concatenate([ex + nx * o for o in outs]).astype(np.float32)[:, None]
    ys = np.concatenate([ey + ny * o for o in outs]).astype(np.float32)[:, None]
    samples = cv2.remap(bgr, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    col = samples.reshape(len(outs), -1, 3).astype(np.float64).mean(axis=0)
    if len(col) == 0:
        return np.empty(0)
    lo = col.min(axis=1)
    # the white reference: the brightest samples (most likely sclera) that are not clipped (a specular
    # highlight is white whatever the light's colour: balancing on it made a sclera under warm light look
    # coloured)
    pool = col.max(axis=1) < 250.0
    if not pool.any():
        pool[:] = True
    bright = pool & (lo >= 0.8 * lo[pool].max())
    col = col / np.maximum(col[bright].mean(axis=0), 1.0)
    white = col.min(axis=1) / np.maximum(col.max(axis=1), 1e-6)
    w0, w1 = cfg.whiteness_range
    floor = cfg.whiteness_floor
    return floor + (1.0 - floor) * np.clip((white - w0) / (w1 - w0), 0.0, 1.0)


def _tukey_refit(e: Ellipse, pts: FloatArray, wts: FloatArray, threshold: float) -> Ellipse | None:
    """One direct fit weighted by Tukey biweights (cut-off 2 x threshold) of the distances to ``e``."""
    r = _signed_distances(_params(e), pts)[0] / (2.0 * threshold)
    keep = (np.abs(r) < 1.0) & (wts > 0)
    if np.count_nonzero(keep) < 5:
        return None
    return _conic_ellipse(_fit_conic(pts[keep], wts[keep] * (1.0 - r[keep] ** 2) ** 2))


def _lm_fit(e: Ellipse, pts: FloatArray, wts: FloatArray, threshold: float, prior: _Prior,
            cfg: FitConfig) -> Ellipse | None:
    """Levenberg-Marquardt on (cx, cy, a, b, angle) of the Tukey- and whiteness-weighted edge
    distances (in units of their robust spread) plus the eye prior's two pseudo-residuals."""
    p = _params(e)[0]
    d = np.abs(_signed_distances(p[None, :], pts)[0])
    near = d < threshold
    noise = max(1.4826 * float(np.median(d[near])) if near.any() else threshold, cfg.edge_noise_floor_px)
    steps = np.array([1e-3, 1e-3, 1e-3, 1e-3, 1e-5])
    probe = np.vstack([np.zeros(5), np.diag(steps)])
    damping = 1e-3
    for _ in range(cfg.lm_iterations):
        D = _signed_distances(p + probe, pts)  # at p, then with one parameter nudged per row
        r = D[0] / (2.0 * threshold)
        sw = np.sqrt(wts * np.where(np.abs(r) < 1.0, (1.0 - r * r) ** 2, 0.0)) / noise
        if np.count_nonzero(sw) < 5:
            return None
        R = np.hstack([D * sw, _eye_residuals(p + probe, prior)])
        J = ((R[1:] - R[0]) / steps[:, None]).T
        H, g, cost = J.T @ J, J.T @ R[0], float(R[0] @ R[0])
        moved = None
        for _ in range(4):
            try:
                q = p + np.linalg.solve(H + damping * np.diag(np.diag(H) + 1e-9), -g)
            except np.linalg.LinAlgError:
                return None
            rq = np.hstack([_signed_distances(q[None, :], pts)[0] * sw, _eye_residuals(q[None, :], prior)[0]])
            if q[2] > 0 and q[3] > 0 and float(rq @ rq) < cost:
                moved, p, damping = q - p, q, damping * 0.3
                break
            damping *= 10.0
        if moved is None or float(np.max(np.abs(moved[:4]))) < 1e-3:
            break
    out = normalize_ellipse(p[0], p[1], p[2], p[3], math.degrees(p[4]))
    return out if all(math.isfinite(v) for v in out) else None


def _params(e: Ellipse) -> FloatArray:
    """``e`` as a (1, 5) parameter row (cx, cy, a, b, angle_rad)."""
    return np.array([[e.cx, e.cy, e.a, e.b, math.radians(e.angle_deg)]])


def _signed_distances(P: FloatArray, pts: FloatArray) -> FloatArray:
    """First-order signed distances (px, positive outside) of the points to each ellipse
    ``P[k] = (cx, cy, a, b, angle_rad)`` (``a`` along the angle): shape (k, n)."""
    cx, cy, a, b, t = (P[:, i : i + 1] for i in range(5))
    c, s = np.cos(t), np.sin(t)
    dx, dy = pts[:, 0] - cx, pts[:, 1] - cy
    u, v = (c * dx + s * dy) / a, (-s * dx + c * dy) / b
    rho = np.sqrt(u * u + v * v)
    grad = np.sqrt((u / a) ** 2 + (v / b) ** 2) / np.maximum(rho, 1e-12)
    return (rho - 1.0) / np.maximum(grad, 1e-12)


def _eye_residuals(P: FloatArray, prior: _Prior) -> FloatArray:
    """The eye prior's pseudo-residuals (centre offset over its sigma) for each parameter row:
    shape (k, 2), or (k, 0) without an eye."""
    if prior.eye is None:
        return np.empty((len(P), 0))
    a, b = np.maximum(P[:, 2], P[:, 3]), np.minimum(P[:, 2], P[:, 3])
    minor = P[:, 4] + np.where(P[:, 2] >= P[:, 3], 0.5 * math.pi, 0.0)
    dx, dy = prior.eye_offset(P[:, 0], P[:, 1], a, b, minor)
    return np.stack([dx, dy], axis=1) / (prior.eye_sigma_frac * a)[:, None]


# ------------------------------------------------------------------------------------- video track


@dataclass(frozen=True)
class Track:
    """A video's iris track: a Kalman filter on five ellipse components (centre x, y, mean semi-axis, and the
    ellipticity vector ``(a - b) / 2 (cos 2 angle, sin 2 angle)``: all in px and continuous however the ellipse
    turns), the centre's with a rate that decays (an eye moves, then stops), each with its measurement noise
    estimated from the fits themselves.

    ``x`` holds (value, rate per s) per component, ``P`` their 2x2 covariances; ``scatter`` the last
    ``track_noise_frames`` normalised third differences of the components (the fits' scatter about a smooth
    motion: a steady or steadily speeding motion has none); ``recent`` the last three fits' (time, components);
    ``fits`` how many fits the track has taken."""

    t_s: float
    x: FloatArray
    P: FloatArray
    scatter: tuple[FloatArray, ...]
    recent: tuple[tuple[float, FloatArray], ...]
    fits: int = 1

    @property
    def ellipse(self) -> Ellipse:
        return components_ellipse(self.x[:, 0])

    @property
    def noise_px(self) -> FloatArray:
        """Each component's measurement noise (standard deviation, px): the median third difference scaled to a
        normal spread, so one odd fit or one step of the eye does not count; 0 until three are known."""
        if len(self.scatter) < 3:
            return np.zeros(5)
        return 1.4826 * np.median(np.stack(self.scatter), axis=0)


def ellipse_components(e: Ellipse) -> FloatArray:
    """(cx, cy, (a + b) / 2, (a - b) / 2 cos 2t, (a - b) / 2 sin 2t), t the angle of the ``a`` axis."""
    t = math.radians(2.0 * e.angle_deg)
    h = (e.a - e.b) / 2.0
    return np.array([e.cx, e.cy, (e.a + e.b) / 2.0, h * math.cos(t), h * math.sin(t)])


def components_ellipse(z: FloatArray) -> Ellipse:
    """The inverse of :func:`ellipse_components` (a >= b, angle in [0, 180))."""
    h = float(math.hypot(z[3], z[4]))
    m = max(float(z[2]), h + 1e-6)
    return normalize_ellipse(float(z[0]), float(z[1]), m + h, m - h, math.degrees(math.atan2(z[4], z[3])) / 2.0)


def fading_best(value: float, set_s: float, t_s: float, memory_s: float) -> float:
    """``value`` (set at ``set_s``) faded to half per ``memory_s`` by ``t_s``; ``memory_s`` 0: as it is (then
    :func:`track_reference` replaces it with each new value rather than keeping the best)."""
    if memory_s <= 0.0:
        return value
    return value * 0.5 ** (max(t_s - set_s, 0.0) / memory_s)


def track_reference(reference: tuple[float, float], confidence: float, t_s: float,
                    cfg: FitConfig) -> tuple[float, float]:
    """The track's reference confidence (value, set at s) after a fit of ``confidence`` at ``t_s`` joined it: the
    better of that fit's and the faded reference (``track_keep_memory_s``; 0: that fit's)."""
    if cfg.track_keep_memory_s <= 0.0:
        return confidence, t_s
    return max(confidence, fading_best(*reference, t_s, cfg.track_keep_memory_s)), t_s


def fit_support(fit: FitResult, rays: int) -> float:
    """The share of the fit's edge rays that found an inlier edge (0..1): how much of the limbus it saw."""
    return min(max(fit.inliers / rays, 0.0), 1.0) if rays > 0 else 0.0


def centre_precision_px(fit: FitResult) -> float | None:
    """The fit's own centre precision: its edge residual over the root of half its inliers (None without any)."""
    return fit.residual_px * math.sqrt(2.0 / fit.inliers) if fit.inliers > 0 else None


def track_start(e: Ellipse, t_s: float) -> Track:
    """A new track at the fit ``e``: its position as measured, its rate unknown (about a semi-axis per s)."""
    z = ellipse_components(e)
    x = np.stack([z, np.zeros(5)], axis=1)
    P = np.tile(np.diag([0.0, max(z[2], 1.0) ** 2]), (5, 1, 1))
    P[2:, 1, 1] = 0.0  # the shape has no rate (see track_update)
    return Track(t_s, x, P, (), ((t_s, z),))


def _transition(dt: float, cfg: FitConfig) -> FloatArray:
    """The rate decays with time constant ``track_rate_decay_s``: it carries a value ``tau (1 - exp(-dt / tau))``."""
    keep = math.exp(-dt / cfg.track_rate_decay_s)
    return np.array([[1.0, cfg.track_rate_decay_s * (1.0 - keep)], [0.0, keep]])


def track_predict(track: Track, t_s: float, cfg: FitConfig) -> Ellipse:
    """The track's ellipse extrapolated to ``t_s``."""
    F = _transition(max(t_s - track.t_s, 0.0), cfg)
    return components_ellipse(track.x @ F[0])


def track_agrees(e: Ellipse, ref: Ellipse, cfg: FitConfig, spread_px: float = 0.0) -> bool:
    """``e`` is the same iris as ``ref``: its centre within ``track_gate_frac`` of ``ref``'s major semi-axis
    or ``track_gate_sigmas`` x ``spread_px`` (the track's expected scatter of a fit's centre), whichever is
    more, and its mean semi-axis within ``track_size_gate`` (relative)."""
    size = (ref.a + ref.b) / 2.0
    gate = max(cfg.track_gate_frac * ref.a, cfg.track_gate_sigmas * spread_px)
    return (math.hypot(e.cx - ref.cx, e.cy - ref.cy) <= gate
            and abs((e.a + e.b) / 2.0 / size - 1.0) <= cfg.track_size_gate)


def size_jumped(e: Ellipse, ref: Ellipse, cfg: FitConfig) -> bool:
    """``e``'s major semi-axis differs from ``ref``'s by more than ``track_size_jump`` of it: not the same iris a
    frame later (the major axis changes only with the eye's distance; a turn of the eye changes the minor one)."""
    return cfg.track_size_jump > 0 and abs(e.a / max(ref.a, 1e-9) - 1.0) > cfg.track_size_jump


def track_spread(track: Track, t_s: float, cfg: FitConfig) -> float:
    """The expected distance (rms, px) of a fit's centre at ``t_s`` from the track's prediction: the fits' own
    scatter and the prediction's uncertainty."""
    F = _transition(max(t_s - track.t_s, 0.0), cfg)
    var = [float(F[0] @ track.P[k] @ F[0]) for k in (0, 1)]
    return math.sqrt(var[0] + var[1] + float(np.sum(track.noise_px[:2] ** 2)))


def track_update(track: Track, e: Ellipse, t_s: float, cfg: FitConfig, confidence: float = 0.0,
                 precision_px: float | None = None, support: float = 0.0) -> Track:
    """The track after the fit ``e`` at ``t_s`` (which agrees with it) of confidence ``confidence``.

    Each component's measurement noise is the fits' own scatter (:attr:`Track.noise_px`): a fit's difference from
    the parabola through the three before it (their Lagrange extrapolation), over ``sqrt(1 + sum L_i^2)``, is
    white noise of the fits' spread, and zero for a steady or steadily speeding motion, so a renderer's or a
    clear view's fits (hundredths of a pixel) pass through at once, and a partly hidden limbus's (pixels) is
    smoothed. The process noise is an acceleration of ``track_accel_frac`` mean semi-axes per s^2
    and a random walk of ``track_walk_frac`` mean semi-axes per sqrt(s). A confident fit (at least
    ``track_jump_confidence``) further from the prediction than ``track_snap_sigmas`` x its expected spread (the
    eye sped up, or stopped, faster than the filter assumes) is taken as it is: a clear view is not smoothed into
    a lag. A clear view's fit (``support`` of the limbus at least ``track_clear_support``, confidence at least
    ``track_jump_confidence``) of centre precision ``precision_px`` (its own: residual over the root of its inliers)
    has that as its centre's noise, if less than the recent fits' scatter, which the eye's own stops and starts
    inflate."""
    z = ellipse_components(e)
    dt = max(t_s - track.t_s, 0.0)  # 0: the same instant again (a repeated frame)
    scatter = track.scatter
    if len(track.recent) == 3 and dt > 0:
        ts = [t for t, _ in track.recent]
        if ts[0] < ts[1] < ts[2]:
            L = [math.prod((t_s - ts[j]) / (ts[i] - ts[j]) for j in range(3) if j != i) for i in range(3)]
            pred = sum(li * zi for li, (_, zi) in zip(L, track.recent, strict=True))
            dd = np.abs(z - pred) / math.sqrt(1.0 + sum(li * li for li in L))
            scatter = (*scatter, dd)[-cfg.track_noise_frames:]
    F = _transition(dt, cfg)
    x = track.x @ F.T
    size = max(float(x[2, 0]), 1.0)
    G = np.array([dt * dt / 2.0, dt])
    P = F @ track.P @ F.T + (cfg.track_accel_frac * size) ** 2 * np.outer(G, G)
    # and a random walk of the value: fits steadier than it (a render's, a clear view's) pass through unsmoothed
    P[:, 0, 0] += (cfg.track_walk_frac * size) ** 2 * dt
    R = Track(t_s, x, P, scatter, track.recent).noise_px ** 2 + 1e-12
    if precision_px is not None and support >= cfg.track_clear_support and confidence >= cfg.track_jump_confidence:
        R[:2] = np.minimum(R[:2], precision_px ** 2 + 1e-12)  # the centre of a clear view's fit: as it measured
    # the first fits were taken before their scatter was known: the track's value is no surer than their mean
    P[:, 0, 0] = np.maximum(P[:, 0, 0], R / track.fits)
    K = P[:, :, 0] / (P[:, 0, 0] + R)[:, None]
    innov = z - x[:, 0]
    if confidence >= cfg.track_jump_confidence and np.any(
            np.abs(innov[:2]) > cfg.track_snap_sigmas * np.sqrt(P[:2, 0, 0] + R[:2])):
        x[:, 0] = z
        P[:, 0, 0] = R
        P[:, 0, 1] = P[:, 1, 0] = 0.0
    else:
        x = x + K * innov[:, None]
        P = P - K[:, :, None] * P[:, None, 0, :]
    # the shape has no rate: read from scattered fits of a partly hidden limbus it would carry the shape away (it
    # follows a turning eye through the random walk and the fits)
    x[2:, 1] = 0.0
    P[2:, 0, 1] = P[2:, 1, 0] = P[2:, 1, 1] = 0.0
    recent = (*track.recent, (t_s, z))[-3:] if dt > 0 else track.recent
    return Track(t_s, x, P, scatter, recent, track.fits + 1)


# ----------------------------------------------------------------------------------- conic fitting


def _normalizer(pts: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Points moved to their mean and scaled to unit RMS radius, and the 3x3 transform used."""
    mean = pts.sum(axis=0) / len(pts)
    scale = math.sqrt(float(np.sum((pts - mean) ** 2)) / len(pts)) or 1.0
    T = np.array([[1.0 / scale, 0.0, -mean[0] / scale], [0.0, 1.0 / scale, -mean[1] / scale], [0.0, 0.0, 1.0]])
    return (pts - mean) / scale, T


def _design(p: FloatArray) -> FloatArray:
    x, y = p[:, 0], p[:, 1]
    return np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=1)


def _fit_conic(pts: FloatArray, weights: FloatArray) -> FloatArray | None:
    """Weighted direct least-squares ellipse (Fitzgibbon, in Halir & Flusser's stable form):
    the 3x3 conic matrix in the points' coordinates, or None if degenerate."""
    if len(pts) < 5:
        return None
    p, T = _normalizer(pts)
    D = _design(p)
    S = D.T @ (weights[:, None] * D)
    S1, S2, S3 = S[:3, :3], S[:3, 3:], S[3:, 3:]
    try:
        Tm = -np.linalg.solve(S3, S2.T)
    except np.linalg.LinAlgError:
        return None
    M = S1 + S2 @ Tm
    _, evecs = np.linalg.eig(np.array([M[2] / 2.0, -M[1], M[0] / 2.0]))
    evecs = np.real(evecs)
    idx = np.flatnonzero(4.0 * evecs[0] * evecs[2] - evecs[1] ** 2 > 0)
    if idx.size == 0:
        return None
    A, B, C = evecs[:, idx[0]]
    D_, E, F = Tm @ evecs[:, idx[0]]
    conic = np.array([[A, B / 2, D_ / 2], [B / 2, C, E / 2], [D_ / 2, E / 2, F]])
    return T.T @ conic @ T


def _conics_through(q: FloatArray) -> FloatArray:
    """Conic coefficients (A, B, C, D, E, F) through each set of 5 points ``q`` (H, 5, 2): the
    member of the pencil of the line pairs (12)(34) and (13)(24) that passes through point 5.
    Repeated points give the zero conic (no ellipse)."""
    x, y = q[:, :, 0], q[:, :, 1]

    def line(i: int, j: int) -> tuple[FloatArray, FloatArray, FloatArray]:  # l . (x, y, 1) = 0
        return y[:, i] - y[:, j], x[:, j] - x[:, i], x[:, i] * y[:, j] - x[:, j] * y[:, i]

    def at5(m: tuple[FloatArray, FloatArray, FloatArray]) -> FloatArray:
        return m[0] * x[:, 4] + m[1] * y[:, 4] + m[2]

    def pair(m: tuple[FloatArray, ...], n: tuple[FloatArray, ...]) -> FloatArray:  # sym(m n^T)
        return np.stack([m[0] * n[0], m[0] * n[1] + m[1] * n[0], m[1] * n[1],
                         m[0] * n[2] + m[2] * n[0], m[1] * n[2] + m[2] * n[1], m[2] * n[2]], axis=1)

    l12, l34, l13, l24 = line(0, 1), line(2, 3), line(0, 2), line(1, 3)
    f1, f2 = at5(l12) * at5(l34), at5(l13) * at5(l24)
    return f2[:, None] * pair(l12, l34) - f1[:, None] * pair(l13, l24)


def _ransac_conic(pts: FloatArray, wts: FloatArray, threshold: float, iterations: int, prior: _Prior,
                  rng: np.random.Generator) -> NDArray[np.bool_] | None:
    """Inlier mask of the best 5-point ellipse hypothesis that the prior admits (weighted MSAC),
    or None.

    A hypothesis is the conic through 5 random points; distances are first order (Sampson)."""
    n = len(pts)
    if n < 5:
        return None
    p, T = _normalizer(pts)
    scale = 1.0 / T[0, 0]
    thr = threshold / scale
    D = _design(p)
    theta = _conics_through(p[rng.integers(0, n, (iterations, 5))])
    cx, cy, a, b, minor = _conic_params(theta)
    mean = pts.sum(axis=0) / n
    ok = prior.admits(cx * scale + mean[0], cy * scale + mean[1], a * scale, b * scale, minor)
    if not ok.any():
        return None
    theta = theta[ok]
    A, B, C, Dd, E = theta[:, 0], theta[:, 1], theta[:, 2], theta[:, 3], theta[:, 4]
    x, y = p[:, 0:1], p[:, 1:2]
    with np.errstate(divide="ignore", invalid="ignore"):
        dist = np.abs(D @ theta.T) / np.hypot(2.0 * A * x + B * y + Dd, B * x + 2.0 * C * y + E)
    dist = np.nan_to_num(dist, nan=np.inf)
    best = int(np.argmin(wts @ (np.minimum(dist, thr) ** 2 - thr * thr)))
    return (dist[:, best] < thr) & (wts > 0)


def _conic_params(theta: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Centre, semi-axes (a >= b) and minor-axis angle (rad) of the conics
    ``A x^2 + B xy + C y^2 + D x + E y + F = 0`` in the rows of ``theta``; NaN where a row is
    not a real ellipse."""
    A, B, C, D, E, F = theta.T
    with np.errstate(divide="ignore", invalid="ignore"):
        den = B * B - 4.0 * A * C
        x0 = (2.0 * C * D - B * E) / den
        y0 = (2.0 * A * E - B * D) / den
        f0 = A * x0 * x0 + B * x0 * y0 + C * y0 * y0 + D * x0 + E * y0 + F
        root = np.sqrt(((A - C) / 2.0) ** 2 + (B / 2.0) ** 2)
        q1, q2 = -f0 / ((A + C) / 2.0 + root), -f0 / ((A + C) / 2.0 - root)
        real = (den < 0) & (q1 > 0) & (q2 > 0)
        a = np.where(real, np.sqrt(np.maximum(q1, q2)), np.nan)
        b = np.where(real, np.sqrt(np.minimum(q1, q2)), np.nan)
    # the eigenvector of the larger eigenvalue (A + C)/2 + root lies at this angle: the minor
    # axis when the quadratic part is positive definite, the major one when it is negative
    minor = 0.5 * np.arctan2(B, A - C) + np.where(A + C > 0, 0.0, 0.5 * math.pi)
    return x0, y0, a, b, minor


def _conic_ellipse(conic: FloatArray | None) -> Ellipse | None:
    """The shared geometry's ellipse of a conic matrix, or None if it is not a real ellipse."""
    if conic is None or not np.all(np.isfinite(conic)):
        return None
    try:
        e = conic_to_ellipse(conic)
    except (ValueError, np.linalg.LinAlgError):
        return None
    return e if all(math.isfinite(v) for v in e) and e.b > 0 else None

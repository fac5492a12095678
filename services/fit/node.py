"""The fit stage as a state machine: one IrisFit out for every Regions in, so downstream sees
every frame (``found=False`` with a reason when there is no iris box, bad input, or no fit).

A stream's fits are tracked (:class:`services.fit.core.Track`): a fit that agrees with the track's prediction
updates it and the track's filtered ellipse is reported; one that does not (an eye's jump, or an instrument's
edge taken for the limbus) is reported at once only if it is confident (``track_jump_confidence``) and of the
track's size (``track_size_jump``: an iris does not grow or shrink between frames), otherwise not found
(``unconfirmed_jump``) until ``track_confirm_frames`` consecutive fits agree with it: a lost frame rather than a
wrong track. Without a recent track (the first frame, or ``track_max_age_s`` after the last fit)
the fit starts a new one. The track's prediction starts the next frame's search while it is recent."""

from __future__ import annotations

import collections
import logging
from dataclasses import replace

import cv2
import numpy as np

from schemas import Box, Crop, EllipseMsg, IrisFit, Message, Regions
from services.common.geometry import Ellipse
from services.fit.config import FitConfig
from services.fit.core import (
    BoxPx,
    FitInputError,
    FitResult,
    Image,
    Track,
    centre_precision_px,
    fading_best,
    fit_iris,
    fit_support,
    size_jumped,
    track_agrees,
    track_predict,
    track_reference,
    track_spread,
    track_start,
    track_update,
)

log = logging.getLogger("irisnav.fit")

IRIS_LABEL = "iris"
SCLERA_LABEL = "sclera"


class FitNode:
    """``handle("regions", Regions)`` -> ``[("iris", IrisFit)]`` with the input's header."""

    def __init__(self, config: FitConfig | None = None) -> None:
        self.config = config if config is not None else FitConfig()
        self.config.validate()
        self.counters: collections.Counter[str] = collections.Counter()
        self._track: Track | None = None  # the stream's iris track
        self._pending: tuple[Ellipse, float, int] | None = None  # a jump or start awaiting confirmation: fit, t, count
        self._track_confidence = (0.0, 0.0)  # the track's reference confidence and when it was set (s)

    def handle(self, topic: str, msg: Message, now_ns: int) -> list[tuple[str, Message]]:
        if topic != "regions":
            self.counters[f"ignored.{topic}"] += 1
            return []
        if not isinstance(msg, Regions):
            self._reject(msg, "wrong_type", f"expected Regions on 'regions', got {type(msg).__name__}")
            return []
        self.counters["received.regions"] += 1
        result = self._tracked(self._fit(msg), msg.header.stamp_ns * 1e-9)
        self.counters["published.iris"] += 1
        self.counters["found" if result.found else f"not_found.{result.reason}"] += 1
        return [("iris", _to_message(msg, result, self.config.rays))]

    def _fit(self, msg: Regions) -> FitResult:
        iris = _first(msg.boxes, IRIS_LABEL)
        if iris is None:
            return FitResult(found=False, reason="no_iris_box")
        try:
            iris.validate()
        except ValueError as exc:
            return self._reject(msg, "bad_box", str(exc))
        sclera = _first(msg.boxes, SCLERA_LABEL)
        sclera_box: BoxPx | None = None
        if sclera is not None:
            try:
                sclera.validate()
                sclera_box = _xyxy(sclera)
            except ValueError as exc:
                self._reject(msg, "bad_sclera_box", f"{exc} (fitting without it)")
        if msg.crop is None:
            return self._reject(msg, "no_crop", "regions carry an iris box but no crop")
        try:
            pixels = _pixels(msg.crop)
            previous = self._previous(msg.header.stamp_ns)
            return fit_iris(pixels, (msg.crop.x0, msg.crop.y0), _xyxy(iris), sclera_box, self.config, previous,
                            self._reference(msg.header.stamp_ns * 1e-9) if previous is not None else 0.0,
                            box_score=iris.score)
        except FitInputError as exc:
            return self._reject(msg, exc.reason, str(exc))
        except (ValueError, cv2.error, np.linalg.LinAlgError) as exc:  # a bug, but never a crash
            return self._reject(msg, "fit_error", f"{type(exc).__name__}: {exc}", exc_info=True)

    def _reference(self, t_s: float) -> float:
        """The confidence the track is held to at ``t_s``: its recent best, faded (``track_keep_memory_s``)."""
        return fading_best(*self._track_confidence, t_s, self.config.track_keep_memory_s)

    def _previous(self, stamp_ns: int) -> Ellipse | None:
        """The track's prediction if the track is recent (a video: it starts this frame's search)."""
        track = self._recent(stamp_ns * 1e-9)
        return None if track is None else track_predict(track, stamp_ns * 1e-9, self.config)

    def _recent(self, t_s: float) -> Track | None:
        """The track unless it is older than ``track_max_age_s`` or newer than ``t_s`` (a new stream)."""
        if self._track is None or not 0.0 <= t_s - self._track.t_s <= self.config.track_max_age_s:
            return None
        return self._track

    def _tracked(self, result: FitResult, t_s: float) -> FitResult:
        """The fit as reported given the track (which it updates, starts or leaves): see the module's doc."""
        cfg = self.config
        track = self._recent(t_s)
        if track is None:
            self._track = None
        if self._pending is not None and not 0.0 < t_s - self._pending[1] <= cfg.track_max_age_s:
            self._pending = None
        if not result.found or result.ellipse is None:
            return result
        e = result.ellipse
        predicted = None if track is None else track_predict(track, t_s, cfg)
        if track is not None and predicted is not None and track_agrees(e, predicted, cfg,
                                                                         track_spread(track, t_s, cfg)):
            self._track = track_update(track, e, t_s, cfg, result.confidence, centre_precision_px(result),
                                       fit_support(result, cfg.rays))
            self._pending = None
            self._track_confidence = track_reference(self._track_confidence, result.confidence, t_s, cfg)
            return replace(result, ellipse=self._track.ellipse) if cfg.track_smoothing else result
        count = 1
        if self._pending is not None and track_agrees(e, self._pending[0], cfg):
            count = self._pending[2] + 1
        # an iris does not change its size from one frame to the next (its major axis is its distance's: 15 % in
        # a frame at 30 fps is 1 m/s): a fit that did (a pupil or a lid's arc in a blink, an instrument's edge) is
        # confirmed by the next frames however confident it is
        resized = predicted is not None and size_jumped(e, predicted, cfg)
        confident = result.confidence >= cfg.track_jump_confidence and not resized
        if track is None or confident or count >= cfg.track_confirm_frames:
            self._track, self._pending, self._track_confidence = track_start(e, t_s), None, (result.confidence, t_s)
            self.counters["track.started" if track is None else "track.jumped"] += 1
            return result
        self._pending = (e, t_s, count)
        return replace(result, found=False, reason="unconfirmed_jump")

    def _reject(self, msg: Message, reason: str, detail: str, exc_info: bool = False) -> FitResult:
        self.counters[f"rejected.{reason}"] += 1
        log.warning("seq %d: rejected regions (%s): %s", msg.header.seq, reason, detail, exc_info=exc_info)
        return FitResult(found=False, reason=reason)


def _first(boxes: tuple[Box, ...], label: str) -> Box | None:
    """The best box of a class: detect lists boxes best first per class."""
    return next((b for b in boxes if b.label.lower() == label), None)


def _xyxy(b: Box) -> BoxPx:
    return (b.x0, b.y0, b.x1, b.y1)


def _pixels(crop: Crop) -> Image:
    """The crop's pixels as an HxW (mono8) or HxWx3 (bgr8) array; FitInputError if malformed."""
    try:
        crop.validate()
    except ValueError as exc:
        raise FitInputError("bad_crop", str(exc)) from None
    channels = 3 if crop.encoding == "bgr8" else 1
    a = np.frombuffer(crop.data, dtype=np.uint8).reshape(crop.height, crop.width, channels)
    return a if channels == 3 else a[:, :, 0]


def _to_message(msg: Regions, r: FitResult, rays: int) -> IrisFit:
    e = r.ellipse if r.found else None
    return IrisFit(
        header=msg.header,
        found=r.found and e is not None,
        iris=None if e is None else EllipseMsg(e.cx, e.cy, e.a, e.b, e.angle_deg),
        sclera_center_px=r.sclera_center,
        inliers=r.inliers,
        residual_px=r.residual_px,
        confidence=r.confidence,
        reason=r.reason,
        support=fit_support(r, rays) if e is not None else 0.0,
    )

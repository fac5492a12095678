"""The fit stage as a state machine: one IrisFit out for every Regions in, so downstream sees
every frame (``found=False`` with a reason when there is no iris box, bad input, or no fit)."""

from __future__ import annotations

import collections
import logging

import cv2
import numpy as np

from schemas import Box, Crop, EllipseMsg, IrisFit, Message, Regions
from services.common.geometry import Ellipse
from services.fit.config import FitConfig
from services.fit.core import BoxPx, FitInputError, FitResult, Image, fit_iris

log = logging.getLogger("irisnav.fit")

IRIS_LABEL = "iris"
SCLERA_LABEL = "sclera"


class FitNode:
    """``handle("regions", Regions)`` -> ``[("iris", IrisFit)]`` with the input's header."""

    def __init__(self, config: FitConfig | None = None) -> None:
        self.config = config if config is not None else FitConfig()
        self.config.validate()
        self.counters: collections.Counter[str] = collections.Counter()
        self._last: tuple[Ellipse, int] | None = None  # the last found ellipse and its stamp (a video's track)

    def handle(self, topic: str, msg: Message, now_ns: int) -> list[tuple[str, Message]]:
        if topic != "regions":
            self.counters[f"ignored.{topic}"] += 1
            return []
        if not isinstance(msg, Regions):
            self._reject(msg, "wrong_type", f"expected Regions on 'regions', got {type(msg).__name__}")
            return []
        self.counters["received.regions"] += 1
        result = self._fit(msg)
        if result.found and result.ellipse is not None:
            self._last = (result.ellipse, msg.header.stamp_ns)
        self.counters["published.iris"] += 1
        self.counters["found" if result.found else f"not_found.{result.reason}"] += 1
        return [("iris", _to_message(msg, result))]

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
            return fit_iris(pixels, (msg.crop.x0, msg.crop.y0), _xyxy(iris), sclera_box, self.config,
                            self._previous(msg.header.stamp_ns))
        except FitInputError as exc:
            return self._reject(msg, exc.reason, str(exc))
        except (ValueError, cv2.error, np.linalg.LinAlgError) as exc:  # a bug, but never a crash
            return self._reject(msg, "fit_error", f"{type(exc).__name__}: {exc}", exc_info=True)

    def _previous(self, stamp_ns: int) -> Ellipse | None:
        """The last found ellipse if it is recent (a video: it starts this frame's search)."""
        if self._last is None or not 0 <= stamp_ns - self._last[1] <= self.config.track_max_age_s * 1e9:
            return None
        return self._last[0]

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


def _to_message(msg: Regions, r: FitResult) -> IrisFit:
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
    )

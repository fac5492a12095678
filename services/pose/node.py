"""The pose stage as a state machine: camera calibration + iris fits in, eye poses out (no I/O).

Every "iris" message gives exactly one "eye" message (tracked or not), with the fit's header, so
downstream sees every frame. Counters: ``received.<topic>``, ``published.eye``, ``tracked``,
``untracked.<reason>`` (``not_found``, ``no_calibration``) and ``rejected.<reason>`` for bad input
(``bad_ellipse``, ``outside_image``, ``too_small``, ``too_oblique``, ``degenerate``, ``bad_sclera``,
``bad_calibration``, ``wrong_type``, ``unknown_topic``).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from schemas import CameraCalibration, EllipseMsg, EyePose, IrisFit, Message
from services.common.geometry import Ellipse, FloatArray, angle_between_deg
from services.pose.config import PoseConfig
from services.pose.core import (
    AmbiguityState,
    CirclePose,
    PoseError,
    PoseFilterState,
    exact_pose,
    filter_pose,
    implied_eyeball_center,
    paper_pose,
    pose_confidence,
    predict_pose,
    track_ambiguity,
    undistort_ellipse,
    undistort_point,
)

log = logging.getLogger("irisnav.pose")
T = TypeVar("T")

LOG_EVERY = 100  # a repeated rejection reason is logged at its 1st, 100th, 200th... occurrence
DISTORTION_MODELS = ("plumb_bob", "rational_polynomial")
OPENCV_D_LENGTHS = (0, 4, 5, 8, 12, 14)


class Rejected(ValueError):
    """An input the node refuses; ``reason`` is the countable label."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


@dataclass(frozen=True)
class Camera:
    K: FloatArray
    D: FloatArray
    width: int
    height: int

    @property
    def distorted(self) -> bool:
        return bool(np.any(self.D != 0.0))

    def same_as(self, other: Camera) -> bool:
        return (self.width, self.height) == (other.width, other.height) and bool(
            np.array_equal(self.K, other.K) and np.array_equal(self.D, other.D))


class PoseNode:
    """``handle("camera_info", CameraCalibration)`` -> []; ``handle("iris", IrisFit)`` -> [("eye", EyePose)]."""

    def __init__(self, config: PoseConfig | None = None) -> None:
        self.config = config if config is not None else PoseConfig()
        self.config.validate()
        self.counters: Counter[str] = Counter()
        self._filter_params = self.config.filter_params()
        self._camera: Camera | None = None
        self._filter: PoseFilterState | None = None  # kept even with filter_enabled=False: history
        self._ambiguity: AmbiguityState | None = None
        self._ambiguity_params = self.config.ambiguity_params()

    def handle(self, topic: str, msg: Message, now_ns: int) -> list[tuple[str, Message]]:
        self.counters[f"received.{topic}"] += 1
        if topic == "camera_info" and isinstance(msg, CameraCalibration):
            self._set_camera(msg)
            return []
        if topic == "iris" and isinstance(msg, IrisFit):
            out = self._eye_pose(msg)
            self.counters["published.eye"] += 1
            return [("eye", out)]
        reason = "wrong_type" if topic in ("camera_info", "iris") else "unknown_topic"
        self._reject(Rejected(reason, f"topic {topic!r} got {type(msg).__name__}"))
        return []

    # ------------------------------------------------------------------ calibration

    def _set_camera(self, msg: CameraCalibration) -> None:
        try:
            camera = _camera_from(msg)
        except Rejected as exc:
            self._reject(exc)
            return
        if self._camera is None or not self._camera.same_as(camera):
            # capture repeats camera_info every N frames: only a new calibration restarts the history
            self._filter = None
            self._ambiguity = None
        self._camera = camera

    # ------------------------------------------------------------------ iris -> eye

    def _eye_pose(self, msg: IrisFit) -> EyePose:
        sclera = self._sclera(msg)
        if not msg.found or msg.iris is None:
            return self._untracked(msg, None, sclera, "not_found")
        try:
            ellipse = _checked_ellipse(msg.iris)
        except Rejected as exc:
            self._reject(exc)
            return self._untracked(msg, None, sclera, None)
        if self._camera is None:
            return self._untracked(msg, msg.iris, sclera, "no_calibration")
        try:
            return self._solve(msg, ellipse, sclera, self._camera)
        except Rejected as exc:
            self._reject(exc)
            return self._untracked(msg, msg.iris, sclera, None)

    def _solve(self, msg: IrisFit, ellipse: Ellipse, sclera: tuple[float, float] | None, cam: Camera) -> EyePose:
        cfg = self.config
        _check_in_image(ellipse, cam, cfg)
        sclera_und = sclera
        if cfg.undistort and cam.distorted:
            ellipse = _pose_step(undistort_ellipse, ellipse, cam.K, cam.D)
            sclera_und = undistort_point(sclera, cam.K, cam.D) if sclera is not None else None
        solve = exact_pose if cfg.method == "exact" else paper_pose
        candidates = _pose_step(solve, ellipse, cam.K, cfg.iris_radius_mm)
        t_s = msg.header.stamp_ns * 1e-9
        history = self._recent_history(t_s)
        choice, self._ambiguity = track_ambiguity(self._ambiguity, candidates, sclera_und, cam.K, ellipse.a, t_s,
                                                  self._ambiguity_params)
        raw = choice.pose
        predicted = predict_pose(history, t_s) if history else None
        jump_mm = float(np.linalg.norm(raw.center - predicted.center)) if predicted else None
        jump_deg = angle_between_deg(raw.normal, predicted.normal) if predicted else None
        pose = self._update_filter(raw, t_s)
        confidence = pose_confidence(msg.confidence, choice, cfg.frontal_deg, jump_mm, jump_deg,
                                     cfg.consistency_mm, cfg.consistency_deg)
        eyeball = implied_eyeball_center(pose.center, pose.normal, cfg.eyeball_radius_mm, cfg.iris_radius_mm)
        self.counters["tracked"] += 1
        return EyePose(
            header=msg.header, tracked=True, center_mm=_vec3(pose.center), normal=_vec3(pose.normal),
            eyeball_center_mm=_vec3(eyeball), confidence=confidence, iris=msg.iris,
            sclera_center_px=sclera, method=cfg.method, ambiguity=choice.rule,
        )

    def _sclera(self, msg: IrisFit) -> tuple[float, float] | None:
        s = msg.sclera_center_px
        if s is None:
            return None
        if len(s) != 2 or not all(math.isfinite(v) for v in s):
            self._reject(Rejected("bad_sclera", f"sclera_center_px {s} is not a finite (u, v); ignored"))
            return None
        return float(s[0]), float(s[1])

    def _recent_history(self, t_s: float) -> PoseFilterState | None:
        """The filter state if it is recent enough for continuity and prediction."""
        h = self._filter
        if h is None or not 0.0 < t_s - h.center.t_s <= self.config.continuity_timeout_s:
            return None
        return h

    def _update_filter(self, raw: CirclePose, t_s: float) -> CirclePose:
        """Feed the filter; return its output, or ``raw`` when smoothing is off."""
        self._filter, restarted = filter_pose(self._filter, raw.center, raw.normal, t_s, self._filter_params)
        if restarted:
            self.counters["filter_reset"] += 1
        if not self.config.filter_enabled:
            return raw
        return CirclePose(center=self._filter.center.x, normal=self._filter.unit_normal)

    # ------------------------------------------------------------------ outputs and counting

    def _untracked(self, msg: IrisFit, iris: EllipseMsg | None, sclera: tuple[float, float] | None,
                   reason: str | None) -> EyePose:
        """A tracked=False pose carrying the (valid) fit for display; counts ``untracked.<reason>``."""
        if reason is not None:
            self.counters[f"untracked.{reason}"] += 1
        return EyePose(header=msg.header, tracked=False, iris=iris, sclera_center_px=sclera,
                       method=self.config.method)

    def _reject(self, exc: Rejected) -> None:
        key = f"rejected.{exc.reason}"
        self.counters[key] += 1
        n = self.counters[key]
        level = logging.WARNING if n == 1 or n % LOG_EVERY == 0 else logging.DEBUG
        log.log(level, "rejected %s (#%d): %s", exc.reason, n, exc)


def _camera_from(msg: CameraCalibration) -> Camera:
    try:
        msg.validate()
    except ValueError as exc:
        raise Rejected("bad_calibration", f"camera_info: {exc}") from exc
    D = np.asarray(msg.D, dtype=np.float64)
    if np.any(D != 0.0) and (msg.distortion_model not in DISTORTION_MODELS or len(D) not in OPENCV_D_LENGTHS):
        raise Rejected("bad_calibration",
                       f"camera_info: distortion_model {msg.distortion_model!r} with {len(D)} coefficients "
                       f"is not supported (use {', '.join(DISTORTION_MODELS)})")
    K = np.asarray(msg.K, dtype=np.float64).reshape(3, 3)
    return Camera(K=K, D=D, width=msg.width, height=msg.height)


def _pose_step(fn: Callable[..., T], *args: Any) -> T:
    """Run a core step; its PoseError becomes a counted "degenerate" rejection."""
    try:
        return fn(*args)
    except PoseError as exc:
        raise Rejected("degenerate", f"{fn.__name__}{args[:1]}: {exc}") from exc


def _checked_ellipse(m: EllipseMsg) -> Ellipse:
    try:
        m.validate()
    except ValueError as exc:
        raise Rejected("bad_ellipse", str(exc)) from exc
    return Ellipse(m.cx, m.cy, m.a, m.b, m.angle_deg)


def _check_in_image(e: Ellipse, cam: Camera, cfg: PoseConfig) -> None:
    slack = e.a + cfg.max_outside_px
    if not (-slack <= e.cx <= cam.width - 1 + slack and -slack <= e.cy <= cam.height - 1 + slack):
        raise Rejected("outside_image", f"ellipse centre ({e.cx:.1f}, {e.cy:.1f}) with a={e.a:.1f} lies outside "
                                        f"the {cam.width}x{cam.height} image")
    if e.a > math.hypot(cam.width, cam.height):
        raise Rejected("outside_image", f"ellipse a={e.a:.1f} px is larger than the image")
    if e.b < cfg.min_minor_px:
        raise Rejected("too_small", f"ellipse b={e.b:.2f} px is below min_minor_px={cfg.min_minor_px}")
    tilt = math.degrees(math.acos(min(1.0, e.b / e.a)))
    if tilt > cfg.max_tilt_deg:
        raise Rejected("too_oblique", f"ellipse b/a={e.b / e.a:.3f} ({tilt:.1f} deg) exceeds max_tilt_deg="
                                      f"{cfg.max_tilt_deg}")


def _vec3(v: FloatArray) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])

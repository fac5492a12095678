"""The pose stage as a state machine: camera calibration + iris fits (+ the arm's camera pose) in, eye poses
out (no I/O).

Every "iris" message gives exactly one "eye" message (tracked or not), with the fit's header, so
downstream sees every frame. The one estimator of the gaze: the ellipse's two solutions, the sclera centre
and the eyeball centre (tracked in the robot base when ``arm/state`` reports the camera's pose, where it stays
put while the camera moves; else in the camera's frame) resolve the ambiguity; the reported normal fuses the
ellipse's normal with the direction from the tracked eyeball centre (best near frontal views, where the
ellipse hardly tells its tilt); the filter runs in that world frame, so a moving camera adds no lag.

Counters: ``received.<topic>``, ``published.eye``, ``tracked``,
``untracked.<reason>`` (``not_found``, ``no_calibration``, ``low_confidence``, ``ambiguous``, ``gaze_disagree``) and
``rejected.<reason>`` for bad input
(``bad_ellipse``, ``outside_image``, ``too_small``, ``too_oblique``, ``degenerate``, ``bad_sclera``,
``bad_calibration``, ``bad_arm_state``, ``wrong_type``, ``unknown_topic``); ``gaze.fused`` / ``gaze.disagree``
count frames whose normal took the eyeball centre in, or where the two disagreed (the normal alone is used and
the confidence halved; untracked where the normal is the less sure, see ``PoseConfig.untrack_unresolved``),
``world_changed`` restarts of the history when the camera's pose came or went.
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, TypeVar

import numpy as np

from schemas import ArmState, CameraCalibration, EllipseMsg, EyePose, IrisFit, Message
from services.common.geometry import Ellipse, FloatArray, angle_between_deg
from services.common.transforms import BadPose, checked_pose_from_msg
from services.pose.config import PoseConfig
from services.pose.core import (
    AmbiguityState,
    CirclePose,
    Eyeball,
    Gaze,
    PoseError,
    PoseFilterState,
    Residuals,
    axis_sigma_px,
    camera_pose_at,
    centre_biased,
    coin_flip,
    exact_pose,
    filter_pose,
    fuse_gaze,
    gaze_confidence,
    implied_eyeball_center,
    limbus_settled,
    paper_pose,
    partly_seen_sigma,
    pose_confidence,
    predict_pose,
    relative_support,
    temporal_consistency,
    to_camera,
    track_ambiguity,
    undistort_ellipse,
    undistort_point,
    update_residuals,
)

log = logging.getLogger("irisnav.pose")
T = TypeVar("T")

#: the untracked reason of a pose whose iris is found but whose two gazes nothing tells apart (see core.coin_flip)
AMBIGUOUS = "ambiguous"
GAZE_DISAGREE = "gaze_disagree"
GAZE_ONLY = (AMBIGUOUS, GAZE_DISAGREE)
"""untracked reasons that leave the iris found: only the gaze is in doubt"""
LOG_EVERY = 100  # a repeated rejection reason is logged at its 1st, 100th, 200th... occurrence
DISTORTION_MODELS = ("plumb_bob", "rational_polynomial")
OPENCV_D_LENGTHS = (0, 4, 5, 8, 12, 14)
CAMERA_HISTORY = 512  # arm/state camera poses kept (4 s at 125 Hz)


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
    """``handle("camera_info", CameraCalibration)`` -> []; ``handle("arm/state", ArmState)`` -> [];
    ``handle("iris", IrisFit)`` -> [("eye", EyePose)]."""

    def __init__(self, config: PoseConfig | None = None) -> None:
        self.config = config if config is not None else PoseConfig()
        self.config.validate()
        self.counters: Counter[str] = Counter()
        self._filter_params = self.config.filter_params()
        self._camera: Camera | None = None
        self._filter: PoseFilterState | None = None  # kept even with filter_enabled=False: history
        self._ambiguity: AmbiguityState | None = None
        self._ambiguity_params = self.config.ambiguity_params()
        self._eyeball_params = self.config.eyeball_params()
        self._cameras: deque[tuple[int, FloatArray]] = deque(maxlen=CAMERA_HISTORY)  # (stamp_ns, T_base_cam)
        self._world: str | None = None  # the frame the history is kept in: "base" or "camera"
        self._disagree_since: float | None = None  # stamp (s) of the first of the unresolved poses in a row
        self._residuals: Residuals | None = None  # the normals against the tracked centre's direction, averaged
        self._support: tuple[float, float] | None = None  # (stamp s, share of the limbus the recent fits saw)
        self._disturbed_s: float | None = None  # when a fit last missed the limbus or saw markedly less of it

    def handle(self, topic: str, msg: Message, now_ns: int) -> list[tuple[str, Message]]:
        self.counters[f"received.{topic}"] += 1
        if topic == "camera_info" and isinstance(msg, CameraCalibration):
            self._set_camera(msg)
            return []
        if topic == "iris" and isinstance(msg, IrisFit):
            out = self._eye_pose(msg)
            self.counters["published.eye"] += 1
            return [("eye", out)]
        if topic == "arm/state" and isinstance(msg, ArmState):
            self._set_arm_state(msg)
            return []
        reason = "wrong_type" if topic in ("camera_info", "iris", "arm/state") else "unknown_topic"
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
            self._forget_history()
        self._camera = camera

    def _set_arm_state(self, msg: ArmState) -> None:
        """Keep the camera's reported pose in the base frame (in stamp order; an out-of-order report is dropped)."""
        if msg.camera is None or not msg.connected:
            return
        try:
            msg.validate()
            T = checked_pose_from_msg(msg.camera)
        except (ValueError, BadPose) as exc:
            self._reject(Rejected("bad_arm_state", f"arm/state seq={msg.header.seq}: {exc}"))
            return
        stamp = msg.header.stamp_ns
        if self._cameras and stamp <= self._cameras[-1][0]:
            return
        self._cameras.append((stamp, T))

    def _world_pose(self, stamp_ns: int) -> tuple[FloatArray, str]:
        """The camera's pose in the world the history is kept in, at ``stamp_ns``: the base frame when the arm
        reported the camera's pose near then, else the camera's own frame (identity)."""
        T = camera_pose_at(self._cameras, stamp_ns, round(self.config.camera_pose_max_gap_ms * 1e6))
        return (np.eye(4), "camera") if T is None else (T, "base")

    # ------------------------------------------------------------------ iris -> eye

    def _eye_pose(self, msg: IrisFit) -> EyePose:
        sclera = self._sclera(msg)
        if not msg.found or msg.iris is None:  # a limbus not seen: what follows waits until it settles
            _, self._disturbed_s = limbus_settled(self._disturbed_s, msg.header.stamp_ns * 1e-9, True,
                                                  self.config.eyeball_update_settle_s)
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
        T, world = self._world_pose(msg.header.stamp_ns)
        if world != self._world:
            if self._world is not None:
                self.counters["world_changed"] += 1
            self._world = world
            self._forget_history()
        history = self._recent_history(t_s)
        ep = self._eyeball_params
        # a fit that saw less of the limbus than the recent ones (a blink's lid, an instrument coming over it)
        # leaves the shape (the tilt) extrapolated while its seen arcs fit well: in the fusion and in what it
        # teaches the tracked eyeball centre its axes count as known less well (a limbus always seen in part, lids
        # over a still eye, is biased the same way in every frame: no other frame would do better). Whether the
        # two gazes are a coin flip is judged on the edges' own error (``plain_axis``)
        plain_axis = axis_sigma_px(msg.residual_px, msg.inliers, ep.axis_sigma_px, ep.axis_floor_px)
        support = self._relative_support(msg.support, t_s)
        axis = partly_seen_sigma(plain_axis, support, ep.support_power)
        # what it teaches the tracked eyeball centre waits until the limbus is seen undisturbed again
        disturbed = 0.0 < support < cfg.eyeball_update_min_support
        settled, self._disturbed_s = limbus_settled(self._disturbed_s, t_s, disturbed, cfg.eyeball_update_settle_s)
        choice, self._ambiguity = track_ambiguity(self._ambiguity, candidates, sclera_und, cam.K, ellipse.a, t_s,
                                                  self._ambiguity_params, T, axis, settled)
        ball = self._ambiguity.eyeball if cfg.gaze_fusion else None
        depth = self._ambiguity_params.depth_mm
        gaze = fuse_gaze(choice.pose.center, choice.pose.normal, ellipse.a, ball, T, depth, ep, axis)
        if self._stale_centre(gaze, t_s) or self._biased_centre(gaze, choice.pose.normal, ball, T, t_s):
            self._ambiguity = replace(self._ambiguity, eyeball=None)
            self.counters["gaze.centre_forgotten"] += 1
            self._residuals, self._disagree_since = None, None
            gaze = fuse_gaze(choice.pose.center, choice.pose.normal, ellipse.a, None, T, depth, ep, axis)
        self.counters["gaze.fused"] += gaze.fused
        self.counters["gaze.disagree"] += gaze.disagree
        R = T[:3, :3]
        raw_w = CirclePose(center=R @ choice.pose.center + T[:3, 3], normal=R @ gaze.normal)
        predicted = predict_pose(history, t_s) if history else None
        jump_mm = float(np.linalg.norm(raw_w.center - predicted.center)) if predicted else None
        jump_deg = angle_between_deg(raw_w.normal, predicted.normal) if predicted else None
        pose_w = self._update_filter(raw_w, t_s)
        center = R.T @ (pose_w.center - T[:3, 3])
        normal = R.T @ pose_w.normal
        confidence = pose_confidence(msg.confidence, choice, cfg.frontal_deg, jump_mm, jump_deg,
                                     cfg.consistency_mm, cfg.consistency_deg, math.degrees(gaze.sigma_rad),
                                     math.degrees(gaze.ellipse_sigma_rad))
        confidence *= gaze_confidence(gaze)
        eyeball = to_camera(T, ball.center) if ball is not None else \
            implied_eyeball_center(center, normal, cfg.eyeball_radius_mm, cfg.iris_radius_mm)
        if confidence < cfg.min_confidence:  # lost is better than wrong: the arm would follow it
            return self._untracked(msg, msg.iris, sclera, "low_confidence")
        if cfg.untrack_unresolved and gaze.disagree and (gaze.unresolved or temporal_consistency(
                jump_mm, jump_deg, cfg.consistency_mm, cfg.consistency_deg,
                math.degrees(gaze.sigma_rad)) < cfg.disagree_jump_consistency):
            # the tracked centre contradicts the normal, and the normal is the less sure of the two or jumped from
            # the recent poses: two signs that the normal is the odd one out (a lid's or an instrument's mis-fit)
            return self._untracked(msg, msg.iris, sclera, GAZE_DISAGREE)
        if coin_flip(choice, gaze, candidates[1 - choice.index], ellipse.a, ball, T, depth, ep, plain_axis,
                     cfg.min_ambiguity_margin, cfg.frontal_deg):
            return self._untracked(msg, msg.iris, sclera, AMBIGUOUS)  # two far-apart gazes, nothing to tell them
        self.counters["tracked"] += 1
        return EyePose(
            header=msg.header, tracked=True, center_mm=_vec3(center), normal=_vec3(normal),
            eyeball_center_mm=_vec3(eyeball), confidence=confidence, iris=msg.iris,
            sclera_center_px=sclera, method=cfg.method, ambiguity=choice.rule,
            gaze_sigma_deg=math.degrees(gaze.sigma_rad),
        )

    def _relative_support(self, support: float, t_s: float) -> float:
        """``support`` (the share of the limbus this fit saw; 0: not reported) against the most the recent fits saw
        (``support_memory_s``, see ``core.relative_support``)."""
        rel, self._support = relative_support(self._support, support, t_s, self.config.support_memory_s)
        return rel

    def _forget_history(self) -> None:
        """A new calibration or world frame: the filter, the ambiguity's tracks and tracked centre, and the
        checks kept on that centre start anew."""
        self._filter, self._ambiguity, self._disagree_since, self._residuals = None, None, None, None

    def _stale_centre(self, gaze: Gaze, t_s: float) -> bool:
        """Whether the tracked eyeball centre has disagreed with the normals, each time the surer of the two, for
        ``disagree_forget_s`` in a row (see ``PoseConfig.untrack_unresolved``): then it is the stale one."""
        if not gaze.unresolved:
            self._disagree_since = None
            return False
        if self._disagree_since is None or t_s < self._disagree_since:
            self._disagree_since = t_s
        if t_s - self._disagree_since < self.config.disagree_forget_s:
            return False
        self._disagree_since = None
        return True

    def _biased_centre(self, gaze: Gaze, normal: FloatArray, ball: Eyeball | None, T: FloatArray,
                       t_s: float) -> bool:
        """Whether the fused frames' normals, averaged over ``centre_bias_memory_s`` (for at least a quarter of
        it) against the tracked centre ``ball``, show it is off (see ``core.centre_biased``); counts
        ``gaze.centre_biased``."""
        if gaze.direction is None or ball is None:
            self._residuals = None
            return False
        if not gaze.fused:
            return False  # a frame outside the gate is an outlier or a moved head: the disagreement rules decide
        cfg = self.config
        R = T[:3, :3]
        self._residuals = update_residuals(self._residuals, R @ normal, R @ gaze.direction, gaze.ellipse_sigma_rad, t_s,
                                           cfg.centre_bias_memory_s, ball.center,
                                           self._eyeball_params.outlier_floor_mm)
        if not centre_biased(self._residuals, gaze.direction_sigma_rad, cfg.centre_bias_sigmas,
                             0.25 * cfg.centre_bias_memory_s, math.radians(cfg.gaze_gate_floor_deg)):
            return False
        self.counters["gaze.centre_biased"] += 1
        return True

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
                       method=self.config.method, untracked_reason=reason or "")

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

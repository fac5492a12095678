"""The arm stage as a state machine: eye poses and enable commands in, backend commands and
arm/target, arm/state messages out. No I/O and no clock: the shell passes ``now_ns`` and the
backend's state, and applies the returned commands to the backend.

Rules (see :mod:`services.arm.safety` for their names):
- no motion until ``arm/enable`` enables it; a disable, an e-stop (latched until the next enable),
  or a robot protective/emergency stop or lost connection stops it, and the last two also
  disable motion, so it resumes only after a new enable;
- only tracked, valid, confident eye poses in range make targets; a target whose TCP or camera
  would leave the workspace box is rejected; while enabled, a target more than
  ``max_jump_mm``/``max_jump_deg`` from the previous accepted one is rejected (the reference is
  reset only by a new enable, so an operator acknowledges a large move);
- with no accepted pose for ``stale_ms`` the arm stops; ``ArmState.limit`` then names the last
  rejection reason, or ``stale_pose``;
- the commanded pose moves towards the smoothed target within the speed/acceleration limits;
- the eye turns about an eyeball centre that stays put in the base frame while the camera moves; the node tracks
  it and uses it against wrong picks of the pose's two-fold ambiguity (it takes the mirror solution when that puts
  the eyeball centre clearly nearer the tracked one: ``ambiguity_flipped``) and for the gaze near frontal views,
  where the iris centre's direction from the eyeball centre is better than the ellipse's normal.
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from schemas.arm import ArmEnable, ArmMode, ArmState, ArmTarget
from schemas.base import Header, Message
from schemas.eye import EyePose
from services.arm import safety
from services.arm.backend import BackendState, Command, MoveCommand, ServoCommand, StopCommand
from services.arm.config import ArmConfig
from services.arm.core import (
    EyeInBase,
    FloatArray,
    Limits,
    Motion,
    at_rest,
    eye_in_base,
    eyeball_in_base,
    fuse_directions,
    gaze_error,
    in_box,
    interpolate,
    is_finite_pose,
    limit_step,
    mirror_normal,
    normal_sigma,
    pose_delta,
    pose_to_msg,
    tcp_target,
)

log = logging.getLogger("irisnav.arm")

Outgoing = list[tuple[str, Message]]


@dataclass(frozen=True)
class Eyeball:
    """An eyeball centre in the base frame (mm), its information (1 / variance, mm^-2) and when it was seen."""

    center: FloatArray
    info: float
    ns: int


@dataclass
class ArmTick:
    commands: list[Command] = field(default_factory=list)
    messages: Outgoing = field(default_factory=list)


class ArmNode:
    def __init__(self, config: ArmConfig) -> None:
        config.validate()
        self.cfg = config
        self.T_tcp_cam = config.hand_eye()
        self.limits = Limits(config.v_max_mm_s, math.radians(config.w_max_deg_s), config.a_max_mm_s2,
                             math.radians(config.alpha_max_deg_s2))
        self.counters: Counter[str] = Counter()
        self.enabled = False
        self.estop = False
        self._eye: EyeInBase | None = None
        self._eye_ns: int | None = None
        self._eyeball: Eyeball | None = None  # the tracked eyeball centre
        self._target: FloatArray | None = None  # last accepted target TCP
        self._goal: FloatArray | None = None  # the smoothed target the arm heads for
        self._acquired = False  # a target was accepted since the last enable
        self._motion: Motion | None = None
        self._moving = False
        self._last_move: FloatArray | None = None
        self._last_reject = ""
        self._last_logged = ""
        self._backend: BackendState | None = None
        self._last_tcp = np.eye(4)
        self._history: deque[tuple[int, FloatArray]] = deque(maxlen=max(2, int(config.control_rate_hz)))
        self._last_tick_ns: int | None = None
        self._last_state_ns: int | None = None
        self._last_limit: str | None = None
        self._state_seq = 0
        self.rejected = 0

    # ---- messages -----------------------------------------------------------------------------
    def handle(self, topic: str, msg: Message, now_ns: int) -> Outgoing:
        self.counters[f"received.{topic}"] += 1
        if topic == "eye":
            if isinstance(msg, EyePose):
                return self._on_eye(msg, now_ns)
        elif topic == "arm/enable":
            if isinstance(msg, ArmEnable):
                self._on_enable(msg)
                return []
        else:
            self._reject("unknown_topic", f"topic {topic!r} is not an arm input")
            return []
        self._reject("bad_message", f"{type(msg).__name__} is not a valid message for topic {topic!r}")
        return []

    def _on_enable(self, msg: ArmEnable) -> None:
        who = f" by {msg.operator}" if msg.operator else ""
        if msg.estop:
            self.estop, self.enabled = True, False
            self.counters["estop"] += 1
            log.warning("arm: E-STOP%s: motion stopped, latched until the next enable", who)
        elif msg.enable:
            self.estop, self.enabled, self._acquired, self._eyeball = False, True, False, None
            self.counters["enabled"] += 1
            log.info("arm: motion enabled%s", who)
        else:
            self.enabled = False
            self.counters["disabled"] += 1
            log.info("arm: motion disabled%s", who)

    def _on_eye(self, eye: EyePose, now_ns: int) -> Outgoing:
        reason = safety.check_eye(eye, self.cfg)
        if reason:
            return self._reject(reason, f"eye pose seq={eye.header.seq} rejected: {reason}")
        if self._backend is None or not self._backend.connected or not is_finite_pose(self._backend.tcp):
            return self._reject(safety.NO_ARM_STATE, "eye pose rejected: no arm state yet")
        assert eye.center_mm is not None and eye.normal is not None  # check_eye guarantees both
        T_base_tcp = self._tcp_at(eye.header.stamp_ns)
        T_base_cam = T_base_tcp @ self.T_tcp_cam
        center = np.array(eye.center_mm)
        normal, eyeball = self._gaze(eye, T_base_cam, center, np.array(eye.normal), now_ns)
        eye_b = eye_in_base(T_base_cam, center, normal)
        target = tcp_target(eye_b, T_base_tcp, self.T_tcp_cam, self.cfg.standoff_mm)
        reference = self._target if self.enabled and self._acquired else None
        reason = safety.check_target(target, eye_b, reference, self.cfg, self.T_tcp_cam)
        if reason:
            return self._reject(reason, f"target from eye pose seq={eye.header.seq} rejected: {reason}")
        self._eye, self._eye_ns, self._target = eye_b, now_ns, target
        self._track_eyeball(eyeball, now_ns)
        self._last_reject = self._last_logged = ""
        if self._goal is None or not self._acquired:
            self._goal = target
        self._acquired = self._acquired or self.enabled
        self.counters["accepted"] += 1
        self.counters["published.arm/target"] += 1
        header = Header(eye.header.seq, eye.header.stamp_ns, self.cfg.base_frame, eye.header.trace)
        return [("arm/target", ArmTarget(header=header, tcp=pose_to_msg(target), source_seq=eye.header.seq))]

    def _gaze(self, eye: EyePose, T_base_cam: FloatArray, center: FloatArray, normal: FloatArray,
              now_ns: int) -> tuple[FloatArray, Eyeball | None]:
        """The normal (camera frame) to act on, and this pose's eyeball-centre sample if it may update the tracked
        centre: the pose's normal or its mirror solution, whichever agrees with the tracked eyeball centre, fused
        with the direction from that centre to the iris centre."""
        if not self.cfg.eyeball_tracking or eye.eyeball_center_mm is None:
            return normal, None
        depth = float(np.linalg.norm(center - np.array(eye.eyeball_center_mm)))
        if not 1.0 <= depth <= 30.0:  # not an eyeball behind an iris: nothing to go by
            return normal, None
        ball = self.eyeball_at(now_ns)
        own = eyeball_in_base(T_base_cam, center, normal, depth)
        if ball is not None:
            mirror = mirror_normal(center, normal)
            other = eyeball_in_base(T_base_cam, center, mirror, depth)
            if np.linalg.norm(other - ball.center) + self.cfg.eyeball_margin_mm < np.linalg.norm(own - ball.center):
                self.counters["ambiguity_flipped"] += 1
                normal, own = mirror, other
        sigma_n = normal_sigma(normal, center, math.radians(self.cfg.normal_sigma_deg))
        sigma_c = self.cfg.iris_center_sigma_mm
        los = center / np.linalg.norm(center)
        oblique = float(np.linalg.norm(np.cross(normal, los))) >= math.sin(math.radians(self.cfg.eyeball_min_tilt_deg))
        sample = Eyeball(own, 1.0 / ((depth * sigma_n) ** 2 + sigma_c**2), now_ns) if oblique else None
        if ball is None:
            return normal, sample
        R, t = T_base_cam[:3, :3], T_base_cam[:3, 3]
        from_ball = center - R.T @ (ball.center - t)
        var_from_ball = (1.0 / self._information(ball, now_ns) + sigma_c**2) / depth**2
        fused = fuse_directions(normal, sigma_n**2, from_ball / np.linalg.norm(from_ball), var_from_ball)
        return fused, sample

    def _information(self, ball: Eyeball, now_ns: int) -> float:
        return ball.info * math.exp(-max(0, now_ns - ball.ns) / (self.cfg.eyeball_tau_s * 1e9))

    def eyeball_at(self, now_ns: int) -> Eyeball | None:
        """The tracked eyeball centre, unless forgotten (no pose for ``eyeball_reset_s``) by ``now_ns``."""
        if self._eyeball is None or self._eye_ns is None or now_ns - self._eye_ns > self.cfg.eyeball_reset_s * 1e9:
            return None
        return self._eyeball

    def _track_eyeball(self, sample: Eyeball | None, now_ns: int) -> None:
        """Fold an accepted oblique pose's eyeball centre into the tracked one (older information fades with
        ``eyeball_tau_s``); only oblique views count: there the normal is sharp and its mirror far off."""
        ball = self.eyeball_at(now_ns)
        if sample is None:
            if ball is None:
                self._eyeball = None
            return
        if ball is None:
            self._eyeball = sample
            return
        info = self._information(ball, now_ns)
        total = info + sample.info
        self._eyeball = Eyeball((info * ball.center + sample.info * sample.center) / total, total, now_ns)

    def _reject(self, reason: str, text: str) -> Outgoing:
        self.counters[f"rejected.{reason}"] += 1
        self.rejected += 1
        if reason != self._last_logged:  # one line per change of reason, not one per frame
            log.warning("arm: %s", text)
            self._last_logged = reason
        if reason not in ("unknown_topic", "bad_message"):
            self._last_reject = reason
        return []

    def _tcp_at(self, stamp_ns: int) -> FloatArray:
        """The TCP pose when the frame was captured (nearest tick), or the latest if out of range."""
        if self._history and self._history[0][0] <= stamp_ns <= self._history[-1][0]:
            return min(self._history, key=lambda h: abs(h[0] - stamp_ns))[1]
        return self._last_tcp

    # ---- control tick -------------------------------------------------------------------------
    def tick(self, now_ns: int, backend: BackendState) -> ArmTick:
        dt = 1.0 / self.cfg.control_rate_hz
        if self._last_tick_ns is not None:
            dt = min(max((now_ns - self._last_tick_ns) / 1e9, 1e-4), 0.1)
        self._last_tick_ns = now_ns
        self._backend = backend
        if backend.connected and is_finite_pose(backend.tcp):
            self._last_tcp = backend.tcp
            self._history.append((now_ns, backend.tcp))
        if backend.limit and self.enabled:
            self.enabled = False
            self.counters["disabled"] += 1
            log.warning("arm: motion disabled by the robot: %s%s; re-enable to resume", backend.limit,
                        f" ({backend.detail})" if backend.detail else "")
        out = ArmTick()
        limit = self._limit(now_ns, backend)
        if not limit:
            limit = self._advance(dt, out)
        if limit:
            if self._moving:
                out.commands.append(StopCommand(limit))
                self.counters["commands.stop"] += 1
            self._moving, self._motion, self._last_move = False, None, None
        if self._state_due(now_ns, limit):
            out.messages.append(("arm/state", self._state_msg(now_ns, backend, limit)))
        return out

    def _limit(self, now_ns: int, backend: BackendState) -> str:
        if self.estop:
            return safety.ESTOP
        if backend.limit:
            return backend.limit
        if not self.enabled:
            return safety.NOT_ENABLED
        if not self._acquired or safety.is_stale(self._eye_ns, now_ns, self.cfg):
            return self._last_reject or safety.STALE_POSE
        return ""

    def _advance(self, dt: float, out: ArmTick) -> str:
        """Move the commanded pose one tick towards the smoothed target; returns a limit if the
        command would leave the workspace."""
        assert self._target is not None and self._goal is not None and self._backend is not None
        tau = self.cfg.smoothing_tau_s
        self._goal = interpolate(self._goal, self._target, 1.0 if tau == 0 else 1.0 - math.exp(-dt / tau))
        if self.cfg.mode == "servo":
            motion = self._motion or at_rest(self._backend.tcp)
            motion = limit_step(motion, self._goal, self.limits, dt)
            if not self._in_workspace(motion.pose):
                return safety.WORKSPACE
            self._motion = motion
            out.commands.append(ServoCommand(motion.pose))
            self.counters["commands.servo"] += 1
            self._moving = True
            return ""
        if self._last_move is None or self._moved_enough(self._last_move, self._goal):
            if not self._in_workspace(self._goal):
                return safety.WORKSPACE
            out.commands.append(MoveCommand(self._goal.copy(), self.cfg.v_max_mm_s, self.cfg.a_max_mm_s2))
            self.counters["commands.move"] += 1
            self._last_move, self._moving = self._goal.copy(), True
        return ""

    def _moved_enough(self, a: FloatArray, b: FloatArray) -> bool:
        dist, ang = pose_delta(a, b)
        return dist > self.cfg.step_min_mm or math.degrees(ang) > self.cfg.step_min_deg

    def _in_workspace(self, tcp: FloatArray) -> bool:
        lo, hi = self.cfg.workspace_min_mm, self.cfg.workspace_max_mm
        return in_box(tcp[:3, 3], lo, hi) and in_box((tcp @ self.T_tcp_cam)[:3, 3], lo, hi)

    # ---- state report -------------------------------------------------------------------------
    def _state_due(self, now_ns: int, limit: str) -> bool:
        period_ns = 1e9 / self.cfg.state_rate_hz
        due = self._last_state_ns is None or now_ns - self._last_state_ns >= period_ns or limit != self._last_limit
        if due:
            self._last_state_ns, self._last_limit = now_ns, limit
        return due

    def _mode(self, backend: BackendState, limit: str) -> ArmMode:
        if self.estop or backend.emergency_stop:
            return "estop"
        if not backend.connected:
            return "disconnected"
        if backend.limit:
            return "stopped"
        if not self.enabled:
            return "disabled"
        if not self._acquired:
            return "idle"
        return "holding" if limit else "tracking"

    def _state_msg(self, now_ns: int, backend: BackendState, limit: str) -> ArmState:
        camera = self._last_tcp @ self.T_tcp_cam
        err = gaze_error(self._eye, camera) if self._eye is not None else None
        self._state_seq += 1
        self.counters["published.arm/state"] += 1
        return ArmState(
            header=Header(self._state_seq, now_ns, self.cfg.base_frame),
            mode=self._mode(backend, limit),
            tcp=pose_to_msg(self._last_tcp),
            target=pose_to_msg(self._goal) if self._goal is not None else None,
            camera=pose_to_msg(camera),
            enabled=self.enabled,
            connected=backend.connected,
            limit=limit,
            distance_mm=err.distance_mm if err else None,
            error_deg=err.error_deg if err else None,
            rejected=self.rejected,
        )

"""The arm stage as a state machine: eye poses and enable commands in, backend commands and
arm/target, arm/state messages out. No I/O and no clock: the shell passes ``now_ns`` (a monotonic
clock: every timeout runs on it), ``wall_ns`` (the robot PC's wall clock, only to judge message
stamps, which come from other machines' clocks) and the backend's state, and applies the returned
commands to the backend.

Rules (see :mod:`services.arm.safety` for their names):
- no motion until ``arm/enable`` enables it; a disable, an e-stop (latched until a new enable),
  or a robot protective/emergency stop or lost connection stops it, and the last two also
  disable motion, so it resumes only after a new enable;
- operator commands carry an id and an issue time: a command id already applied is ignored
  (resends are idempotent), an enable issued more than ``command_max_age_s`` ago (or in the future)
  is refused, and so is an enable not issued after the latest e-stop, or one without an id while an
  e-stop is latched: only a new, deliberate enable clears the latch;
- a pose's stamp must be fresh by the robot PC's clock (``max_pose_age_ms`` +- ``max_clock_skew_ms``)
  and newer than the last accepted pose's (no replays);
- targets move at most ``max_target_speed_mm_s`` / ``max_target_rate_deg_s`` (beyond the jump
  allowance) from every target accepted in the last ``target_rate_window_s``, and the camera's
  orientation stays within ``max_camera_tilt_deg`` of ``camera_axis_base`` (targets and commands);
- the measured TCP must follow the command (``max_follow_error_mm``/``_deg`` for
  ``follow_window_ms``), or the arm stops (``not_following``) and needs a new enable;
- only tracked, valid, confident eye poses in range make targets (the first after an enable, the reference of the
  jump limits, at least ``acquire_min_confidence``); a target whose TCP or camera
  would leave the workspace box is rejected; while enabled, a target more than
  ``max_jump_mm``/``max_jump_deg`` from the previous accepted one is rejected (the reference is
  reset by a new enable, so an operator acknowledges a large move, or by a saccade of the eye: refused targets
  that agree with each other for ``reacquire_after_s``, each sure and with its implied eyeball centre where the
  last accepted pose had it; then every other limit still applies);
- with no accepted pose for ``stale_ms`` the arm stops; ``ArmState.limit`` then names the last
  rejection reason while refused poses keep arriving, and ``stale_pose`` once none has arrived for ``stale_ms``;
- the commanded pose moves towards the smoothed target within the speed/acceleration limits; in servo mode the
  smoothed target's velocity is fed forward and, in pursuit, the goal is led by it over the smoothing's lag and the
  poses' latency (``feedforward``, at most ``lead_max_mm``/``lead_max_deg`` ahead), within the same limits;
- the pose stage is the one gaze estimator; the arm checks each pose against the recently accepted ones: the
  eye turns about an eyeball centre that stays put in the base frame while the camera moves, so a pose whose
  implied eyeball centre lies more than ``consistency_mm`` from theirs is held back (``inconsistent_pose``), and
  one whose implied eyeball centre is more than ``max_eyeball_drift_mm`` from where it was when the arm took the
  eye after the enable is refused (``eyeball_drift``: the arm holds while they are that far; a new enable takes the
  eye where it is).
"""

from __future__ import annotations

import logging
import math
from collections import Counter, OrderedDict, deque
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
    gaze_error,
    lead_pose,
    limit_step,
    pose_velocity,
    segment_distance,
    tcp_target,
    trapezoid_time,
)
from services.common.transforms import interpolate, is_finite_pose, pose_delta, pose_to_msg

log = logging.getLogger("irisnav.arm")

Outgoing = list[tuple[str, Message]]


@dataclass(frozen=True)
class StepMove:
    """A step move under way: where it started (measured TCP), its goal, when (monotonic ns), how long it takes."""

    start: FloatArray
    goal: FloatArray
    t0_ns: int
    duration_s: float


#: how many operator command ids the arm remembers (resends of these are ignored)
SEEN_COMMANDS = 256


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
        self._balls: deque[tuple[int, FloatArray]] = deque()  # accepted poses' eyeball centres (monotonic ns, base)
        self._target: FloatArray | None = None  # last accepted target TCP
        self._goal: FloatArray | None = None  # the smoothed target the arm heads for
        self._acquired = False  # a target was accepted since the last enable
        self._ball_ref: FloatArray | None = None  # the implied eyeball centre when it was (max_eyeball_drift_mm)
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
        self._estop_ns = 0  # issue time of the latest e-stop (operator console clock)
        self._seen: OrderedDict[str, None] = OrderedDict()  # operator command ids already applied
        self._command_id = ""
        self._command_refused = ""
        self._eye_stamp: tuple[int, int] | None = None  # (stamp_ns, seq) of the last accepted pose
        self._eye_latency_s = 0.0  # its age on arrival by the robot PC's clock
        self._eye_rx_ns: int | None = None  # when the last eye pose arrived, accepted or not
        self._recent: deque[tuple[int, FloatArray]] = deque()  # accepted targets, (monotonic ns, target)
        self._last_ball: FloatArray | None = None  # the last accepted pose's eyeball centre (base)
        self._jumped: list[tuple[int, FloatArray]] = []  # agreeing targets refused as a jump (monotonic ns, target)
        self._step: StepMove | None = None
        self._diverged_ns: int | None = None  # since when the robot is not following the command
        self._fault = ""  # a rule that stopped and disabled the arm until a new enable (not_following)

    # ---- messages -----------------------------------------------------------------------------
    def handle(self, topic: str, msg: Message, now_ns: int, wall_ns: int | None = None) -> Outgoing:
        """``now_ns``: monotonic arrival time; ``wall_ns``: the wall clock then (default: ``now_ns``, for
        callers whose one clock is both)."""
        wall = now_ns if wall_ns is None else wall_ns
        self.counters[f"received.{topic}"] += 1
        if topic == "eye":
            if isinstance(msg, EyePose):
                self._eye_rx_ns = now_ns
                return self._on_eye(msg, now_ns, wall)
        elif topic == "arm/enable":
            if isinstance(msg, ArmEnable):
                self._on_enable(msg, wall)
                return []
        else:
            self._reject("unknown_topic", f"topic {topic!r} is not an arm input")
            return []
        self._reject("bad_message", f"{type(msg).__name__} is not a valid message for topic {topic!r}")
        return []

    def _on_enable(self, msg: ArmEnable, wall_ns: int) -> None:
        who = f" by {msg.operator!r}" if msg.operator else ""
        cid = msg.command_id
        issued = msg.issued_ns or msg.header.stamp_ns
        if cid and cid in self._seen:  # a resend of a command already applied: idempotent
            self.counters["duplicate_command"] += 1
            return
        if msg.estop:
            # an e-stop is always obeyed; its issue time orders it against enables (one from a console whose
            # clock runs ahead counts from when it arrived)
            self.estop, self.enabled = True, False
            self._estop_ns = max(self._estop_ns, min(issued, wall_ns))
            self._applied(cid)
            self.counters["estop"] += 1
            log.warning("arm: E-STOP%s (command %r): motion stopped, latched until a new enable", who, cid)
            return
        if not msg.enable:
            self.enabled = False
            self._applied(cid)
            self.counters["disabled"] += 1
            log.info("arm: motion disabled%s", who)
            return
        reason = self._enable_refused(cid, issued, wall_ns)
        if reason:
            self._command_refused = f"{cid or '-'}: {reason}"
            self._reject(reason, f"enable{who} (command {cid!r}) refused: {reason}")
            return
        self.estop, self.enabled, self._acquired, self._balls = False, True, False, deque()
        self._ball_ref = None
        self._fault, self._recent, self._eye_stamp, self._jumped = "", deque(), None, []
        self._applied(cid)
        self.counters["enabled"] += 1
        log.info("arm: motion enabled%s (command %r)", who, cid)

    def _enable_refused(self, cid: str, issued_ns: int, wall_ns: int) -> str:
        age_s = (wall_ns - issued_ns) / 1e9
        if age_s > self.cfg.command_max_age_s + self.cfg.max_clock_skew_ms / 1e3 or \
                age_s < -self.cfg.max_clock_skew_ms / 1e3:
            return safety.STALE_COMMAND
        if issued_ns <= self._estop_ns:
            return safety.ENABLE_BEFORE_ESTOP
        if self.estop and not cid:
            return safety.ENABLE_WITHOUT_ID
        return ""

    def _applied(self, cid: str) -> None:
        self._command_refused = ""
        if not cid:
            return
        self._command_id = cid
        self._seen[cid] = None
        while len(self._seen) > SEEN_COMMANDS:
            self._seen.popitem(last=False)

    def _on_eye(self, eye: EyePose, now_ns: int, wall_ns: int) -> Outgoing:
        reason = safety.check_eye(eye, self.cfg) or safety.check_stamp(eye.header.stamp_ns, wall_ns, self.cfg)
        if not reason and self._eye_stamp is not None and \
                (eye.header.stamp_ns, eye.header.seq) <= self._eye_stamp:
            reason = safety.REPLAYED
        if reason:
            return self._reject(reason, f"eye pose seq={eye.header.seq} stamp={eye.header.stamp_ns} rejected: "
                                        f"{reason}")
        if self._backend is None or not self._backend.connected or not is_finite_pose(self._backend.tcp):
            return self._reject(safety.NO_ARM_STATE, "eye pose rejected: no arm state yet")
        assert eye.center_mm is not None and eye.normal is not None  # check_eye guarantees both
        T_base_tcp = self._tcp_at(eye.header.stamp_ns)
        T_base_cam = T_base_tcp @ self.T_tcp_cam
        ball = safety.implied_eyeball(T_base_cam, eye)
        window_ns = self.cfg.consistency_window_s * 1e9
        while self._balls and now_ns - self._balls[0][0] > window_ns:
            self._balls.popleft()
        reason = safety.check_consistency(ball, [b for _, b in self._balls], self.cfg)
        if reason:
            return self._reject(reason, f"eye pose seq={eye.header.seq} rejected: {reason} (its eyeball centre is "
                                        f"more than {self.cfg.consistency_mm} mm from the recent poses')")
        if self.enabled and self._ball_ref is not None and \
                float(np.linalg.norm(ball - self._ball_ref)) > self.cfg.max_eyeball_drift_mm:
            return self._reject(safety.EYEBALL_DRIFT, f"eye pose seq={eye.header.seq} rejected: its eyeball centre "
                                                      f"is more than {self.cfg.max_eyeball_drift_mm} mm from where it "
                                                      "was when the arm took the eye; re-enable to take it there")
        eye_b = eye_in_base(T_base_cam, np.array(eye.center_mm), np.array(eye.normal))
        target = tcp_target(eye_b, T_base_tcp, self.T_tcp_cam, self.cfg.standoff_mm)
        reference = self._target if self.enabled and self._acquired else None
        if self.enabled and not self._acquired and eye.confidence < self.cfg.acquire_min_confidence:
            return self._reject(safety.UNSURE_ACQUIRE, f"eye pose seq={eye.header.seq} (confidence "
                                                       f"{eye.confidence:.2f}) not taken as the first target: below "
                                                       f"acquire_min_confidence={self.cfg.acquire_min_confidence}")
        window_ns = self.cfg.target_rate_window_s * 1e9
        while self._recent and now_ns - self._recent[0][0] > window_ns:
            self._recent.popleft()
        recent = self._recent if reference is not None else ()
        reason = safety.check_target(target, eye_b, reference, self.cfg, self.T_tcp_cam, recent, now_ns)
        if reason == safety.JUMP and self._saccade_done(target, ball, eye.confidence, now_ns):
            reason = safety.check_target(target, eye_b, None, self.cfg, self.T_tcp_cam)  # as after an enable
            if not reason:
                assert self._target is not None  # the jump was measured from it
                dist, ang = pose_delta(self._target, target)
                log.warning("arm: took up a jump of the eye (%.1f mm / %.1f deg, eyeball centre in place, %d "
                            "agreeing poses over %.2f s)", dist, math.degrees(ang), len(self._jumped),
                            (now_ns - self._jumped[0][0]) / 1e9)
                self.counters["reacquired"] += 1
                self._recent, self._jumped = deque(), []
        elif reason != safety.JUMP:
            self._jumped = []
        if reason:
            return self._reject(reason, f"target from eye pose seq={eye.header.seq} rejected: {reason}")
        self._eye, self._eye_ns, self._target = eye_b, now_ns, target
        self._eye_stamp = (eye.header.stamp_ns, eye.header.seq)
        # how old the pose was on arrival (the pipeline's latency), which the goal's lead makes up for: held until
        # the next pose, so the lead does not saw with each pose's arrival
        self._eye_latency_s = min(max((wall_ns - eye.header.stamp_ns) / 1e9, 0.0), self.cfg.max_pose_age_ms / 1e3)
        if self.enabled:
            self._recent.append((now_ns, target))
        self._balls.append((now_ns, ball))
        self._last_ball, self._jumped = ball, []
        self._last_reject = self._last_logged = ""
        if self._goal is None or not self._acquired:
            self._goal = target
        if self.enabled and not self._acquired:
            self._ball_ref = ball
        self._acquired = self._acquired or self.enabled
        self.counters["accepted"] += 1
        self.counters["published.arm/target"] += 1
        header = Header(eye.header.seq, eye.header.stamp_ns, self.cfg.base_frame, eye.header.trace)
        return [("arm/target", ArmTarget(header=header, tcp=pose_to_msg(target), source_seq=eye.header.seq))]

    def _saccade_done(self, target: FloatArray, ball: FloatArray, confidence: float, now_ns: int) -> bool:
        """Whether a target refused as a jump ends a saccade to take up (see ``ArmConfig.reacquire_after_s``):
        it and the refused ones before it agree, sure, about the eyeball centre the arm last followed, for long
        enough. Keeps the run of agreeing refused targets."""
        cfg = self.cfg
        if cfg.reacquire_after_s <= 0 or self._last_ball is None:
            return False
        eyeball_ok = float(np.linalg.norm(ball - self._last_ball)) <= cfg.reacquire_eyeball_mm
        if not eyeball_ok or confidence < cfg.acquire_min_confidence:
            self._jumped = []
            return False
        if self._jumped:
            dist, ang = pose_delta(self._jumped[0][1], target)
            if dist > cfg.reacquire_spread_mm or math.degrees(ang) > cfg.reacquire_spread_deg:
                self._jumped = []
        self._jumped.append((now_ns, target))
        return (now_ns - self._jumped[0][0]) / 1e9 >= cfg.reacquire_after_s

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
        """The TCP pose when the frame was captured (nearest tick by the wall clock), or the latest if out of
        range."""
        if self._history and self._history[0][0] <= stamp_ns <= self._history[-1][0]:
            return min(self._history, key=lambda h: abs(h[0] - stamp_ns))[1]
        return self._last_tcp

    # ---- control tick -------------------------------------------------------------------------
    def tick(self, now_ns: int, backend: BackendState, wall_ns: int | None = None) -> ArmTick:
        """``now_ns``: monotonic; ``wall_ns``: the wall clock (stamps of arm/state; default ``now_ns``)."""
        wall = now_ns if wall_ns is None else wall_ns
        dt = 1.0 / self.cfg.control_rate_hz
        if self._last_tick_ns is not None:
            dt = min(max((now_ns - self._last_tick_ns) / 1e9, 1e-4), 0.1)
        self._last_tick_ns = now_ns
        self._backend = backend
        if backend.connected and is_finite_pose(backend.tcp):
            self._last_tcp = backend.tcp
            self._history.append((wall, backend.tcp))
        if backend.limit and self.enabled:
            self.enabled = False
            self.counters["disabled"] += 1
            log.warning("arm: motion disabled by the robot: %s%s; re-enable to resume", backend.limit,
                        f" ({backend.detail})" if backend.detail else "")
        if self.enabled and not self._following(now_ns, backend):
            self.enabled, self._fault = False, safety.NOT_FOLLOWING
            self.counters["disabled"] += 1
            self.counters[f"rejected.{safety.NOT_FOLLOWING}"] += 1
            log.warning("arm: the robot does not follow the command (measured TCP off by more than %.1f mm / "
                        "%.1f deg for %.0f ms): stopped and disabled; re-enable to resume",
                        self.cfg.max_follow_error_mm, self.cfg.max_follow_error_deg, self.cfg.follow_window_ms)
        out = ArmTick()
        limit = self._limit(now_ns, backend)
        if not limit:
            limit = self._advance(dt, out, self._eye_latency_s)
        if limit:
            if self._moving:
                out.commands.append(StopCommand(limit))
                self.counters["commands.stop"] += 1
            self._moving, self._motion, self._last_move, self._step = False, None, None, None
            self._diverged_ns = None
        if self._state_due(now_ns, limit):
            out.messages.append(("arm/state", self._state_msg(wall, backend, limit)))
        return out

    def _following(self, now_ns: int, backend: BackendState) -> bool:
        """False once the measured TCP has been off the command for longer than ``follow_window_ms``."""
        cfg = self.cfg
        if not self._moving or not backend.connected or not is_finite_pose(backend.tcp):
            self._diverged_ns = None
            return True
        off = False
        if self._motion is not None:  # servo: the measured TCP near the last commanded pose
            dist, ang = pose_delta(self._motion.pose, backend.tcp)
            off = dist > cfg.max_follow_error_mm or math.degrees(ang) > cfg.max_follow_error_deg
        elif self._step is not None:  # step: on the way from the start to the goal, and there in time
            m = self._step
            off = segment_distance(backend.tcp[:3, 3], m.start[:3, 3], m.goal[:3, 3]) > cfg.max_follow_error_mm
            if now_ns > m.t0_ns + (m.duration_s + cfg.follow_window_ms / 1e3) * 1e9:
                dist, ang = pose_delta(m.goal, backend.tcp)
                off = off or dist > cfg.max_follow_error_mm or math.degrees(ang) > cfg.max_follow_error_deg
        if not off:
            self._diverged_ns = None
            return True
        if self._diverged_ns is None:
            self._diverged_ns = now_ns
        return now_ns - self._diverged_ns <= cfg.follow_window_ms * 1e6

    def _limit(self, now_ns: int, backend: BackendState) -> str:
        if self.estop:
            return safety.ESTOP
        if backend.limit:
            return backend.limit
        if not self.enabled:
            return self._fault or safety.NOT_ENABLED
        if not self._acquired or safety.is_stale(self._eye_ns, now_ns, self.cfg):
            # poses that keep arriving but are refused hold it for their reason; none arriving, for staleness
            if safety.is_stale(self._eye_rx_ns, now_ns, self.cfg):
                return safety.STALE_POSE
            return self._last_reject or safety.STALE_POSE
        return ""

    def _advance(self, dt: float, out: ArmTick, latency_s: float = 0.0) -> str:
        """Move the commanded pose one tick towards the smoothed target (servo: led by its velocity over the
        smoothing's lag and the poses' latency ``latency_s``); returns a limit if the command would leave the
        workspace."""
        assert self._target is not None and self._goal is not None and self._backend is not None
        cfg = self.cfg
        tau = cfg.smoothing_tau_s
        before = self._goal
        self._goal = interpolate(self._goal, self._target, 1.0 if tau == 0 else 1.0 - math.exp(-dt / tau))
        if cfg.mode == "servo":
            motion = self._motion or at_rest(self._backend.tcp)
            goal = self._goal
            ff = None
            # the goal's motion is fed forward only while the arm follows it (a first move starts from rest)
            if cfg.feedforward and self._motion is not None:
                ff = pose_velocity(before, self._goal, dt)
                # led only in pursuit: catching up with a far target (an acquisition, a saccade's take-up) the goal
                # races towards it, and leading by that speed would aim past it
                gap_mm, gap_rad = pose_delta(self._goal, self._target)
                if gap_mm <= cfg.lead_max_mm and math.degrees(gap_rad) <= cfg.lead_max_deg:
                    goal = lead_pose(self._goal, ff, tau + latency_s, cfg.lead_max_mm,
                                     math.radians(cfg.lead_max_deg), cfg.lead_deadband_mm_s,
                                     math.radians(cfg.lead_deadband_deg_s))
            motion = limit_step(motion, goal, self.limits, dt, ff)
            reason = safety.check_pose_in_space(motion.pose, self.cfg, self.T_tcp_cam)
            if reason:
                return reason
            self._motion = motion
            out.commands.append(ServoCommand(motion.pose))
            self.counters["commands.servo"] += 1
            self._moving = True
            return ""
        if self._last_move is None or self._moved_enough(self._last_move, self._goal):
            reason = safety.check_pose_in_space(self._goal, self.cfg, self.T_tcp_cam)
            if reason:
                return reason
            out.commands.append(self._step_move(self._backend.tcp, self._goal))
            self.counters["commands.move"] += 1
            self._last_move, self._moving = self._goal.copy(), True
        return ""

    def _step_move(self, start: FloatArray, goal: FloatArray) -> MoveCommand:
        """A step move within the speed and the rotation limits: a move that turns a lot for its length goes
        slower, so it turns at most ``w_max_deg_s`` (a UR linear move has one speed for the whole move)."""
        lim = self.limits
        dist, ang = pose_delta(start, goal)
        speed, accel = lim.v_max, lim.a_max
        if ang > 1e-9:
            speed = min(speed, dist * lim.w_max / ang)
            accel = min(accel, dist * lim.alpha_max / ang)
        speed, accel = max(speed, 1e-3), max(accel, 1e-3)
        duration = max(trapezoid_time(dist, speed, accel), trapezoid_time(ang, lim.w_max, lim.alpha_max))
        assert self._last_tick_ns is not None
        self._step = StepMove(start.copy(), goal.copy(), self._last_tick_ns, duration)
        return MoveCommand(goal.copy(), speed, accel, lim.w_max, lim.alpha_max)

    def _moved_enough(self, a: FloatArray, b: FloatArray) -> bool:
        dist, ang = pose_delta(a, b)
        return dist > self.cfg.step_min_mm or math.degrees(ang) > self.cfg.step_min_deg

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
        if backend.limit or self._fault:
            return "stopped"
        if not self.enabled:
            return "disabled"
        if not self._acquired:
            return "idle"
        return "holding" if limit else "tracking"

    def _state_msg(self, wall_ns: int, backend: BackendState, limit: str) -> ArmState:
        camera = self._last_tcp @ self.T_tcp_cam
        err = gaze_error(self._eye, camera) if self._eye is not None else None
        self._state_seq += 1
        self.counters["published.arm/state"] += 1
        return ArmState(
            header=Header(self._state_seq, wall_ns, self.cfg.base_frame),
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
            estop_ns=self._estop_ns,
            command_id=self._command_id,
            command_refused=self._command_refused,
        )

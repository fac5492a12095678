"""What the closed loop needs from the arm: translation and rotation move together, so an eye-in-hand camera
swinging around the eye keeps it in view; and a pose that disagrees with the recent ones (its eyeball centre, which
stays put in the base frame while the eye turns, elsewhere) is held back."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from schemas.base import Header
from schemas.eye import EyePose
from services.arm import safety
from services.arm.config import ArmConfig
from services.arm.core import EyeInBase, Limits, at_rest, limit_step
from services.common.anatomy import LIMBUS_DEPTH_MM
from services.common.transforms import pose_delta, rpy_to_matrix, transform
from services.pose.core import mirror_normal
from tests.test_arm_safety import Rig

LIM = Limits(v_max=50.0, w_max=math.radians(20.0), a_max=100.0, alpha_max=math.radians(40.0))
DT = 1.0 / 125.0


def test_translation_and_rotation_arrive_together_within_their_limits() -> None:
    start = np.eye(4)
    goal = transform(rpy_to_matrix(math.radians(10.0), 0.0, 0.0), np.array([0.0, 100.0, 0.0]))
    d0, a0 = pose_delta(start, goal)
    m = at_rest(start)
    done_t, done_r, speeds, rates = [], [], [], []
    for _ in range(600):
        prev = m.pose
        m = limit_step(m, goal, LIM, DT)
        d, a = pose_delta(m.pose, goal)
        done_t.append(1.0 - d / d0)
        done_r.append(1.0 - a / a0)
        step_d, step_a = pose_delta(prev, m.pose)
        speeds.append(step_d / DT)
        rates.append(step_a / DT)
    assert max(speeds) <= 50.0 + 1e-9 and max(rates) <= math.radians(20.0) + 1e-9
    # the rotation (10 deg, 0.5 s alone) is stretched over the translation's 2.5 s, in step with it
    assert np.max(np.abs(np.subtract(done_t, done_r))) < 0.12
    t_t = next(i for i, f in enumerate(done_t) if f > 0.999) * DT
    t_r = next(i for i, f in enumerate(done_r) if f > 0.999) * DT
    assert t_t == pytest.approx(2.5, abs=0.15) and t_r == pytest.approx(t_t, abs=0.15)


def test_a_camera_swinging_30_degrees_around_the_eye_keeps_it_near_the_image_centre() -> None:
    radius = 220.0  # camera to eyeball centre

    def facing(angle_deg: float) -> np.ndarray:
        """Camera on a circle about the eye (at the origin), optical axis (z) towards it."""
        a = math.radians(angle_deg)
        R = rpy_to_matrix(a, 0.0, 0.0) @ rpy_to_matrix(math.pi, 0.0, 0.0)  # looking down, turned about x
        return transform(R, -radius * R[:, 2])

    m = at_rest(facing(0.0))
    goal = facing(-30.0)
    off_axis = []
    for _ in range(800):
        m = limit_step(m, goal, LIM, DT)
        to_eye = -m.pose[:3, 3] / np.linalg.norm(m.pose[:3, 3])
        off_axis.append(math.degrees(math.acos(float(np.clip(to_eye @ m.pose[:3, 2], -1.0, 1.0)))))
    assert pose_delta(m.pose, goal)[0] < 1e-3
    # independent limits would turn the camera first (1.5 s) and leave the eye 9 deg off axis mid-way
    assert max(off_axis) < 4.0


# ---- the arm checks a pose against the recent ones -----------------------------------------------------------------



def _wrong_picks_after(rig: Rig, seconds: float) -> None:
    """From ``seconds`` on, every pose carries the mirror solution (a pose stage that picked wrong)."""
    t_wrong = rig.now_ns + round(seconds * 1e9)

    def override(msg: EyePose) -> EyePose:
        if rig.now_ns < t_wrong:
            return msg
        n = mirror_normal(np.array(msg.center_mm), np.array(msg.normal))
        return msgspec.structs.replace(msg, normal=tuple(float(v) for v in n))

    rig.eye_override = override


def test_a_pose_whose_eyeball_centre_jumps_is_held_back_and_the_arm_does_not_follow_it() -> None:
    """The mirror solution of a 10 deg view puts the eyeball centre 3.6 mm away and the gaze 20 deg off: held back
    (while the agreeing poses are recent) and then, as a 20 deg jump of the target, refused for good."""
    rig = Rig(consistency_mm=2.0)
    _wrong_picks_after(rig, 0.6)
    rig.enable()
    rig.run(0.6)
    error_then = rig.error()[1]
    rig.run(2.4)
    assert rig.node.counters[f"rejected.{safety.INCONSISTENT}"] >= 10
    assert rig.node.counters["accepted"] >= 10  # before the wrong picks
    # it finished the move the good poses asked for, and did not turn towards the mirror solution
    assert rig.error()[1] <= error_then
    assert rig.states[-1].mode == "holding"


def test_poses_of_an_eye_turning_about_its_centre_are_consistent() -> None:
    """A quick turn of the gaze is about the fixed eyeball centre: no pose is held back for it."""
    rig = Rig()
    ball = rig.eye.center - LIMBUS_DEPTH_MM * rig.eye.normal
    rig.enable()
    rig.run(3.0)
    turned = rpy_to_matrix(math.radians(3.0), 0.0, 0.0) @ rig.eye.normal  # (bigger: a jump the arm refuses)
    rig.eye = EyeInBase(ball + LIMBUS_DEPTH_MM * turned, turned)
    rig.run(1.5)
    assert rig.node.counters[f"rejected.{safety.INCONSISTENT}"] == 0
    assert rig.error()[1] < 1.0


def test_a_lasting_move_of_the_eye_is_taken_up_once_the_old_poses_have_aged_out() -> None:
    rig = Rig(consistency_mm=2.0, consistency_window_s=0.3)
    rig.enable()
    rig.run(0.5)
    rig.eye = EyeInBase(rig.eye.center + np.array([4.0, 0.0, 0.0]), rig.eye.normal)  # the head moved 4 mm
    rig.run(2.0)
    held = rig.node.counters[f"rejected.{safety.INCONSISTENT}"]
    assert 3 <= held <= 15  # about the window's worth of frames, then the new place is the reference
    assert rig.error()[1] < 1.0 and abs(rig.error()[0] - 210.0) < 1.0


def test_the_implied_eyeball_centre_uses_the_poses_own_depth_when_plausible() -> None:
    T = transform(np.eye(3), np.array([10.0, 0.0, 0.0]))
    eye = EyePose(header=Header(1, 1), tracked=True, center_mm=(0.0, 0.0, 200.0), normal=(0.0, 0.0, -1.0),
                  eyeball_center_mm=(0.0, 0.0, 212.0), confidence=0.9)
    assert np.allclose(safety.implied_eyeball(T, eye), [10.0, 0.0, 212.0])
    implausible = msgspec.structs.replace(eye, eyeball_center_mm=(0.0, 0.0, 900.0))
    assert np.allclose(safety.implied_eyeball(T, implausible), [10.0, 0.0, 200.0 + LIMBUS_DEPTH_MM])
    assert safety.check_consistency(np.zeros(3), [], ArmConfig()) == ""
    assert safety.check_consistency(np.array([6.0, 0.0, 0.0]), [np.zeros(3)] * 3, ArmConfig()) == safety.INCONSISTENT


def test_the_first_target_after_an_enable_needs_a_surer_pose() -> None:
    """The first target is the reference of the jump limits: a barely confident (maybe wrong) pose must not set it."""
    rig = Rig()
    rig.confidence = 0.7  # above min_confidence 0.5, below acquire_min_confidence 0.8
    rig.enable()
    rig.run(0.5)
    assert rig.node.counters[f"rejected.{safety.UNSURE_ACQUIRE}"] >= 10 and not rig.targets
    assert rig.last_state().mode == "idle"
    rig.confidence = 0.9
    rig.run(0.3)
    assert rig.targets
    rig.confidence = 0.7  # once acquired, min_confidence applies
    n = len(rig.targets)
    rig.run(0.3)
    assert len(rig.targets) > n


# ---- a saccade: the eye jumps about the same eyeball centre -----------------------------------------------------


def _saccade(rig: Rig, deg: float, shift_mm: float = 0.0) -> None:
    """Turn the gaze by ``deg`` about the eyeball centre (moved by ``shift_mm`` along x: a moved head)."""
    ball = rig.eye.center - LIMBUS_DEPTH_MM * rig.eye.normal + np.array([shift_mm, 0.0, 0.0])
    turned = rpy_to_matrix(math.radians(deg), 0.0, 0.0) @ rig.eye.normal
    rig.eye = EyeInBase(ball + LIMBUS_DEPTH_MM * turned, turned)


def _max_speed_mm_s(rig: Rig, since: int) -> float:
    tcps = rig.tcp_log[since:]
    return max(pose_delta(a, b)[0] for a, b in zip(tcps, tcps[1:], strict=False)) / DT


def test_a_saccade_is_taken_up_once_its_poses_agree_and_the_arm_moves_there_within_its_limits() -> None:
    rig = Rig()
    rig.enable()
    rig.run(4.0)
    assert rig.error()[1] < 0.5
    start, held = len(rig.tcp_log), rig.tcp
    _saccade(rig, 15.0)  # beyond max_jump_deg
    rig.run(0.3)
    assert rig.node.counters["reacquired"] == 0 and rig.node.counters["rejected.jump"] > 0
    assert rig.moved_since(held) < 0.5  # held while the refused poses have agreed for less than reacquire_after_s
    rig.run(5.0)
    assert rig.node.counters["reacquired"] == 1
    assert rig.error()[1] < 0.5 and abs(rig.error()[0] - rig.cfg.standoff_mm) < 1.0
    assert _max_speed_mm_s(rig, start) <= rig.cfg.v_max_mm_s * 1.02


@pytest.mark.parametrize("case", ["eyeball_moved", "unsure", "off", "scattered"])
def test_a_jump_that_is_not_a_clean_saccade_holds_the_arm_until_a_new_enable(case: str) -> None:
    rig = Rig(**({"reacquire_after_s": 0.0} if case == "off" else {}))
    rig.enable()
    rig.run(4.0)
    held = rig.tcp
    if case == "eyeball_moved":  # the head moved 2 mm as the gaze jumped (or a mirror pick): not the same eye
        _saccade(rig, 15.0, shift_mm=2.0)
    else:
        _saccade(rig, 15.0)
    if case == "unsure":
        rig.confidence = 0.7  # tracked, above min_confidence, below acquire_min_confidence
    if case == "scattered":  # refused targets that do not agree with each other: 15 and 25 deg in turn
        base_normal, ball = rig.eye.normal, rig.eye.center - LIMBUS_DEPTH_MM * rig.eye.normal
        flip = [0]

        def alternate(msg: EyePose) -> EyePose:
            flip[0] ^= 1
            if not flip[0]:
                return msg
            n_b = rpy_to_matrix(math.radians(10.0), 0.0, 0.0) @ base_normal
            inv = np.linalg.inv(rig.camera())
            c = inv[:3, :3] @ (ball + LIMBUS_DEPTH_MM * n_b) + inv[:3, 3]
            n = inv[:3, :3] @ n_b
            return msgspec.structs.replace(msg, center_mm=tuple(float(v) for v in c),
                                           normal=tuple(float(v) for v in n))

        rig.eye_override = alternate
    rig.run(3.0)
    assert rig.node.counters["reacquired"] == 0 and rig.node.counters["rejected.jump"] > 20
    assert rig.moved_since(held) < 0.5
    assert rig.last_state().mode == "holding"


def _follow_a_steady_turn(rig: Rig, deg_s: float, seconds: float) -> list[float]:
    """Turn the gaze steadily about the eyeball centre; the pointing error (deg) after each pose."""
    errors = []
    step = 1.0 / 30.0
    for _ in range(round(seconds / step)):
        _saccade(rig, deg_s * step)
        rig.run(step)
        errors.append(rig.error()[1])
    return errors


def test_an_eye_turning_steadily_is_followed_closely_with_the_goals_motion_fed_forward() -> None:
    """A gaze turning at 6 deg/s (the camera swinging around the eye at 22 mm/s): a profile that slows to stop at
    each smoothed goal trails it; with the goal's velocity fed forward and the goal led over the smoothing's lag,
    the camera keeps up, within the speed limit all the while."""
    trailing = {}
    for ff in (False, True):
        rig = Rig(feedforward=ff, smoothing_tau_s=0.25, max_jump_deg=30.0, max_jump_mm=60.0)
        rig.enable()
        rig.run(4.0)
        start = len(rig.tcp_log)
        errors = _follow_a_steady_turn(rig, 6.0, 3.0)
        trailing[ff] = float(np.mean(errors[15:]))  # once the turn is under way
        assert rig.node.counters["rejected.jump"] == 0
        assert _max_speed_mm_s(rig, start) <= rig.cfg.v_max_mm_s * 1.02
    assert trailing[False] > 1.0
    assert trailing[True] < 0.4 * trailing[False], trailing


def test_the_lead_does_not_carry_the_camera_past_an_eye_that_stops() -> None:
    """After a 6 deg/s turn the eye stops: the goal's lead falls away with its velocity, the camera overshoots the
    gaze by a fraction of a degree at most and settles on it."""
    rig = Rig(smoothing_tau_s=0.25, max_jump_deg=30.0, max_jump_mm=60.0)
    rig.enable()
    rig.run(4.0)
    _follow_a_steady_turn(rig, 6.0, 2.0)
    after = []
    for _ in range(60):  # 2 s of the eye holding still
        rig.run(1.0 / 30.0)
        after.append(rig.error()[1])
    assert max(after) < 0.6, max(after)
    assert after[-1] < 0.1 and abs(rig.error()[0] - rig.cfg.standoff_mm) < 0.5


@pytest.mark.parametrize("offset_mm", [0.5, 8.0])
def test_a_pose_stream_that_walks_the_eye_away_holds_the_arm_within_the_drift_bound(offset_mm: float) -> None:
    """The eye pose of a view frozen with fresh stamps stays fixed in the moving camera's frame: the target walks
    away with the camera, creeping (too slowly for the eyeball-centre check) or in steps the check takes up as
    lasting changes. Once the implied eyeball centre is max_eyeball_drift_mm from where it was when the arm took
    the eye, the arm holds (``eyeball_drift``) until a new enable."""
    rig = Rig()
    rig.enable()
    rig.run(4.0)  # on target
    frozen: dict[str, EyePose] = {}

    def stuck(msg: EyePose) -> EyePose:
        if "pose" not in frozen:
            shifted = (msg.center_mm[0] + offset_mm, msg.center_mm[1], msg.center_mm[2])
            frozen["pose"] = msgspec.structs.replace(msg, center_mm=shifted)
        return msgspec.structs.replace(frozen["pose"], header=msg.header)

    start = rig.tcp
    rig.eye_override = stuck
    rig.run(12.0)
    assert rig.node.counters[f"rejected.{safety.EYEBALL_DRIFT}"] > 10
    assert pose_delta(start, rig.tcp)[0] < rig.cfg.max_eyeball_drift_mm + 10.0
    late = rig.tcp
    rig.run(2.0)
    assert pose_delta(late, rig.tcp)[0] < 0.1 and rig.last_state().limit == safety.EYEBALL_DRIFT

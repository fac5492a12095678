"""What the closed loop needs from the arm: translation and rotation move together, so an eye-in-hand camera
swinging around the eye keeps it in view; and wrong picks of the pose's two-fold ambiguity (which the loop meets
near every frontal view) are seen through by tracking the eyeball centre in the base frame."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from schemas.eye import EyePose
from services.arm.core import (
    EyeInBase,
    Limits,
    at_rest,
    limit_step,
    mirror_normal,
    pose_delta,
    rpy_to_matrix,
    transform,
)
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


# ---- the pose's two-fold ambiguity, seen from the arm -------------------------------------------------------------

LIMBUS_DEPTH_MM = math.sqrt(12.0**2 - 5.9**2)


def _as_pose_stage(msg: EyePose, normal: np.ndarray) -> EyePose:
    """The message with this normal and the eyeball centre the pose stage would publish with it."""
    c = np.array(msg.center_mm)
    return msgspec.structs.replace(msg, normal=tuple(float(v) for v in normal),
                                   eyeball_center_mm=tuple(float(v) for v in c - LIMBUS_DEPTH_MM * normal))


def _wrong_picks_after(rig: Rig, seconds: float) -> None:
    """From ``seconds`` on, every pose carries the mirror solution (as a bad sclera cue would make pose choose)."""
    t_wrong = rig.now_ns + round(seconds * 1e9)

    def override(msg: EyePose) -> EyePose:
        n = np.array(msg.normal)
        return _as_pose_stage(msg, mirror_normal(np.array(msg.center_mm), n) if rig.now_ns >= t_wrong else n)

    rig.eye_override = override


def test_mirror_normal_is_the_circle_poses_other_solution() -> None:
    c = np.array([12.0, -8.0, 215.0])
    los = c / np.linalg.norm(c)
    n = rpy_to_matrix(math.radians(14.0), math.radians(-6.0), 0.0) @ -los
    m = mirror_normal(c, n)
    # same angle to the line of sight, on the other side of it, in the plane of both
    assert float(m @ los) == pytest.approx(float(n @ los), abs=1e-12)
    assert abs(float(np.linalg.det(np.column_stack([n, m, los])))) < 1e-12  # coplanar
    assert np.allclose(mirror_normal(c, m), n, atol=1e-12)
    assert np.allclose(n + m, 2.0 * float(n @ los) * los, atol=1e-12)


def test_the_arm_sees_through_wrong_ambiguity_picks_by_tracking_the_eyeball_centre() -> None:
    rig = Rig()
    _wrong_picks_after(rig, 0.3)
    rig.enable()
    rig.run(6.0)
    assert rig.node.counters["ambiguity_flipped"] > 30
    distance, error, off_axis = rig.error()
    assert error < 1.0 and abs(distance - 210.0) < 1.0 and off_axis < 5.0


def test_without_the_eyeball_centre_wrong_picks_lead_the_arm_away() -> None:
    rig = Rig(eyeball_tracking=False)
    _wrong_picks_after(rig, 0.3)
    rig.enable()
    rig.run(6.0)
    assert rig.node.counters["ambiguity_flipped"] == 0
    assert rig.error()[1] > 5.0  # it turned towards the mirror solution, away from the eye


def test_the_eyeball_centre_is_learnt_from_oblique_views_and_forgotten_at_enable_and_after_a_gap() -> None:
    for forget in ("enable", "gap"):
        rig = Rig(eyeball_reset_s=0.5)
        rig.eye_override = lambda m: _as_pose_stage(m, np.array(m.normal))
        rig.enable()
        rig.run(0.5)  # the eye is seen 10 deg off the camera's axis at first: oblique
        ball = rig.node.eyeball_at(rig.now_ns)
        assert ball is not None
        true_center = rig.eye.center - LIMBUS_DEPTH_MM * rig.eye.normal
        # to within the rig's one-tick lag between the pose the eye is seen from and the one the node looks up
        assert np.linalg.norm(ball.center - true_center) < 0.3
        if forget == "enable":
            rig.enable()
        else:
            rig.sending = False
            rig.run(0.6)
        assert rig.node.eyeball_at(rig.now_ns) is None


def test_near_frontal_views_do_not_teach_the_eyeball_centre() -> None:
    rig = Rig()
    cam = rig.camera()
    rig.eye = EyeInBase(rig.eye.center, -cam[:3, 2])  # facing the camera (3 deg off its line of sight at most)
    rig.eye_override = lambda m: _as_pose_stage(m, np.array(m.normal))
    rig.enable()
    rig.run(1.0)
    assert rig.node.eyeball_at(rig.now_ns) is None and rig.error()[1] < 0.1

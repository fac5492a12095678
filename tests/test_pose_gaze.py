"""The pose stage as the one gaze estimator in the closed loop: the camera's pose from ``arm/state``, the eyeball
centre tracked in the robot base (where it stays put while the camera moves), the ellipse normal fused with the
direction from that centre near frontal views, and the mirror solution seen through."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from schemas import ArmState, CameraCalibration, EllipseMsg, EyePose, Header, IrisFit
from services.common.anatomy import IRIS_RADIUS_MM, LIMBUS_DEPTH_MM
from services.common.geometry import (
    FloatArray,
    Intrinsics,
    angle_between_deg,
    conic_to_ellipse,
    normalize_ellipse,
    project_circle_conic,
)
from services.common.transforms import interpolate, invert, pose_delta, pose_to_msg, rpy_to_matrix, transform
from services.pose.config import PoseConfig
from services.pose.core import (
    Choice,
    CirclePose,
    Eyeball,
    EyeballParams,
    axis_sigma_px,
    camera_pose_at,
    centre_biased,
    coin_flip,
    fuse_gaze,
    limbus_settled,
    mirror_normal,
    normal_sigma,
    relative_support,
    update_eyeball,
    update_residuals,
)
from services.pose.node import PoseNode

CAM = Intrinsics(1920, 1080, 1400.0, 1400.0, 959.5, 539.5)
DEPTH = LIMBUS_DEPTH_MM
FRAME_NS = 33_333_333
T0_NS = 5_000_000_000
BALL = np.array([40.0, -20.0, 0.0])  # the eyeball centre in the base frame


def _calibration() -> CameraCalibration:
    return CameraCalibration(header=Header(seq=0, stamp_ns=0), width=CAM.width, height=CAM.height,
                             distortion_model="plumb_bob", D=(), K=tuple(CAM.K.ravel()))


def _camera_facing(gaze_base: FloatArray, distance_mm: float, off_deg: float, roll_deg: float = 0.0) -> FloatArray:
    """A camera on the gaze axis of an eye at BALL, ``distance_mm`` from the iris, turned ``off_deg`` about its
    own x axis so that it sees the iris that much obliquely (0: head-on)."""
    z = -gaze_base / np.linalg.norm(gaze_base)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(z, x), z]) @ rpy_to_matrix(0.0, 0.0, math.radians(roll_deg))
    iris = BALL + DEPTH * gaze_base
    T = transform(R, iris - distance_mm * z)
    turn = transform(rpy_to_matrix(math.radians(off_deg), 0.0, 0.0), np.zeros(3))
    pivot = transform(np.eye(3), iris)
    return pivot @ turn @ invert(pivot) @ T


def _gaze(pitch_deg: float, yaw_deg: float = 0.0) -> FloatArray:
    """The eye's gaze in the base: looking up (+z) turned about x by ``pitch`` and about y by ``yaw``."""
    return rpy_to_matrix(math.radians(pitch_deg), math.radians(yaw_deg), 0.0) @ np.array([0.0, 0.0, 1.0])


def _fit(i: int, T_base_cam: FloatArray, gaze_base: FloatArray, rng: np.random.Generator | None = None,
         noise_px: float = 0.0, sclera_px: FloatArray | None = None) -> IrisFit:
    inv = invert(T_base_cam)
    ball_cam = inv[:3, :3] @ BALL + inv[:3, 3]
    n_cam = inv[:3, :3] @ gaze_base
    e = conic_to_ellipse(project_circle_conic(CAM.K, ball_cam + DEPTH * n_cam, n_cam, IRIS_RADIUS_MM))
    if rng is not None and noise_px:
        e = normalize_ellipse(e.cx + rng.normal(0, noise_px), e.cy + rng.normal(0, noise_px),
                              e.a + rng.normal(0, noise_px), e.b + rng.normal(0, noise_px), e.angle_deg)
    s = CAM.project(ball_cam)[0] if sclera_px is None else sclera_px
    return IrisFit(header=Header(seq=i, stamp_ns=T0_NS + i * FRAME_NS, frame_id="cam0"), found=True,
                   iris=EllipseMsg(*e), confidence=0.9, sclera_center_px=(float(s[0]), float(s[1])))


def _arm_state(i: int, T_base_cam: FloatArray, stamp_ns: int | None = None) -> ArmState:
    return ArmState(header=Header(seq=i, stamp_ns=T0_NS + i * FRAME_NS if stamp_ns is None else stamp_ns),
                    mode="tracking", tcp=pose_to_msg(T_base_cam), camera=pose_to_msg(T_base_cam), connected=True)


def msgspec_replace(fit: IrisFit, **changes: object) -> IrisFit:
    return msgspec.structs.replace(fit, **changes)


def _eye(node: PoseNode, fit: IrisFit) -> EyePose:
    out = node.handle("iris", fit, now_ns=0)
    assert len(out) == 1 and isinstance(out[0][1], EyePose)
    return out[0][1]


def _error_deg(pose: EyePose, T_base_cam: FloatArray, gaze_base: FloatArray) -> float:
    assert pose.tracked and pose.normal is not None
    return angle_between_deg(T_base_cam[:3, :3] @ np.array(pose.normal), gaze_base)


# ---- pure parts -------------------------------------------------------------------------------------------------


def test_mirror_normal_is_the_circle_poses_other_solution() -> None:
    c = np.array([12.0, -8.0, 215.0])
    los = c / np.linalg.norm(c)
    n = rpy_to_matrix(math.radians(14.0), math.radians(-6.0), 0.0) @ -los
    m = mirror_normal(c, n)
    # same angle to the line of sight, on the other side of it, in the plane of both
    assert float(m @ los) == pytest.approx(float(n @ los), abs=1e-12)
    assert abs(float(np.linalg.det(np.column_stack([n, m, los])))) < 1e-12  # coplanar
    assert np.allclose(mirror_normal(c, m), n, atol=1e-12)


def test_the_camera_pose_at_a_frame_is_interpolated_between_reports_or_unknown_beyond_the_gap() -> None:
    A = transform(np.eye(3), np.array([0.0, 0.0, 0.0]))
    B = transform(rpy_to_matrix(0.0, 0.0, math.radians(10.0)), np.array([20.0, 0.0, 0.0]))
    history = [(1_000, A), (21_000, B)]
    mid = camera_pose_at(history, 11_000, max_gap_ns=50_000)
    assert mid is not None
    d, ang = pose_delta(mid, interpolate(A, B, 0.5))
    assert d < 1e-9 and ang < 1e-9 and mid[0, 3] == pytest.approx(10.0)
    assert camera_pose_at(history, 1_000, 10) is A  # a report at the very stamp
    near = camera_pose_at(history, 30_000, max_gap_ns=10_000)  # after the last report, within the gap
    assert near is B
    assert camera_pose_at(history, 40_000, max_gap_ns=10_000) is None
    assert camera_pose_at(history, 11_000, max_gap_ns=5_000) is None  # reports too far apart to interpolate
    assert camera_pose_at([], 11_000, max_gap_ns=5_000) is None


def test_the_normals_error_is_largest_head_on_and_falls_with_obliquity() -> None:
    c = np.array([0.0, 0.0, 200.0])
    sig = [math.degrees(normal_sigma(rpy_to_matrix(math.radians(t), 0.0, 0.0) @ np.array([0.0, 0.0, -1.0]), c,
                                     40.0, 0.2)) for t in (0.0, 3.0, 10.0, 30.0)]
    assert sig == sorted(sig, reverse=True)
    assert sig[0] == pytest.approx(6.9, abs=0.1) and sig[2] == pytest.approx(2.4, abs=0.1)
    assert sig[3] == pytest.approx(0.81, abs=0.02)
    # a bigger iris, a sharper fit: a smaller error
    assert normal_sigma(np.array([0.0, 0.0, -1.0]), c, 80.0, 0.1) == pytest.approx(math.radians(sig[0]) / 2)


def test_gaze_fusion_pulls_a_frontal_normal_to_the_eyeball_direction_and_gates_a_disagreeing_one() -> None:
    p = EyeballParams()
    T = np.eye(4)
    center = np.array([5.0, -3.0, 210.0])
    truth = np.array([0.0, 0.0, -1.0])
    ball = Eyeball(center - DEPTH * truth, 0.001, 0.0)  # well learnt: 0.03 mm
    noisy = rpy_to_matrix(math.radians(1.5), 0.0, 0.0) @ truth  # the ellipse's normal 1.5 deg off, head on
    g = fuse_gaze(center, noisy, 60.0, ball, T, DEPTH, p)
    assert g.fused and not g.disagree
    assert angle_between_deg(g.normal, truth) < 0.5 < 1.5
    assert g.sigma_rad < normal_sigma(noisy, center, 60.0, p.axis_sigma_px)
    # an eyeball centre 8 mm off (a moved head, a wrong track): 37 deg off the normal, beyond what even a head-on
    # normal's error (5.6 deg here) explains: the normal alone
    far = Eyeball(ball.center + np.array([8.0, 0.0, 0.0]), 0.01, 0.0)
    g = fuse_gaze(center, noisy, 60.0, far, T, DEPTH, p)
    assert g.disagree and not g.fused and np.allclose(g.normal, noisy)
    # ... and the normal, head on, is the less sure of the two: nothing says it is the right one (the node
    # publishes such a pose untracked)
    assert g.unresolved and g.ellipse_sigma_rad > g.direction_sigma_rad
    # from an oblique view the normal is sure (0.6 deg) and a loosely known centre (1.2 mm: 6.6 deg) 6 mm off
    # disagrees with it: the normal is reported, resolved
    oblique = rpy_to_matrix(math.radians(30.0), 0.0, 0.0) @ truth
    loose = Eyeball(center - DEPTH * oblique + np.array([6.0, 0.0, 0.0]), 1.2**2, 0.0)
    g = fuse_gaze(center, oblique, 60.0, loose, T, DEPTH, p)
    assert g.disagree and not g.unresolved and np.allclose(g.normal, oblique)
    none = fuse_gaze(center, noisy, 60.0, None, T, DEPTH, p)
    assert not none.fused and not none.unresolved and none.direction_sigma_rad == math.inf


def test_a_coin_flip_counts_only_where_the_other_pick_would_move_the_reported_gaze() -> None:
    p = EyeballParams()
    T = np.eye(4)
    center = np.array([5.0, -3.0, 210.0])
    # 5.5 deg off the line of sight: the candidates 11 deg apart, the normal known to 2.8 deg
    n = rpy_to_matrix(math.radians(5.5), 0.0, 0.0) @ (-center / np.linalg.norm(center))
    mirror = mirror_normal(center, n)
    chosen, other = CirclePose(center, n), CirclePose(center, mirror)
    gaze = fuse_gaze(center, n, 60.0, None, T, DEPTH, p)  # no tracked eyeball centre: the normal alone

    def flip(margin: float, ball: Eyeball | None) -> bool:
        g = gaze if ball is None else fuse_gaze(center, n, 60.0, ball, T, DEPTH, p)
        return coin_flip(Choice(chosen, 0, "none", margin, 11.0), g, other, 60.0, ball, T, DEPTH, p, None, 0.5,
                         5.0)

    assert flip(0.1, None)  # 11 deg apart, nothing to tell them: lost
    assert not flip(0.6, None)  # sure enough
    # a well-learnt eyeball centre outweighs the ellipse: either pick fuses to nearly the same gaze (the mirror
    # is still within the fusion's gate)
    assert not flip(0.1, Eyeball(center - DEPTH * n, 1e-4, 0.0))


def test_the_tracked_eyeball_centre_averages_its_samples_and_its_variance_grows_unobserved() -> None:
    p = EyeballParams(process_mm2_s=0.1)
    ball = update_eyeball(None, Eyeball(np.array([1.0, 0.0, 0.0]), 1.0, 0.0), 0.0, p)
    ball = update_eyeball(ball, Eyeball(np.array([-1.0, 0.0, 0.0]), 1.0, 0.0), 0.0, p)
    assert ball is not None and ball.var == pytest.approx(0.5) and np.allclose(ball.center, 0.0)
    assert ball.at(10.0, p).var == pytest.approx(1.5)
    assert update_eyeball(ball, None, 1.0, p) is ball


def test_new_settings_are_validated_naming_the_key() -> None:
    for key, value in (("camera_pose_max_gap_ms", 0.0), ("ellipse_axis_sigma_px", -1.0),
                       ("eyeball_process_mm2_s", -0.1), ("gaze_gate_sigmas", float("nan")),
                       ("min_ambiguity_margin", 1.5), ("eyeball_update_step_mm", -1.0),
                       ("eyeball_update_min_support", 1.5), ("eyeball_update_min_support", -0.1)):
        with pytest.raises(ValueError, match=key):
            PoseConfig(**{key: value}).validate()  # type: ignore[arg-type]


# ---- the node in the closed loop --------------------------------------------------------------------------------


def _node(**cfg: object) -> PoseNode:
    node = PoseNode(PoseConfig(filter_enabled=False, **cfg))  # type: ignore[arg-type]
    node.handle("camera_info", _calibration(), now_ns=0)
    return node


def _run_facing(node: PoseNode, frames: int, seed: int, noise_px: float) -> list[float]:
    """1 s seen 12 deg obliquely while the camera swings around the eye, then the camera faces the eye's gaze
    (within 1 deg) while the eye turns slowly about x by +-4 deg: the gaze errors of the frontal part (of the
    frames published tracked: a coin flip between far-apart candidates is published untracked.ambiguous)."""
    rng = np.random.default_rng(seed)
    errors = []
    for i in range(frames):
        pitch = 4.0 * math.sin(2.0 * math.pi * i / 90.0)
        g = _gaze(pitch)
        off = 12.0 if i < 30 else 1.0 * math.sin(i / 7.0)
        T = _camera_facing(g, 210.0, off, roll_deg=0.3 * i)
        node.handle("arm/state", _arm_state(i, T), now_ns=0)
        pose = _eye(node, _fit(i, T, g, rng, noise_px))
        if i >= 40 and pose.tracked:
            errors.append(_error_deg(pose, T, g))
    return errors


def test_near_frontal_the_fused_gaze_beats_the_ellipse_normal_alone() -> None:
    fused_node = _node()
    fused = _run_facing(fused_node, 240, seed=3, noise_px=0.1)
    alone_node = _node(gaze_fusion=False)
    alone = _run_facing(alone_node, 240, seed=3, noise_px=0.1)
    # the oblique second (12 deg, the camera only rolling: nothing moves the eye in the base frame) is a coin flip
    # whatever the sclera box says, frame after frame; head-on, every frame is tracked
    assert len(fused) == 200 and fused_node.counters["untracked.ambiguous"] == 30
    # the ellipse alone cannot tell a few of its head-on candidates apart (14 deg apart, 3.4 deg sigma): lost
    assert 30 < alone_node.counters["untracked.ambiguous"] < 70 and len(alone) >= 160
    assert fused_node.counters["gaze.fused"] >= 230 and fused_node.counters["gaze.disagree"] == 0
    assert fused_node.counters["world_changed"] == 0
    # 0.1 px on the axes of a 39 px iris: the ellipse alone is 6.5 deg off at p95 head-on, fused 0.6 deg
    assert np.percentile(fused, 95) < 0.25 * np.percentile(alone, 95), (np.percentile(fused, 95),
                                                                         np.percentile(alone, 95))
    assert max(fused) < 1.5


def test_the_eyeball_centre_is_tracked_in_the_base_while_the_camera_moves() -> None:
    node = _node()
    g = _gaze(15.0)
    tracked = []
    for i in range(60):  # the camera moves 60 mm sideways and turns, seeing the iris 10-25 deg obliquely
        T = _camera_facing(g, 210.0, 10.0 + 0.25 * i) @ transform(np.eye(3), np.array([i * 1.0, 0.0, 0.0]))
        node.handle("arm/state", _arm_state(i, T), now_ns=0)
        pose = _eye(node, _fit(i, T, g))
        if pose.tracked:
            assert _error_deg(pose, T, g) < 1e-3
            tracked.append(i)
        else:  # 10 deg obliquely one frame's sclera box is a coin flip, however often repeated ...
            assert pose.untracked_reason == "ambiguous" and not tracked
    # ... until the camera's motion has shown which candidate's eyeball centre stays put in the base
    assert tracked and tracked[0] <= 15 and tracked == list(range(tracked[0], 60))
    assert pose.confidence > 0.85
    state = node._ambiguity
    assert state is not None and state.eyeball is not None
    assert np.linalg.norm(state.eyeball.center - BALL) < 1e-3  # in the base frame: it stayed put
    eyeball_cam = np.array(pose.eyeball_center_mm)
    assert np.linalg.norm(T[:3, :3] @ eyeball_cam + T[:3, 3] - BALL) < 1e-3


def test_a_sclera_box_on_the_wrong_side_near_frontal_does_not_flip_the_gaze() -> None:
    """Once the eyeball centre is known, a sclera centre that points to the mirror solution (a biased box)
    cannot take over while the camera faces the eye (3-6 deg obliquely)."""
    node = _node()
    g = _gaze(5.0)
    worst = 0.0
    for i in range(150):
        off = 15.0 if i < 30 else 3.0 + 3.0 * abs(math.sin(i / 11.0))
        T = _camera_facing(g, 210.0, off)
        node.handle("arm/state", _arm_state(i, T), now_ns=0)
        fit = _fit(i, T, g)
        if i >= 30:  # the sclera centre moved to the mirror solution's projected eyeball centre
            inv = invert(T)
            c = inv[:3, :3] @ (BALL + DEPTH * g) + inv[:3, 3]
            wrong = c - DEPTH * mirror_normal(c, inv[:3, :3] @ g)
            fit = _fit(i, T, g, sclera_px=CAM.project(wrong)[0])
        pose = _eye(node, fit)
        if i >= 30:
            worst = max(worst, _error_deg(pose, T, g))
    assert worst < 0.5


def test_a_bad_arm_state_is_rejected_and_counted_and_the_frame_still_gets_a_pose() -> None:
    node = _node()
    T = _camera_facing(_gaze(10.0), 210.0, 35.0)  # oblique enough for one frame's sclera to decide
    good = _arm_state(0, T)
    bad_q = good.camera.orientation.__class__(x=0.0, y=0.0, z=0.0, w=0.5)  # not a unit quaternion
    bad = ArmState(header=good.header, mode="tracking", tcp=good.tcp,
                   camera=good.camera.__class__(position=good.camera.position, orientation=bad_q), connected=True)
    assert node.handle("arm/state", bad, now_ns=0) == []
    assert node.counters["rejected.bad_arm_state"] == 1
    pose = _eye(node, _fit(0, T, _gaze(10.0)))
    assert pose.tracked  # without the camera's pose: the camera's own frame
    # the camera's pose arrives: the history restarts in the base frame, once
    node.handle("arm/state", _arm_state(1, T), now_ns=0)
    assert _eye(node, _fit(1, T, _gaze(10.0))).tracked
    assert node.counters["world_changed"] == 1
    # reports out of stamp order are dropped, not interpolated
    node.handle("arm/state", _arm_state(0, T), now_ns=0)
    assert [s for s, _ in node._cameras] == [T0_NS + FRAME_NS]


def test_an_outlying_sample_is_left_out_until_they_keep_coming() -> None:
    p = EyeballParams(process_mm2_s=0.0)
    ball = Eyeball(np.zeros(3), 0.01, 0.0)
    far = Eyeball(np.array([5.0, 0.0, 0.0]), 0.01, 0.0)  # a lid over the limbus, a mis-fit
    out = update_eyeball(ball, far, 0.1, p)
    assert out is not None and np.allclose(out.center, 0.0) and out.outliers == 1
    for k in range(2, p.outlier_reset):
        out = update_eyeball(out, far, 0.1 * k, p)
        assert out is not None and np.allclose(out.center, 0.0) and out.outliers == k
    out = update_eyeball(out, far, 1.0, p)  # outlier_reset in a row: the tracked centre was the wrong one
    assert out is not None and np.allclose(out.center, far.center) and out.outliers == 0
    near = update_eyeball(ball, Eyeball(np.array([0.1, 0.0, 0.0]), 0.01, 0.0), 0.1, p)
    assert near is not None and near.center[0] == pytest.approx(0.05) and near.outliers == 0


def test_scattered_outliers_never_replace_the_tracked_centre() -> None:
    """A blink or an instrument across the limbus: mis-fits in a row that disagree with each other as much as with
    the tracked centre leave it where it is; only outliers that agree with each other start it anew."""
    p = EyeballParams(process_mm2_s=0.0)
    ball = Eyeball(np.zeros(3), 0.01, 0.0)
    out: Eyeball | None = ball
    for k in range(3 * p.outlier_reset):  # each 5 mm off, each in another direction
        angle = 2.0 * math.pi * k / 7.0
        sample = Eyeball(np.array([5.0 * math.cos(angle), 5.0 * math.sin(angle), 0.0]), 0.01, 0.0)
        out = update_eyeball(out, sample, 0.1 * (k + 1), p)
        assert out is not None and np.allclose(out.center, 0.0), k
    assert out is not None and out.outliers < p.outlier_reset
    # outliers that agree with each other (the head moved 5 mm) take over after outlier_reset of them, averaged
    for k in range(p.outlier_reset):
        sample = Eyeball(np.array([0.0, 5.0 + (0.1 if k % 2 else -0.1), 0.0]), 0.01, 0.0)
        out = update_eyeball(out, sample, 2.0 + 0.1 * k, p)
        assert out is not None
        if k < p.outlier_reset - 1:
            assert np.allclose(out.center, 0.0), k
    assert out is not None and out.center[1] == pytest.approx(5.0, abs=0.05) and out.outliers == 0
    assert out.var < 0.01  # the run's samples were folded together, not just the last one kept


def test_the_normals_averaged_against_the_centre_start_anew_with_a_new_centre() -> None:
    n, d, c = np.array([0.0, 0.0, -1.0]), np.array([0.1, 0.0, -1.0]), np.zeros(3)
    s = update_residuals(None, n, d, 0.02, 0.0, 2.0, c, 1.0)
    s = update_residuals(s, n, d, 0.02, 0.5, 2.0, c + 0.5, 1.0)  # the centre refined, not replaced
    assert s.t0_s == 0.0 and s.sum_w == pytest.approx(2500.0 * (1.0 + math.exp(-0.25)))
    assert centre_biased(s, 0.0, 4.0, 0.5) and not centre_biased(s, 0.0, 4.0, 1.0)  # not before least_s
    assert not centre_biased(s, 0.1, 4.0)  # the centre's own error explains the difference
    for fresh in (update_residuals(s, n, n, 0.02, 1.0, 2.0, c + 2.0, 1.0),  # a new centre
                  update_residuals(s, n, n, 0.02, 0.2, 2.0, c, 1.0)):  # time went back
        assert fresh.sum_w == pytest.approx(2500.0) and not centre_biased(fresh, 0.0, 4.0)


def test_a_partly_seen_limbus_knows_its_axes_less_well() -> None:
    # the share of the limbus seen divides the axis error by its power: half of it, twice squared
    assert axis_sigma_px(0.5, 100, 0.2, 0.1) == pytest.approx(0.1)
    assert axis_sigma_px(0.5, 100, 0.2, 0.1, support=0.5, support_power=2.0) == pytest.approx(0.4)
    assert axis_sigma_px(0.5, 100, 0.2, 0.1, support=0.0, support_power=2.0) == pytest.approx(0.1)  # not reported
    assert axis_sigma_px(0.5, 100, 0.2, 0.1, support=0.01, support_power=2.0) == pytest.approx(0.1 / 0.04)  # floor
    assert axis_sigma_px(0.0, 0, 0.2, 0.1, support=0.5, support_power=1.0) == pytest.approx(0.4)  # the default too


def _biased_fit(i: int, T_base_cam: FloatArray, gaze_base: FloatArray, normal_base: FloatArray,
                support: float) -> IrisFit:
    """The iris where the eye at BALL looking along ``gaze_base`` has it, its ellipse that of a circle facing
    ``normal_base``: a fit whose normal is off while its centre is right (a lid over the limbus)."""
    inv = invert(T_base_cam)
    ball_cam = inv[:3, :3] @ BALL + inv[:3, 3]
    centre = ball_cam + DEPTH * (inv[:3, :3] @ gaze_base)
    e = conic_to_ellipse(project_circle_conic(CAM.K, centre, inv[:3, :3] @ normal_base, IRIS_RADIUS_MM))
    s = CAM.project(ball_cam)[0]
    return IrisFit(header=Header(seq=i, stamp_ns=T0_NS + i * FRAME_NS, frame_id="cam0"), found=True,
                   iris=EllipseMsg(*e), confidence=0.9, sclera_center_px=(float(s[0]), float(s[1])), support=support)


def _oblique_views(node: PoseNode, g: FloatArray, frames: range) -> None:
    """Oblique, changing views of the eye looking along ``g`` (12 +- 3 deg off its axis), each fit seeing all of
    the limbus: what the tracked eyeball centre learns from."""
    for i in frames:
        T = _camera_facing(g, 210.0, 12.0 + 3.0 * math.cos(i / 3.0))
        node.handle("arm/state", _arm_state(i, T), now_ns=0)
        _eye(node, msgspec_replace(_fit(i, T, g), support=1.0))


def _learnt_centre(node: PoseNode, g: FloatArray) -> FloatArray:
    """15 oblique views (the centre is learnt); the tracked centre then."""
    _oblique_views(node, g, range(15))
    assert node._ambiguity is not None and node._ambiguity.eyeball is not None
    return node._ambiguity.eyeball.center.copy()


def test_a_blinks_partial_fit_moves_the_tracked_eyeball_centre_less_or_not_at_all() -> None:
    """A lid half over the limbus leaves the fit's minor axis extrapolated: its normal is off by degrees while its
    edges fit well. A fit that saw markedly less of the limbus than the recent ones (under
    ``eyeball_update_min_support`` of them: a lid closing or opening) teaches the tracked eyeball centre nothing (in
    a closed-loop run one such frame after a blink moved it 0.17 mm: a 1 deg gaze error held for the 28 s of
    fixation that followed); with that rule off, it teaches it far less than a fit that does not say what it saw
    (support 0), and a fit that saw nearly as much as the recent ones (0.95) still teaches it, a little less."""
    moved = {}
    for support, rule in ((0.0, 0.9), (0.5, 0.9), (0.95, 0.9), (0.5, 0.0)):
        node = _node(eyeball_update_min_support=rule)
        g = _gaze(0.0)
        before = _learnt_centre(node, g)
        T = _camera_facing(g, 210.0, 12.0)
        node.handle("arm/state", _arm_state(15, T), now_ns=0)
        _eye(node, _biased_fit(15, T, g, _gaze(4.0), support))
        assert node._ambiguity is not None and node._ambiguity.eyeball is not None
        moved[support, rule] = float(np.linalg.norm(node._ambiguity.eyeball.center - before))
    assert moved[0.0, 0.9] > 0.01 and moved[0.5, 0.9] == 0.0, moved
    assert 0.0 < moved[0.95, 0.9] < moved[0.0, 0.9], moved
    assert 0.0 < moved[0.5, 0.0] < 0.2 * moved[0.0, 0.9], moved


def test_the_frames_just_after_a_blink_teach_the_tracked_eyeball_centre_nothing() -> None:
    """A lid reopening biases the fits for a frame or two after it stops visibly cutting the limbus (one that saw
    98 % of it, its minor axis 0.5 px short, moved the centre 0.27 mm in a closed-loop run: 1.9 deg held for 28 s).
    Within ``eyeball_update_settle_s`` of a fit that missed the limbus or saw markedly less of it, a fit teaches
    the centre nothing, however much of the limbus it saw; once the limbus has been seen undisturbed that long,
    fits teach it again."""
    moved = {}
    for settle in (0.25, 0.0):
        node = _node(eyeball_update_settle_s=settle)
        g = _gaze(0.0)
        before = _learnt_centre(node, g)
        closed = IrisFit(header=Header(seq=15, stamp_ns=T0_NS + 15 * FRAME_NS, frame_id="cam0"), found=False,
                         reason="no_iris_box")
        assert not _eye(node, closed).tracked
        T = _camera_facing(g, 210.0, 12.0)
        node.handle("arm/state", _arm_state(16, T), now_ns=0)
        _eye(node, _biased_fit(16, T, g, _gaze(4.0), 1.0))  # the lid is off the limbus, the fit still biased
        assert node._ambiguity is not None and node._ambiguity.eyeball is not None
        moved[settle] = float(np.linalg.norm(node._ambiguity.eyeball.center - before))
        if settle:
            var = node._ambiguity.eyeball.var
            _oblique_views(node, g, range(17, 30))  # 0.43 s of undisturbed views: the centre learns again
            assert node._ambiguity.eyeball is not None and node._ambiguity.eyeball.var < var
    assert moved[0.25] == 0.0 and moved[0.0] > 0.01, moved


def test_the_limbus_settles_after_a_disturbance() -> None:
    assert limbus_settled(None, 1.0, False, 0.25) == (True, None)
    assert limbus_settled(None, 1.0, True, 0.25) == (False, 1.0)
    assert limbus_settled(1.0, 1.2, False, 0.25) == (False, 1.0)
    assert limbus_settled(1.0, 1.25, False, 0.25) == (True, 1.0)
    assert limbus_settled(1.0, 0.5, False, 0.25) == (True, None)  # time went back: anew
    assert limbus_settled(1.0, 1.1, False, 0.0) == (True, 1.0)


def test_the_limbus_seen_counts_against_what_the_recent_fits_saw() -> None:
    rel, state = relative_support(None, 0.9, 0.0, 1.0)
    assert rel == 1.0 and state == (0.0, 0.9)
    rel, state = relative_support(state, 0.45, 0.033, 1.0)  # a lid comes over half of it
    assert rel == pytest.approx(0.45 / (0.45 + 0.45 * math.exp(-0.033)), rel=1e-6) and rel < 0.52
    for k in range(90):  # a limbus always seen in part (lids over a still eye): it becomes the reference
        rel, state = relative_support(state, 0.45, 0.066 + k / 30.0, 1.0)
    assert rel > 0.95
    assert relative_support(state, 0.0, 5.0, 1.0) == (0.0, state)  # not reported: nothing changes
    rel, state = relative_support(state, 0.9, 5.1, 1.0)  # a fit that saw more raises the reference at once
    assert rel == 1.0 and state == (5.1, 0.9)

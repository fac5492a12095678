"""PoseNode with built messages: calibration, fits, every frame answered, bad input counted."""

from __future__ import annotations

import logging
import math

import cv2
import msgspec
import numpy as np
import pytest

from schemas import (
    CameraCalibration,
    EllipseMsg,
    EyePose,
    Header,
    IrisFit,
    RawImage,
    StageStamp,
    decode,
    encode,
)
from services.common.geometry import FloatArray, Intrinsics, angle_between_deg, conic_to_ellipse, project_circle_conic
from services.pose.config import PoseConfig
from services.pose.core import fit_conic
from services.pose.node import PoseNode

cv2.setNumThreads(1)

CAM = Intrinsics(1920, 1080, 1400.0, 1400.0, 959.5, 539.5)
DEPTH = math.sqrt(12.0**2 - 5.9**2)
FRAME_NS = 33_333_333


def calibration(D: tuple[float, ...] = (), model: str = "plumb_bob", K: tuple[float, ...] | None = None
                ) -> CameraCalibration:
    return CameraCalibration(header=Header(seq=0, stamp_ns=0), width=CAM.width, height=CAM.height,
                             distortion_model=model, D=D, K=K if K is not None else tuple(CAM.K.ravel()))


def gaze(yaw_deg: float, pitch_deg: float) -> FloatArray:
    """Eye turned ``yaw`` about the camera's y axis after ``pitch`` about its x axis; (0, 0) faces the camera."""
    p, y = math.radians(pitch_deg), math.radians(yaw_deg)
    n = np.array([0.0, math.sin(p), -math.cos(p)])
    return np.array([n[0] * math.cos(y) + n[2] * math.sin(y), n[1], -n[0] * math.sin(y) + n[2] * math.cos(y)])


def fit_for(seq: int, eyeball: FloatArray, normal: FloatArray, *, sclera: bool = True, confidence: float = 0.9,
            ) -> IrisFit:
    """What a perfect fit stage would publish for this eye (truth from the geometry module)."""
    center = eyeball + DEPTH * normal
    e = conic_to_ellipse(project_circle_conic(CAM.K, center, normal, 5.9))
    s = CAM.project(eyeball)[0]
    header = Header(seq=seq, stamp_ns=1_000_000_000 + seq * FRAME_NS, frame_id="cam0",
                    trace=(StageStamp("fit", 1, 2),))
    return IrisFit(header=header, found=True, iris=EllipseMsg(*e), confidence=confidence,
                   sclera_center_px=(float(s[0]), float(s[1])) if sclera else None)


def bad_fit(seq: int, **ellipse: float) -> IrisFit:
    good = {"cx": 900.0, "cy": 500.0, "a": 80.0, "b": 60.0, "angle_deg": 10.0}
    return IrisFit(header=Header(seq=seq, stamp_ns=seq * FRAME_NS), found=True,
                   iris=EllipseMsg(**{**good, **ellipse}), confidence=0.9)


def one_eye(node: PoseNode, msg: IrisFit) -> EyePose:
    out = node.handle("iris", msg, now_ns=0)
    assert len(out) == 1 and out[0][0] == "eye"
    pose = out[0][1]
    assert isinstance(pose, EyePose)
    assert pose.header == msg.header  # copied unchanged
    decode(EyePose, *encode(pose))  # valid on the wire (runs EyePose.validate)
    return pose


EYEBALL = np.array([8.0, -5.0, 110.0])


def test_calibration_then_fits_give_the_true_pose() -> None:
    node = PoseNode()
    assert node.handle("camera_info", calibration(), now_ns=0) == []
    for seq, yaw in enumerate(range(-30, 31, 5)):
        n = gaze(yaw, 30.0)
        pose = one_eye(node, fit_for(seq, EYEBALL, n))
        assert pose.tracked and pose.center_mm is not None and pose.normal is not None
        assert pose.ambiguity == "sclera" and pose.method == "exact"
        assert pose.eyeball_center_mm is not None
        # the filter follows a 5 deg/frame turn (150 deg/s) less than one frame behind (measured <= 3.1 deg)
        assert angle_between_deg(np.array(pose.normal), n) < 3.5
        assert np.linalg.norm(np.array(pose.eyeball_center_mm) - EYEBALL) < 0.2
        # consistency with the predicted pose dips while the filter learns the turn rate, then recovers
        assert (0.3 if seq < 8 else 0.75) < pose.confidence <= 0.9
    assert node.counters["tracked"] == 13 and node.counters["published.eye"] == 13


def test_static_eye_is_exact_through_the_filter() -> None:
    node = PoseNode()
    node.handle("camera_info", calibration(), now_ns=0)
    n = gaze(-20.0, 25.0)
    poses = [one_eye(node, fit_for(seq, EYEBALL, n)) for seq in range(5)]
    pose = poses[-1]
    assert pose.normal is not None and pose.center_mm is not None
    assert angle_between_deg(np.array(pose.normal), n) < 1e-5
    assert np.linalg.norm(np.array(pose.center_mm) - (EYEBALL + DEPTH * n)) < 1e-6
    # an oblique view: the gaze is sharp (its factor > 0.99); a still eye under a still camera proves nothing
    # beyond what one frame's sclera says, however many frames repeat it: the fit's 0.9 times that pick's chance
    assert all(p.confidence == pytest.approx(poses[0].confidence, abs=1e-3) for p in poses)
    assert 0.85 < pose.confidence < 0.9


def test_near_frontal_uses_continuity() -> None:
    node = PoseNode(PoseConfig(filter_enabled=False))
    node.handle("camera_info", calibration(), now_ns=0)
    eyeball = np.array([0.0, 0.0, 110.0])
    rules = []
    for seq, yaw in enumerate((20.0, 12.0, 6.0, 2.0, 1.0, 0.5, 1.5)):
        n = gaze(yaw, 0.0)
        pose = one_eye(node, fit_for(seq, eyeball, n))
        assert pose.normal is not None
        assert angle_between_deg(np.array(pose.normal), n) < 1e-5
        rules.append(pose.ambiguity)
    # at 6 deg the sclera's evidence is weighted down (the two eyeball centres are close) and the tracked
    # eyeball centre decides
    assert rules[:2] == ["sclera"] * 2 and rules[-4:] == ["continuity"] * 4


def test_repeated_camera_info_keeps_the_history_a_new_one_restarts_it() -> None:
    """Capture repeats camera_info every N frames: the same calibration must not restart the filter or the
    ambiguity tracks (it did, every 30 frames); a different one must."""
    node = PoseNode()
    node.handle("camera_info", calibration(), now_ns=0)
    n = gaze(-20.0, 25.0)
    first = [one_eye(node, fit_for(seq, EYEBALL, n)) for seq in range(4)][0]
    node.handle("camera_info", calibration(), now_ns=0)
    pose = one_eye(node, fit_for(4, EYEBALL, n))
    assert node.counters["filter_reset"] == 1  # only the first frame started it
    assert pose.ambiguity == "sclera" and pose.confidence == pytest.approx(first.confidence, abs=1e-3)
    fx_changed = (1500.0, 0.0, 959.5, 0.0, 1500.0, 539.5, 0.0, 0.0, 1.0)
    node.handle("camera_info", calibration(K=fx_changed), now_ns=0)
    one_eye(node, fit_for(5, EYEBALL, n))
    assert node.counters["filter_reset"] == 2


def test_missing_calibration_gives_untracked_poses() -> None:
    node = PoseNode()
    pose = one_eye(node, fit_for(1, EYEBALL, gaze(10.0, 10.0)))
    assert not pose.tracked and pose.center_mm is None and pose.confidence == 0.0
    assert pose.iris is not None  # the fit is passed on for display
    assert node.counters["untracked.no_calibration"] == 1


def test_not_found_gives_untracked_pose() -> None:
    node = PoseNode()
    node.handle("camera_info", calibration(), now_ns=0)
    msg = IrisFit(header=Header(seq=4, stamp_ns=5), found=False, reason="no_region")
    pose = one_eye(node, msg)
    assert not pose.tracked
    assert node.counters["untracked.not_found"] == 1


@pytest.mark.parametrize(
    ("ellipse", "reason"),
    [
        ({"a": 50.0, "b": 60.0}, "bad_ellipse"),
        ({"a": 0.0, "b": 0.0}, "bad_ellipse"),
        ({"cx": float("nan")}, "bad_ellipse"),
        ({"b": float("inf")}, "bad_ellipse"),
        ({"angle_deg": 200.0}, "bad_ellipse"),
        ({"cx": 5000.0}, "outside_image"),
        ({"cy": -300.0}, "outside_image"),
        ({"a": 5000.0}, "outside_image"),
        ({"b": 1.0}, "too_small"),
        ({"b": 5.0}, "too_oblique"),
    ],
)
def test_bad_ellipses_are_counted_logged_and_answered(ellipse: dict[str, float], reason: str,
                                                      caplog: pytest.LogCaptureFixture) -> None:
    node = PoseNode()
    node.handle("camera_info", calibration(), now_ns=0)
    with caplog.at_level(logging.WARNING, logger="irisnav.pose"):
        pose = one_eye(node, bad_fit(3, **ellipse))
    assert not pose.tracked
    assert (pose.iris is None) == (reason == "bad_ellipse")  # only a valid ellipse is passed on for display
    assert node.counters[f"rejected.{reason}"] == 1
    assert sum(v for k, v in node.counters.items() if k.startswith("rejected.")) == 1
    assert [r for r in caplog.records if reason in r.getMessage()], caplog.text


def test_failed_undistortion_is_counted_as_degenerate() -> None:
    node = PoseNode(PoseConfig(max_tilt_deg=89.5))
    node.handle("camera_info", calibration(D=(50.0, 0.0, 0.0, 0.0, 0.0)), now_ns=0)
    pose = one_eye(node, bad_fit(1, cx=960.0, cy=540.0, a=900.0, b=20.0, angle_deg=45.0))
    assert not pose.tracked and pose.iris is not None
    assert node.counters["rejected.degenerate"] == 1


def test_repeated_rejections_log_sparingly(caplog: pytest.LogCaptureFixture) -> None:
    node = PoseNode()
    node.handle("camera_info", calibration(), now_ns=0)
    with caplog.at_level(logging.WARNING, logger="irisnav.pose"):
        for seq in range(250):
            one_eye(node, bad_fit(seq, a=0.0, b=0.0))
    assert node.counters["rejected.bad_ellipse"] == 250
    assert len(caplog.records) == 3  # 1st, 100th, 200th


def test_bad_sclera_is_ignored_and_counted() -> None:
    node = PoseNode()
    node.handle("camera_info", calibration(), now_ns=0)
    msg = msgspec.structs.replace(fit_for(1, EYEBALL, gaze(20.0, 20.0)), sclera_center_px=(float("nan"), 3.0))
    pose = one_eye(node, msg)
    # without a sclera centre nothing tells the two oblique candidates apart: a coin flip, published untracked
    assert not pose.tracked and pose.iris is not None and pose.ambiguity == "none"
    assert pose.untracked_reason == "ambiguous"
    assert node.counters["rejected.bad_sclera"] == 1 and node.counters["untracked.ambiguous"] == 1
    # looking into the camera the two candidates meet and the pick does not matter: tracked without a sclera (a
    # fresh node: 33 ms after a 40 deg different gaze the jump alone would make the pose too unsure to track)
    node = PoseNode()
    node.handle("camera_info", calibration(), now_ns=0)
    msg = msgspec.structs.replace(fit_for(2, EYEBALL, -EYEBALL / np.linalg.norm(EYEBALL)), sclera_center_px=None)
    assert one_eye(node, msg).tracked


@pytest.mark.parametrize(
    "calib",
    [calibration(K=(1.0, 0.0, 0.0)), calibration(K=(0.0, 0, 959.5, 0, 1400.0, 539.5, 0, 0, 1)),
     calibration(D=(0.1, 0.0, 0.0, 0.0), model="equidistant"), calibration(D=(0.1, 0.2, 0.3))],
)
def test_bad_calibration_is_rejected(calib: CameraCalibration) -> None:
    node = PoseNode()
    assert node.handle("camera_info", calib, now_ns=0) == []
    assert node.counters["rejected.bad_calibration"] == 1
    assert not one_eye(node, fit_for(1, EYEBALL, gaze(0.0, 20.0))).tracked
    assert node.counters["untracked.no_calibration"] == 1


def test_wrong_message_types_and_topics_are_counted() -> None:
    node = PoseNode()
    img = RawImage(header=Header(seq=1, stamp_ns=1), width=1, height=1, encoding="mono8", step=1,
                   data=memoryview(b"\0"))
    assert node.handle("iris", img, now_ns=0) == []
    assert node.handle("camera_info", img, now_ns=0) == []
    assert node.handle("regions", img, now_ns=0) == []
    assert node.counters["rejected.wrong_type"] == 2 and node.counters["rejected.unknown_topic"] == 1


def test_paper_method_is_selectable_and_close_for_a_centred_eye() -> None:
    node = PoseNode(PoseConfig(method="paper"))
    node.handle("camera_info", calibration(), now_ns=0)
    n = gaze(-25.0, 30.0)
    pose = one_eye(node, fit_for(1, np.array([0.0, 0.0, 110.45]), n))
    assert pose.method == "paper" and pose.normal is not None
    assert angle_between_deg(np.array(pose.normal), n) < 0.2  # measured 0.08 deg


def test_distorted_calibration_undistorts_the_ellipse() -> None:
    D = (-0.25, 0.08, 0.001, -0.0015, 0.0)
    n, eyeball = gaze(-15.0, 20.0), np.array([30.0, 18.0, 110.0])
    truth = fit_for(1, eyeball, n)
    assert truth.iris is not None and truth.sclera_center_px is not None
    # the distorted image of the rim and of the sclera centre, as a fit stage would see them
    t = np.linspace(0, 2 * math.pi, 360, endpoint=False)
    e = truth.iris
    c, s = math.cos(math.radians(e.angle_deg)), math.sin(math.radians(e.angle_deg))
    rim = np.column_stack([e.cx + c * e.a * np.cos(t) - s * e.b * np.sin(t),
                           e.cy + s * e.a * np.cos(t) + c * e.b * np.sin(t)])
    pts = np.vstack([rim, [truth.sclera_center_px]])
    rays = np.column_stack([(pts[:, 0] - CAM.cx) / CAM.fx, (pts[:, 1] - CAM.cy) / CAM.fy, np.ones(len(pts))])
    raw = np.asarray(cv2.projectPoints(rays, np.zeros(3), np.zeros(3), CAM.K, np.array(D))[0], dtype=np.float64)
    raw = raw.reshape(-1, 2)
    seen = conic_to_ellipse(fit_conic(raw[:-1]))
    sclera = (float(raw[-1, 0]), float(raw[-1, 1]))
    msg = msgspec.structs.replace(truth, iris=EllipseMsg(*seen), sclera_center_px=sclera)

    plain = PoseNode(PoseConfig(undistort=False))
    plain.handle("camera_info", calibration(D=D), now_ns=0)
    fixed = PoseNode()
    fixed.handle("camera_info", calibration(D=D), now_ns=0)
    err_plain = angle_between_deg(np.array(one_eye(plain, msg).normal), n)
    pose = one_eye(fixed, msg)
    assert pose.normal is not None and pose.center_mm is not None and pose.ambiguity == "sclera"
    err_fixed = angle_between_deg(np.array(pose.normal), n)
    assert err_fixed < 0.2 < 3.0 < err_plain, (err_fixed, err_plain)
    assert np.linalg.norm(np.array(pose.center_mm) - (eyeball + DEPTH * n)) < 0.2


def test_jump_lowers_confidence_and_resets_the_filter() -> None:
    node = PoseNode(PoseConfig(min_confidence=0.1))  # above the default gate (0.01)
    node.handle("camera_info", calibration(), now_ns=0)
    n = gaze(10.0, 20.0)
    for seq in range(3):
        steady = one_eye(node, fit_for(seq, EYEBALL, n))
    assert steady.confidence > 0.75
    # a 12 mm jump: its confidence falls below min_confidence, so the frame is lost rather than followed
    jumped = one_eye(node, fit_for(3, EYEBALL + np.array([12.0, 0.0, 0.0]), n))
    assert not jumped.tracked and jumped.iris is not None and node.counters["untracked.low_confidence"] == 1
    assert node.counters["filter_reset"] == 2  # first frame and the jump
    # the next frames agree with the new place, but the tracked eyeball centre (12 mm away) disagrees with them,
    # and it is the surer of the two: which is wrong (a moved head, or a mis-fit) nothing tells, so they are lost
    # (untracked.gaze_disagree) until the centre has started anew from them; then tracked again, exactly there
    moved = EYEBALL + np.array([12.0, 0.0, 0.0])
    after = [one_eye(node, fit_for(seq, moved, n)) for seq in range(4, 14)]
    lost = [p for p in after if not p.tracked]
    assert lost and all(p.untracked_reason == "gaze_disagree" and p.iris is not None for p in lost)
    assert len(lost) <= 8 and all(p.tracked for p in after[len(lost):])  # a quarter of a second, then followed
    assert node.counters["untracked.gaze_disagree"] == len(lost)
    assert after[-1].confidence > 0.75 and after[-1].center_mm is not None
    assert np.linalg.norm(np.array(after[-1].center_mm) - (moved + DEPTH * n)) < 1e-6


def test_config_validation_names_the_field() -> None:
    for bad, field in (({"iris_radius_mm": -1.0}, "iris_radius_mm"), ({"eyeball_radius_mm": 5.0}, "eyeball_radius_mm"),
                       ({"method": "magic"}, "method"), ({"frontal_deg": float("nan")}, "frontal_deg"),
                       ({"max_tilt_deg": 95.0}, "max_tilt_deg"), ({"filter_beta_center": -0.1}, "filter_beta_center"),
                       ({"sclera_bias_frac": -0.5}, "sclera_bias_frac")):
        with pytest.raises(ValueError, match=field):
            PoseConfig(**bad).validate()  # type: ignore[arg-type]
        with pytest.raises(ValueError, match=field):
            PoseNode(PoseConfig(**bad))  # type: ignore[arg-type]
    with pytest.raises(msgspec.ValidationError, match="unknown field"):
        msgspec.convert({"iris_radius": 6.0}, PoseConfig)
    assert msgspec.convert({"method": "paper", "iris_radius_mm": 6.0}, PoseConfig).iris_radius_mm == 6.0
    PoseConfig().validate()


def test_a_tracked_centre_that_keeps_disagreeing_at_frontal_views_is_forgotten() -> None:
    """A head that moved while the eye looks at the camera: the tracked eyeball centre (learnt from oblique
    views, where it can learn) contradicts every frontal normal, and frontal views cannot teach it anew. A lid's
    mis-fit disagrees for a frame or two; this keeps on, so after disagree_forget_s the centre is forgotten and the
    normal alone is reported (not lost for good)."""
    node = PoseNode(PoseConfig())
    node.handle("camera_info", calibration(), now_ns=0)
    seq = 0
    for yaw in np.linspace(25.0, 1.0, 40):  # from an oblique view to frontal: the centre is learnt
        learnt = one_eye(node, fit_for(seq, EYEBALL, gaze(float(yaw), 0.5)))
        seq += 1
    assert learnt.tracked and node.counters["gaze.fused"] > 0
    moved = EYEBALL + np.array([3.0, 0.0, 0.0])
    poses = []
    for _ in range(60):
        poses.append(one_eye(node, fit_for(seq, moved, gaze(1.0, 0.5))))
        seq += 1
    lost = next(i for i, p in enumerate(poses) if p.untracked_reason != "gaze_disagree")
    period_s = FRAME_NS * 1e-9
    assert PoseConfig().disagree_forget_s <= lost * period_s <= PoseConfig().disagree_forget_s + 2 * period_s
    assert node.counters["gaze.centre_forgotten"] == 1
    # the centre forgotten, nothing tells the two gazes apart in this still view (the sclera box alone is a coin
    # flip here): the iris is reported, the gaze in doubt, never a wrong one ...
    for p in poses[lost:]:
        assert p.untracked_reason == "ambiguous" and p.iris is not None if not p.tracked else \
            angle_between_deg(np.array(p.normal), gaze(1.0, 0.5)) < 3.0
    # ... until the eye turns and shows where its centre now is (not lost for good)
    turned = [one_eye(node, fit_for(seq + k, moved, gaze(1.0 + 0.5 * k, 0.5))) for k in range(40)]
    for k, p in enumerate(turned):
        assert not p.tracked or angle_between_deg(np.array(p.normal), gaze(1.0 + 0.5 * k, 0.5)) < 3.0
    assert all(p.tracked for p in turned[-10:])


def test_a_tracked_centre_that_is_off_within_the_gate_is_found_out_and_forgotten() -> None:
    """A centre 1.5 mm off (a wrong pick, a small move of the head): at frontal views each normal is known to
    only some degrees, so every frame agrees with the centre within the fusion's gate, and the fusion follows the
    centre, 8 deg off, for good. Averaged, the normals are clearly elsewhere: once the oblique views that taught the
    centre have faded from the average (a few seconds), the centre is forgotten and the normals alone are right
    again."""
    def run(cfg: PoseConfig) -> tuple[list[float], PoseNode]:
        node = PoseNode(cfg)
        node.handle("camera_info", calibration(), now_ns=0)
        seq = 0
        for yaw in np.linspace(25.0, 1.0, 40):  # learnt from an oblique view on
            one_eye(node, fit_for(seq, EYEBALL, gaze(float(yaw), 0.5)))
            seq += 1
        moved = EYEBALL + np.array([1.5, 0.0, 0.0])
        errors = []
        for _ in range(180):
            pose = one_eye(node, fit_for(seq, moved, gaze(1.0, 0.5)))
            seq += 1
            if not pose.tracked:  # a coin flip between the two gazes (the iris still reported)
                assert pose.untracked_reason == "ambiguous" and pose.iris is not None
                errors.append(None)
                continue
            assert pose.normal is not None
            errors.append(angle_between_deg(np.array(pose.normal), gaze(1.0, 0.5)))
        return errors, node

    errors, node = run(PoseConfig())
    assert node.counters["gaze.centre_biased"] == 1 and node.counters["gaze.centre_forgotten"] == 1
    assert max(e for e in errors[:10] if e is not None) > 5.0  # the fusion followed the centre at first
    # within 5 s it is found out: no longer reported; with the centre gone, nothing proves which of the two gazes
    # this still, slightly oblique view shows, so the gaze is in doubt rather than wrong
    assert all(e is None or e < 0.5 for e in errors[150:])
    kept, _ = run(PoseConfig(centre_bias_sigmas=1e9))  # the check off: the bias stays
    assert all(e is not None and e > 5.0 for e in kept[150:])

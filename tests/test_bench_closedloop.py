"""``irisnav bench closedloop``: its measuring functions on hand-made recordings, the eye-motion scripts' motions,
and one short real run of the closed-loop graph."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from irisnav.bench import closedloop as cl
from schemas import ArmState, EllipseMsg, EyePose, EyeTruth, Header, Pose, Quaternion, StageStamp, Vector3
from schemas.arm import ArmMode
from services.common.geometry import angle_between_deg
from services.sim.errors import SynthError
from services.sim.scenes import (
    ARM_SCENARIOS,
    EYE_SCRIPTS,
    MIN_JERK_PEAK,
    SCENES,
    SWEEP_PERIOD_S,
    EyeScript,
    eye_script,
    gaze_angle_deg,
    get_arm_scenario,
    script_gaze,
    script_scenario_name,
)

FACING = (0.0, 0.0, -1.0)


def tilted(deg: float) -> tuple[float, float, float]:
    """(0, 0, -1) turned by ``deg`` about x."""
    a = math.radians(deg)
    return (0.0, math.sin(a), -math.cos(a))


def truth(seq: int, normal: tuple[float, float, float] = FACING, z: float = 210.0) -> EyeTruth:
    return EyeTruth(header=Header(seq=seq, stamp_ns=1_000_000 * seq), iris=EllipseMsg(320.0, 240.0, 42.0, 42.0, 0.0),
                    iris_center_px=(320.0, 240.0), center_mm=(0.0, 0.0, z), normal=normal,
                    eyeball_center_mm=(0.0, 0.0, z + 10.45), iris_radius_mm=5.9)


def eye(seq: int, normal: tuple[float, float, float] | None = FACING, confidence: float = 0.9,
        trace: tuple[StageStamp, ...] = (), stamp_ns: int = 0) -> EyePose:
    tracked = normal is not None
    return EyePose(header=Header(seq=seq, stamp_ns=stamp_ns, trace=trace), tracked=tracked,
                   center_mm=(0.0, 0.0, 210.0) if tracked else None, normal=normal, confidence=confidence)


# ---- measuring --------------------------------------------------------------------------------------------------


def test_gaze_errors_tracking_and_the_split_by_view() -> None:
    tr = {0: truth(0), 1: truth(1), 2: truth(2, tilted(10.0)), 3: truth(3), 4: truth(4)}
    eyes = {0: eye(0), 1: eye(1, tilted(1.0)), 2: eye(2, tilted(16.0), confidence=0.3), 3: eye(3, None),
            7: eye(7)}  # frame 4: no eye pose; frame 7: no truth
    errors = cl.gaze_errors(tr, eyes)
    assert sorted(errors) == [0, 1, 2]
    assert errors[0] == pytest.approx(0.0, abs=1e-6)
    assert errors[1] == pytest.approx(1.0, abs=1e-9) and errors[2] == pytest.approx(6.0, abs=1e-9)
    assert cl.tracking(tr, eyes) == {"frames": 5, "tracked": 3, "untracked": 1, "missing": 1, "low_confidence": 1}
    s = cl.summary(list(errors.values()), over=5.0)
    assert s == {"n": 3, "mean": pytest.approx(7.0 / 3.0, abs=1e-3), "p95": pytest.approx(5.5, abs=1e-3),
                 "max": 6.0, "over": 1}
    by = cl.gaze_by_view(tr, errors)  # frames 0 and 1 seen head-on, frame 2 10 deg obliquely
    assert by["frontal"]["n"] == 2 and by["frontal"]["max"] == 1.0
    assert by["oblique"] == {"n": 1, "mean": 6.0, "p95": 6.0, "max": 6.0, "over": 1}
    assert cl.summary([]) == {"n": 0, "mean": None, "p95": None, "max": None}


def test_eye_speeds_and_the_moving_settled_split() -> None:
    gazes = [script_gaze(float(i), 0.0) for i in range(4)]  # 1 deg a frame
    assert cl.eye_speeds(gazes, 30.0) == pytest.approx([0.0, 30.0, 30.0, 30.0], abs=1e-6)
    speeds = [0.0] * 30
    speeds[10] = speeds[11] = 5.0  # at 10 frames/s: the eye moves at 1.0 and 1.1 s
    got = cl.phases(speeds, 10.0, acquire_s=0.5)
    want = ["acquire"] * 5 + ["settled"] * 5 + ["moving"] * 7 + [""] * 5 + ["settled"] * 8
    assert got == want
    assert cl.phases([0.0, 1.9, 2.1], 1.0, acquire_s=0.0) == ["settled", "settled", "moving"]


def test_the_arms_approach_after_a_late_acquisition_is_not_scored() -> None:
    # the arm took its first target in time: the script's acquisition window alone
    assert cl.scored_from(4.0, 0.6) == 4.0
    # a pose that stayed ambiguous until the eye turned: the approach after the late first target is left out
    assert cl.scored_from(4.0, 5.1) == pytest.approx(5.1 + cl.APPROACH_S)
    assert cl.scored_from(4.0, None) == 4.0  # never acquired: every frame after the window counts (and fails)
    speeds = [0.0] * 10 + [5.0] * 20 + [0.0] * 20
    phase_of = cl.phases(speeds, 10.0, acquire_s=cl.scored_from(1.0, 1.5, approach_s=1.0))
    assert phase_of[:25] == ["acquire"] * 25 and phase_of[25] == "moving"


def test_pointing_error_and_distance_by_phase() -> None:
    tr = {0: truth(0), 1: truth(1, tilted(2.0), z=212.0), 2: truth(2, tilted(1.0), z=209.0), 3: truth(3)}
    phase_of = ["acquire", "moving", "moving", "settled"]
    moving = cl.aim(tr, phase_of, "moving", 210.0)
    assert moving["frames"] == 2
    assert moving["error_mean_deg"] == pytest.approx(1.5, abs=1e-3) and moving["error_max_deg"] == 2.0
    assert (moving["distance_mean_mm"], moving["distance_min_mm"], moving["distance_max_mm"]) == (210.5, 209.0, 212.0)
    assert moving["distance_p95_dev_mm"] == pytest.approx(1.95, abs=1e-3)  # |dev| 2 and 1
    settled = cl.aim(tr, phase_of, "settled", 210.0)
    assert settled["frames"] == 1 and settled["error_mean_deg"] == 0.0 and settled["distance_p95_dev_mm"] == 0.0
    assert cl.aim(tr, phase_of, "", 210.0)["error_mean_deg"] is None


def test_latency_from_capture_and_from_exposure() -> None:
    ms = 1_000_000
    msgs = {}
    rx = {}
    for seq, (render_end, received) in enumerate([(100, 110), (200, 220), (300, 330)]):
        trace = (StageStamp("capture", render_end * ms, render_end * ms + ms), StageStamp("detect", 0, 0))
        msgs[seq] = eye(seq, trace=trace, stamp_ns=(render_end - 40) * ms)  # exposure 40 ms before
        rx[seq] = received * ms
    msgs[3] = eye(3, stamp_ns=0)  # never received: not counted
    lat = cl.latency(msgs, rx)
    assert lat == {"n": 3, "p50": 20.0, "p99": pytest.approx(29.8), "exposure_p50": 60.0,
                   "exposure_p99": pytest.approx(69.8)}
    assert cl.latency({}, {}) == {"n": 0, "p50": None, "p99": None, "exposure_p50": None, "exposure_p99": None}


def test_skipped_frames_per_stage_and_merged_counters() -> None:
    counters = {"capture": {"published.image": 100}, "detect": {"received.image": 98, "skipped.image": 4},
                "fit": {"received.regions": 94}, "pose": {"skipped.iris": 2}, "arm": {"skipped.eye": 1},
                "recorder": {"skipped.image": 3, "rerun.thinned.image": 1, "dropped.tap": 2}}
    assert cl.skipped(counters) == {"detect": 4, "fit": 0, "pose": 2, "arm": 1, "lost_before_detect": 2,
                                    "recorder_not_drawn": 4, "recorder_dropped": 2}
    assert cl.skipped({"detect": {"skipped.image": 1}}) == {"detect": 1, "fit": None, "pose": None, "arm": None,
                                                           "lost_before_detect": None}
    assert cl.merge_counters({"received.eye": 10, "skipped.eye": 1}, {"received.eye": 9, "rejected.jump": 3}) == \
        {"received.eye": 10, "rejected.jump": 3, "skipped.eye": 1}


def test_cpu_window_and_split() -> None:
    samples = [cl.CpuSample(0.0, {"capture": 1.0, "detect": 1.0}),
               cl.CpuSample(1.0, {"capture": 2.0, "detect": 1.5, "bench": 0.1}),
               cl.CpuSample(3.0, {"capture": 4.0, "detect": 2.5, "fit": 0.5, "bench": 0.3, "recorder": 1.0}),
               cl.CpuSample(5.0, {"capture": 9.0, "detect": 9.0})]
    window, cpu = cl.cpu_window(samples, 0.5, 4.0)
    assert window == 2.0 and cpu == {"capture": 2.0, "detect": 1.0, "fit": 0.5, "bench": 0.2, "recorder": 1.0}
    split = cl.cpu_split(window, cpu, frames=40)
    assert split["capture_cores"] == 1.0 and split["capture_ms_per_frame"] == 50.0
    assert split["pipeline_cores"] == 0.75 and split["stage_cores"] == {"detect": 0.5, "fit": 0.25, "pose": 0.0,
                                                                        "arm": 0.0}
    assert (split["recorder_cores"], split["router_cores"], split["bench_cores"]) == (0.5, 0.0, 0.1)
    assert cl.cpu_window(samples, 3.5, 4.5) == (0.0, {})


def test_an_arm_held_on_a_refused_jump() -> None:
    def state(mode: ArmMode, limit: str, enabled: bool = True) -> ArmState:
        return ArmState(header=Header(seq=0, stamp_ns=0), mode=mode, tcp=Pose(Vector3(0.0, 0.0, 0.0),
                        Quaternion(0.0, 0.0, 0.0, 1.0)), enabled=enabled, connected=True, limit=limit)

    assert cl.held_by_refusal(state("holding", "jump")) and cl.held_by_refusal(state("holding", "target_rate"))
    assert not cl.held_by_refusal(state("holding", "low_confidence"))
    assert not cl.held_by_refusal(state("tracking", ""))
    assert not cl.held_by_refusal(state("disabled", "jump", enabled=False)) and not cl.held_by_refusal(None)


def figures(**over: Any) -> dict[str, Any]:
    """One script's figures, meeting every target unless ``over`` changes a flat figure."""
    flat = {"gaze_p95_deg": 0.5, "gaze_max_deg": 1.0, "gaze_over_5deg": 0, "aim_moving_mean_deg": 0.5,
            "aim_moving_p95_deg": 1.0, "aim_settled_mean_deg": 0.1, "distance_moving_p95_dev_mm": 0.5,
            "distance_settled_p95_dev_mm": 0.2, "latency_eye_p99_ms": 30.0, "detect_skipped": 0, "fps_ratio": 1.0,
            **over}
    return {"gaze_deg": {"p95": flat["gaze_p95_deg"], "max": flat["gaze_max_deg"], "over": flat["gaze_over_5deg"]},
            "aim_moving": {"error_mean_deg": flat["aim_moving_mean_deg"], "error_p95_deg": flat["aim_moving_p95_deg"],
                           "distance_p95_dev_mm": flat["distance_moving_p95_dev_mm"]},
            "aim_settled": {"error_mean_deg": flat["aim_settled_mean_deg"],
                            "distance_p95_dev_mm": flat["distance_settled_p95_dev_mm"]},
            "latency_eye_ms": {"p99": flat["latency_eye_p99_ms"]}, "skipped": {"detect": flat["detect_skipped"]},
            "fps_ratio": flat["fps_ratio"]}


def test_targets_pass_and_fail_per_script() -> None:
    ok = cl.check_targets({"a": figures(), "b": figures(aim_settled_mean_deg=None)})
    assert set(ok) == set(cl.TARGETS) and all(t["pass"] for t in ok.values())
    assert ok["aim_settled_mean_deg"]["per_script"] == {"a": True, "b": None}
    bad = cl.check_targets({"a": figures(gaze_max_deg=3.5, fps_ratio=0.5), "b": figures(gaze_max_deg=4.0)})
    assert not bad["gaze_max_deg"]["pass"] and bad["gaze_max_deg"]["worst"] == 4.0
    assert bad["gaze_max_deg"]["worst_script"] == "b" and bad["gaze_max_deg"]["limit"] == "<= 3"
    assert not bad["fps_ratio"]["pass"] and bad["fps_ratio"]["worst_script"] == "a"
    assert bad["gaze_p95_deg"]["pass"]
    # no script has the figure (the blink script alone: no eye motion once the arm has the eye): not applicable,
    # which the report says rather than "met" or "MISSED"
    none = cl.check_targets({"a": figures(aim_moving_mean_deg=None)})
    assert none["aim_moving_mean_deg"]["pass"] is None and none["aim_moving_mean_deg"]["worst"] is None
    assert "aim_moving_mean_deg n/a (no such frames)" in cl.report({}, none, 210.0)


def test_script_choice_and_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    assert cl.parse_scripts("saccades, sweep,saccades") == ["saccades", "sweep"]
    with pytest.raises(ValueError, match="known: sweep, saccades, tremor, blink, shadow"):
        cl.parse_scripts("sweep,wobble")
    assert cl.plan(["sweep", "blink"], 1.0) == {"sweep": 30.0, "blink": 30.0}
    for argv, message in ((["--scripts", "wobble"], "unknown script wobble; known: sweep, saccades"),
                          (["--minutes", "0"], "--minutes"), (["--fps", "0"], "--fps"),
                          (["--reenable", "-1"], "--reenable")):
        with pytest.raises(SystemExit) as exc:
            cl.main(argv)
        assert exc.value.code == 2
        assert message in capsys.readouterr().err


# ---- the scripts ------------------------------------------------------------------------------------------------


def fixations(script: EyeScript) -> list[tuple[float, float]]:
    return [script.start_deg] + [(m.x_deg, m.y_deg) for m in script.moves]


def test_saccades_jump_10_to_20_degrees_fast_then_fixate_1_to_2_s() -> None:
    s = eye_script("saccades", 60.0)
    assert len(s.moves) >= 25 and s.moves[0].start_s >= s.acquire_s
    points = fixations(s)
    for a, b, m in zip(points, points[1:], s.moves, strict=False):
        amp = gaze_angle_deg(a, b)
        assert 10.0 <= amp <= 20.0
        assert 300.0 <= MIN_JERK_PEAK * amp / m.duration_s <= 500.0 + 1e-9
        assert max(abs(b[0]), abs(b[1])) <= 20.0
        assert gaze_angle_deg(s.angles_at(m.end_s), b) < 1e-5  # arrived (acos near 1: ~1e-6)
    for m, n in zip(s.moves, s.moves[1:], strict=False):
        assert 1.0 <= n.start_s - m.end_s <= 2.0
    assert s.duration_s - s.moves[-1].end_s >= 1.0
    assert eye_script("saccades", 60.0) == s and eye_script("saccades", 30.0).moves == s.moves[:len(
        eye_script("saccades", 30.0).moves)]  # seeded: a shorter run plays the same jumps


def test_the_sweep_stays_within_30_degrees_at_10_deg_s() -> None:
    s = eye_script("sweep", 60.0)
    t = np.arange(0.0, s.duration_s, 1.0 / 30.0)
    xy = np.array([s.angles_at(v) for v in t])
    assert np.abs(xy).max() == pytest.approx(30.0, abs=0.01) and np.abs(xy).max() <= 30.0
    assert [w.axis for w in s.waves] == ["x", "y"]  # about x, then about y
    gazes = [s.gaze_at(v) for v in t]
    speeds = cl.eye_speeds(gazes, 30.0)
    assert max(speeds) == pytest.approx(10.0, abs=0.05)
    assert s.angles_at(s.duration_s) == (0.0, 0.0) and s.angles_at(s.waves[-1].end_s) == pytest.approx((0.0, 0.0))
    short = eye_script("sweep", 6.0)  # at least one whole sweep
    assert short.duration_s == pytest.approx(short.acquire_s + SWEEP_PERIOD_S + 1.0)


def test_tremor_is_a_fixation_with_small_movements() -> None:
    s = eye_script("tremor", 60.0)
    fix = s.moves[0]
    t = np.arange(fix.end_s + 1.0, s.duration_s, 1.0 / 30.0)
    off = [gaze_angle_deg(s.angles_at(v), (fix.x_deg, fix.y_deg)) for v in t]
    assert max(off) < 1.0
    points = fixations(s)[1:]
    jumps = [gaze_angle_deg(a, b) for a, b in zip(points, points[1:], strict=False)]
    assert len(jumps) >= 20 and min(jumps) >= 0.09 and max(jumps) <= 0.51
    # between microsaccades the tremor alone stays under the bench's "still" speed
    quiet = [v for v in t if all(not (m.start_s - 0.05 <= v <= m.end_s + 0.05) for m in s.moves)]
    speeds = [angle_between_deg(s.gaze_at(v - 0.01), s.gaze_at(v + 0.01)) / 0.02 for v in quiet]
    assert len(quiet) > 0.8 * len(t) and 0.2 < max(speeds) < cl.STILL_DEG_S


def test_blinks_close_the_lids_over_300_ms_and_hide_the_iris() -> None:
    sc = get_arm_scenario("eye-blink@20s@30fps")
    s = sc.motion
    assert isinstance(s, EyeScript) and len(s.blinks) >= 3
    for a, b in zip(s.blinks, s.blinks[1:], strict=False):
        assert 3.0 <= b.start_s - a.start_s <= 5.0
    b = s.blinks[0]
    assert b.end_s - b.start_s == pytest.approx(0.3)
    assert s.lid_closure(b.start_s - 0.01) == 0.0 and s.lid_closure(b.start_s + 0.12) == 1.0
    assert s.lid_closure(b.end_s + 0.01) == 0.0
    fps = sc.scene.fps
    open_i, shut_i = round((b.start_s - 0.5) * fps), round((b.start_s + 0.12) * fps)
    assert sc.scene.render(open_i)[1].iris_visible_fraction > 0.99
    assert sc.scene.render(shut_i)[1].iris_visible_fraction < 0.01


def test_shadows_cross_the_eye_while_it_turns_slowly() -> None:
    sc = get_arm_scenario("eye-shadow@20s@30fps")
    s = sc.motion
    assert isinstance(s, EyeScript) and len(s.crossings) >= 4 and s.moves
    c = s.crossings[0]
    mid = sc.scene.spec(round((c.start_s + c.duration_s / 2) * sc.scene.fps)).appearance
    assert len(mid.shadows) == 1 and abs(mid.shadows[0].offset_px) < 10.0  # through the image centre
    gazes = [sc.scene.gaze(sc.scene.time(i)) for i in range(sc.scene.frames)]
    assert max(cl.eye_speeds(gazes, sc.scene.fps)) < 10.0


def test_script_scenarios_by_name() -> None:
    assert {f"eye-{s}" for s in EYE_SCRIPTS} <= set(ARM_SCENARIOS) & set(SCENES)
    sc = get_arm_scenario("eye-saccades@12s@20fps")
    assert (sc.scene.fps, sc.scene.frames, sc.standoff_mm) == (20.0, 241, 210.0)
    assert script_scenario_name("tremor", 12.5, 30.0) == "eye-tremor@12.5s@30fps"
    default = get_arm_scenario("eye-tremor")
    assert (default.scene.fps, default.scene.frames) == (30.0, 1801)
    same = get_arm_scenario(script_scenario_name("tremor", 60.0, 30.0))
    assert np.allclose(default.scene.gaze(0.37), same.scene.gaze(0.37))
    rig = get_arm_scenario("arm640steps")  # the same rig and start as the arm scenarios
    assert sc.scene.eyeball_center_mm == rig.scene.eyeball_center_mm and sc.scene.camera == rig.scene.camera
    assert np.allclose(sc.T_world_camera_start(), rig.T_world_camera_start())
    with pytest.raises(SynthError, match="known: sweep, saccades"):
        get_arm_scenario("eye-wobble@10s")
    with pytest.raises(SynthError, match="eye-NAME@SECONDSs"):
        get_arm_scenario("eye-sweep@fast")
    with pytest.raises(SynthError, match="frame rate"):
        get_arm_scenario("eye-sweep@10s@0fps")


# ---- a real run -------------------------------------------------------------------------------------------------


def _numbers(x: Any) -> list[float]:
    if isinstance(x, dict):
        return [v for y in x.values() for v in _numbers(y)]
    if isinstance(x, list):
        return [v for y in x for v in _numbers(y)]
    return [float(x)] if isinstance(x, int | float) and not isinstance(x, bool) else []


@pytest.mark.slow
def test_a_short_run_writes_every_figure(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "closedloop.json"
    assert cl.main(["--minutes", "0.2", "--scripts", "saccades", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "saccades" in printed and "capture (renderer, test rig)" in printed and "targets:" in printed
    fig = json.loads(out.read_text())
    assert set(fig["scripts"]) == {"saccades"} and set(fig["targets"]) == set(cl.TARGETS)
    assert all(isinstance(t["pass"], bool) for t in fig["targets"].values())
    s = fig["scripts"]["saccades"]
    assert all(math.isfinite(v) for v in _numbers(fig))
    assert s["acquired_s"] is not None and 0.0 <= s["acquired_s"] < s["seconds"]
    flat = cl.flat_figures(s)
    assert all(v is not None for v in flat.values()), flat
    # before the arm takes the eye its pick is unproven (the eye still, the camera 8 deg off): those frames are a
    # coin flip, published untracked; after it, nearly every one is tracked
    after = s["frames"] * (1.0 - s["acquired_s"] / s["seconds"])
    assert s["tracking"]["frames"] >= 0.9 * s["frames"] and s["tracking"]["tracked"] >= 0.8 * after, (
        s["tracking"], s.get("skipped"), printed)
    assert s["gaze_deg"]["n"] == s["tracking"]["tracked"] and s["gaze_deg"]["max"] < 20.0
    settled = s["aim_settled"]
    assert settled["frames"] > 0 and 200.0 <= settled["distance_min_mm"] <= settled["distance_max_mm"] <= 220.0
    assert 0 < s["latency_eye_ms"]["p50"] <= s["latency_eye_ms"]["p99"] < 2000.0
    assert s["latency_eye_ms"]["exposure_p50"] >= s["latency_eye_ms"]["p50"]  # the rendering is in it
    cpu = s["cpu"]
    assert cpu["window_s"] > 5.0 and cpu["capture_cores"] > 0.05 and cpu["pipeline_cores"] > 0.05
    assert set(cpu["stage_cores"]) == set(cl.STAGES) and all(v > 0 for v in cpu["stage_cores"].values())
    assert s["skipped"]["lost_before_detect"] is not None and s["recording_mb"]["run.mcap"] > 0

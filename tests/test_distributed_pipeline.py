"""The whole pipeline across three machines over mutual TLS, closed on the simulated arm: the camera
PC renders what the arm's camera sees (synthetic-arm:arm640sweep) and sends JPEG frames; the vision
PC detects, fits and estimates the eye pose; the robot PC's arm follows it. Then faults with the
real pipeline: the camera PC's cable pulled, a vision stage frozen, the router restarted."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from irisnav.bench.faults import freeze, pull_cable, restart
from irisnav.tools.orlab import Watcher
from schemas import DecodeError, EyePose, EyeTruth, decode_any
from services.common.geometry import angle_between_deg
from services.recorder.mcaplog import LogReader
from tests.netns import Rig, certs, make_rig  # noqa: F401

STAGES = ("detect", "fit", "pose", "recorder", "arm")


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory: pytest.TempPathFactory, certs: Any) -> Iterator[tuple[Rig, Watcher]]:  # noqa: F811
    with make_rig(tmp_path_factory.mktemp("pipeline"), certs) as rig:
        for name in ("router", *STAGES):
            rig.start(name)
        w = rig.watch()
        w.wait(lambda: {"router", *STAGES} <= w.alive(), 60, "the vision and robot PCs' services alive")
        r = rig.operator("enable")
        assert r.returncode == 0, r.stdout + r.stderr
        rig.start("capture")  # the closed loop renders from the arm's camera pose: after the arm
        yield rig, w


def _ms(a_ns: int, b_ns: int) -> float:
    return (b_ns - a_ns) / 1e6


def _recorded(rig: Rig) -> tuple[dict[int, EyePose], dict[int, EyeTruth], set[str]]:
    """Eye poses, truth (by frame seq) and the image types in the recorder's log so far."""
    eyes: dict[int, EyePose] = {}
    truth: dict[int, EyeTruth] = {}
    images: set[str] = set()
    for m in LogReader(Path(rig.dep.settings).parent / "or1.mcap"):
        try:
            msg = decode_any(m.payload, m.encoding)
        except DecodeError:
            continue
        if isinstance(msg, EyePose):
            eyes[msg.header.seq] = msg
        elif isinstance(msg, EyeTruth):
            truth[msg.header.seq] = msg
        elif m.key.endswith("/image"):
            images.add(type(msg).__name__)
    return eyes, truth, images


def test_three_machines_track_the_synthetic_eye_over_tls(pipeline: tuple[Rig, Watcher]) -> None:
    rig, w = pipeline
    t0 = time.time_ns()
    first = w.tracking(t0, 60, "the arm tracking the eye")
    accepted = w.wait(lambda: [h for h in w.health("arm") if h["counters"].get("accepted", 0) >= 30], 60,
                      "30 eye poses accepted by the arm")[0]
    print(f"\nfirst tracking state {_ms(t0, first['stamp_ns']):.0f} ms after the camera started; "
          f"{accepted['counters']['accepted']} poses accepted")
    states = w.arm(t0)
    moved = np.array([s["tcp_mm"] for s in states])
    assert np.linalg.norm(moved.max(axis=0) - moved.min(axis=0)) > 5.0, "the arm follows the eye"
    for name, topic in (("capture", "image"), ("detect", "regions"), ("fit", "iris"), ("pose", "eye"),
                        ("arm", "arm/state")):
        rates = w.health(name)[-1]["counters"]
        assert rates.get(f"published.{topic}", 0) > 0, f"{name} publishes {topic}"

    eyes, truth, images = _recorded(rig)
    assert images == {"CompressedImage"}, "frames cross machines as JPEG"
    tracked = [(e, truth[s]) for s, e in eyes.items() if e.tracked and s in truth]
    assert len(tracked) >= 20
    stages = [st.stage for st in tracked[-1][0].header.trace]
    assert stages[:4] == ["capture", "detect", "fit", "pose"], stages
    gaze = [angle_between_deg(np.array(e.normal), np.array(t.normal)) for e, t in tracked]
    centre = [float(np.linalg.norm(np.subtract(e.center_mm or (np.nan,) * 3, t.center_mm))) for e, t in tracked]
    print(f"tracked poses vs truth: gaze median {np.median(gaze):.2f} deg, centre median {np.median(centre):.2f} mm")
    # generous: near-frontal views leave the two-fold pose ambiguity to continuity (seen: 0.2-4.3 deg)
    assert np.median(gaze) < 8.0 and np.median(centre) < 3.0
    latency = [(e.header.trace[-1].out_ns - e.header.trace[0].in_ns) / 1e6 for e, _ in tracked]
    print(f"capture -> pose latency across machines: median {np.median(latency):.0f} ms")
    assert np.median(latency) < 500.0


def test_the_camera_pcs_cable_pulled_stops_the_arm_and_tracking_resumes(pipeline: tuple[Rig, Watcher]) -> None:
    rig, w = pipeline
    o = pull_cable(rig.lab, w, "camera-pc", 2.0, "capture")
    assert o.held is not None, "the arm kept tracking without frames"
    held = [s for s in w.arm(o.held) if s["stamp_ns"] < o.t_repair]
    assert all(s["mode"] == "holding" for s in held), "once held, it stays held until frames come back"
    still = [s for s in held if s["stamp_ns"] > o.held + 200_000_000]
    assert len(still) >= 10 and np.ptp(np.array([s["tcp_mm"] for s in still]), axis=0).max() < 0.5
    print(f"\ncamera PC cut: arm held {o.must('held'):.0f} ms after the cut (frames in flight + 150 ms "
          f"stale-pose timeout); capture lost after {o.must('lost'):.0f} ms; tracking {o.must('tracking'):.0f} ms "
          "after the repair")
    assert o.must("held") < 1000.0 and o.lost is not None and o.alive is not None


def test_a_frozen_vision_stage_is_reported_and_the_arm_holds(pipeline: tuple[Rig, Watcher]) -> None:
    rig, w = pipeline
    o = freeze(w, "fit", rig.procs["fit"].pid, 2.0)
    lost_ms = o.ms("lost")
    assert lost_ms is not None and 500.0 < lost_ms < 1800.0, f"fit's freeze seen after {lost_ms} ms: its lease is 1 s"
    frozen = [s for s in w.arm(o.t_fault + 1_000_000_000) if s["stamp_ns"] < o.t_repair]
    assert frozen and all(s["mode"] == "holding" for s in frozen), "no poses while fit is frozen: the arm holds"
    assert o.alive is not None
    print(f"\nSIGSTOP fit: lost after {lost_ms:.0f} ms; tracking {o.must('tracking'):.0f} ms after SIGCONT")


def test_a_restarted_router_brings_the_pipeline_back_within_3_s(pipeline: tuple[Rig, Watcher]) -> None:
    rig, w = pipeline
    o = restart(w, "router", rig.procs["router"], lambda: rig.start("router"))
    poses_ms, tracking_ms = _ms(o.t_fault, o.poses or 0), _ms(o.t_fault, o.tracking or 0)
    print(f"\nrouter kill -9 + restart: fresh eye poses {poses_ms:.0f} ms and tracking {tracking_ms:.0f} ms "
          "after the kill")
    assert poses_ms < 3000.0, "the pipeline is back within 3 s"
    assert tracking_ms < 15000.0, "and the arm tracks again (when the synthetic eye is next found)"

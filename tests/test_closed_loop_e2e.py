"""The closed loop as real processes: capture (synthetic-arm) -> detect -> fit -> pose -> arm (sim), enabled as an
operator would; the arm must follow the eye through a short step scenario and settle facing it."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

from irisnav.bench.arm import closed_loop_processes, measure_steps, run_closed_loop, run_stats
from schemas import ArmState
from services.arm.config import ArmConfig
from services.sim.scenes import EyeSteps, get_arm_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "arm640short"


def _camera_position(s: ArmState) -> np.ndarray:
    assert s.camera is not None
    return np.array([s.camera.position.x, s.camera.position.y, s.camera.position.z])


def test_the_arm_follows_the_eye_through_two_steps_and_settles_facing_it(tmp_path: Path) -> None:
    sc = get_arm_scenario(SCENARIO)
    assert isinstance(sc.motion, EyeSteps)
    rec = run_closed_loop(SCENARIO, closed_loop_processes(SCENARIO), tmp_path)
    stats = run_stats(rec, sc.scene.frames)
    assert stats["truth_frames"] >= 0.95 * sc.scene.frames, stats
    # the camera starts 8 deg off the still eye: nothing tells the two gaze solutions apart beyond the sclera box,
    # so until the eye's first step proves the pick the poses are a coin flip (published untracked, ambiguous) or
    # too unsure for the arm to take the eye; from then on nearly every pose is tracked
    with rec.lock:
        eyes = [rec.eyes[k] for k in sorted(rec.eyes)]
    proven = next(i for i in range(len(eyes)) if all(e.tracked for e in eyes[i:i + 15]))
    assert proven < 0.5 * len(eyes), proven
    unproven = eyes[:proven]
    assert all(e.untracked_reason in ("ambiguous", "not_found") for e in unproven if not e.tracked), unproven
    assert all(e.confidence < ArmConfig().acquire_min_confidence for e in unproven), unproven
    assert sum(e.tracked for e in eyes[proven:]) >= 0.9 * len(eyes[proven:]), stats

    results = measure_steps(sc.motion, rec.truth, sc.scene.fps)
    assert [r.eye_deg for r in results] == [10.0, -10.0]
    for r in results:  # settled facing the eye at the stand-off, within the first targets
        assert r.error_deg <= 1.0, r
        assert abs(r.distance_mm - sc.standoff_mm) <= 1.0, r
        assert r.settle_s is not None and r.settle_s <= 3.0, r

    # it really moved: from +10 to -10 deg the camera swings ~77 mm along its arc around the eye
    states = [s for s in rec.arm if s.camera is not None]
    assert all(s.enabled for s in states[-20:]) and states[-1].mode in ("tracking", "holding")
    start_of_last = sc.motion.steps()[-1].start_s
    before = [s for s in states if s.header.stamp_ns <= rec.truth[round(start_of_last * sc.scene.fps)].header.stamp_ns]
    assert np.linalg.norm(_camera_position(states[-1]) - _camera_position(before[-1])) > 60.0


def test_the_graph_file_is_the_bench_graph() -> None:
    """deploy/local.toml (make demo) is the bench's loop; only its camera sends JPEG (a small demo.mcap)."""
    graph = tomllib.loads((ROOT / "deploy" / "local.toml").read_text())
    procs = {p["name"]: p["args"] for p in graph["process"]}
    cap = procs["capture"]
    i = cap.index("--transport")
    assert cap[i + 1] == "jpeg"
    procs["capture"] = cap[:i] + cap[i + 2:]
    bench = {p.name: p.args for p in closed_loop_processes("arm640sweep", loop=True, observer=None,
                                                           health_period_s=None)}
    assert set(procs) == set(bench) | {"recorder"}
    for name, args in bench.items():
        assert args == procs[name], name

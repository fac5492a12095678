"""``irisnav bench closedloop [--minutes 5] [--scripts a,b] [--json OUT]``: the closed loop on eye-motion scripts.

For each script (services/sim/scenes.py ``EYE_SCRIPTS``; ``--minutes`` split evenly over them, each at least its
shortest) the closed-loop graph runs as real processes, as ``irisnav bench arm`` runs it: capture
(``synthetic-arm:eye-SCRIPT@SECONDSs@FPSfps``, rendering what the camera on the simulated UR5e sees, sending JPEG
as deploy/local.toml does) -> detect -> fit -> pose -> arm (sim), a router, and the recorder writing an .rrd and an
.mcap file (as ``irisnav demo``; ``--no-recorder`` leaves it out). Once the arm is up the bench enables it, as an
operator would, and records until capture has played the script. A target the arm refuses as a jump (a saccade,
a wrong first pose) holds it until a new enable, as designed: ``--reenable`` has the bench enable it again then.

The scripts (each with a fixed seed; the eye turns about the rig's x axis, as in ``bench arm``, and its y axis):
  sweep     slow sinusoidal sweeps of +-30 deg (10 deg/s at the centre), about x, then y, ...
  saccades  jumps of 10-20 deg in random directions at 300-500 deg/s peak, each followed by 1-2 s of fixation
  tremor    fixation with drift/tremor (0.1 deg sines) and microsaccades of 0.1-0.5 deg every 1-2.5 s
  blink     fixation, the lids closing and reopening over 300 ms every 3-5 s
  shadow    sharp dark shadow bands crossing the image every 3.5 s, the eye holding and turning slowly

Per script, from the exact truth of every rendered frame (in the frame of the camera pose it was rendered from):
  gaze      angle between the estimated and the true eye normal on tracked frames: mean, p95, max, frames over
            5 deg; frames tracked, untracked (the pipeline said so) and missing (no eye pose at all); the same split
            into near-frontal views (within 5 deg of head-on) and oblique ones, and over the poses confident
            enough for the arm (>= its min_confidence 0.5)
  aim       the arm's pointing error (the camera's reversed optical axis against the true gaze normal) and the
            distance (camera to iris centre), split into "moving" (the eye turning faster than --still-deg-s, or
            up to 0.5 s after) and "settled" (the eye still for more than 1 s); the arm's acquisition is not
            scored: neither the first 4 s nor, if the arm took its first target later (a pose that stays
            ambiguous until the eye turns: lids bound the sclera box), the 3 s approach after it; when that was
            is reported ("acquired")
  latency   capture -> eye pose and capture -> arm target (the arm's accepted command on arm/target): from
            capture's trace stamp (the frame rendered and about to be encoded and sent) to the bench receiving it,
            so the rendering is left out; also from the frame's exposure stamp (the arm pose it was rendered from),
            which includes the rendering and the pose's age (up to 20 ms)
  skipped   frames each stage's newest-only inbox overwrote (detect: skipped.image, fit: skipped.regions, pose:
            skipped.iris, arm: skipped.eye; their final counters), frames lost between capture and detect
  cpu       CPU cores used while the script streamed, from /proc/PID/stat: capture (the renderer: the test rig,
            not the pipeline), the pipeline (detect, fit, pose, arm), the recorder, the router and the bench

Targets (issue): gaze p95 <= 1.0 deg, max <= 3 deg, no frame over 5 deg; aim while moving: mean <= 1.0 deg, p95 <=
2.0 deg (the paper: 2.078 deg mean); settled: mean <= 0.2 deg; distance 210 +- 1 mm (p95 of |distance - 210|,
moving and settled); capture -> eye p99 <= 50 ms; no frame skipped by detect; at the asked frame rate (the frames
delivered at >= 95 % of --fps: a renderer that cannot keep up slows the script down in wall time).
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from irisnav.bench.arm import (
    ARM_SETTINGS,
    POSE_SETTINGS,
    LoopRecording,
    add_closed_loop_args,
    closed_loop_processes,
    distance_mm,
    enable_arm,
    error_deg,
    record_closed_loop,
)
from irisnav.bench.soak import final_counters
from irisnav.bench.stats import pct, table, write_json
from irisnav.launcher import Graph, ProcessSpec, Supervisor
from irisnav.tools.procs import endpoint, free_port
from schemas import ArmState, ArmTarget, EyePose, EyeTruth, Message
from services.arm.config import ArmConfig
from services.common.bus import zenoh_config
from services.common.geometry import angle_between_deg
from services.common.run import setup_logging
from services.common.topics import Keys
from services.sim.errors import SynthError
from services.sim.scenes import (
    EYE_SCRIPTS,
    SCRIPT_FPS,
    ArmScenario,
    EyeScript,
    eye_script,
    get_arm_scenario,
    script_scenario_name,
)

F64 = NDArray[np.float64]

OBSERVER = "clbench"
CELL = "closedloop"
STAGES = ("detect", "fit", "pose", "arm")
#: each stage's frame input (its newest-only inbox counts what it overwrote as skipped.<topic>)
STAGE_INPUTS = {"detect": "image", "fit": "regions", "pose": "iris", "arm": "eye"}
#: what is not the pipeline: the renderer (the test rig), the recorder, the transport, the bench
OTHERS = ("capture", "recorder", "router", "bench")
MOVING_AFTER_S = 0.5
SETTLED_AFTER_S = 1.0
STILL_DEG_S = 2.0
#: the arm's approach after it took its first target: not scored as tracking (its distance and aim close in)
APPROACH_S = 3.0
OVER_DEG = 5.0
#: views closer to head-on than this count as frontal (gaze errors are split by view)
FRONTAL_VIEW_DEG = 5.0
CPU_SAMPLE_S = 0.25
#: the arm refuses eye poses less confident than this (its default min_confidence)
MIN_CONFIDENCE = ArmConfig().min_confidence
#: the limits that hold the arm until a new enable (services/arm/safety.py)
HELD_BY = ("jump", "target_rate")

#: the issue's targets: figure -> (comparison, limit); figures are per script (see :func:`flat_figures`)
TARGETS: dict[str, tuple[str, float]] = {
    "gaze_p95_deg": ("<=", 1.0),
    "gaze_max_deg": ("<=", 3.0),
    "gaze_over_5deg": ("<=", 0),
    "aim_moving_mean_deg": ("<=", 1.0),
    "aim_moving_p95_deg": ("<=", 2.0),
    "aim_settled_mean_deg": ("<=", 0.2),
    "distance_moving_p95_dev_mm": ("<=", 1.0),
    "distance_settled_p95_dev_mm": ("<=", 1.0),
    "latency_eye_p99_ms": ("<=", 50.0),
    "detect_skipped": ("<=", 0),
    "fps_ratio": (">=", 0.95),
}


# ---- recording --------------------------------------------------------------------------------------------------


@dataclass
class Observed(LoopRecording):
    """:class:`LoopRecording` plus when the bench received each eye pose and arm target (wall clock, ns), the arm
    targets, and when the first and last truth frames arrived (monotonic s)."""

    eye_rx_ns: dict[int, int] = field(default_factory=dict)
    targets: dict[int, ArmTarget] = field(default_factory=dict)
    target_rx_ns: dict[int, int] = field(default_factory=dict)
    first_truth_s: float | None = None
    last_truth_s: float | None = None

    def keep(self, msg: Message, rx_ns: int, now_s: float) -> None:
        """:meth:`LoopRecording.keep`, then the arrival times and the arm targets."""
        super().keep(msg, rx_ns, now_s)
        if isinstance(msg, EyeTruth):
            self.first_truth_s = now_s if self.first_truth_s is None else self.first_truth_s
            self.last_truth_s = now_s
        elif isinstance(msg, EyePose):
            self.eye_rx_ns[msg.header.seq] = rx_ns
        elif isinstance(msg, ArmTarget):
            self.targets[msg.header.seq], self.target_rx_ns[msg.header.seq] = msg, rx_ns


@dataclass(frozen=True)
class CpuSample:
    t_s: float  # monotonic
    cpu_s: dict[str, float]  # process name -> user + system CPU seconds so far


def proc_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a process (all its threads), or None if it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class CpuSampler:
    """Samples the CPU time of the supervisor's children (and of this process, as ``bench``) every
    ``period_s`` until stopped."""

    def __init__(self, sup: Supervisor, period_s: float = CPU_SAMPLE_S) -> None:
        self.sup, self.period_s = sup, period_s
        self.samples: list[CpuSample] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            cpu = {"bench": time.process_time()}
            for child in list(self.sup.children):
                proc = child.proc
                value = proc_cpu_s(proc.pid) if proc is not None else None
                if value is not None:
                    cpu[child.spec.name] = value
            self.samples.append(CpuSample(time.monotonic(), cpu))
            self._stop.wait(self.period_s)

    def __enter__(self) -> CpuSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


@dataclass
class ScriptRun:
    """What one script's run left: the recording, the CPU samples, each service's final counters, restarts."""

    scenario: ArmScenario
    rec: Observed
    cpu: list[CpuSample]
    counters: dict[str, dict[str, int]]
    restarts: dict[str, int]
    files_mb: dict[str, float]
    reenables: int | None = None  # None: the bench did not re-enable the arm


def script_processes(scenario: str, *, recorder: Path | None, transport: str, model: str | None,
                     arm_settings: Sequence[str], pose_settings: Sequence[str], rig_nice: int = 0
                     ) -> list[ProcessSpec]:
    """The closed-loop graph (:func:`closed_loop_processes`) with capture sending ``transport`` and, if
    ``recorder`` (a folder) is given, the recorder writing ``run.rrd`` and ``run.mcap`` there, started before
    capture, which waits for it; the renderer (capture) and the recorder at niceness ``rig_nice``."""
    procs = closed_loop_processes(scenario, model=model, arm_settings=arm_settings, pose_settings=pose_settings,
                                  observer=OBSERVER)
    capture = procs[-1]
    capture.args += ["--transport", transport]
    capture.nice = rig_nice
    if recorder is not None:
        capture.args += ["--wait-alive", "recorder"]
        procs.insert(-1, ProcessSpec(name="recorder", nice=rig_nice, args=[
            "-m", "services.recorder", "--rrd", str(recorder / "run.rrd"), "--mcap", str(recorder / "run.mcap"),
            "--health-period", "0.5"]))
    return procs


class Reenabler:
    """An operator who enables the arm again once it has held on refused targets (:func:`held_by_refusal`) for
    ``after_s``; counts how often."""

    def __init__(self, session: zenoh.Session, keys: Keys, rec: Observed, stop: threading.Event,
                 after_s: float) -> None:
        self.session, self.keys, self.rec, self.stop, self.after_s = session, keys, rec, stop, after_s
        self.count = 0
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _held(self) -> bool:
        with self.rec.lock:
            return held_by_refusal(self.rec.arm[-1] if self.rec.arm else None)

    def _run(self) -> None:
        since: float | None = None
        while not self.stop.is_set():
            now = time.monotonic()
            if not self._held():
                since = None
            elif since is None:
                since = now
            elif now - since >= self.after_s:
                enable_arm(self.session, self.keys, lambda: not self._held(), 3.0, self.stop,
                           operator="closedloop-bench")
                self.count, since = self.count + 1, None
            self.stop.wait(0.05)

    def start(self) -> None:
        self._thread.start()


def run_script(scenario_name: str, processes: list[ProcessSpec], workdir: Path,
               reenable_after_s: float | None = None) -> ScriptRun:
    """Start the graph on a free port, record (declaring the ``OBSERVER`` liveliness token capture waits for), enable
    the arm (and, with ``reenable_after_s``, again whenever it holds on refused targets that long), sample CPU
    times, and stop when capture has played the script."""
    sc = get_arm_scenario(scenario_name)
    keys = Keys(CELL, "cam0")
    graph = Graph(cell=keys.cell, camera=keys.camera, router=endpoint(free_port()), startup_timeout_s=60.0,
                  process=processes)
    logs = workdir / "logs"
    sup = Supervisor(graph, logs)
    rec = Observed()
    limit = 120.0 + 3.0 * sc.scene.frames / sc.scene.fps
    with zenoh.open(zenoh_config("peer", [graph.router], [])) as session, CpuSampler(sup) as sampler:
        reenabler = None if reenable_after_s is None else Reenabler(session, keys, rec, sup.stop, reenable_after_s)
        record_closed_loop(session, sup, rec, ("truth", "eye", "arm/state", "arm/target"), limit_s=limit,
                           enable_timeout_s=120.0, operator="closedloop-bench", observer=OBSERVER,
                           on_enabled=None if reenabler is None else reenabler.start)
    counters = {}
    for c in sup.children:
        log = logs / f"{c.spec.name}.log"
        counters[c.spec.name] = merge_counters(final_counters(log) if log.exists() else {},
                                               rec.health[c.spec.name].counters if c.spec.name in rec.health else {})
    files = {p.name: round(p.stat().st_size / 1e6, 1) for p in workdir.glob("recording/run.*")}
    return ScriptRun(sc, rec, sampler.samples, counters, {c.spec.name: c.restarts for c in sup.children}, files,
                     reenabler.count if reenabler is not None else None)


# ---- measuring (pure) -------------------------------------------------------------------------------------------


def merge_counters(final: Mapping[str, int], health: Mapping[str, int]) -> dict[str, int]:
    """A service's counters: the final ones its log ends with (the shell's: inbox, publisher) and the last health
    report's (the node's too, e.g. the arm's rejected.*), the larger of the two for a key in both."""
    return {k: max(final.get(k, 0), health.get(k, 0)) for k in sorted({*final, *health})}


def held_by_refusal(state: ArmState | None) -> bool:
    """The arm is enabled but holds because it refused the targets (a jump, or faster than its rate limit)."""
    return state is not None and state.enabled and state.mode == "holding" and state.limit in HELD_BY


def _r(v: float | None, nd: int = 3) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), nd)


def summary(values: Sequence[float], over: float | None = None) -> dict[str, Any]:
    """mean, p95, max (None without values) and, with ``over``, how many exceed it."""
    a = np.asarray(values, dtype=np.float64)
    out: dict[str, Any] = {"n": int(a.size), "mean": _r(float(a.mean())) if a.size else None,
                           "p95": _r(float(np.percentile(a, 95))) if a.size else None,
                           "max": _r(float(a.max())) if a.size else None}
    if over is not None:
        out["over"] = int(np.sum(a > over))
    return out


def gaze_errors(truth: Mapping[int, EyeTruth], eyes: Mapping[int, EyePose]) -> dict[int, float]:
    """Per frame with truth and a tracked eye pose: the angle (deg) between the estimated and the true normal."""
    return {seq: angle_between_deg(np.array(e.normal), np.array(truth[seq].normal))
            for seq, e in sorted(eyes.items()) if seq in truth and e.tracked and e.normal is not None}


def gaze_by_view(truth: Mapping[int, EyeTruth], errors: Mapping[int, float],
                 frontal_deg: float = FRONTAL_VIEW_DEG) -> dict[str, dict[str, Any]]:
    """The gaze errors split by how the camera saw the eye: "frontal" (the eye's normal within ``frontal_deg`` of the
    reversed optical axis, where an ellipse hardly tells the tilt) and "oblique"."""
    view = {s: error_deg(truth[s]) for s in errors}
    return {"frontal": summary([e for s, e in errors.items() if view[s] < frontal_deg], OVER_DEG),
            "oblique": summary([e for s, e in errors.items() if view[s] >= frontal_deg], OVER_DEG)}


def tracking(truth: Mapping[int, EyeTruth], eyes: Mapping[int, EyePose],
             min_confidence: float = MIN_CONFIDENCE) -> dict[str, int]:
    """Of the frames with truth: tracked, untracked (the pipeline said so) and missing (no eye pose received); and
    of the tracked, how many are below ``min_confidence`` (which the arm refuses)."""
    tracked = [s for s in truth if s in eyes and eyes[s].tracked]
    untracked = sum(1 for s in truth if s in eyes and not eyes[s].tracked)
    return {"frames": len(truth), "tracked": len(tracked), "untracked": untracked,
            "missing": len(truth) - len(tracked) - untracked,
            "low_confidence": sum(1 for s in tracked if eyes[s].confidence < min_confidence)}


def eye_speeds(gazes: Sequence[F64], fps: float) -> list[float]:
    """The eye's angular speed (deg/s) at each frame: the turn since the previous frame times ``fps`` (0 first)."""
    return [0.0] + [angle_between_deg(a, b) * fps for a, b in zip(gazes, gazes[1:], strict=False)]


def phases(speeds: Sequence[float], fps: float, acquire_s: float, still_deg_s: float = STILL_DEG_S,
           moving_after_s: float = MOVING_AFTER_S, settled_after_s: float = SETTLED_AFTER_S) -> list[str]:
    """Per frame: "acquire" before ``acquire_s``; "moving" while the eye turns faster than ``still_deg_s`` and up
    to ``moving_after_s`` after; "settled" once it has been still for more than ``settled_after_s``; "" between."""
    out, last_move = [], -math.inf
    for i, v in enumerate(speeds):
        t = i / fps
        if v > still_deg_s:
            last_move = t
        if t < acquire_s:
            out.append("acquire")
        elif t - last_move <= moving_after_s + 1e-9:
            out.append("moving")
        elif t - last_move > settled_after_s + 1e-9:
            out.append("settled")
        else:
            out.append("")
    return out


def scored_from(acquire_s: float, acquired_s: float | None, approach_s: float = APPROACH_S) -> float:
    """When the arm's aim starts to count (script s): after the script's acquisition window ``acquire_s`` and
    ``approach_s`` after the frame of the arm's first target (``acquired_s``; None: it never took one)."""
    return acquire_s if acquired_s is None else max(acquire_s, acquired_s + approach_s)


def aim(truth: Mapping[int, EyeTruth], phase_of: Sequence[str], phase: str, standoff_mm: float) -> dict[str, Any]:
    """The arm's pointing error (deg) and distance (mm) over the frames in ``phase``."""
    frames = [s for s in sorted(truth) if 0 <= s < len(phase_of) and phase_of[s] == phase]
    err = summary([error_deg(truth[s]) for s in frames])
    d = [distance_mm(truth[s]) for s in frames]
    dev = summary([abs(v - standoff_mm) for v in d])
    return {"frames": len(frames), "error_mean_deg": err["mean"], "error_p95_deg": err["p95"],
            "error_max_deg": err["max"], "distance_mean_mm": _r(float(np.mean(d))) if d else None,
            "distance_min_mm": _r(min(d)) if d else None, "distance_max_mm": _r(max(d)) if d else None,
            "distance_p95_dev_mm": dev["p95"]}


def _percentiles(values: Sequence[float]) -> dict[str, float | None]:
    return {k: _r(v) for k, v in pct(values, 50, 99).items()}


def latency(msgs: Mapping[int, Message], rx_ns: Mapping[int, int]) -> dict[str, Any]:
    """From capture's trace stamp (rendering left out) and from the exposure stamp (rendering in) to the bench
    receiving each message: p50 and p99 in ms."""
    from_capture, from_exposure = [], []
    for seq, m in msgs.items():
        if seq not in rx_ns:
            continue
        trace = m.header.trace
        if trace and trace[0].stage == "capture":
            from_capture.append((rx_ns[seq] - trace[0].in_ns) / 1e6)
        from_exposure.append((rx_ns[seq] - m.header.stamp_ns) / 1e6)
    return {"n": len(from_capture), **_percentiles(from_capture),
            **{f"exposure_{k}": v for k, v in _percentiles(from_exposure).items()}}


def skipped(counters: Mapping[str, Mapping[str, int]]) -> dict[str, Any]:
    """Frames each stage's inbox overwrote, frames that never reached detect, what the recorder did not keep."""
    out: dict[str, Any] = {s: counters[s].get(f"skipped.{t}", 0) if counters.get(s) else None
                           for s, t in STAGE_INPUTS.items()}
    sent = counters.get("capture", {}).get("published.image")
    got = counters.get("detect", {}).get("received.image")
    out["lost_before_detect"] = sent - got if sent is not None and got is not None else None
    if counters.get("recorder"):
        rc = counters["recorder"]
        out["recorder_not_drawn"] = rc.get("skipped.image", 0) + rc.get("rerun.thinned.image", 0)
        out["recorder_dropped"] = sum(v for k, v in rc.items() if k.startswith(("dropped.", "rerun.dropped.")))
    return out


def cpu_window(samples: Sequence[CpuSample], t0: float, t1: float) -> tuple[float, dict[str, float]]:
    """CPU seconds per process between the first sample at or after ``t0`` and the last at or before ``t1`` (a
    process missing from the first started later: from 0), and that window's length."""
    inside = [s for s in samples if t0 <= s.t_s <= t1]
    if len(inside) < 2:
        return 0.0, {}
    a, b = inside[0], inside[-1]
    return b.t_s - a.t_s, {name: round(v - a.cpu_s.get(name, 0.0), 3) for name, v in b.cpu_s.items()}


def cpu_split(window_s: float, cpu_s: Mapping[str, float], frames: int) -> dict[str, Any]:
    """Cores used by the renderer (capture), the pipeline (and each stage), the recorder, router and bench; the
    capture process's CPU ms per frame."""
    def cores(v: float) -> float | None:
        return round(v / window_s, 3) if window_s > 0 else None

    return {"window_s": round(window_s, 2), "cpu_s": dict(cpu_s),
            "capture_cores": cores(cpu_s.get("capture", 0.0)),
            "capture_ms_per_frame": round(1e3 * cpu_s.get("capture", 0.0) / frames, 2) if frames else None,
            "pipeline_cores": cores(sum(cpu_s.get(s, 0.0) for s in STAGES)),
            "stage_cores": {s: cores(cpu_s.get(s, 0.0)) for s in STAGES},
            **{f"{n}_cores": cores(cpu_s.get(n, 0.0)) for n in OTHERS[1:]}}


def fps_delivered(truth: Mapping[int, EyeTruth]) -> float | None:
    """Frames a second by their exposure stamps."""
    stamps = sorted(t.header.stamp_ns for t in truth.values())
    span = (stamps[-1] - stamps[0]) / 1e9 if len(stamps) > 1 else 0.0
    return round((len(stamps) - 1) / span, 2) if span > 0 else None


def measure(run: ScriptRun, still_deg_s: float = STILL_DEG_S) -> dict[str, Any]:
    """Every figure of one script's run."""
    sc, rec = run.scenario, run.rec
    scene, script = sc.scene, sc.motion
    assert isinstance(script, EyeScript)
    with rec.lock:
        truth, eyes = dict(rec.truth), dict(rec.eyes)
        targets, eye_rx, target_rx = dict(rec.targets), dict(rec.eye_rx_ns), dict(rec.target_rx_ns)
        t0, t1 = rec.first_truth_s, rec.last_truth_s
    gazes = [scene.gaze(scene.time(i)) for i in range(scene.frames)]
    acquired_s = min(targets) / scene.fps if targets else None
    phase_of = phases(eye_speeds(gazes, scene.fps), scene.fps, scored_from(script.acquire_s, acquired_s),
                      still_deg_s)
    errors = gaze_errors(truth, eyes)
    blink = {i for i in range(scene.frames) if script.lid_closure(i / scene.fps) > 0.0}
    window_s, cpu_s = cpu_window(run.cpu, t0 or 0.0, t1 or 0.0)
    fps = fps_delivered(truth)
    arm_counters = run.counters.get("arm", {})
    return {
        "script": script.name, "scenario": scene.name, "seconds": round(script.duration_s, 2),
        "fps_asked": scene.fps, "fps": fps, "fps_ratio": _r(fps / scene.fps) if fps else None,
        "frames": scene.frames, "acquired_s": _r(acquired_s, 2), "tracking": tracking(truth, eyes),
        "gaze_deg": summary(list(errors.values()), OVER_DEG),
        "gaze_by_view_deg": gaze_by_view(truth, errors),
        "gaze_confident_deg": summary([e for q, e in errors.items() if eyes[q].confidence >= MIN_CONFIDENCE], OVER_DEG),
        "blink_frames": {"frames": sum(1 for s in truth if s in blink),
                         "tracked": sum(1 for s in errors if s in blink),
                         "over_5deg": sum(1 for s, e in errors.items() if s in blink and e > OVER_DEG)},
        "aim_moving": aim(truth, phase_of, "moving", sc.standoff_mm),
        "aim_settled": aim(truth, phase_of, "settled", sc.standoff_mm),
        "latency_eye_ms": latency(eyes, eye_rx),
        "latency_target_ms": latency(targets, target_rx),
        "skipped": skipped(run.counters),
        "cpu": cpu_split(window_s, cpu_s, len(truth)),
        "arm_rejected": {k.removeprefix("rejected."): v for k, v in arm_counters.items() if k.startswith("rejected.")},
        "arm_limits": sorted({s.limit for s in rec.arm if s.limit}),
        "reenables": run.reenables,
        "restarts": {k: v for k, v in run.restarts.items() if v},
        "recording_mb": run.files_mb,
    }


def flat_figures(fig: Mapping[str, Any]) -> dict[str, float | None]:
    """The figures :data:`TARGETS` names, from one script's :func:`measure`."""
    return {
        "gaze_p95_deg": fig["gaze_deg"]["p95"], "gaze_max_deg": fig["gaze_deg"]["max"],
        "gaze_over_5deg": fig["gaze_deg"]["over"],
        "aim_moving_mean_deg": fig["aim_moving"]["error_mean_deg"],
        "aim_moving_p95_deg": fig["aim_moving"]["error_p95_deg"],
        "aim_settled_mean_deg": fig["aim_settled"]["error_mean_deg"],
        "distance_moving_p95_dev_mm": fig["aim_moving"]["distance_p95_dev_mm"],
        "distance_settled_p95_dev_mm": fig["aim_settled"]["distance_p95_dev_mm"],
        "latency_eye_p99_ms": fig["latency_eye_ms"]["p99"],
        "detect_skipped": fig["skipped"]["detect"],
        "fps_ratio": fig["fps_ratio"],
    }


def meets(value: float | None, comparison: str, limit: float) -> bool | None:
    if value is None:
        return None
    return value <= limit if comparison == "<=" else value >= limit


def check_targets(figures: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Per target: its limit, each script's verdict (None: no such frames), the worst figure and where, and
    ``pass`` (every script with the figure meets it; None when no script has it: a run of the blink script
    alone has no eye motion to aim at once the arm has the eye)."""
    out: dict[str, Any] = {}
    for name, (cmp, limit) in TARGETS.items():
        per = {s: flat_figures(f)[name] for s, f in figures.items()}
        known = {s: v for s, v in per.items() if v is not None}
        worst = (max if cmp == "<=" else min)(known, key=lambda s: known[s]) if known else None
        verdicts = {s: meets(v, cmp, limit) for s, v in per.items()}
        out[name] = {"limit": f"{cmp} {limit:g}", "worst": known[worst] if worst else None, "worst_script": worst,
                     "per_script": verdicts,
                     "pass": all(v for v in verdicts.values() if v is not None) if known else None}
    return out


# ---- report -----------------------------------------------------------------------------------------------------


def _f(v: float | None, nd: int = 2) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def _dist(a: Mapping[str, Any]) -> str:
    return "-" if a["distance_mean_mm"] is None else f"{a['distance_mean_mm']:.1f} ±{a['distance_p95_dev_mm']:.2f}"


def _pair(lat: Mapping[str, Any], prefix: str = "") -> str:
    return f"{_f(lat[prefix + 'p50'], 1)}/{_f(lat[prefix + 'p99'], 1)}"


VERDICT = {True: "met", False: "MISSED", None: "n/a (no such frames)"}


def report(figures: Mapping[str, Mapping[str, Any]], targets: Mapping[str, Any], standoff_mm: float) -> str:
    header = ["script", "s", "fps", "tracked", "gaze mean", "p95", "max", ">5°", "aim mov mean", "p95",
              "aim settled", "dist mov mm", "dist settled mm", "eye p50/p99 ms", "target p50/p99 ms",
              "skipped d/f/p/a"]
    rows: list[list[Any]] = []
    for name, f in figures.items():
        g, tr, mv, st, sk = f["gaze_deg"], f["tracking"], f["aim_moving"], f["aim_settled"], f["skipped"]
        rows.append([name, f"{f['seconds']:.0f}", _f(f["fps"], 1), f"{tr['tracked']}/{tr['frames']}",
                     _f(g["mean"], 3), _f(g["p95"], 3), _f(g["max"], 2), g["over"], _f(mv["error_mean_deg"], 3),
                     _f(mv["error_p95_deg"], 3), _f(st["error_mean_deg"], 3), _dist(mv), _dist(st),
                     _pair(f["latency_eye_ms"]), _pair(f["latency_target_ms"]),
                     "/".join("-" if sk[s] is None else str(sk[s]) for s in STAGES)])
    lim = {k: v["limit"].replace("<= ", "≤").replace(">= ", "≥") for k, v in targets.items()}
    rows.append(["target", "", f"≥{TARGETS['fps_ratio'][1]:g}x", "", "", lim["gaze_p95_deg"],
                 lim["gaze_max_deg"], lim["gaze_over_5deg"], lim["aim_moving_mean_deg"], lim["aim_moving_p95_deg"],
                 lim["aim_settled_mean_deg"], f"±{TARGETS['distance_moving_p95_dev_mm'][1]:g}",
                 f"±{TARGETS['distance_settled_p95_dev_mm'][1]:g}", f"-/{lim['latency_eye_p99_ms']}", "",
                 f"d {lim['detect_skipped']}"])
    fps_asked = next(iter(figures.values()))["fps_asked"] if figures else SCRIPT_FPS
    out = table(f"closed loop on eye-motion scripts (capture -> detect -> fit -> pose -> arm sim, camera asked for "
                f"{fps_asked:g} frames/s), set-point {standoff_mm:g} mm; angles in deg", header, rows)
    out += ("\ngaze = estimate vs truth on tracked frames; aim = camera axis vs true gaze (mov: eye moving or < 0.5 s "
            f"after, settled: still > 1 s; not scored: the first 4 s and {APPROACH_S:g} s after the arm took its "
            "first target); dist = mean ±p95 |distance - set-point|; latency "
            "from capture's stamp (rendering left out) to the bench; skipped by detect/fit/pose/arm")
    for name, f in figures.items():
        c, lat = f["cpu"], f["latency_eye_ms"]
        stages = ", ".join(f"{s} {_f(c['stage_cores'][s])}" for s in STAGES)
        extra = [f"acquired at {_f(f['acquired_s'], 1)} s" if f["acquired_s"] is not None else "never acquired"]
        extra += [f"arm refused {f['arm_rejected']}"] if f["arm_rejected"] else []
        extra += [f"re-enabled {f['reenables']} times"] if f["reenables"] is not None else []
        extra += [f"restarts {f['restarts']}"] if f["restarts"] else []
        views = "; ".join(f"{k} views {v['n']} frames, mean/p95/max {_f(v['mean'], 3)}/{_f(v['p95'], 3)}/"
                          f"{_f(v['max'])}" for k, v in f["gaze_by_view_deg"].items())
        extra.append(f"gaze at {views} (frontal: within {FRONTAL_VIEW_DEG:g}° of head-on)")
        conf = f["gaze_confident_deg"]
        extra.append(f"gaze of the poses the arm may use (confidence >= {MIN_CONFIDENCE:g}) {conf['n']} frames, "
                     f"mean/p95/max {_f(conf['mean'], 3)}/{_f(conf['p95'], 3)}/{_f(conf['max'])}, "
                     f"{conf['over']} over 5°")
        tr = f["tracking"]
        extra += [f"untracked {tr['untracked']}, missing {tr['missing']}, tracked below confidence "
                  f"{MIN_CONFIDENCE:g} {tr['low_confidence']}"]
        if f["blink_frames"]["frames"]:
            b = f["blink_frames"]
            extra.append(f"lids moving in {b['frames']} frames: {b['tracked']} tracked, {b['over_5deg']} over 5°")
        out += (f"\n{name}: CPU cores over {c['window_s']:.0f} s: capture (renderer, test rig) {_f(c['capture_cores'])}"
                f" ({_f(c['capture_ms_per_frame'], 1)} ms a frame); pipeline {_f(c['pipeline_cores'])} ({stages}); "
                f"recorder {_f(c['recorder_cores'])}, router {_f(c['router_cores'])}, bench {_f(c['bench_cores'])}; "
                f"from exposure (rendering in) eye p50/p99 {_pair(lat, 'exposure_')} ms; " + "; ".join(extra))
    verdicts = [f"{k} {VERDICT[v['pass']]}" + ("" if v["pass"] is not False or v["worst_script"] is None else
                f" ({v['worst']:g} in {v['worst_script']})") for k, v in targets.items()]
    return out + "\ntargets: " + ", ".join(verdicts)


# ---- command ----------------------------------------------------------------------------------------------------


def parse_scripts(text: str) -> list[str]:
    """``a,b``: known script names, in order, once each; raises ValueError naming the known ones."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in EYE_SCRIPTS]
    if unknown or not names:
        what = f"unknown script {', '.join(unknown)}" if unknown else "no script given"
        raise ValueError(f"{what}; known: {', '.join(EYE_SCRIPTS)}")
    return list(dict.fromkeys(names))


def plan(scripts: Sequence[str], minutes: float) -> dict[str, float]:
    """Each script's asked length in seconds: ``minutes`` split evenly (a script may be longer: its shortest)."""
    share = minutes * 60.0 / len(scripts)
    return {s: round(share, 3) for s in scripts}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="irisnav bench closedloop", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=5.0,
                   help="total scripted time, split evenly over the scripts (default 5; each script runs at least "
                        "its shortest: sweep ~24 s, the others 8-10 s)")
    p.add_argument("--scripts", default=",".join(EYE_SCRIPTS), metavar="A,B",
                   help=f"which scripts, in order (default all: {','.join(EYE_SCRIPTS)})")
    p.add_argument("--fps", type=float, default=SCRIPT_FPS, help=f"camera frames/s (default {SCRIPT_FPS:g})")
    p.add_argument("--transport", choices=["jpeg", "raw"], default="jpeg", help="how capture sends frames")
    p.add_argument("--no-recorder", dest="recorder", action="store_false", help="run without the recorder")
    p.add_argument("--rig-nice", type=int, default=10, choices=range(20), metavar="0-19",
                   help="niceness of the renderer (the test rig) and the recorder, so that on a shared machine the "
                        "pipeline's stages get the CPU first (default 10; 0: all alike)")
    p.add_argument("--still-deg-s", type=float, default=STILL_DEG_S,
                   help=f"eye speed below which it counts as still (default {STILL_DEG_S:g} deg/s)")
    p.add_argument("--reenable", type=float, nargs="?", const=0.5, default=None, metavar="SECONDS",
                   help="enable the arm again (as an operator) whenever it has held on refused targets (a jump) "
                        "for SECONDS (default 0.5); without it a refused jump holds the arm, as designed")
    add_closed_loop_args(p)
    p.add_argument("--log-dir", default=None, help="keep the processes' logs and the recordings here (per script)")
    p.add_argument("--json", default=None, metavar="OUT", help="write every figure and the targets as JSON")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        scripts = parse_scripts(args.scripts)
    except ValueError as exc:
        parser.error(f"--scripts: {exc}")
    if not (math.isfinite(args.minutes) and 0 < args.minutes <= 600):
        parser.error(f"--minutes must be in (0, 600], got {args.minutes:g}")
    if not (math.isfinite(args.fps) and 1 <= args.fps <= 240):
        parser.error(f"--fps must be in [1, 240], got {args.fps:g}")
    if args.reenable is not None and not (math.isfinite(args.reenable) and args.reenable >= 0):
        parser.error(f"--reenable must be >= 0 s, got {args.reenable:g}")
    if not args.still_deg_s > 0:
        parser.error(f"--still-deg-s must be > 0, got {args.still_deg_s:g}")
    setup_logging("bench-closedloop", args.verbose)
    seconds = plan(scripts, args.minutes)
    try:
        names = {s: script_scenario_name(s, seconds[s], args.fps) for s in scripts}
        lengths = {s: eye_script(s, seconds[s]).duration_s for s in scripts}
    except SynthError as exc:
        parser.error(str(exc))
    print("scripts: " + ", ".join(f"{s} {lengths[s]:.0f} s" for s in scripts) +
          f" at {args.fps:g} frames/s ({sum(lengths.values()) / 60:.1f} min scripted)", flush=True)
    t_start = time.monotonic()
    figures: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="irisnav-closedloop-") as tmp:
        base = Path(args.log_dir) if args.log_dir else Path(tmp)
        for s in scripts:
            work = base / s
            recording = work / "recording"
            if args.recorder:
                recording.mkdir(parents=True, exist_ok=True)
            procs = script_processes(names[s], recorder=recording if args.recorder else None,
                                     transport=args.transport, model=args.model, arm_settings=args.arm_set,
                                     pose_settings=args.pose_set, rig_nice=args.rig_nice)
            t0 = time.monotonic()
            run = run_script(names[s], procs, work, args.reenable)
            figures[s] = measure(run, args.still_deg_s) | {"run_s": round(time.monotonic() - t0, 1)}
            if not args.log_dir:
                shutil.rmtree(recording, ignore_errors=True)  # the recordings are big; only their sizes are kept
            print(f"{s}: done in {figures[s]['run_s']:.0f} s", flush=True)
    targets = check_targets(figures)
    standoff = get_arm_scenario(names[scripts[0]]).standoff_mm
    print(report(figures, targets, standoff))
    print(f"run {time.monotonic() - t_start:.0f} s")
    write_json(args.json, {
        "settings": {"minutes": args.minutes, "fps": args.fps, "transport": args.transport,
                     "recorder": args.recorder, "still_deg_s": args.still_deg_s, "setpoint_mm": standoff,
                     "reenable_after_s": args.reenable,
                     "arm_settings": [*ARM_SETTINGS, *args.arm_set], "pose_settings": [*POSE_SETTINGS, *args.pose_set],
                     "moving_after_s": MOVING_AFTER_S, "settled_after_s": SETTLED_AFTER_S},
        "scripts": figures,
        "targets": targets,
    })
    return 0

"""``irisnav bench arm [--json OUT]``: the paper's arm experiment in the closed-loop simulation.

The real processes run: capture (``synthetic-arm:SCENARIO``: renders what the camera on the simulated arm sees) ->
detect -> fit -> pose -> arm (simulated UR5e), with a router. Once the arm is up the bench enables it, as an
operator would. The eye, held in the world, is turned about the world x axis to -30, -20, ..., +30 degrees
(``arm640steps``: a smooth 20 deg/s ramp to each angle, then a hold).

For every held angle, from the exact truth of each rendered frame (which is in the frame of the camera pose it was
rendered from): the distance from the camera to the iris centre and the error angle between the eye's normal and
the reversed optical axis, averaged over the last ``--window`` seconds of the hold; and the settling time: from the
start of the ramp until the distance and the error stay within ``--band-mm`` / ``--band-deg`` of those settled
values for the rest of the hold (null if they never do). The paper reports 209.36 mm mean distance (206-213 mm) and
a 2.078 deg mean error.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from irisnav.bench.stats import pct, table, write_json
from irisnav.launcher import Graph, ProcessSpec, Supervisor
from irisnav.tools.procs import endpoint, free_port
from schemas import ArmEnable, ArmState, DecodeError, EyePose, EyeTruth, Header, Health, Message, decode_any, encode
from services.common.bus import zenoh_config
from services.common.run import setup_logging
from services.common.topics import Keys
from services.sim.scenes import EyeSteps, Step, get_arm_scenario

PAPER = {"mean_distance_mm": 209.362, "mean_error_deg": 2.078}
STAGES = ("detect", "fit", "pose", "arm")
OBSERVER = "armbench"
#: closed-loop settings (measured with arm640steps): the arm reports its pose at 50 Hz (the frames' exposure
#: stamps and the rendered view are at most 20 ms old) and smooths its target over 0.25 s; pose does not filter
#: in the moving camera's frame (that lags by tens of ms at 50 mm/s) and the arm smooths in the base frame
ARM_SETTINGS = ("state_rate_hz=50", "smoothing_tau_s=0.25")
POSE_SETTINGS = ("filter_enabled=false",)


def closed_loop_processes(scenario: str, *, loop: bool = False, model: str | None = None,
                          arm_settings: Sequence[str] = (), pose_settings: Sequence[str] = (),
                          observer: str | None = OBSERVER, health_period_s: float | None = 0.5) -> list[ProcessSpec]:
    """The closed-loop graph's processes (deploy/local.toml is the same graph as a file, its camera sending JPEG), with
    ``ARM_SETTINGS`` / ``POSE_SETTINGS`` and then ``arm_settings`` / ``pose_settings`` (KEY=VALUE). Capture starts
    when the stages and ``observer`` (the liveliness name of whoever records the run) are alive."""
    health = [] if health_period_s is None else ["--health-period", str(health_period_s)]

    def sets(pairs: Sequence[str]) -> list[str]:
        return [a for kv in pairs for a in ("--set", kv)]

    procs = [
        ProcessSpec(name="detect", args=["-m", "services.detect", *health, *(["--model", model] if model else [])]),
        ProcessSpec(name="fit", args=["-m", "services.fit", *health]),
        ProcessSpec(name="pose", args=["-m", "services.pose", *health, *sets((*POSE_SETTINGS, *pose_settings))]),
        ProcessSpec(name="arm", args=["-m", "services.arm", "--backend", "sim", *health,
                                      *sets((*ARM_SETTINGS, *arm_settings))]),
    ]
    procs.append(ProcessSpec(name="capture", restart="never", args=[
        "-m", "services.capture", "--source", f"synthetic-arm:{scenario}", *health, *(["--loop"] if loop else []),
        *[a for name in (*STAGES, *([observer] if observer else [])) for a in ("--wait-alive", name)]]))
    return procs


def add_closed_loop_args(p: argparse.ArgumentParser) -> None:
    """The options that go to :func:`closed_loop_processes`: ``--model``, ``--arm-set`` and ``--pose-set``."""
    p.add_argument("--model", default=None, help="a YOLO .onnx instead of the shipped one")
    p.add_argument("--arm-set", action="append", default=[], metavar="KEY=VALUE",
                   help=f"an arm setting, after {' '.join(ARM_SETTINGS)} (repeatable)")
    p.add_argument("--pose-set", action="append", default=[], metavar="KEY=VALUE",
                   help=f"a pose setting, after {' '.join(POSE_SETTINGS)} (repeatable)")


@dataclass
class LoopRecording:
    """What a closed-loop run published: truth and eye poses by frame, arm states in order, last health."""

    truth: dict[int, EyeTruth] = field(default_factory=dict)
    eyes: dict[int, EyePose] = field(default_factory=dict)
    arm: list[ArmState] = field(default_factory=list)
    health: dict[str, Health] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_sample(self, sample: zenoh.Sample) -> None:
        rx_ns, now_s = time.time_ns(), time.monotonic()
        try:
            msg: Message = decode_any(sample.payload.to_bytes(), str(sample.encoding))
        except DecodeError:
            return
        with self.lock:
            self.keep(msg, rx_ns, now_s)

    def keep(self, msg: Message, rx_ns: int, now_s: float) -> None:
        """File one decoded message that arrived at ``rx_ns`` (wall clock) / ``now_s`` (monotonic); the lock is
        held."""
        if isinstance(msg, EyeTruth):
            self.truth[msg.header.seq] = msg
        elif isinstance(msg, EyePose):
            self.eyes[msg.header.seq] = msg
        elif isinstance(msg, ArmState):
            self.arm.append(msg)
        elif isinstance(msg, Health):
            self.health[msg.service] = msg

    def arm_enabled(self) -> bool:
        with self.lock:
            return bool(self.arm) and self.arm[-1].enabled


def enable_arm(session: zenoh.Session, keys: Keys, is_enabled: Callable[[], bool], timeout_s: float,
               stop: threading.Event, operator: str = "bench") -> bool:
    """Send ``arm/enable`` (as an operator would) every 0.3 s until ``is_enabled()`` (e.g. the last arm state
    says motion is enabled), ``stop`` is set or ``timeout_s`` passes; returns ``is_enabled()``."""
    deadline = time.monotonic() + timeout_s
    seq = 0
    command_id, issued, decided = "", 0, -1e9
    while time.monotonic() < deadline and not stop.is_set() and not is_enabled():
        if time.monotonic() - decided > 5.0:  # resends repeat one command; a new one every 5 s (the arm refuses
            command_id, issued, decided = uuid.uuid4().hex, time.time_ns(), time.monotonic()  # old enables)
        payload, enc = encode(ArmEnable(header=Header(seq=seq, stamp_ns=time.time_ns()), enable=True,
                                        operator=operator, command_id=command_id, issued_ns=issued))
        session.put(keys.topic("arm/enable"), payload, encoding=zenoh.Encoding(enc))
        seq += 1
        stop.wait(0.3)
    return is_enabled()


def record_closed_loop(session: zenoh.Session, sup: Supervisor, rec: LoopRecording, topics: Sequence[str], *,
                       limit_s: float, enable_timeout_s: float, operator: str = "bench", observer: str = OBSERVER,
                       on_enabled: Callable[[], None] | None = None) -> None:
    """Run ``sup``'s graph until capture exits, recording ``topics`` and every health report into ``rec`` through
    ``session`` (declaring the ``observer`` liveliness token that capture waits for); enable the arm as
    ``operator``, then call ``on_enabled``. RuntimeError naming the logs when the arm is not enabled within
    ``enable_timeout_s``, the graph still runs after ``limit_s`` or it fails."""
    keys, logs = sup.keys, sup.log_dir
    result: list[int] = []
    runner = threading.Thread(target=lambda: result.append(sup.run(until_exit=["capture"])), daemon=True)
    subs = [session.declare_subscriber(keys.topic(t), rec.on_sample) for t in topics]
    subs.append(session.declare_subscriber(keys.health_all(), rec.on_sample))
    token = session.liveliness().declare_token(keys.alive(observer))
    runner.start()
    try:
        if not enable_arm(session, keys, rec.arm_enabled, enable_timeout_s, sup.stop, operator=operator):
            raise RuntimeError(f"the arm never reported motion enabled; logs in {logs}")
        if on_enabled is not None:
            on_enabled()
        runner.join(timeout=limit_s)
        if runner.is_alive():
            raise RuntimeError(f"the closed loop did not finish within {limit_s:.0f} s; logs in {logs}")
    finally:
        sup.stop.set()
        runner.join(timeout=60)
        token.undeclare()
        for s in subs:
            s.undeclare()
    if not result or result[0] != 0:
        raise RuntimeError(f"the closed-loop graph failed; process logs are in {logs}")


def run_closed_loop(scenario: str, processes: list[ProcessSpec], workdir: Path,
                    timeout_s: float | None = None) -> LoopRecording:
    """Start the closed-loop graph (``processes``, see :func:`closed_loop_processes`) on a free port, record
    (declaring the ``OBSERVER`` liveliness token that capture waits for), enable the arm, and stop when capture has
    played the scenario."""
    sc = get_arm_scenario(scenario)
    keys = Keys("armbench", "cam0")
    graph = Graph(cell=keys.cell, camera=keys.camera, router=endpoint(free_port()), startup_timeout_s=60.0,
                  process=processes)
    sup = Supervisor(graph, workdir / "logs")
    rec = LoopRecording()
    limit = timeout_s if timeout_s is not None else 90.0 + 3.0 * sc.scene.frames / sc.scene.fps
    with zenoh.open(zenoh_config("peer", [graph.router], [])) as session:
        record_closed_loop(session, sup, rec, ("truth", "eye", "arm/state"), limit_s=limit, enable_timeout_s=90.0)
    return rec


# ---- measurement ----------------------------------------------------------------------------------------------


def distance_mm(t: EyeTruth) -> float:
    """Camera centre to iris centre (the truth is in the camera frame)."""
    return float(np.linalg.norm(t.center_mm))


def error_deg(t: EyeTruth) -> float:
    """Angle between the eye's normal and the reversed optical axis (0, 0, -1)."""
    n = np.asarray(t.normal, dtype=np.float64)
    return math.degrees(math.atan2(math.hypot(n[0], n[1]), -n[2]))


@dataclass(frozen=True)
class StepResult:
    eye_deg: float
    distance_mm: float
    error_deg: float
    settle_s: float | None
    distance_range_mm: tuple[float, float]  # over the settled window
    frames: int  # truth frames in the step

    def figures(self) -> dict[str, Any]:
        return {"eye_deg": self.eye_deg, "distance_mm": round(self.distance_mm, 3),
                "error_deg": round(self.error_deg, 3),
                "settle_s": None if self.settle_s is None else round(self.settle_s, 3)}


def measure_step(step: Step, truth: dict[int, EyeTruth], fps: float, window_s: float, band_mm: float,
                 band_deg: float) -> StepResult:
    """One held angle: settled distance and error (mean over the last ``window_s`` of the hold) and settling time."""
    frames = sorted(i for i in truth if step.start_s <= i / fps < step.end_s)
    window = [i for i in frames if i / fps >= step.end_s - window_s]
    if not window:
        raise RuntimeError(f"no frames of the eye at {step.eye_deg:g} deg were received")
    d = {i: distance_mm(truth[i]) for i in frames}
    e = {i: error_deg(truth[i]) for i in frames}
    d_final = float(np.mean([d[i] for i in window]))
    e_final = float(np.mean([e[i] for i in window]))
    settled_from: int | None = None
    for i in frames:  # the first frame of the trailing run inside the band
        inside = abs(d[i] - d_final) <= band_mm and abs(e[i] - e_final) <= band_deg
        if not inside:
            settled_from = None
        elif settled_from is None:
            settled_from = i
    settle = None
    if settled_from is not None and frames[-1] / fps >= step.end_s - 1.5 / fps:  # in band up to the end
        settle = (truth[settled_from].header.stamp_ns - truth[frames[0]].header.stamp_ns) / 1e9
        settle += frames[0] / fps - step.start_s  # the first received frame may be a little after the step
    window_d = [d[i] for i in window]
    return StepResult(step.eye_deg, d_final, e_final, settle, (min(window_d), max(window_d)), len(frames))


def measure_steps(steps: EyeSteps, truth: dict[int, EyeTruth], fps: float, window_s: float = 1.5,
                  band_mm: float = 1.0, band_deg: float = 1.0) -> list[StepResult]:
    return [measure_step(s, truth, fps, window_s, band_mm, band_deg) for s in steps.steps()]


def arm_holds(step: Step, rec: LoopRecording, fps: float, window_s: float) -> str:
    """What held the arm during a step's settled window (the arm's most frequent limit there), or "-" if it was
    tracking: a "settled" step that the arm was not following (e.g. after a refused jump) shows here."""
    frames = [i for i in rec.truth if step.end_s - window_s <= i / fps < step.end_s]
    if not frames:
        return "?"
    t0, t1 = min(rec.truth[i].header.stamp_ns for i in frames), max(rec.truth[i].header.stamp_ns for i in frames)
    with rec.lock:
        limits = [s.limit for s in rec.arm if t0 <= s.header.stamp_ns <= t1]
    held = Counter(limit for limit in limits if limit)
    return held.most_common(1)[0][0] if held and sum(held.values()) > len(limits) / 2 else "-"


def run_stats(rec: LoopRecording, frames: int) -> dict[str, Any]:
    """How the loop ran: frames seen, tracking rate, capture -> eye latency, what the arm refused."""
    with rec.lock:
        eyes, health, arm = list(rec.eyes.values()), dict(rec.health), list(rec.arm)
    lat = [(e.header.trace[-1].out_ns - e.header.trace[0].in_ns) / 1e6 for e in eyes if len(e.header.trace) >= 2]
    arm_counters = health["arm"].counters if "arm" in health else {}
    seqs = sorted(rec.truth)
    span_s = (rec.truth[seqs[-1]].header.stamp_ns - rec.truth[seqs[0]].header.stamp_ns) / 1e9 if seqs else 0.0
    return {
        "frames": frames, "truth_frames": len(seqs), "eye_poses": len(eyes),
        "tracked": sum(e.tracked for e in eyes),
        "fps": round((len(seqs) - 1) / span_s, 2) if span_s > 0 else 0.0,
        "latency_ms": pct(lat, 50, 95, 99),
        "arm_rejected": {k.removeprefix("rejected."): v for k, v in arm_counters.items() if k.startswith("rejected.")},
        "arm_modes": sorted({s.mode for s in arm}),
    }


def report(scenario: str, results: list[StepResult], held: list[str], standoff_mm: float,
           args: argparse.Namespace) -> str:
    """The people's table: one row per held angle, the means, and the paper's figures."""
    rows: list[list[Any]] = []
    for r, h in zip(results, held, strict=True):
        span = f"{r.distance_range_mm[0]:.2f}-{r.distance_range_mm[1]:.2f}"
        rows.append([f"{r.eye_deg:+.0f}", r.distance_mm, span, r.error_deg,
                     "-" if r.settle_s is None else f"{r.settle_s:.2f}", h])
    rows.append(["mean", float(np.mean([r.distance_mm for r in results])), "",
                 float(np.mean([r.error_deg for r in results])), "", ""])
    rows.append(["paper", PAPER["mean_distance_mm"], "206-213", PAPER["mean_error_deg"], "", ""])
    title = (f"arm: closed loop ({scenario}: capture -> detect -> fit -> pose -> arm sim), "
             f"set-point {standoff_mm:g} mm")
    header = ["eye deg", "distance mm", "range mm", "error deg", "settle s", "arm held by"]
    note = (f"settled = last {args.window:g} s of each hold; settle s = ramp start until within {args.band_mm:g} mm "
            f"and {args.band_deg:g} deg of that for the rest of the hold; arm held by = its limit then (- = tracking)")
    return table(title, header, rows) + "\n" + note


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="irisnav bench arm", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="arm640steps", help="a closed-loop step scenario (default arm640steps)")
    p.add_argument("--window", type=float, default=1.5, help="seconds at the end of each hold that are averaged")
    p.add_argument("--band-mm", type=float, default=1.0, help="settling band on the distance")
    p.add_argument("--band-deg", type=float, default=1.0, help="settling band on the error angle")
    add_closed_loop_args(p)
    p.add_argument("--log-dir", default=None, help="keep the processes' logs here")
    p.add_argument("--json", default=None, metavar="OUT")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging("bench")
    sc = get_arm_scenario(args.scenario)
    if not isinstance(sc.motion, EyeSteps):
        raise SystemExit(f"irisnav bench arm: scenario {args.scenario} has no held steps")
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="irisnav-armbench-") as tmp:
        workdir = Path(args.log_dir) if args.log_dir else Path(tmp)
        procs = closed_loop_processes(args.scenario, model=args.model, arm_settings=args.arm_set,
                                      pose_settings=args.pose_set)
        rec = run_closed_loop(args.scenario, procs, workdir)
    results = measure_steps(sc.motion, rec.truth, sc.scene.fps, args.window, args.band_mm, args.band_deg)
    held = [arm_holds(s, rec, sc.scene.fps, args.window) for s in sc.motion.steps()]
    stats = run_stats(rec, sc.scene.frames)
    print(report(args.scenario, results, held, sc.standoff_mm, args))
    print(f"loop: {stats['truth_frames']}/{stats['frames']} frames at {stats['fps']} fps, tracked "
          f"{stats['tracked']}/{stats['eye_poses']}, capture->eye latency p50 {stats['latency_ms']['p50']} ms "
          f"p95 {stats['latency_ms']['p95']} ms; arm rejected {stats['arm_rejected'] or 'nothing'}; "
          f"run {time.monotonic() - t0:.0f} s")
    write_json(args.json, {
        "steps": [r.figures() for r in results],
        "mean_error_deg": round(float(np.mean([r.error_deg for r in results])), 3),
        "mean_distance_mm": round(float(np.mean([r.distance_mm for r in results])), 3),
        "setpoint_mm": sc.standoff_mm,
        "max_distance_deviation_mm": round(max(abs(r.distance_mm - sc.standoff_mm) for r in results), 3),
        "scenario": args.scenario,
        "loop": stats,
    })
    return 0

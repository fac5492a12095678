"""``irisnav bench pipeline --resolution 1920x1080 --fps 30 --seconds 20 [--json OUT]``

The real processes (a router, the fake camera replaying a rendered clip, detect, fit, pose) on this
machine; latencies are read from each eye pose's timing trace: end to end = pose out - capture in
of the frame, and per stage = that stage's out - in (in = arrival at the stage, so queueing, decode
and work). ``--fps 0`` replays as fast as the stages take frames (newest-first: what a slow stage
cannot take is skipped and counted).
"""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from irisnav.bench.stats import pct, table, write_json
from irisnav.launcher import Graph, ProcessSpec, Supervisor
from irisnav.tools.procs import endpoint, free_port
from schemas import DecodeError, EyePose, Health, decode_any
from services.common.bus import zenoh_config
from services.common.run import setup_logging
from services.common.topics import Keys
from services.sim import write_scene

SCENES = {"1920x1080": "paper1080", "640x360": "paper360"}
CLIP_FRAMES = 150


def clip_for(resolution: str, cache: Path) -> tuple[Path, Path]:
    """A rendered clip of the paper protocol at this resolution (mp4v: cheap to decode), cached."""
    scene = SCENES.get(resolution)
    if scene is None:
        raise SystemExit(f"irisnav bench pipeline: --resolution must be one of {', '.join(SCENES)}")
    out = cache / f"{scene}-{CLIP_FRAMES}-mp4v"
    paths = (out / f"{scene}.mp4", out / f"{scene}.camera.yaml")
    if not all(p.exists() for p in paths):
        print(f"rendering a {CLIP_FRAMES}-frame {scene} clip into {out} (once) ...", flush=True)
        write_scene(scene, out, frames=CLIP_FRAMES, codec="mp4v")
    return paths


class Observer:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.eyes: list[EyePose] = []
        self.health: dict[str, Health] = {}
        self.recording = False

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode_any(sample.payload.to_bytes(), str(sample.encoding))
        except DecodeError:
            return
        with self.lock:
            if isinstance(msg, EyePose) and self.recording:
                self.eyes.append(msg)
            elif isinstance(msg, Health):
                self.health[msg.service] = msg


def figures(obs: Observer, seconds: float) -> dict[str, Any]:
    with obs.lock:
        eyes, health = list(obs.eyes), dict(obs.health)
    e2e: list[float] = []
    stages: dict[str, list[float]] = {}
    for e in eyes:
        tr = e.header.trace
        if len(tr) < 2:
            continue
        e2e.append((tr[-1].out_ns - tr[0].in_ns) / 1e6)
        for s in tr[1:]:
            stages.setdefault(s.stage, []).append((s.out_ns - s.in_ns) / 1e6)
    seqs = sorted({e.header.seq for e in eyes})
    captured = seqs[-1] - seqs[0] + 1 if seqs else 0
    skipped_counters = {name: sum(v for k, v in h.counters.items() if k.startswith("skipped."))
                        for name, h in health.items()}
    return {"fps": round(len(eyes) / seconds, 2), "frames": captured, "skipped": captured - len(seqs),
            "e2e_ms": pct(e2e, 50, 95, 99), "stages": {k: pct(v, 50, 99) for k, v in stages.items()},
            "skipped_by_stage": skipped_counters, "tracked": sum(e.tracked for e in eyes), "poses": len(eyes)}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="irisnav bench pipeline", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--resolution", default="1920x1080", choices=sorted(SCENES))
    p.add_argument("--fps", type=float, default=30.0, help="camera rate (0: as fast as possible)")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--warmup", type=float, default=3.0, help="seconds ignored at the start")
    p.add_argument("--cache", default=".cache/bench", help="where the rendered clip is kept")
    p.add_argument("--transport", choices=["raw", "jpeg"], default="raw")
    p.add_argument("--json", default=None, metavar="OUT")
    args = p.parse_args(argv)
    setup_logging("bench")
    video, camera = clip_for(args.resolution, Path(args.cache))
    keys = Keys("bench", "cam0")
    procs = [ProcessSpec(name=n, args=["-m", f"services.{n}", "--health-period", "0.5"]) for n in
             ("detect", "fit", "pose")]
    procs.append(ProcessSpec(name="capture", args=[
        "-m", "services.capture", "--source", f"video:{video}", "--calibration", str(camera), "--rate", str(args.fps),
        "--loop", "--transport", args.transport, "--health-period", "0.5",
        *[a for n in ("detect", "fit", "pose") for a in ("--wait-alive", n)]]))
    graph = Graph(cell=keys.cell, camera=keys.camera, router=endpoint(free_port()), process=procs)
    sup = Supervisor(graph, Path(args.cache) / "logs")
    obs = Observer()
    with zenoh.open(zenoh_config("peer", [graph.router], [])) as session:
        subs = [session.declare_subscriber(keys.topic("eye"), obs.on_sample),
                session.declare_subscriber(keys.health_all(), obs.on_sample)]
        runner = threading.Thread(target=sup.run, kwargs={"duration_s": None}, daemon=True)
        runner.start()
        deadline = time.monotonic() + 90
        while not obs.health.get("capture") and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(args.warmup)
        with obs.lock:
            obs.recording = True
        time.sleep(args.seconds)
        with obs.lock:
            obs.recording = False
        fig = figures(obs, args.seconds)
        sup.stop.set()
        runner.join(timeout=60)
        for s in subs:
            s.undeclare()
    rows = [[name, v["p50"], v["p99"]] for name, v in fig["stages"].items()]
    rows.append(["end to end", fig["e2e_ms"]["p50"], fig["e2e_ms"]["p99"]])
    print(table(f"pipeline: {args.resolution} at {args.fps:g} fps for {args.seconds:g} s "
                f"(capture -> detect -> fit -> pose, real processes)", ["stage", "p50 ms", "p99 ms"], rows))
    print(f"throughput {fig['fps']} poses/s; frames {fig['frames']}, skipped {fig['skipped']}, "
          f"tracked {fig['tracked']}/{fig['poses']}; e2e p95 {fig['e2e_ms']['p95']} ms")
    write_json(args.json, {"fps": fig["fps"], "frames": fig["frames"], "skipped": fig["skipped"],
                           "e2e_ms": fig["e2e_ms"], "stages": fig["stages"], "resolution": args.resolution,
                           "camera_fps": args.fps, "tracked": fig["tracked"],
                           "skipped_by_stage": fig["skipped_by_stage"]})
    return 0

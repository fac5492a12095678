"""``irisnav track VIDEO --camera CAMERA.yaml --iris-radius-mm R --out OUT.jsonl``

One JSON line per input frame, in order, none skipped (docs/ARCHITECTURE.md §9):
``{"frame", "tracked", "iris": {"cx","cy","a","b","angle_deg"}|null, "sclera_center", "center_mm",
"normal", "confidence", "latency_ms"}``. ``--mode inproc`` runs the stages' code in this process;
``--mode pipeline`` starts the real processes (router, detect, fit, pose, and capture as the fake
camera in lockstep); both give the same numbers for the same video.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import msgspec
import zenoh

from irisnav.graph import Graph, ServiceSpec
from irisnav.inproc import InprocGraph, Stage
from irisnav.launcher import Supervisor
from irisnav.tools.procs import endpoint, free_port
from irisnav.tools.progress import Progress
from schemas import EyePose, Message, decode_any
from services.capture.__main__ import load_calibration
from services.capture.config import CaptureConfig
from services.capture.node import CaptureNode
from services.capture.sources import open_source
from services.common.anatomy import IRIS_RADIUS_MM
from services.common.bus import zenoh_config
from services.common.errors import BadInput
from services.common.run import service_main
from services.common.settings import load_settings
from services.common.topics import Keys
from services.detect.config import DetectConfig
from services.detect.node import DetectNode, open_detector
from services.fit.config import FitConfig
from services.fit.node import FitNode
from services.pose.config import PoseConfig
from services.pose.node import PoseNode


def eye_line(eye: EyePose) -> dict[str, Any]:
    """The design's JSON line for one eye pose (latency from the capture -> pose trace)."""
    tr = eye.header.trace
    latency = (tr[-1].out_ns - tr[0].in_ns) / 1e6 if len(tr) >= 2 else 0.0
    e = eye.iris
    return {
        "frame": eye.header.seq,
        "tracked": eye.tracked,
        "iris": None if e is None else {"cx": e.cx, "cy": e.cy, "a": e.a, "b": e.b, "angle_deg": e.angle_deg},
        "sclera_center": None if eye.sclera_center_px is None else list(eye.sclera_center_px),
        "center_mm": None if eye.center_mm is None else list(eye.center_mm),
        "normal": None if eye.normal is None else list(eye.normal),
        "confidence": eye.confidence,
        "latency_ms": round(latency, 3),
    }


def vision_stages(config: str | None, model: str | None, iris_radius_mm: float | None) -> list[Stage]:
    det_cfg = load_settings(DetectConfig, config, {"model": model}, section="detect")
    try:
        detector = open_detector(det_cfg)
    except (OSError, ValueError) as exc:
        raise BadInput(f"model {det_cfg.model_path()}: {exc}") from None
    fit_cfg = load_settings(FitConfig, config, section="fit")
    pose_cfg = load_settings(PoseConfig, config, {"iris_radius_mm": iris_radius_mm}, section="pose")
    return [
        Stage("detect", DetectNode(det_cfg, detector), frozenset({"image", "camera_info"})),
        Stage("fit", FitNode(fit_cfg), frozenset({"regions"})),
        Stage("pose", PoseNode(pose_cfg), frozenset({"iris", "camera_info"})),
    ]


def frame_count(video: Path) -> int | None:
    cap = cv2.VideoCapture(str(video))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    cap.release()
    return n or None


def check_camera_fits(video: Path, camera: Path) -> None:
    """BadInput unless the video has a frame and the calibration is for its image size: detect refuses every frame
    of another size (a counted ``size_mismatch``), and the run would end without a single line."""
    cal = load_calibration(str(camera))
    source = open_source(f"video:{video}")
    try:
        first = source.read()
    finally:
        source.close()
    if first is None:
        raise BadInput(f"video {video}: no frame can be read from it")
    h, w = first.shape[:2]
    if (cal.width, cal.height) != (w, h):
        raise BadInput(f"calibration file {camera} is for {cal.width}x{cal.height} images but video {video} is "
                       f"{w}x{h}: every frame would be refused")


def track_inproc(video: Path, camera: Path, iris_radius_mm: float | None, config: str | None,
                 model: str | None) -> Iterator[dict[str, Any]]:
    source = open_source(f"video:{video}")
    cal = load_calibration(str(camera))
    cap_cfg = CaptureConfig(source=f"video:{video}", stamp="media")
    capture = CaptureNode(cap_cfg, cal)
    graph = InprocGraph(vision_stages(config, model, iris_radius_mm))
    rate = source.fps or 30.0
    try:
        while (frame := source.read()) is not None:
            wall = time.time_ns()
            outs = capture.frame(frame, round(capture.seq * 1e9 / rate))
            outs = [(t, msgspec.structs.replace(m, header=m.header.traced("capture", wall))) for t, m in outs]
            for topic, msg in graph.feed(outs):
                if topic == "eye" and isinstance(msg, EyePose):
                    yield eye_line(msg)
    finally:
        source.close()


def track_pipeline(video: Path, camera: Path, iris_radius_mm: float | None, config: str | None,
                   model: str | None, record: str | None, workdir: Path) -> Iterator[dict[str, Any]]:
    keys = Keys("track", "cam0")
    common = ["--config", config] if config else []
    pose_args = ["--iris-radius-mm", str(iris_radius_mm)] if iris_radius_mm else []
    procs = [
        ServiceSpec(name="detect", args=["-m", "services.detect", *common, *(["--model", model] if model else [])]),
        ServiceSpec(name="fit", args=["-m", "services.fit", *common]),
        ServiceSpec(name="pose", args=["-m", "services.pose", *common, *pose_args]),
    ]
    if record:
        procs.append(ServiceSpec(name="recorder", args=["-m", "services.recorder", "--rrd", f"{record}.rrd",
                                                        "--mcap", f"{record}.mcap"]))
    waits = [a for p in procs for a in ("--wait-alive", p.name)]
    procs.append(ServiceSpec(name="capture", restart="never", args=[
        "-m", "services.capture", "--source", f"video:{video}", "--calibration", str(camera), "--rate", "0",
        "--ack", "eye", "--ack-timeout", "30", "--stamp", "media", *waits]))
    graph = Graph(cell=keys.cell, camera=keys.camera, router=endpoint(free_port()), process=procs)
    sup = Supervisor(graph, workdir / "logs")
    lines: dict[int, dict[str, Any]] = {}
    cond = threading.Condition()

    def on_eye(sample: zenoh.Sample) -> None:
        msg: Message = decode_any(sample.payload.to_bytes(), str(sample.encoding))
        if isinstance(msg, EyePose):
            with cond:
                lines.setdefault(msg.header.seq, eye_line(msg))
                cond.notify_all()

    result: list[int] = []
    runner = threading.Thread(target=lambda: result.append(sup.run(until_exit=["capture"])), daemon=True)
    with zenoh.open(zenoh_config("peer", [graph.router], [])) as session:
        session.declare_subscriber(keys.topic("eye"), on_eye)
        runner.start()
        emitted = 0
        try:
            while runner.is_alive() or emitted in lines:
                with cond:
                    if emitted not in lines:
                        cond.wait(timeout=0.5)
                while emitted in lines:
                    yield lines.pop(emitted)
                    emitted += 1
        finally:
            sup.stop.set()
            runner.join(timeout=60)
    if result and result[0] != 0:
        raise RuntimeError(f"pipeline failed; process logs are in {workdir / 'logs'}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="irisnav track", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("video", type=Path)
    p.add_argument("--camera", required=True, type=Path, help="calibration: ROS camera_info or OpenCV YAML/JSON")
    p.add_argument("--iris-radius-mm", type=float, default=None,
                   help=f"iris (limbus) radius (default {IRIS_RADIUS_MM:g})")
    p.add_argument("--out", required=True, type=Path, help="JSON lines output")
    p.add_argument("--mode", choices=["inproc", "pipeline"], default="inproc")
    p.add_argument("--record", default=None, metavar="PREFIX", help="pipeline mode: also write PREFIX.rrd/.mcap")
    p.add_argument("--config", default=None, help="settings file with [detect], [fit], [pose] sections")
    p.add_argument("--model", default=None, help="a YOLO .onnx instead of the shipped one")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def body(args: argparse.Namespace) -> int:
    if not args.video.is_file():
        raise BadInput(f"video file {args.video} does not exist")
    if args.record and args.mode != "pipeline":
        raise BadInput("--record needs --mode pipeline")
    check_camera_fits(args.video, args.camera)
    total = frame_count(args.video)
    progress = Progress(total, f"track {args.video.name}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="irisnav-track-") as tmp, args.out.open("w") as out:
        if args.mode == "inproc":
            lines = track_inproc(args.video, args.camera, args.iris_radius_mm, args.config, args.model)
        else:
            lines = track_pipeline(args.video, args.camera, args.iris_radius_mm, args.config, args.model,
                                   args.record, Path(tmp))
        for line in lines:
            out.write(json.dumps(line) + "\n")
            progress.update()
    progress.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return service_main("track", body, build_parser(), argv, interrupt_is_stop=False)

"""capture: publish frames and camera calibration from a camera, a video, an image folder or the
synthetic eye. ``python -m services.capture --help``"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from contextlib import closing
from pathlib import Path

from schemas import ArmState, CameraCalibration
from services.capture.config import CaptureConfig
from services.capture.node import CaptureNode
from services.capture.sources import ArmFollower, Source, open_source
from services.capture.synthetic import truth_message
from services.common.calibration import CalibrationError, parse_calibration
from services.common.errors import BadInput
from services.common.run import Service, decode_or_reject, open_service, publish_traced, service_main
from services.common.stage import stage_parser, stage_settings


def build_parser() -> argparse.ArgumentParser:
    p = stage_parser("python -m services.capture", __doc__)
    p.add_argument("--source", help="video:PATH | images:DIR | camera:INDEX|URL | synthetic:SCENE | "
                   "synthetic-arm:SCENARIO (closed loop: follows arm/state)")
    p.add_argument("--calibration", help="camera calibration: ROS camera_info YAML or OpenCV YAML/JSON")
    p.add_argument("--rate", type=float, help="frames/s (default: the source's own; 0: as fast as possible)")
    p.add_argument("--ack", help="lockstep: wait for this topic (e.g. eye) to echo each frame's seq")
    p.add_argument("--ack-timeout", dest="ack_timeout_s", type=float, help="seconds to wait for an ack")
    p.add_argument("--frames", type=int, help="stop after this many frames (0: all)")
    p.add_argument("--loop", action="store_true", default=None, help="replay the source forever")
    p.add_argument("--transport", choices=["raw", "jpeg"], help="frame encoding on the wire")
    p.add_argument("--jpeg-quality", dest="jpeg_quality", type=int)
    p.add_argument("--wait-match", dest="wait_match_s", type=float,
                   help="seconds to wait for a subscriber before the first frame")
    p.add_argument("--wait-alive", dest="wait_alive", action="append", default=None, metavar="SERVICE",
                   help="wait for this service's liveliness before the first frame (repeatable)")
    p.add_argument("--stamp", choices=["wall", "media"], help="header stamps: capture clock or media time")
    p.add_argument("--pixel-format", dest="pixel_format", choices=["auto", "bgr8", "mono8"],
                   help="pixels sent (auto: mono8 for a mono source)")
    return p


def load_calibration(path: str) -> CameraCalibration:
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise BadInput(f"calibration file {p} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInput(f"calibration file {p} cannot be read: {exc}") from None
    try:
        return parse_calibration(text)
    except CalibrationError as exc:
        raise BadInput(f"calibration file {p}: {exc}") from None


def _follow_arm(svc: Service, source: ArmFollower, wait_s: float) -> bool:
    """Hand the newest arm/state to a closed-loop source; until it has one, wait up to ``wait_s`` for it."""
    deadline = time.monotonic() + wait_s
    while not svc.stop.is_set():
        wait = 0.0 if source.following else deadline - time.monotonic()
        if wait < 0:
            return False
        item = svc.inbox.get(timeout=wait)
        if item is None:
            if source.following:
                return True
            continue
        msg = decode_or_reject(svc, item)
        if isinstance(msg, ArmState):
            source.follow(msg)
    return source.following


def stream(svc: Service, cfg: CaptureConfig, source: Source, node: CaptureNode) -> None:
    rate = cfg.rate if cfg.rate is not None else (source.fps or 0.0)
    period = 1.0 / rate if rate > 0 else 0.0
    media_rate = source.fps or rate or 30.0
    follower = source if isinstance(source, ArmFollower) else None
    if follower is not None:
        svc.subscribe("arm/state", "latest")
    if cfg.ack:
        svc.subscribe(cfg.ack, "queue")
    svc.publisher.prepare_shm()  # frames are large: the pool is made before the first one, not while it is sent
    svc.ready()
    missing = svc.wait_alive(cfg.wait_alive, cfg.wait_alive_s)
    if missing:
        raise BadInput(f"services not alive after {cfg.wait_alive_s:.0f} s: {', '.join(missing)}")
    if not svc.publisher.wait_matching("image", cfg.wait_match_s, svc.stop):
        svc.log.warning("no subscriber for frames after %.1f s; publishing anyway", cfg.wait_match_s)
    svc.log.info("streaming %s at %s", source.name, f"{rate:g} frames/s" if period else "full speed")
    next_t = time.monotonic()
    while not svc.stop.is_set() and not (cfg.frames and node.seq >= cfg.frames):
        if follower is not None and not _follow_arm(svc, follower, cfg.wait_alive_s):
            if svc.stop.is_set():
                break
            raise BadInput(f"no camera pose on arm/state after {cfg.wait_alive_s:.0f} s: is the arm running?")
        frame = source.read()
        if frame is None:
            if cfg.loop and source.rewind():
                continue
            break
        wall = time.time_ns()
        exposure = getattr(source, "last_stamp_ns", None)  # a source that knows when its frame was taken
        stamp = (exposure or wall) if cfg.stamp == "wall" else round(node.seq * 1e9 / media_rate)
        outs = node.frame(frame, stamp)
        truth = getattr(source, "last_truth", None)
        if truth is not None and outs:
            outs.append(("truth", truth_message(truth, outs[-1][1].header)))
        publish_traced(svc, "capture", outs, wall)
        if cfg.ack and not svc.wait_ack(cfg.ack, node.seq - 1, cfg.ack_timeout_s):
            svc.counters["ack_timeout"] += 1
            svc.log.warning("no ack for frame %d within %.1f s", node.seq - 1, cfg.ack_timeout_s)
        if period:
            next_t = max(next_t + period, time.monotonic() - period)
            svc.stop.wait(max(0.0, next_t - time.monotonic()))
        svc.maybe_report_health(node.counters)
    svc.log.info("done after %d frames", node.seq)
    svc.maybe_report_health(node.counters, force=True)


def body(args: argparse.Namespace) -> int:
    names = ("source", "calibration", "rate", "ack", "ack_timeout_s", "frames", "loop", "transport", "jpeg_quality",
             "wait_match_s", "wait_alive", "stamp", "pixel_format")
    cfg = stage_settings(CaptureConfig, args, "capture", {k: getattr(args, k) for k in names})
    with closing(open_source(cfg.source)) as source:
        if cfg.ack and isinstance(source, ArmFollower):
            raise BadInput("--ack cannot be used with a closed-loop source (synthetic-arm:...), "
                           "which follows arm/state")
        calibration = load_calibration(cfg.calibration) if cfg.calibration else source.calibration
        node = CaptureNode(cfg, calibration)
        with open_service("capture", args) as svc:
            if calibration is None:
                svc.log.warning("no calibration for %s: pose cannot be estimated downstream", source.name)
            stream(svc, cfg, source, node)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return service_main("capture", body, build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())

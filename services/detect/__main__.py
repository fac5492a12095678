"""detect: YOLO (onnxruntime) finds the iris and sclera in each frame and publishes their boxes
with the pixels of the eye region. Newest frame first; skipped frames are counted.
``python -m services.detect [--model MODEL.onnx]``"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from services.common.errors import BadInput
from services.common.run import service_main
from services.common.stage import run_stage, stage_parser, stage_settings
from services.detect.config import DetectConfig
from services.detect.node import DetectNode, open_detector


def build_parser() -> argparse.ArgumentParser:
    p = stage_parser("python -m services.detect", __doc__)
    p.add_argument("--model", help="a YOLO .onnx (Ultralytics v8/v11, v5 or end-to-end layout; default: shipped)")
    p.add_argument("--threads", dest="intra_op_threads", type=int, help="onnxruntime intra-op threads (default 1)")
    return p


def body(args: argparse.Namespace) -> int:
    cfg = stage_settings(DetectConfig, args, "detect", {"model": args.model, "intra_op_threads": args.intra_op_threads})
    try:
        detector = open_detector(cfg)
    except (OSError, ValueError) as exc:
        raise BadInput(f"model {cfg.model_path()}: {exc}") from None
    return run_stage("detect", args, DetectNode(cfg, detector), [("camera_info", "queue"), ("image", "latest")],
                     large_payloads=True)  # the eye's crop


def main(argv: Sequence[str] | None = None) -> int:
    return service_main("detect", body, build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())

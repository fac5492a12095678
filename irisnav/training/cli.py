"""``irisnav train-detector``: render (once) a synthetic training set, train, export ONNX, evaluate.

Reproduce the shipped model (services/detect/models/irisnav_yolo.onnx and .json): the exact command is
the ``command`` of the model's .json (and its README); it fine-tunes the previous model (``--init-from``)
on renders mixed with the annotated real images' training split (``--real-annotations``)::

    irisnav train-detector --minutes 90 --real ../shared/data/real-eyes --overlay .cache/real_overlay.png
    irisnav train-detector --init-from BASE.onnx --real-annotations tests/data/real/photos.json \
        tests/data/real/surgery.json --minutes 60 ...

``--eval-only`` evaluates an existing model (``--model``, default the one under ``--out``) on the
held-out synthetic set and, with ``--real DIR``, on real photos (counts and an overlay contact sheet).
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import numpy as np

from irisnav.training.data import Sample, SampleFn, sample_rng, synth_sample
from irisnav.training.evaluate import Metrics, evaluate
from irisnav.training.realcheck import check_real
from services.detect.config import SHIPPED_MODEL, DetectConfig
from services.detect.core import Detection, Detector

log = logging.getLogger("irisnav.detect.training")

EVAL_SEED = 20_240_917  # the held-out set: fixed, and never a training seed (those are small integers)


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="irisnav train-detector", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=None,
                   help="folder for NAME.onnx and NAME.json (required unless --eval-only; to ship a model, "
                        "copy it into services/detect/models/ after looking at its report)")
    p.add_argument("--name", default=SHIPPED_MODEL.stem, help="model file name without extension")
    p.add_argument("--cache", type=Path, default=Path(".cache") / "detect",
                   help="folder for the rendered sets (relative to the current folder)")
    p.add_argument("--minutes", type=float, default=90.0, help="wall-clock training budget")
    p.add_argument("--steps", type=int, default=100_000, help="step budget (whichever budget ends first)")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--imgsz", type=int, default=320, help="square input size, a multiple of 32")
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--train-images", type=int, default=24_000, help="size of the rendered training set")
    p.add_argument("--eval-images", type=int, default=1000, help="size of the held-out set")
    p.add_argument("--workers", type=int, default=2, help="processes rendering the training set")
    p.add_argument("--threads", type=int, default=2, help="torch threads for training")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-only", action="store_true", help="only evaluate --model")
    p.add_argument("--model", type=Path, default=None, help="model to evaluate (default OUT/NAME.onnx)")
    p.add_argument("--real", type=Path, default=None, help="folder of real eye photos to check the model on")
    p.add_argument("--overlay", type=Path, default=None, help="contact sheet PNG of the real-photo detections")
    p.add_argument("--init-from", type=Path, default=None,
                   help="start from this exported model's weights (same spec); batch norms stay frozen")
    p.add_argument("--real-annotations", type=Path, nargs="*", default=None,
                   help="annotation files whose checked 'train' entries are mixed into the training set")
    p.add_argument("--turn", type=float, default=0.0,
                   help="probability of turning a training image by a quarter, half or three-quarter turn "
                        "(a microscope camera turned with the surgeon's side, an eye camera mounted upside down)")
    p.add_argument("--real-fraction", type=float, default=0.35,
                   help="fraction of the training set made from the real images (with --real-annotations)")
    p.add_argument("--scene-frames", type=int, default=8, help="frames of each named synthetic scene to check")
    p.add_argument("--smoke", action="store_true", help="a few steps of a tiny model on a tiny set (for tests)")
    args = p.parse_args(argv)
    if args.out is None and not args.eval_only:
        p.error("--out DIR is required: training writes its model where you say")
    if args.out is None and args.model is None:
        args.model = SHIPPED_MODEL
    if args.imgsz % 32 or args.imgsz < 64:
        p.error(f"--imgsz {args.imgsz} must be a multiple of 32, >= 64")
    if args.smoke:
        args.imgsz, args.batch, args.steps, args.train_images, args.eval_images = 64, 4, 3, 8, 4
        args.workers = 1
    return args


def held_out(n: int, fn: SampleFn, size_hint: int) -> list[Sample]:
    """The fixed held-out frames (at the renderer's own size, as the runtime would see them)."""
    return [fn(sample_rng(EVAL_SEED, i), size_hint) for i in range(n)]


def run_eval(detector: Detector, frames: Sequence[Sample]) -> Metrics:
    preds: list[list[Detection]] = [detector.detect(img) for img, _ in frames]
    return evaluate(preds, [g for _, g in frames], [(img.shape[1], img.shape[0]) for img, _ in frames],
                    detector.names)


def time_inference(detector: Detector, runs: int = 100) -> dict[str, float]:
    """Median and p95 ms per 1920x1080 frame, letterbox + inference + decode/NMS (the detector's threads)."""
    frame = np.random.default_rng(0).integers(0, 255, (1080, 1920, 3), dtype=np.uint8)
    for _ in range(5):
        detector.detect(frame)
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        detector.detect(frame)
        ts.append((time.perf_counter() - t) * 1e3)
    return {"median_ms": float(np.median(ts)), "p95_ms": float(np.percentile(ts, 95))}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cv2.setNumThreads(1)
    model_path = args.model or args.out / f"{args.name}.onnx"
    out = model_path.with_suffix(".json")
    command = "irisnav train-detector " + shlex.join(argv)
    if args.eval_only:  # refresh the evaluation part of an existing report (or start one)
        report: dict[str, object] = json.loads(out.read_text()) if out.exists() else {}
        report["eval_command"] = command
    else:
        report = {"command": command, **train_and_export(args, model_path)}
    runtime = DetectConfig()  # evaluate with the thresholds the detect stage uses
    detector = Detector(model_path, conf=runtime.conf_threshold, iou=runtime.iou_threshold, intra_op_threads=1)
    frames = held_out(args.eval_images, synth_sample, args.imgsz)
    metrics = run_eval(detector, frames)
    print(f"held-out synthetic: {metrics.summary()}")
    timing = time_inference(detector, runs=10 if args.smoke else 100)
    print(f"inference (1080p frame incl. letterbox, 1 thread): median {timing['median_ms']:.2f} ms, "
          f"p95 {timing['p95_ms']:.2f} ms")
    scenes = scene_check(detector, 2 if args.smoke else args.scene_frames)
    for name, row in scenes.items():
        print(f"scene {name}: iris found {row['iris_found']}/{row['frames']}, crop holds iris "
              f"{row['crop_holds_iris']}/{row['frames']}, centre error median {row['center_error_px_median']:.2f} px")
    report.update(model=model_path.name, size_bytes=model_path.stat().st_size,
                  eval_seed=EVAL_SEED, heldout=asdict(metrics), scenes=scenes, inference=timing)
    if args.real_annotations:
        rv = real_val(detector, args.real_annotations)
        print(f"real validation split: {rv['summary']}")
        report["real_val"] = rv
    if args.real is not None:
        real = check_real(detector, args.real, args.overlay)
        print(f"real photos: {real['plausible']}/{real['images']} with a plausible iris box")
        report["real"] = real
    out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


def real_val(detector: Detector, files: Sequence[Path]) -> dict[str, object]:
    """AP50 / AP50-95 and the iris figures on the checked 'val' entries (never trained on), per file and all."""
    from irisnav.realdata import visible_iris_box
    from irisnav.training.real import load_real_eyes

    out: dict[str, object] = {}
    every: list[Sample] = []
    for f in files:
        frames: list[Sample] = []
        for eye in load_real_eyes([f], split="val", allow_empty=True):
            h, w = eye.image.shape[:2]
            boxes: list[tuple[int, float, float, float, float]] = []
            if eye.limbus is not None:
                b = visible_iris_box(eye.limbus, eye.eye_box, (w, h))
                boxes.append((0, b[0] + 0.5, b[1] + 0.5, b[2] + 0.5, b[3] + 0.5))
            if eye.eye_box is not None:
                b = eye.eye_box
                boxes.append((1, b[0] + 0.5, b[1] + 0.5, b[2] + 0.5, b[3] + 0.5))
            frames.append((eye.image, boxes))
        if not frames:
            continue
        m = run_eval(detector, frames)
        out[f.name] = asdict(m)
        print(f"real validation {f.name}: {m.summary()}")
        every += frames
    m = run_eval(detector, every)
    out["all"] = asdict(m)
    out["summary"] = m.summary()
    return out


def scene_check(detector: Detector, per_scene: int) -> dict[str, dict[str, float]]:
    """The named services.sim scenes (what tracking runs on), ``per_scene`` frames each, full size."""
    from services.sim.scenes import SCENES, get_scene

    rows: dict[str, dict[str, float]] = {}
    for name in SCENES:
        scene = get_scene(name)
        frames = []
        for i in np.linspace(0, scene.frames - 1, per_scene).round().astype(int):
            img, truth = scene.render(int(i))
            boxes = [(c, b[0] + 0.5, b[1] + 0.5, b[2] + 0.5, b[3] + 0.5)
                     for c, b in ((0, truth.iris_box), (1, truth.sclera_box)) if b is not None]
            frames.append((img, boxes))
        m = run_eval(detector, frames)
        rows[name] = {"frames": per_scene, "iris_found": round(m.iris_found * per_scene),
                      "crop_holds_iris": round(m.crop_holds_iris * per_scene),
                      "center_error_px_median": m.center_error_px["median"],
                      "center_error_rel_median": m.center_error_rel["median"]}
    return rows


def train_and_export(args: argparse.Namespace, model_path: Path) -> dict[str, object]:
    """Render or reuse the set, train, export; returns the training half of the report."""
    try:
        import torch
    except ModuleNotFoundError as e:  # the pipeline's venv has no torch: training is the one thing that needs it
        raise SystemExit("irisnav train-detector: training needs the [train] extra (torch, onnx): run "
                         "`make venv-train` or `pip install -e .[train]` (--eval-only works without it)") from e

    from irisnav.training.data import Augment, JoinedSets, SampleSet, batches, render_set
    from irisnav.training.export import export_onnx, max_export_error
    from irisnav.training.model import TINY, ModelSpec, count_parameters
    from irisnav.training.train import TrainConfig, train

    spec = TINY if args.smoke else ModelSpec()
    cfg = TrainConfig(imgsz=args.imgsz, batch=args.batch, steps=args.steps, minutes=args.minutes, lr=args.lr,
                      threads=args.threads, seed=args.seed, spec=spec, log_every=1 if args.smoke else 20)
    n_real = round(args.real_fraction * args.train_images) if args.real_annotations else 0
    n_synth = args.train_images - n_real
    t0 = time.monotonic()
    # the renderer's domains (visible, surgical microscope, NIR) are version 2 of the synthetic set
    data: SampleSet = render_set(args.cache / f"train_{args.imgsz}_s{args.seed}_n{n_synth}_v2", n_synth, args.imgsz,
                                 args.seed, synth_sample, workers=args.workers)
    if args.real_annotations:
        from irisnav.training.real import RealSampler, load_real_eyes

        eyes = load_real_eyes(list(args.real_annotations), split="train")
        real_fn = RealSampler(eyes)
        log.info("%d samples made from %d annotated real training images", n_real, len(eyes))
        real = render_set(args.cache / f"real_{args.imgsz}_s{args.seed}_n{n_real}_{real_fn.__qualname__}", n_real,
                          args.imgsz, args.seed, real_fn, workers=args.workers)
        data = JoinedSets([data, real])  # type: ignore[list-item]
    render_s = time.monotonic() - t0
    model = None
    if args.init_from is not None:
        from irisnav.training.model import Detector as TorchDetector
        from irisnav.training.warmstart import load_onnx_weights, max_load_error

        model = load_onnx_weights(TorchDetector(spec), args.init_from, args.imgsz)
        log.info("started from %s (max difference to its ONNX %.1e)", args.init_from,
                 max_load_error(model, args.init_from, args.imgsz))
        cfg = replace(cfg, freeze_bn=True)
    if not 0.0 <= args.turn <= 1.0:
        raise SystemExit(f"--turn must be a probability in [0, 1], got {args.turn}")
    result = train(cfg, batches(data, args.batch, np.random.default_rng(args.seed), Augment(turn=args.turn)), model)
    export_onnx(result.model, model_path, args.imgsz,
                {"params": str(count_parameters(result.model)), "train_steps": str(result.steps)})
    torch.save({"spec": asdict(spec), "state_dict": result.model.state_dict()}, args.cache / "last_ema.pt")
    err = max_export_error(result.model, model_path, args.imgsz)
    log.info("onnx vs torch max abs difference %.2e", err)
    return {
        "python": platform.python_version(),
        "train": {"steps": result.steps, "images": result.images, "seconds": result.seconds,
                  "render_seconds": render_s, "train_images": len(data), "params": count_parameters(result.model),
                  "config": asdict(cfg), "export_max_abs_error": err},
        "history": result.history[:: max(1, len(result.history) // 60)],
    }

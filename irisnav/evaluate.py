"""``irisnav eval``: the paper's tables on its protocols, rendered by the project's renderer.

- 2D iris recognition (paper Tab. I and II) on ``paper1080`` and ``paper360``: lost frames out of 300
  (lost = untracked, or iris centre off by more than 30 px), mean and standard deviation of the
  centre error in pixels over the frames not lost;
- 3D orientation (paper Tab. III) on ``tilt1080``: per 5 deg of eye rotation, the true and estimated
  normals and their angle, the mean, and ambiguity flips (the wrong one of the two solutions) —
  for the exact perspective pose and the paper's weak-perspective formulas, from the same fits;
- a PNG plot of estimated against true gaze angle.

Frames are rendered in memory (lossless) and run through the stages' own nodes and wire codec.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from irisnav.bench.stats import table, write_json
from irisnav.inproc import InprocGraph, Stage
from irisnav.tools.progress import Progress
from schemas import EyePose, IrisFit
from services.capture.config import CaptureConfig
from services.capture.node import CaptureNode
from services.common.calibration import calibration_of
from services.common.errors import BadInput
from services.common.geometry import angle_between_deg
from services.common.run import setup_logging
from services.detect.config import DetectConfig
from services.detect.node import DetectNode, open_detector
from services.fit.config import FitConfig
from services.fit.node import FitNode
from services.pose.config import PoseConfig
from services.pose.node import PoseNode
from services.sim import Truth, get_scene

LOST_PX = 30.0
FLIP_DEG = 10.0


@dataclass
class FrameResult:
    frame: int
    truth: Truth
    fit: IrisFit | None = None
    poses: dict[str, EyePose] = field(default_factory=dict)

    def centre_error_px(self) -> float | None:
        if self.fit is None or not self.fit.found or self.fit.iris is None:
            return None
        return float(math.hypot(self.fit.iris.cx - self.truth.iris.cx, self.fit.iris.cy - self.truth.iris.cy))

    def gaze_error_deg(self, method: str) -> float | None:
        p = self.poses.get(method)
        if p is None or not p.tracked or p.normal is None:
            return None
        return angle_between_deg(np.array(p.normal), np.asarray(self.truth.normal))


def run_scene(name: str, frames: int, model: str | None, progress: bool = True,
              fit_config: FitConfig | None = None) -> list[FrameResult]:
    """Render ``frames`` frames of scene ``name`` and run detect -> fit (``fit_config``, default its defaults) ->
    pose (exact and paper)."""
    scene = get_scene(name)
    cam = scene.camera
    cal = calibration_of(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    capture = CaptureNode(CaptureConfig(source=f"synthetic:{name}", stamp="media"), cal)
    det_cfg = DetectConfig(model=model or "")
    graph = InprocGraph([
        Stage("detect", DetectNode(det_cfg, open_detector(det_cfg)), frozenset({"image", "camera_info"})),
        Stage("fit", FitNode(fit_config or FitConfig()), frozenset({"regions"})),
        Stage("pose", PoseNode(PoseConfig(method="exact")), frozenset({"iris", "camera_info"})),
        Stage("pose_paper", PoseNode(PoseConfig(method="paper")), frozenset({"iris", "camera_info"})),
    ])
    bar = Progress(frames, f"eval {name}") if progress else None
    results = []
    for i in range(frames):
        img, truth = scene.render(i, frames)
        outs = capture.frame(img, round(i * 1e9 / scene.fps))
        res = FrameResult(i, truth)
        for topic, msg in graph.feed(outs):
            if topic == "iris" and isinstance(msg, IrisFit):
                res.fit = msg
            elif topic == "eye" and isinstance(msg, EyePose):
                res.poses[msg.method] = msg
        results.append(res)
        if bar:
            bar.update()
    if bar:
        bar.close()
    return results


def tracking_figures(results: list[FrameResult]) -> dict[str, Any]:
    """Lost frames and the centre error (the paper's 2D tables), and the exact pose's gaze error and flips
    (error > ``FLIP_DEG``: the wrong one of the two solutions) over the tracked frames."""
    errs = [r.centre_error_px() for r in results]
    kept = [e for e in errs if e is not None and e <= LOST_PX]
    gaze = [g for g in (r.gaze_error_deg("exact") for r in results) if g is not None]
    fine = [g for g in gaze if g <= FLIP_DEG]

    def r4(values: list[float], f: Any) -> float | None:
        return round(float(f(values)), 4) if values else None

    return {"frames": len(results), "lost": len(results) - len(kept),
            "mean_px": r4(kept, np.mean), "std_px": r4(kept, np.std), "max_px": r4(kept, np.max),
            "gaze_mean_deg": r4(fine, np.mean), "gaze_max_deg": r4(fine, np.max),
            "flips": len(gaze) - len(fine)}


def yaw_of(n: Sequence[float]) -> float:
    """Gaze yaw about the camera y axis, in the paper's sense (0 facing the camera)."""
    return math.degrees(math.atan2(-float(n[0]), -float(n[2])))


def orientation_figures(results: list[FrameResult], step_deg: float = 5.0) -> dict[str, Any]:
    n = len(results)
    angles = [-30.0 + 60.0 * i / max(1, n - 1) for i in range(n)]
    rows = []
    for target in np.arange(-30.0, 30.0 + 1e-9, step_deg):
        i = int(np.argmin([abs(a - target) for a in angles]))
        r = results[i]
        row: dict[str, Any] = {"eye_deg": round(float(target), 1), "frame": i,
                               "true_normal": [round(float(v), 4) for v in r.truth.normal]}
        for method in ("exact", "paper"):
            p = r.poses.get(method)
            row[f"{method}_normal"] = [round(v, 4) for v in p.normal] if p and p.normal else None
            err = r.gaze_error_deg(method)
            row[f"{method}_error_deg"] = round(err, 4) if err is not None else None
        rows.append(row)
    out: dict[str, Any] = {"table": rows}
    for method in ("exact", "paper"):
        errs = [r.gaze_error_deg(method) for r in results]
        valid = [e for e in errs if e is not None]
        out[method] = {"mean_error_deg": round(float(np.mean(valid)), 4) if valid else None,
                       "max_error_deg": round(float(np.max(valid)), 4) if valid else None,
                       "untracked": sum(e is None for e in errs),
                       "flips": sum(e is not None and e > FLIP_DEG for e in errs),
                       "table_mean_error_deg": round(float(np.mean([row[f"{method}_error_deg"] for row in rows
                                                                    if row[f"{method}_error_deg"] is not None])), 4)}
    return out


def plot_gaze(results: list[FrameResult], path: Path) -> None:
    """Estimated against true gaze yaw (exact: green, paper: orange), drawn with OpenCV."""
    w, h, m = 720, 560, 60
    img = np.full((h, w, 3), 255, np.uint8)

    def xy(true_deg: float, est_deg: float) -> tuple[int, int]:
        return (int(m + (true_deg + 40) / 80 * (w - 2 * m)), int(h - m - (est_deg + 40) / 80 * (h - 2 * m)))

    for v in range(-40, 41, 10):
        cv2.line(img, xy(v, -40), xy(v, 40), (230, 230, 230), 1)
        cv2.line(img, xy(-40, v), xy(40, v), (230, 230, 230), 1)
        cv2.putText(img, str(v), (xy(v, -40)[0] - 10, h - m + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        cv2.putText(img, str(v), (m - 35, xy(-40, v)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.line(img, xy(-40, -40), xy(40, 40), (160, 160, 160), 1)
    for method, colour in (("paper", (0, 140, 255)), ("exact", (0, 160, 0))):
        for r in results:
            p = r.poses.get(method)
            if p is not None and p.tracked and p.normal is not None:
                cv2.circle(img, xy(yaw_of(r.truth.normal), yaw_of(p.normal)), 2, colour, -1)
    cv2.putText(img, "gaze yaw: estimated vs true (deg)", (m, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1)
    cv2.putText(img, "exact", (w - 150, 60), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 160, 0), 1)
    cv2.putText(img, "paper formulas", (w - 150, 80), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 140, 255), 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="irisnav eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=300, help="frames per protocol (the paper: 300)")
    p.add_argument("--scenes", nargs="*", default=["paper1080", "paper360"], help="2D tracking scenes")
    p.add_argument("--orientation-scene", default="tilt1080", help="3D orientation scene")
    p.add_argument("--model", default=None, help="detector .onnx (default: the shipped one)")
    p.add_argument("--plot", default="eval_gaze.png", help="PNG of estimated vs true gaze angle")
    p.add_argument("--json", default=None, metavar="OUT")
    p.add_argument("--real", type=Path, action="append", default=None, metavar="FILE.json",
                   help="score on annotated real images instead of the rendered scenes (repeatable)")
    p.add_argument("--split", choices=["val", "train", "all"], default="val", help="with --real: which split")
    p.add_argument("--sheet", type=Path, default=None,
                   help="with --real: overlay sheet PNG (default FILE.sheet.png; with several files, SHEET's name "
                   "gets each file's: S.png -> S.photos.png)")
    p.add_argument("--fit-set", action="append", default=[], metavar="KEY=VALUE",
                   help="a fit setting (as the fit stage's --set), e.g. min_confidence=0")
    p.add_argument("--photo-focal-scale", type=float, default=1.5, help="with --real: photos' f in image widths")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="with --real: run again with the fit's RANSAC seed +1 ... +N-1 and print how the found and "
                        "wrong counts move over the N seeds (a few images' figures move by one with the seed alone)")
    from irisnav.realdata import VIEW_HELP

    p.add_argument("--view", action="append", default=[], metavar="VIEW",
                   help=f"with --real: score the images as another camera sees them (repeatable, each its own rows): "
                        f"{VIEW_HELP}")
    args = p.parse_args(argv)
    setup_logging("eval")
    if args.real:
        return main_real(args)
    try:
        fit_cfg = _fit_config(args.fit_set)
    except BadInput as exc:
        print(f"irisnav eval: {exc}", file=sys.stderr)
        return 2
    figures: dict[str, Any] = {"tracking": {}, "orientation": {}}
    for name in args.scenes:
        figures["tracking"][name] = tracking_figures(run_scene(name, args.frames, args.model, fit_config=fit_cfg))
    rows = [[n, f["frames"], f["lost"], f["mean_px"], f["std_px"], f["max_px"], f["gaze_mean_deg"], f["flips"]]
            for n, f in figures["tracking"].items()]
    print(table("iris centre tracking (lost = untracked or > 30 px; error over frames not lost) and exact gaze "
                f"error (flips: > {FLIP_DEG:g} deg, excluded from the mean)",
                ["scene", "frames", "lost", "mean px", "std px", "max px", "gaze deg", "flips"], rows))
    if args.orientation_scene:
        res = run_scene(args.orientation_scene, args.frames, args.model, fit_config=fit_cfg)
        orient = orientation_figures(res)
        figures["orientation"] = {args.orientation_scene: orient}
        figures["tracking"][args.orientation_scene] = tracking_figures(res)

        def fmt(v: list[float] | None) -> str:
            return "-" if v is None else "(" + ", ".join(f"{x:+.3f}" for x in v) + ")"

        trows = [[r["eye_deg"], fmt(r["true_normal"]), fmt(r["exact_normal"]), r["exact_error_deg"],
                  fmt(r["paper_normal"]), r["paper_error_deg"]] for r in orient["table"]]
        print(table(f"gaze normals on {args.orientation_scene} (camera frame, OpenCV axes)",
                    ["eye deg", "true", "exact", "err deg", "paper formulas", "err deg"], trows))
        for method in ("exact", "paper"):
            m = orient[method]
            print(f"{method:>6}: mean error {m['mean_error_deg']} deg over all frames (max {m['max_error_deg']}), "
                  f"table mean {m['table_mean_error_deg']} deg, flips {m['flips']}, untracked {m['untracked']}")
        plot_gaze(res, Path(args.plot))
        print(f"plot: {args.plot}")
    write_json(args.json, figures)
    return 0


def _fit_config(overrides: list[str]) -> FitConfig:
    """The fit's defaults with ``--fit-set KEY=VALUE`` overrides; BadInput naming a bad key or value."""
    from services.common.settings import load_settings
    from services.common.stage import parse_overrides

    return load_settings(FitConfig, None, parse_overrides(overrides), section="fit")


def sheet_path(sheet: Path | None, annotations: Path, several: bool) -> Path:
    """Where the overlay sheet of ``annotations`` goes: FILE.sheet.png beside it by default; ``sheet`` as given for
    one file, and with the file's name in it for several (S.png -> S.photos.png)."""
    if sheet is None:
        return annotations.with_suffix(".sheet.png")
    return sheet.with_name(f"{sheet.stem}.{annotations.stem}{sheet.suffix}") if several else sheet


def main_real(args: argparse.Namespace) -> int:
    import msgspec

    from irisnav.evalreal import HEADERS, SPREAD_HEADERS, evaluate_real, rows_of, seed_spread, spread_rows
    from irisnav.realdata import parse_view

    splits = ["train", "val"] if args.split == "all" else [args.split]
    figs: dict[str, Any] = {}
    spreads: dict[str, Any] = {}
    try:
        if args.seeds < 1:
            raise BadInput(f"--seeds {args.seeds}: must be at least 1")
        fit_cfg = _fit_config(args.fit_set)
        views = [parse_view(v) for v in args.view] or [parse_view("as-is")]
        for path in args.real:
            f: dict[str, Any] = {}
            sheets = []
            for view in views:
                sheet = sheet_path(args.sheet, path, several=len(args.real) > 1)
                if view.kind != "as-is":  # each view its own sheet, beside the plain one
                    sheet = sheet.with_name(f"{sheet.stem}.{view.name.replace('=', '')}{sheet.suffix}")
                f.update(evaluate_real(path, args.model, splits, args.photo_focal_scale, sheet, fit_config=fit_cfg,
                                       view=view))
                sheets.append(("" if view.kind == "as-is" else f" ({view.name})", sheet))
            figs[path.name] = f
            print(table(f"{path.name} (split {args.split}): found = tracked, centre within 0.25 r, radius within 15 %",
                        HEADERS, rows_of(f)))
            for name, v in f.items():
                if "/sequence" in name:
                    print(f"{name}: {v['frames']} frames, tracked-centre jitter {v['jitter_px']} (the fit's ellipse); "
                          f"{v['pose_jitter_px']} (the pose's filtered centre in the image, which the arm follows)")
            for label, sheet in sheets:
                print(f"overlay sheet{label}: {sheet}")
            if args.seeds > 1:
                seeds = [fit_cfg.seed + i for i in range(args.seeds)]
                runs = [f]
                for seed in seeds[1:]:
                    cfg = msgspec.structs.replace(fit_cfg, seed=seed)
                    again: dict[str, Any] = {}
                    for view in views:
                        again.update(evaluate_real(path, args.model, splits, args.photo_focal_scale, None,
                                                   fit_config=cfg, view=view))
                    runs.append(again)
                spreads[path.name] = seed_spread(runs, seeds)
                print(table(f"{path.name}: over RANSAC seeds {', '.join(map(str, seeds))} (wrong = tracked, not found)",
                            SPREAD_HEADERS, spread_rows(spreads[path.name])))
    except BadInput as exc:
        print(f"irisnav eval: {exc}", file=sys.stderr)
        return 2
    write_json(args.json, {"real": figs, **({"seed_spread": spreads} if spreads else {})})
    return 0


__all__ = ["FrameResult", "main", "orientation_figures", "run_scene", "tracking_figures"]

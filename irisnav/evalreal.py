"""``irisnav eval --real FILE.json``: the tracker scored on annotated real images.

Photos are tracked one at a time as a 3-frame clip (fresh stages per photo, focal length
``--photo-focal-scale`` x width), scored on the last frame; a video sequence is tracked in order through
one set of stages (focal length ``focal_scale`` x width from the file) and scored on its annotated frames.
Only ``checked`` entries count. "Tracked" is the iris: the eye pose is tracked, or untracked only because its
gaze is in doubt (``untracked_reason`` "ambiguous": the limbus is found, but nothing in a static view tells its
two gazes apart; or "gaze_disagree": the tracked eyeball centre contradicts the normal; counted apart, the arm never
gets such a pose). Per split: found rate (tracked, centre within 0.25
of the annotated mean radius, mean radius within 15 %), precision (found / tracked), centre error median and p95
and IoU median over tracked frames, frame-to-frame jitter of the tracked centre on video, and how the confidence of the
fits separates right from wrong ones, and how many tracked poses are sure enough for the arm to follow
(``ArmConfig.min_confidence``) and to start following (``acquire_min_confidence``). An overlay sheet (annotation
green, tracked estimate blue when found, red when wrong, untracked fit yellow) is written for a person to look at.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from irisnav.inproc import InprocGraph, Stage
from irisnav.realdata import (
    AnnotationSet,
    Entry,
    View,
    ellipse_iou,
    is_found,
    load_annotations,
    percentile,
    read_image,
)
from irisnav.tools.progress import Progress
from schemas import EyePose
from services.arm.config import ArmConfig
from services.capture.config import CaptureConfig
from services.capture.node import CaptureNode
from services.common.calibration import calibration_of, intrinsics_of
from services.common.errors import BadInput
from services.common.geometry import Ellipse, Intrinsics
from services.detect.config import DetectConfig
from services.detect.core import Detector
from services.detect.node import DetectNode, open_detector
from services.fit.config import FitConfig
from services.fit.node import FitNode
from services.pose.config import PoseConfig
from services.pose.node import GAZE_ONLY, PoseNode

PHOTO_CLIP = 3
AS_IS = View()  # the images as they are
ARM = ArmConfig()  # the arm's confidence thresholds, as it runs by default


@dataclass
class Scored:
    entry: Entry
    tracked: bool  # the iris: the pose is tracked, or only its gaze is in doubt (see gaze_in_doubt)
    estimate: Ellipse | None  # the fit carried by the eye pose (tracked or not)
    confidence: float
    gaze_in_doubt: bool = False  # untracked for its gaze alone (ambiguous, gaze_disagree): its iris found

    @property
    def found(self) -> bool:
        return self.tracked and self.entry.limbus is not None and is_found(self.estimate, self.entry.limbus)

    @property
    def right(self) -> bool:
        """The fit (tracked or not) is right by the found rule."""
        return self.entry.limbus is not None and is_found(self.estimate, self.entry.limbus)

    def centre_error_px(self) -> float | None:
        if self.estimate is None or self.entry.limbus is None:
            return None
        return math.hypot(self.estimate.cx - self.entry.limbus.cx, self.estimate.cy - self.entry.limbus.cy)


class Tracker:
    """Fresh detect -> fit -> pose stages over one shared detector (the model loads once)."""

    def __init__(self, model: str | None, config: FitConfig | None = None) -> None:
        self.det_cfg = DetectConfig(model=model or "")
        self.detector: Detector = open_detector(self.det_cfg)
        self.fit_cfg = config or FitConfig()
        self.camera: Intrinsics | None = None  # the last run's camera

    def graph(self) -> InprocGraph:
        return InprocGraph([
            Stage("detect", DetectNode(self.det_cfg, self.detector), frozenset({"image", "camera_info"})),
            Stage("fit", FitNode(self.fit_cfg), frozenset({"regions"})),
            Stage("pose", PoseNode(PoseConfig()), frozenset({"iris", "camera_info"})),
        ])

    def run(self, frames: Iterable[np.ndarray], focal_scale: float, fps: float) -> Iterable[EyePose | None]:
        """One eye pose (or None) per frame, in order."""
        graph: InprocGraph | None = None
        capture: CaptureNode | None = None
        for i, img in enumerate(frames):
            if capture is None:
                h, w = img.shape[:2]
                f = focal_scale * w
                cal = calibration_of(w, h, f, f, (w - 1) / 2.0, (h - 1) / 2.0)
                self.camera = intrinsics_of(cal)
                capture = CaptureNode(CaptureConfig(source="images:eval", stamp="media"), cal)
                graph = self.graph()
            assert graph is not None
            eye = None
            for topic, msg in graph.feed(capture.frame(img, round(i * 1e9 / fps))):
                if topic == "eye" and isinstance(msg, EyePose):
                    eye = msg
            yield eye


def score_eye(entry: Entry, eye: EyePose | None) -> Scored:
    est = None
    if eye is not None and eye.iris is not None:
        e = eye.iris
        est = Ellipse(e.cx, e.cy, e.a, e.b, e.angle_deg)
    # this evaluation scores the limbus: an iris whose gaze alone is a coin flip counts as tracked (the arm never
    # gets such a pose)
    doubt = eye is not None and eye.untracked_reason in GAZE_ONLY
    return Scored(entry, bool(eye is not None and (eye.tracked or doubt)), est,
                  0.0 if eye is None else float(eye.confidence), doubt)


def score_photos(ann: AnnotationSet, entries: list[Entry], tracker: Tracker, focal_scale: float,
                 bar: Progress | None, view: View = AS_IS) -> list[Scored]:
    out = []
    for raw in entries:
        img, e = view.apply(read_image(ann.resolve(raw.image)), raw)
        eyes = list(tracker.run([img] * PHOTO_CLIP, focal_scale, 30.0))
        out.append(score_eye(e, eyes[-1]))
        if bar:
            bar.update()
    return out


def _projected(eye: EyePose, camera: Intrinsics | None) -> tuple[float, float] | None:
    """The pose's (filtered) iris centre in the image."""
    if camera is None or eye.center_mm is None or eye.center_mm[2] <= 0:
        return None
    u, v = camera.project(np.array(eye.center_mm))[0]
    return float(u), float(v)


def score_sequence(ann: AnnotationSet, name: str, entries: list[Entry], tracker: Tracker,
                   bar: Progress | None, view: View = AS_IS,
                   pose_moves: list[float] | None = None) -> tuple[list[Scored], list[float]]:
    """Track the whole sequence; score its annotated frames; the tracked centre's frame-to-frame moves (the fit's
    ellipse centre; ``pose_moves``, when given, gets those of the pose's filtered centre projected into the image:
    what the arm follows)."""
    spec = ann.sequences[name]
    files = ann.sequence_frames(name)
    want = {e.frame: e for e in entries}
    scored: list[Scored] = []
    moves: list[float] = []
    prev: EyePose | None = None
    prev_c: tuple[float, float] | None = None

    def frames() -> Iterable[np.ndarray]:
        for i, f in enumerate(files):
            img, e = view.apply(read_image(f), want.get(i, Entry(str(f))))
            if i in want:
                want[i] = e
            yield img
            if bar:
                bar.update()

    for idx, eye in enumerate(tracker.run(frames(), spec.focal_scale, spec.fps)):
        if eye is not None and (eye.tracked or eye.untracked_reason in GAZE_ONLY) and eye.iris is not None:
            if prev is not None and prev.iris is not None:
                moves.append(math.hypot(eye.iris.cx - prev.iris.cx, eye.iris.cy - prev.iris.cy))
            prev = eye
        else:
            prev = None
        c = _projected(eye, tracker.camera) if eye is not None and eye.tracked else None
        if pose_moves is not None and c is not None and prev_c is not None:
            pose_moves.append(math.hypot(c[0] - prev_c[0], c[1] - prev_c[1]))
        prev_c = c
        if idx in want:
            scored.append(score_eye(want[idx], eye))
    return scored, moves


def figures(scored: Sequence[Scored], moves: Sequence[float] | None = None) -> dict[str, Any]:
    with_limbus = [s for s in scored if s.entry.limbus is not None]
    tracked = [s for s in scored if s.tracked]
    found = [s for s in tracked if s.found]
    errs = [s.centre_error_px() for s in tracked if s.entry.limbus is not None]
    errs_f = [e for e in errs if e is not None]
    ious = [ellipse_iou(s.estimate, s.entry.limbus) for s in tracked if s.estimate and s.entry.limbus]
    right_c = [s.confidence for s in scored if s.estimate is not None and s.right]
    wrong_c = [s.confidence for s in scored if s.estimate is not None and not s.right]
    posed = [s for s in tracked if not s.gaze_in_doubt]  # the arm never gets an untracked pose

    def r(v: float | None, n: int = 3) -> float | None:
        return None if v is None else round(v, n)

    per_image = [{"image": Path(s.entry.image).name, "frame": s.entry.frame, "tracked": s.tracked, "found": s.found,
                  "right": s.right, "gaze_in_doubt": s.gaze_in_doubt, "confidence": round(s.confidence, 4),
                  "centre_err_px": None if s.centre_error_px() is None else round(s.centre_error_px() or 0.0, 2)}
                 for s in scored]
    return {
        "per_image": per_image,
        "images": len(scored), "with_limbus": len(with_limbus), "tracked": len(tracked), "found": len(found),
        "gaze_in_doubt": sum(1 for s in tracked if s.gaze_in_doubt),
        "arm_follows": sum(1 for s in posed if s.confidence >= ARM.min_confidence),
        "arm_acquires": sum(1 for s in posed if s.confidence >= ARM.acquire_min_confidence),
        "found_rate": r(len(found) / len(with_limbus)) if with_limbus else None,
        "precision": r(len(found) / len(tracked)) if tracked else None,
        "tracked_without_limbus": sum(1 for s in tracked if s.entry.limbus is None),
        "centre_err_px": {"median": r(percentile(errs_f, 50), 2), "p95": r(percentile(errs_f, 95), 2)},
        "iou_median": r(percentile(ious, 50)),
        "jitter_px": None if moves is None else {"median": r(percentile(list(moves), 50), 3),
                                                 "p95": r(percentile(list(moves), 95), 3), "pairs": len(moves)},
        "confidence": {"right": {"n": len(right_c), "min": r(min(right_c) if right_c else None),
                                 "median": r(percentile(right_c, 50))},
                       "wrong": {"n": len(wrong_c), "max": r(max(wrong_c) if wrong_c else None),
                                 "median": r(percentile(wrong_c, 50))}},
    }


def _tile(img: np.ndarray, s: Scored, width: int = 260) -> np.ndarray:
    bgr = img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    e = s.entry.limbus
    if e is not None and bgr.shape[1] > 3 * width:  # large frames: a crop around the annotation
        r = 1.8 * e.a
        x0, y0 = max(0, int(e.cx - r)), max(0, int(e.cy - r))
        x1, y1 = min(bgr.shape[1], int(e.cx + r)), min(bgr.shape[0], int(e.cy + r))
    else:
        x0, y0, x1, y1 = 0, 0, bgr.shape[1], bgr.shape[0]
    z = width / (x1 - x0)
    t = cv2.resize(bgr[y0:y1, x0:x1], (width, max(1, round((y1 - y0) * z))), interpolation=cv2.INTER_AREA
                   if z < 1 else cv2.INTER_CUBIC)

    def draw(el: Ellipse, colour: tuple[int, int, int]) -> None:
        cv2.ellipse(t, ((( el.cx - x0 + 0.5) * z - 0.5, (el.cy - y0 + 0.5) * z - 0.5), (2 * el.a * z, 2 * el.b * z),
                        el.angle_deg), colour, 1, cv2.LINE_AA)

    if e is not None:
        draw(e, (0, 255, 0))
    if s.estimate is not None:
        draw(s.estimate, (255, 128, 0) if s.found else (0, 0, 255) if s.tracked else (0, 220, 255))
    label = f"{Path(s.entry.image).stem} {'T' if s.tracked else '-'} c{s.confidence:.2f}"
    cv2.rectangle(t, (0, t.shape[0] - 14), (t.shape[1], t.shape[0]), (0, 0, 0), -1)
    cv2.putText(t, label, (2, t.shape[0] - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.38,
                (255, 255, 255) if s.found or not s.tracked else (0, 0, 255), 1, cv2.LINE_AA)
    return t


def overlay_sheet(ann: AnnotationSet, scored: Sequence[Scored], path: Path, cols: int = 8,
                  view: View = AS_IS) -> None:
    """The tiles of ``scored``, whose entries went through ``view``: each image goes through it with its entry as
    annotated (a close-up's warp is made from the annotated limbus, not from the one already moved)."""
    annotated = {e.image: e for e in ann.entries}
    tiles = [_tile(view.apply(read_image(ann.resolve(s.entry.image)), annotated[s.entry.image])[0], s)
             for s in scored]
    if not tiles:
        return
    h = max(t.shape[0] for t in tiles)
    tiles = [cv2.copyMakeBorder(t, 0, h - t.shape[0] + 3, 0, 3, cv2.BORDER_CONSTANT, value=(30, 30, 30))
             for t in tiles]
    tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % cols)
    sheet = np.vstack([np.hstack(tiles[i: i + cols]) for i in range(0, len(tiles), cols)])
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), sheet)


def evaluate_real(path: Path, model: str | None, splits: Sequence[str], photo_focal_scale: float = 1.5,
                  sheet: Path | None = None, progress: bool = True,
                  fit_config: FitConfig | None = None, view: View = AS_IS) -> dict[str, Any]:
    """Figures per (set, split) for the checked entries of annotation file ``path``, its images seen through
    ``view`` (another camera: mono, NIR-like, more pixels, a close-up; the keys then end in ``@`` and its name)."""
    ann = load_annotations(path)
    checked = [e for e in ann.entries if e.checked and e.split in splits]
    tracker = Tracker(model, fit_config)
    out: dict[str, Any] = {}
    all_scored: list[Scored] = []
    photos = [e for e in checked if e.sequence is None]
    seqs = sorted({e.sequence for e in checked if e.sequence is not None})
    if seqs and view.photos_only:
        raise BadInput(f"{path}: --view {view.name} applies to photos only, and this file has sequences "
                       f"({', '.join(seqs)})")
    tag = "" if view.kind == "as-is" else f"@{view.name}"
    total = len(photos) + sum(len(ann.sequence_frames(s)) for s in seqs)
    bar = Progress(total, f"eval --real {path.name}") if progress else None
    for split in splits:
        ph = [e for e in photos if e.split == split]
        if ph:
            sc = score_photos(ann, ph, tracker, photo_focal_scale, bar, view)
            out[f"photos/{split}{tag}"] = figures(sc)
            all_scored += sc
    for name in seqs:
        ents = [e for e in checked if e.sequence == name]
        pose_moves: list[float] = []
        sc, moves = score_sequence(ann, name, ents, tracker, bar, view, pose_moves)
        all_scored += sc
        for split in splits:
            part = [s for s in sc if s.entry.split == split]
            if part:
                out[f"{name}/{split}{tag}"] = figures(part, moves if len(splits) == 1 else None)
        out[f"{name}/sequence{tag}"] = {"frames": len(ann.sequence_frames(name)),
                                        "jitter_px": figures(sc, moves)["jitter_px"],
                                        "pose_jitter_px": figures(sc, pose_moves)["jitter_px"]}
    if bar:
        bar.close()
    if sheet is not None:
        overlay_sheet(ann, all_scored, sheet, view=view)
    return out


def rows_of(figs: dict[str, Any]) -> list[list[Any]]:
    rows = []
    for name, f in figs.items():
        if "found" not in f:
            continue
        c = f["confidence"]
        jit = f["jitter_px"]["median"] if f.get("jitter_px") else "-"
        rows.append([name, f["images"], f["tracked"], f["gaze_in_doubt"], f["found"], f["found_rate"], f["precision"],
                     f["centre_err_px"]["median"], f["centre_err_px"]["p95"], f["iou_median"], jit,
                     f"{c['right']['min']}/{c['wrong']['max']}", f"{f['arm_follows']}/{f['arm_acquires']}"])
    return rows


def seed_spread(runs: Sequence[Mapping[str, Any]], seeds: Sequence[int]) -> dict[str, Any]:
    """How the found and wrong counts of each (set, split[, view]) row move over RANSAC seeds: ``runs[i]`` is one
    evaluation's figures (as :func:`evaluate_real` returns them, rows by name) with the fit's seed ``seeds[i]``.
    On a few images a single run's figures move by an image or so with the seed alone; a change is worth as much as
    it holds over seeds."""
    out: dict[str, Any] = {}
    for name, f in runs[0].items():
        if "found" not in f:
            continue
        rows = [r[name] for r in runs]
        found = [int(r["found"]) for r in rows]
        wrong = [int(r["tracked"]) - int(r["found"]) for r in rows]
        out[name] = {"images": int(f["images"]), "seeds": list(seeds), "found": found, "wrong": wrong,
                     "found_mean": round(sum(found) / len(found), 3), "wrong_mean": round(sum(wrong) / len(wrong), 3)}
    return out


def spread_rows(spread: Mapping[str, Any]) -> list[list[Any]]:
    return [[name, s["images"], " ".join(str(v) for v in s["found"]), f"{min(s['found'])}-{max(s['found'])}",
             s["found_mean"], " ".join(str(v) for v in s["wrong"]), f"{min(s['wrong'])}-{max(s['wrong'])}",
             s["wrong_mean"]] for name, s in spread.items()]


SPREAD_HEADERS = ["set/split", "images", "found per seed", "found range", "found mean", "wrong per seed",
                  "wrong range", "wrong mean"]

HEADERS = ["set/split", "images", "tracked", "of them gaze in doubt", "found", "found rate", "precision",
           "err med px", "err p95 px", "IoU med", "jitter px", "conf right min/wrong max",
           f"arm follows/acquires (conf >= {ARM.min_confidence}/{ARM.acquire_min_confidence})"]

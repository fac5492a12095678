"""Detector metrics on a held-out set: COCO-style AP50 and AP50-95 per class, and what the pipeline
needs -- the chosen iris' centre error, and how often the published crop holds the whole iris.

Pure numpy, so it evaluates any model the runtime can open (the exported ONNX through
:class:`services.detect.core.Detector`, i.e. with the real letterbox, decode and NMS).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.detect.core import Detection, choose_eye, eye_region_crop

GtBox = tuple[int, float, float, float, float]  # class id, x0, y0, x1, y1 (frame pixels)
IOU_THRESHOLDS = tuple(np.round(np.arange(0.5, 0.96, 0.05), 2))


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every xyxy box in ``a`` (K x 4) with every one in ``b`` (M x 4) -> K x M."""
    if a.size == 0 or b.size == 0:
        return np.zeros((a.shape[0], b.shape[0]))
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return np.asarray(inter / np.maximum(area_a[:, None] + area_b[None] - inter, 1e-12))


def average_precision(preds: Sequence[Sequence[Detection]], gts: Sequence[Sequence[GtBox]], cls: int,
                      iou_threshold: float) -> float:
    """COCO 101-point interpolated AP of class ``cls`` at one IoU threshold (NaN with no ground truth)."""
    n_gt = sum(1 for g in gts for b in g if b[0] == cls)
    if n_gt == 0:
        return float("nan")
    scored: list[tuple[float, bool]] = []
    for p_img, g_img in zip(preds, gts, strict=True):
        p = sorted((d for d in p_img if d.class_id == cls), key=lambda d: -d.score)
        g = np.array([b[1:] for b in g_img if b[0] == cls], dtype=np.float64).reshape(-1, 4)
        ious = iou_matrix(np.array([[d.x0, d.y0, d.x1, d.y1] for d in p]).reshape(-1, 4), g)
        taken = np.zeros(len(g), dtype=bool)
        for k, d in enumerate(p):
            cand = np.where(~taken & (ious[k] >= iou_threshold))[0] if len(g) else np.zeros(0, dtype=int)
            hit = cand.size > 0
            if hit:
                taken[cand[np.argmax(ious[k, cand])]] = True
            scored.append((d.score, hit))
    if not scored:
        return 0.0
    scored.sort(key=lambda t: -t[0])
    tp = np.cumsum([h for _, h in scored])
    fp = np.cumsum([not h for _, h in scored])
    recall = tp / n_gt
    precision = tp / np.maximum(tp + fp, 1e-12)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    grid = np.linspace(0.0, 1.0, 101)
    idx = np.searchsorted(recall, grid, side="left")
    return float(np.mean([envelope[i] if i < len(envelope) else 0.0 for i in idx]))


@dataclass(frozen=True)
class Metrics:
    images: int
    ap50: dict[str, float]
    ap50_95: dict[str, float]
    map50: float
    map50_95: float
    iris_found: float  # of images with an iris: the chosen iris overlaps it with IoU >= 0.5
    center_error_px: dict[str, float]  # chosen iris centre vs truth, frame pixels: mean, median, p95
    center_error_rel: dict[str, float]  # same, divided by the true iris box width
    crop_holds_iris: float  # of images with an iris: the published crop contains the whole true iris box
    false_eye_rate: float  # of images with no eye: any iris or sclera box reported

    def summary(self) -> str:
        return (f"AP50 {self.map50:.4f} (iris {self.ap50['iris']:.4f}, sclera {self.ap50['sclera']:.4f})  "
                f"AP50-95 {self.map50_95:.4f} (iris {self.ap50_95['iris']:.4f}, sclera {self.ap50_95['sclera']:.4f})  "
                f"iris found {self.iris_found:.4f}  centre error median {self.center_error_px['median']:.2f} px "
                f"({100 * self.center_error_rel['median']:.2f} % of iris), p95 {self.center_error_px['p95']:.2f} px  "
                f"crop holds iris {self.crop_holds_iris:.4f}  false eye {self.false_eye_rate:.4f}  "
                f"({self.images} images)")


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"mean": float("nan"), "median": float("nan"), "p95": float("nan")}
    v = np.asarray(values)
    return {"mean": float(v.mean()), "median": float(np.median(v)), "p95": float(np.percentile(v, 95))}


def evaluate(preds: Sequence[Sequence[Detection]], gts: Sequence[Sequence[GtBox]],
             frame_sizes: Sequence[tuple[int, int]], names: dict[int, str], crop_margin: float = 0.35) -> Metrics:
    """Metrics of ``preds`` (all detections per image, as the runtime returns them) against ``gts``."""
    iris_id = next(k for k, v in names.items() if v == "iris")
    sclera_id = next(k for k, v in names.items() if v == "sclera")
    ap50 = {names[c]: average_precision(preds, gts, c, 0.5) for c in (iris_id, sclera_id)}
    ap = {names[c]: float(np.mean([average_precision(preds, gts, c, t) for t in IOU_THRESHOLDS]))
          for c in (iris_id, sclera_id)}
    errs, rel, found, holds, with_iris, no_eye, false_eye = [], [], 0, 0, 0, 0, 0
    for p, g, size in zip(preds, gts, frame_sizes, strict=True):
        truth = [b for b in g if b[0] == iris_id]
        iris, sclera = choose_eye(p, iris_id, sclera_id)
        if not g:
            no_eye += 1
            false_eye += iris is not None or sclera is not None
        if not truth:
            continue
        with_iris += 1
        _, tx0, ty0, tx1, ty1 = truth[0]
        crop = eye_region_crop(size, iris, sclera, crop_margin)
        holds += crop is not None and crop[0] <= tx0 and crop[1] <= ty0 and crop[2] >= tx1 and crop[3] >= ty1
        if iris is None:
            continue
        found += iou_matrix(np.array([[iris.x0, iris.y0, iris.x1, iris.y1]]), np.array([truth[0][1:]]))[0, 0] >= 0.5
        cx, cy = iris.center
        e = float(np.hypot(cx - (tx0 + tx1) / 2, cy - (ty0 + ty1) / 2))
        errs.append(e)
        rel.append(e / max(tx1 - tx0, 1e-9))
    return Metrics(
        images=len(preds), ap50=ap50, ap50_95=ap, map50=float(np.nanmean(list(ap50.values()))),
        map50_95=float(np.nanmean(list(ap.values()))), iris_found=found / max(with_iris, 1),
        center_error_px=_stats(errs), center_error_rel=_stats(rel), crop_holds_iris=holds / max(with_iris, 1),
        false_eye_rate=false_eye / max(no_eye, 1))

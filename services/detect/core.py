"""YOLO detection with onnxruntime + numpy: letterbox, layout detection, decoding, NMS, eye crop.

Three output layouts are read:

- ``yolov8``: ``[1, 4+nc, N]`` -- cx, cy, w, h in input pixels, then nc class scores (Ultralytics
  YOLOv8/YOLO11 detect, and the shipped model);
- ``yolov5``: ``[1, N, 5+nc]`` -- cx, cy, w, h, objectness, nc class probabilities;
- ``end2end``: ``[1, K, 6]`` -- x0, y0, x1, y1, score, class id, already NMS-free (YOLOv10/YOLO26).

Nothing here loads a model at import time; :class:`Detector` opens one session from a path.
"""

from __future__ import annotations

import ast
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

log = logging.getLogger("irisnav.detect")

Layout = Literal["yolov8", "yolov5", "end2end"]
LAYOUTS: tuple[Layout, ...] = ("yolov8", "yolov5", "end2end")
Dim = int | str | None
FloatArray = NDArray[np.float32]
IRIS, SCLERA = "iris", "sclera"
PAD_VALUE = 114


class ModelError(ValueError):
    """A model file that cannot be used: missing, unreadable, or an output layout this decoder does not read."""


@dataclass(frozen=True)
class Detection:
    """One box in full-frame pixels (x0, y0 top-left; x1, y1 bottom-right)."""

    class_id: int
    score: float
    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def center(self) -> tuple[float, float]:
        return (self.x0 + self.x1) / 2.0, (self.y0 + self.y1) / 2.0

    @property
    def size(self) -> tuple[float, float]:
        return self.x1 - self.x0, self.y1 - self.y0


@dataclass(frozen=True)
class LetterboxInfo:
    """How a frame was mapped into the model input: ``input = frame * scale + (pad_x, pad_y)``."""

    scale: float
    pad_x: int
    pad_y: int


# --------------------------------------------------------------------------- pre-processing


def letterbox(img: NDArray[np.uint8], size: tuple[int, int]) -> tuple[NDArray[np.uint8], LetterboxInfo]:
    """Resize ``img`` (H x W x C) to fit ``size`` = (height, width) keeping its aspect ratio, centred,
    padded with grey 114 (the Ultralytics convention, so their exported models see what they trained on)."""
    h, w = img.shape[:2]
    out_h, out_w = size
    r = min(out_h / h, out_w / w)
    new_w, new_h = max(1, round(w * r)), max(1, round(h * r))
    if (new_w, new_h) != (w, h):
        img = np.asarray(cv2.resize(img, (new_w, new_h), interpolation=cv2.INTER_LINEAR), dtype=np.uint8)
    dw, dh = (out_w - new_w) / 2.0, (out_h - new_h) / 2.0
    top, left = round(dh - 0.1), round(dw - 0.1)
    out = cv2.copyMakeBorder(img, top, out_h - new_h - top, left, out_w - new_w - left, cv2.BORDER_CONSTANT,
                             value=(PAD_VALUE, PAD_VALUE, PAD_VALUE))
    return np.asarray(out, dtype=np.uint8), LetterboxInfo(scale=r, pad_x=left, pad_y=top)


def to_input_tensor(padded_bgr: NDArray[np.uint8], dtype: type[np.floating] = np.float32) -> NDArray[np.floating]:
    """H x W x 3 BGR uint8 -> 1 x 3 x H x W RGB in [0, 1] (what Ultralytics models expect)."""
    rgb = padded_bgr[:, :, ::-1].transpose(2, 0, 1)
    return (np.ascontiguousarray(rgb, dtype=dtype) * dtype(1.0 / 255.0))[None]


# --------------------------------------------------------------------------- layouts


def _dim_is(dim: Dim, value: int) -> bool:
    return isinstance(dim, int) and dim == value


def _shape_text(shape: Sequence[Dim]) -> str:
    return "[" + ", ".join(str(d) if d is not None else "?" for d in shape) + "]"


def detect_layout(output_shape: Sequence[Dim], metadata: Mapping[str, str], nc: int) -> Layout:
    """Which layout an output of ``output_shape`` (ints or symbolic names) with ``nc`` classes has.

    A ``layout`` metadata entry is honoured but must agree with the shape; ``end2end: True`` (as
    Ultralytics writes it) selects the end-to-end layout. Raises :class:`ModelError` naming the shape.
    """
    shape = tuple(output_shape)
    text = _shape_text(shape)
    if len(shape) != 3 or not (shape[0] is None or isinstance(shape[0], str) or shape[0] == 1):
        raise ModelError(f"model output shape {text} is not a [1, a, b] detection output")
    fits: dict[Layout, bool] = {
        "yolov8": _dim_is(shape[1], 4 + nc),
        "yolov5": _dim_is(shape[2], 5 + nc),
        "end2end": _dim_is(shape[2], 6),
    }
    wanted = metadata.get("layout", "").strip().lower()
    if not wanted and str(metadata.get("end2end", "")).strip().lower() == "true":
        wanted = "end2end"
    if wanted:
        if wanted not in fits:
            raise ModelError(f"model metadata layout {wanted!r} is unknown (known: {', '.join(LAYOUTS)})")
        layout: Layout = wanted  # type: ignore[assignment]
        if not fits[layout]:
            raise ModelError(f"model metadata says layout {wanted!r} but the output shape {text} does not fit it "
                             f"with {nc} classes")
        return layout
    matches = [name for name in LAYOUTS if fits[name]]
    if len(matches) == 1:
        return matches[0]
    if not matches:
        raise ModelError(f"unknown model output layout {text} for {nc} classes: expected [1, {4 + nc}, N] (yolov8), "
                         f"[1, N, {5 + nc}] (yolov5) or [1, K, 6] (end2end)")
    raise ModelError(f"model output shape {text} is ambiguous ({' or '.join(matches)}); "
                     f"add a 'layout' metadata entry")


def check_output(out: NDArray[np.floating], layout: Layout, nc: int) -> NDArray[np.float32]:
    """The batch-0 rows of a model output as N x C float32, after checking its actual shape fits ``layout``."""
    ok = out.ndim == 3 and out.shape[0] >= 1 and (
        (layout == "yolov8" and out.shape[1] == 4 + nc)
        or (layout == "yolov5" and out.shape[2] == 5 + nc)
        or (layout == "end2end" and out.shape[2] == 6))
    if not ok:
        raise ModelError(f"model output of shape {_shape_text(out.shape)} does not fit layout {layout!r} "
                         f"with {nc} classes")
    rows = out[0].T if layout == "yolov8" else out[0]
    return np.asarray(rows, dtype=np.float32)


# --------------------------------------------------------------------------- decoding


def _cxcywh_to_xyxy(b: FloatArray) -> FloatArray:
    half = b[:, 2:4] / 2.0
    return np.concatenate([b[:, 0:2] - half, b[:, 0:2] + half], axis=1)


Candidates = tuple[FloatArray, FloatArray, NDArray[np.int64]]  # xyxy boxes, scores, class ids


def _multi_label(boxes: FloatArray, scores: FloatArray, conf: float) -> Candidates:
    """Every (row, class) pair scoring above ``conf`` is a candidate: a box can be iris and sclera."""
    rows, cls = np.nonzero(scores > conf)
    return boxes[rows], scores[rows, cls], cls.astype(np.int64)


def decode_yolov8(rows: FloatArray, conf: float) -> Candidates:
    """N x (4+nc) rows (cx, cy, w, h, scores...) -> candidate xyxy boxes, scores, class ids (input pixels)."""
    keep = rows[:, 4:].max(axis=1) > conf
    r = rows[keep]
    return _multi_label(_cxcywh_to_xyxy(r[:, :4]), r[:, 4:], conf)


def decode_yolov5(rows: FloatArray, conf: float) -> Candidates:
    """N x (5+nc) rows (cx, cy, w, h, objectness, probabilities...); score = objectness x probability."""
    r = rows[rows[:, 4] > conf]
    return _multi_label(_cxcywh_to_xyxy(r[:, :4]), r[:, 5:] * r[:, 4:5], conf)


def decode_end2end(rows: FloatArray, conf: float) -> Candidates:
    """K x 6 rows (x0, y0, x1, y1, score, class id), already de-duplicated by the model."""
    r = rows[rows[:, 4] > conf]
    return r[:, :4].copy(), r[:, 4].copy(), np.rint(r[:, 5]).astype(np.int64)


DECODERS = {"yolov8": decode_yolov8, "yolov5": decode_yolov5, "end2end": decode_end2end}


def nms(boxes: FloatArray, scores: FloatArray, iou_threshold: float) -> NDArray[np.int64]:
    """Greedy non-maximum suppression; indices of kept boxes, best first."""
    order = np.argsort(-scores, kind="stable")
    x0, y0, x1, y1 = boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3]
    areas = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    keep: list[int] = []
    while order.size:
        i = int(order[0])
        keep.append(i)
        rest = order[1:]
        iw = np.clip(np.minimum(x1[i], x1[rest]) - np.maximum(x0[i], x0[rest]), 0, None)
        ih = np.clip(np.minimum(y1[i], y1[rest]) - np.maximum(y0[i], y0[rest]), 0, None)
        inter = iw * ih
        iou = inter / np.maximum(areas[i] + areas[rest] - inter, 1e-9)
        order = rest[iou <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


def batched_nms(boxes: FloatArray, scores: FloatArray, classes: NDArray[np.int64],
                iou_threshold: float) -> NDArray[np.int64]:
    """Per-class NMS: boxes of different classes never suppress each other. Indices best first."""
    if boxes.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    span = float(np.abs(boxes).max()) + 1.0
    shifted = boxes + (classes.astype(np.float32) * 2.0 * span)[:, None]
    return nms(shifted, scores, iou_threshold)


def postprocess(out: NDArray[np.floating], layout: Layout, nc: int, lb: LetterboxInfo, frame_size: tuple[int, int],
                conf: float, iou: float, max_det: int = 100, max_candidates: int = 3000) -> list[Detection]:
    """Model output -> detections in frame pixels (best first), clipped to the ``frame_size`` = (w, h) image."""
    boxes, scores, classes = DECODERS[layout](check_output(out, layout, nc), conf)
    if scores.size > max_candidates:
        top = np.argsort(-scores)[:max_candidates]
        boxes, scores, classes = boxes[top], scores[top], classes[top]
    keep = np.argsort(-scores, kind="stable") if layout == "end2end" else batched_nms(boxes, scores, classes, iou)
    keep = keep[:max_det]
    w, h = frame_size
    xy = (boxes[keep] - np.array([lb.pad_x, lb.pad_y, lb.pad_x, lb.pad_y], np.float32)) / np.float32(lb.scale)
    xy[:, 0::2] = np.clip(xy[:, 0::2], 0.0, w)
    xy[:, 1::2] = np.clip(xy[:, 1::2], 0.0, h)
    dets = [Detection(int(c), float(min(max(s, 0.0), 1.0)), *map(float, b))
            for b, s, c in zip(xy, scores[keep], classes[keep], strict=True)]
    return [d for d in dets if d.x1 > d.x0 and d.y1 > d.y0 and 0 <= d.class_id < nc]


# --------------------------------------------------------------------------- metadata


def parse_names(text: str) -> dict[int, str]:
    """Ultralytics ``names`` metadata, e.g. ``"{0: 'iris', 1: 'sclera'}"`` (or a list) -> {id: name}."""
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError) as exc:
        raise ModelError(f"model metadata 'names' is not a dict or list literal: {text!r}") from exc
    if isinstance(value, list | tuple):
        value = dict(enumerate(value))
    if not isinstance(value, dict) or not all(isinstance(k, int) and isinstance(v, str) for k, v in value.items()):
        raise ModelError(f"model metadata 'names' must map class ids to names: {text!r}")
    return {int(k): str(v) for k, v in value.items()}


def parse_imgsz(text: str) -> tuple[int, int]:
    """Ultralytics ``imgsz`` metadata, ``"[320, 320]"`` or ``"320"`` -> (height, width)."""
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError) as exc:
        raise ModelError(f"model metadata 'imgsz' is not a size: {text!r}") from exc
    if isinstance(value, int):
        value = [value, value]
    if not (isinstance(value, list | tuple) and len(value) == 2 and all(isinstance(v, int) and v > 0 for v in value)):
        raise ModelError(f"model metadata 'imgsz' must be [height, width]: {text!r}")
    return int(value[0]), int(value[1])


def class_ids(names: Mapping[int, str]) -> tuple[int, int]:
    """(iris id, sclera id) from a model's class names; raises ModelError if either is missing."""
    by_name = {v.strip().lower(): k for k, v in names.items()}
    missing = [n for n in (IRIS, SCLERA) if n not in by_name]
    if missing:
        raise ModelError(f"model classes {dict(names)} lack {' and '.join(missing)}")
    return by_name[IRIS], by_name[SCLERA]


# --------------------------------------------------------------------------- the detector


class Detector:
    """An onnxruntime session for one YOLO model, plus what its metadata says about it.

    ``names`` come from the ``names`` metadata (default ``{0: iris, 1: sclera}``), the input size
    from the static input shape or ``imgsz`` metadata (else ``default_imgsz``), the layout from
    :func:`detect_layout`. Raises :class:`ModelError` naming the file for anything unusable.
    """

    def __init__(self, path: str | Path, *, conf: float = 0.15, iou: float = 0.5, intra_op_threads: int = 1,
                 max_det: int = 100, default_imgsz: int = 640) -> None:
        import onnxruntime as ort  # imported here: importing it writes telemetry files (docs/ARCHITECTURE.md §11)

        self.path = Path(path)
        if not self.path.is_file():
            raise ModelError(f"model file {self.path} does not exist")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = intra_op_threads
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for unreadable models
            raise ModelError(f"model file {self.path} cannot be loaded: {exc}") from exc
        self.conf, self.iou, self.max_det = conf, iou, max_det
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        self.metadata = meta
        try:
            self.names = parse_names(meta["names"]) if "names" in meta else {0: IRIS, 1: SCLERA}
            self.iris_id, self.sclera_id = class_ids(self.names)
            self.nc = max(self.names) + 1
            inp = self.session.get_inputs()[0]
            self.input_name = inp.name
            self.input_dtype: type[np.floating] = np.float16 if inp.type == "tensor(float16)" else np.float32
            self.imgsz = self._input_size(inp.shape, meta, default_imgsz)
            outs = self.session.get_outputs()
            self.layout = detect_layout(outs[0].shape, meta, self.nc)
        except ModelError as exc:
            raise ModelError(f"model file {self.path}: {exc}") from exc
        log.info("model %s: layout %s, input %dx%d, classes %s, %d intra-op thread(s)", self.path, self.layout,
                 self.imgsz[1], self.imgsz[0], self.names, intra_op_threads)

    @staticmethod
    def _input_size(shape: Sequence[Dim], meta: Mapping[str, str], default: int) -> tuple[int, int]:
        if len(shape) != 4 or (isinstance(shape[1], int) and shape[1] != 3):
            raise ModelError(f"model input shape {_shape_text(shape)} is not [1, 3, H, W]")
        h, w = shape[2], shape[3]
        if isinstance(h, int) and isinstance(w, int) and h > 0 and w > 0:
            return h, w
        return parse_imgsz(meta["imgsz"]) if "imgsz" in meta else (default, default)

    def detect(self, bgr: NDArray[Any]) -> list[Detection]:
        """Detections in ``bgr`` (H x W x 3 uint8) pixels, best first; ValueError for another kind of array."""
        if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8 or min(bgr.shape[:2]) < 1:
            raise ValueError(f"detector input must be an H x W x 3 uint8 image, got {bgr.dtype} {bgr.shape}")
        padded, lb = letterbox(bgr, self.imgsz)
        out = self.session.run(None, {self.input_name: to_input_tensor(padded, self.input_dtype)})[0]
        return postprocess(np.asarray(out), self.layout, self.nc, lb, (bgr.shape[1], bgr.shape[0]),
                           self.conf, self.iou, self.max_det)


# --------------------------------------------------------------------------- choosing boxes, the crop


def _contains(outer: Detection, point: tuple[float, float]) -> bool:
    return outer.x0 <= point[0] <= outer.x1 and outer.y0 <= point[1] <= outer.y1


def choose_eye(dets: Sequence[Detection], iris_id: int, sclera_id: int) -> tuple[Detection | None, Detection | None]:
    """One consistent (iris, sclera) pair: the best-scoring pair whose iris centre lies inside the sclera
    box (score = product); with no such pair, the single best detection of either class alone."""
    irises = [d for d in dets if d.class_id == iris_id]
    scleras = [d for d in dets if d.class_id == sclera_id]
    pairs = [(i.score * s.score, i, s) for i in irises for s in scleras if _contains(s, i.center)]
    if pairs:
        _, iris, sclera = max(pairs, key=lambda p: p[0])
        return iris, sclera
    best = max(irises + scleras, key=lambda d: d.score, default=None)
    if best is None:
        return None, None
    return (best, None) if best.class_id == iris_id else (None, best)


def zoom_window(frame_size: tuple[int, int], input_size: tuple[int, int], iris: Detection | None,
                sclera: Detection | None, min_iris_input_px: float, window: float) -> tuple[int, int, int, int] | None:
    """Where to look again, closer: a square ``window`` x the eye box's longer side around the eye box's centre
    (x0, y0, x1, y1, integer, end-exclusive, inside the ``frame_size`` = (w, h) frame), when the eye was found
    but its iris was not, or is under ``min_iris_input_px`` across in the letterboxed ``input_size`` = (h, w)
    (a 60 px iris in a 1080p frame is 10 px there, too small for the model); None when that would not magnify
    the eye at least 1.5 times."""
    if sclera is None:
        return None
    w, h = frame_size
    scale = min(input_size[0] / h, input_size[1] / w)
    if iris is not None and max(iris.size) * scale >= min_iris_input_px:
        return None
    side = window * max(sclera.size)
    if side * 1.5 > max(w, h) or side < 8:
        return None
    cx, cy = sclera.center
    x0, y0 = max(0, int(math.floor(cx - side / 2))), max(0, int(math.floor(cy - side / 2)))
    x1, y1 = min(w, int(math.ceil(cx + side / 2))), min(h, int(math.ceil(cy + side / 2)))
    return (x0, y0, x1, y1) if x1 - x0 >= 8 and y1 - y0 >= 8 else None


def shifted(dets: Sequence[Detection], dx: float, dy: float) -> list[Detection]:
    """Detections of a sub-image moved into the frame (the sub-image's top-left pixel at (dx, dy))."""
    return [Detection(d.class_id, d.score, d.x0 + dx, d.y0 + dy, d.x1 + dx, d.y1 + dy) for d in dets]


def crop_margin(iris: Detection | None, sclera: Detection | None, margin: float, pupil_margin: float,
                pupil_eye_ratio: float) -> float:
    """The crop's margin: ``margin``, or ``pupil_margin`` if larger when the iris box may hold a pupil (the sclera
    box is more than ``pupil_eye_ratio`` times as wide as it)."""
    if iris is None or sclera is None or sclera.size[0] <= pupil_eye_ratio * iris.size[0]:
        return margin
    return max(margin, pupil_margin)


def eye_region_crop(frame_size: tuple[int, int], iris: Detection | None, sclera: Detection | None,
                    margin: float) -> tuple[int, int, int, int] | None:
    """The rectangle (x0, y0, x1, y1), integer, end-exclusive, that fit receives.

    The iris box grown by ``margin`` x its size on each side, cut to the sclera box (skin beyond the
    visible eye only disturbs fit's threshold) but never cut into the iris box itself; the sclera box
    alone when there is no iris; clipped to the ``frame_size`` = (w, h) image. None if nothing is left.
    """
    w, h = frame_size
    if iris is not None:
        iw, ih = iris.size
        x0, y0 = iris.x0 - margin * iw, iris.y0 - margin * ih
        x1, y1 = iris.x1 + margin * iw, iris.y1 + margin * ih
        if sclera is not None:
            x0, y0 = min(max(x0, sclera.x0), iris.x0), min(max(y0, sclera.y0), iris.y0)
            x1, y1 = max(min(x1, sclera.x1), iris.x1), max(min(y1, sclera.y1), iris.y1)
    elif sclera is not None:
        x0, y0, x1, y1 = sclera.x0, sclera.y0, sclera.x1, sclera.y1
    else:
        return None
    ix0, iy0 = max(0, math.floor(x0)), max(0, math.floor(y0))
    ix1, iy1 = min(w, math.ceil(x1)), min(h, math.ceil(y1))
    if ix1 <= ix0 or iy1 <= iy0:
        return None
    return ix0, iy0, ix1, iy1

"""Annotated real eye images: the JSON file format, loading with clear errors, and the scores.

An annotation file is one JSON object::

    {"version": 1,
     "sequences": {"surgery-cataract": {"frames": "REL/GLOB/frame_*.jpg", "fps": 25, "focal_scale": 1.0}},
     "entries": [{"image": "REL/PATH.png", "sequence": null | "surgery-cataract", "frame": null | 12,
                  "group": "andreas", "split": "train" | "val",
                  "limbus": {"cx", "cy", "a", "b", "angle_deg"} | null,
                  "iris_box": [x0, y0, x1, y1] | null, "eye_box": [x0, y0, x1, y1] | null,
                  "uncertainty_px": 1.5, "note": "...", "checked": true}]}

Paths are relative to the annotation file's folder (the images stay in ``../shared`` beside the
checkout). ``limbus`` is the limbus ellipse (semi-axes, OpenCV's RotatedRect angle:
``cv2.ellipse(img, ((cx, cy), (2a, 2b), angle))`` draws it), continued under lids and instruments
along the visible arcs; ``null`` when no limbus is visible. ``group`` is who (photos) or which
block of frames (video) an entry belongs to: splits are made by group, never by image. Only
``checked`` entries (looked at on an overlay by a person) are scored or trained on.

Found = tracked with the centre within 0.25 of the annotated mean radius and the mean radius within
15 %; precision = found / tracked.
"""

from __future__ import annotations

import glob
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.common.errors import BadInput
from services.common.geometry import Ellipse, half_extents, normalize_ellipse

FOUND_CENTRE_FRAC = 0.25
FOUND_RADIUS_FRAC = 0.15
SPLITS = ("train", "val")


@dataclass
class Entry:
    image: str
    split: str = "train"
    group: str = ""
    sequence: str | None = None
    frame: int | None = None
    limbus: Ellipse | None = None
    iris_box: tuple[float, float, float, float] | None = None
    eye_box: tuple[float, float, float, float] | None = None
    uncertainty_px: float = 2.0
    note: str = ""
    checked: bool = False

    @property
    def name(self) -> str:
        return Path(self.image).name

    def to_json(self) -> dict[str, Any]:
        e = self.limbus
        return {
            "image": self.image, "sequence": self.sequence, "frame": self.frame, "group": self.group,
            "split": self.split,
            "limbus": None if e is None else {"cx": round(e.cx, 2), "cy": round(e.cy, 2), "a": round(e.a, 2),
                                              "b": round(e.b, 2), "angle_deg": round(e.angle_deg, 2)},
            "iris_box": None if self.iris_box is None else [round(v, 1) for v in self.iris_box],
            "eye_box": None if self.eye_box is None else [round(v, 1) for v in self.eye_box],
            "uncertainty_px": self.uncertainty_px, "note": self.note, "checked": self.checked,
        }


@dataclass
class SequenceSpec:
    frames: str
    fps: float = 25.0
    focal_scale: float = 1.0


@dataclass
class AnnotationSet:
    path: Path
    entries: list[Entry] = field(default_factory=list)
    sequences: dict[str, SequenceSpec] = field(default_factory=dict)

    def resolve(self, rel: str) -> Path:
        return (self.path.parent / rel).resolve() if not Path(rel).is_absolute() else Path(rel)

    def relative(self, image: Path) -> str:
        """``image`` relative to the annotation file's folder (as stored)."""
        return os.path.relpath(image.resolve(), self.path.parent.resolve())

    def by_name(self) -> dict[str, Entry]:
        return {e.name: e for e in self.entries}

    def sequence_frames(self, name: str) -> list[Path]:
        spec = self.sequences.get(name)
        if spec is None:
            raise BadInput(f"{self.path}: sequence {name!r} is not in 'sequences'")
        pattern = str(self.resolve(spec.frames))
        files = sorted(Path(p) for p in glob.glob(pattern))
        if not files:
            raise BadInput(f"{self.path}: sequence {name!r}: no frames match {pattern}")
        return files

    def save(self) -> None:
        doc = {"version": 1,
               "sequences": {k: {"frames": v.frames, "fps": v.fps, "focal_scale": v.focal_scale}
                             for k, v in self.sequences.items()},
               "entries": [e.to_json() for e in sorted(self.entries, key=lambda e: (e.sequence or "", e.image))]}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(self.path.suffix + ".tmp")
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
        tmp.replace(self.path)


def _floats(value: Any, n: int, where: str) -> tuple[float, ...]:
    if not isinstance(value, list | tuple) or len(value) != n:
        raise BadInput(f"{where}: expected a list of {n} numbers, got {value!r}")
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise BadInput(f"{where}: expected numbers, got {value!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise BadInput(f"{where}: numbers must be finite, got {value!r}")
    return out


def _ellipse(value: Any, where: str) -> Ellipse | None:
    if value is None:
        return None
    if not isinstance(value, dict):
        raise BadInput(f"{where}: expected an object with cx, cy, a, b, angle_deg")
    missing = [k for k in ("cx", "cy", "a", "b", "angle_deg") if k not in value]
    if missing:
        raise BadInput(f"{where}: missing {', '.join(missing)}")
    cx, cy, a, b, ang = _floats([value[k] for k in ("cx", "cy", "a", "b", "angle_deg")], 5, where)
    if a <= 0 or b <= 0:
        raise BadInput(f"{where}: semi-axes must be positive, got a={a}, b={b}")
    return normalize_ellipse(cx, cy, a, b, ang)


def _box(value: Any, where: str) -> tuple[float, float, float, float] | None:
    if value is None:
        return None
    x0, y0, x1, y1 = _floats(value, 4, where)
    if not (x1 > x0 and y1 > y0):
        raise BadInput(f"{where}: box {value} is empty")
    return x0, y0, x1, y1


def parse_entry(raw: Any, where: str) -> Entry:
    if not isinstance(raw, dict) or not isinstance(raw.get("image"), str):
        raise BadInput(f"{where}: an entry must be an object with an 'image' path")
    known = {"image", "sequence", "frame", "group", "split", "limbus", "iris_box", "eye_box", "uncertainty_px",
             "note", "checked"}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise BadInput(f"{where}: unknown field(s) {', '.join(unknown)}")
    split = raw.get("split", "train")
    if split not in SPLITS:
        raise BadInput(f"{where}: split must be one of {SPLITS}, got {split!r}")
    frame = raw.get("frame")
    if frame is not None and (not isinstance(frame, int) or frame < 0):
        raise BadInput(f"{where}: frame must be a non-negative integer, got {frame!r}")
    unc = raw.get("uncertainty_px", 2.0)
    if not isinstance(unc, int | float) or not math.isfinite(unc) or unc <= 0:
        raise BadInput(f"{where}: uncertainty_px must be a positive number, got {unc!r}")
    return Entry(image=raw["image"], split=split, group=str(raw.get("group", "")), sequence=raw.get("sequence"),
                 frame=frame, limbus=_ellipse(raw.get("limbus"), f"{where}.limbus"),
                 iris_box=_box(raw.get("iris_box"), f"{where}.iris_box"),
                 eye_box=_box(raw.get("eye_box"), f"{where}.eye_box"), uncertainty_px=float(unc),
                 note=str(raw.get("note", "")), checked=bool(raw.get("checked", False)))


def load_annotations(path: Path, must_exist: bool = True) -> AnnotationSet:
    """Read an annotation file; BadInput naming the file and the field on any problem."""
    if not path.exists():
        if must_exist:
            raise BadInput(f"annotation file {path} does not exist")
        return AnnotationSet(path=path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise BadInput(f"annotation file {path}: {exc}") from None
    if not isinstance(doc, dict) or doc.get("version") != 1:
        raise BadInput(f"annotation file {path}: expected an object with \"version\": 1")
    seqs: dict[str, SequenceSpec] = {}
    for name, s in (doc.get("sequences") or {}).items():
        if not isinstance(s, dict) or not isinstance(s.get("frames"), str):
            raise BadInput(f"{path}: sequences.{name}: needs a 'frames' glob")
        seqs[name] = SequenceSpec(frames=s["frames"], fps=float(s.get("fps", 25.0)),
                                  focal_scale=float(s.get("focal_scale", 1.0)))
    entries = [parse_entry(r, f"{path}: entries[{i}]") for i, r in enumerate(doc.get("entries") or [])]
    for i, e in enumerate(entries):
        if e.sequence is not None and e.sequence not in seqs:
            raise BadInput(f"{path}: entries[{i}]: sequence {e.sequence!r} is not in 'sequences'")
        if e.sequence is not None and e.frame is None:
            raise BadInput(f"{path}: entries[{i}]: a sequence entry needs 'frame'")
    return AnnotationSet(path=path, entries=entries, sequences=seqs)


def read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise BadInput(f"image {path} does not exist or cannot be read")
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return np.asarray(img, dtype=np.uint8)


# ------------------------------------------------------------------------------------------ scores


def mean_radius(e: Ellipse) -> float:
    return 0.5 * (e.a + e.b)


def is_found(est: Ellipse | None, truth: Ellipse) -> bool:
    """The design's rule: centre within 0.25 of the annotated mean radius, mean radius within 15 %."""
    if est is None:
        return False
    r = mean_radius(truth)
    return (math.hypot(est.cx - truth.cx, est.cy - truth.cy) <= FOUND_CENTRE_FRAC * r
            and abs(mean_radius(est) - r) <= FOUND_RADIUS_FRAC * r)


def ellipse_mask(e: Ellipse, shape: tuple[int, int], offset: tuple[int, int] = (0, 0)) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    cv2.ellipse(m, ((e.cx - offset[0], e.cy - offset[1]), (2 * e.a, 2 * e.b), e.angle_deg), 255, -1, cv2.LINE_8)
    return m


def ellipse_iou(a: Ellipse, b: Ellipse) -> float:
    """Intersection over union of the two filled ellipses (rasterized at 4x in their joint box)."""
    r = max(a.a, b.a)
    x0, y0 = min(a.cx, b.cx) - r - 2, min(a.cy, b.cy) - r - 2
    x1, y1 = max(a.cx, b.cx) + r + 2, max(a.cy, b.cy) + r + 2
    s = 4.0 if r < 200 else 1.0
    shape = (int((y1 - y0) * s) + 1, int((x1 - x0) * s) + 1)

    def scaled(e: Ellipse) -> Ellipse:
        return Ellipse((e.cx - x0) * s, (e.cy - y0) * s, e.a * s, e.b * s, e.angle_deg)

    ma, mb = ellipse_mask(scaled(a), shape) > 0, ellipse_mask(scaled(b), shape) > 0
    union = int(np.count_nonzero(ma | mb))
    return float(np.count_nonzero(ma & mb)) / union if union else 0.0


def box_of_ellipse(e: Ellipse) -> tuple[float, float, float, float]:
    hx, hy = half_extents(e)
    return e.cx - hx, e.cy - hy, e.cx + hx, e.cy + hy


def visible_iris_box(e: Ellipse, eye_box: tuple[float, float, float, float] | None,
                     size: tuple[int, int]) -> tuple[float, float, float, float]:
    """The iris box as the detector is trained to give it: the ellipse's box clipped to the visible
    eye region (lids cut the iris) and to the image."""
    x0, y0, x1, y1 = box_of_ellipse(e)
    if eye_box is not None:
        x0, y0, x1, y1 = max(x0, eye_box[0]), max(y0, eye_box[1]), min(x1, eye_box[2]), min(y1, eye_box[3])
    w, h = size
    return max(x0, -0.5), max(y0, -0.5), min(x1, w - 0.5), min(y1, h - 0.5)


def percentile(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(values, float), q)) if values else None


# ------------------------------------------------------------------ views: the same eyes as other cameras see them

VIEW_HELP = ("as-is; mono (grey, delivered as mono8); red (the red channel as mono8: the visible band nearest to NIR, "
             "where irises brighten and the sclera's contrast weakens); enlarge=K (K x the pixels, 1 < K <= 8: the "
             "softer limbus a higher-resolution camera sees); close=F (photos: a 640x480 close-up in which the "
             "iris spans F of the height, 0 < F <= 0.95); mirror (left and right swapped: the other eye, instruments "
             "from the other side); turn (rotated 180 degrees: the surgeon at the other side of the head); quarter "
             "(rotated 90 degrees clockwise: a temporal rather than a superior approach, an eye camera on its side); "
             "reflex=F (a dilated pupil lit by the microscope's coaxial light, the red reflex of cataract surgery: an "
             "orange-red disc of F of the limbus' radius about its centre, 0 < F <= 0.8)")


PLAIN_VIEWS = ("as-is", "mono", "red", "mirror", "turn", "quarter")  # the views that take no value


@dataclass(frozen=True)
class View:
    """An annotated image as another camera would see it: ``apply`` maps the image and its entry (limbus and boxes
    follow the pixels: pixel centres map as x' = s (x + 0.5) - 0.5 for a scale, directly for the close-up's warp)."""

    kind: str = "as-is"
    value: float = 0.0

    @property
    def name(self) -> str:
        return self.kind if self.kind in PLAIN_VIEWS else f"{self.kind}={self.value:g}"

    @property
    def photos_only(self) -> bool:
        return self.kind == "close"

    def apply(self, img: np.ndarray, entry: Entry) -> tuple[np.ndarray, Entry]:
        if self.kind == "as-is":
            return img, entry
        if self.kind in ("mono", "red"):
            if img.ndim == 2:
                return img, entry
            return (cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if self.kind == "mono" else
                    np.ascontiguousarray(img[:, :, 2])), entry
        if self.kind in ("mirror", "turn"):  # x -> w - 1 - x; a turn also y -> h - 1 - y
            h, w = img.shape[:2]
            turn = self.kind == "turn"
            m = np.array([[-1.0, 0.0, w - 1.0], [0.0, -1.0 if turn else 1.0, h - 1.0 if turn else 0.0]])
            return np.ascontiguousarray(cv2.flip(img, -1 if turn else 1)), _mapped(entry, m, 1.0)
        if self.kind == "quarter":  # clockwise on screen: pixel (x, y) -> (h - 1 - y, x)
            h = img.shape[0]
            m = np.array([[0.0, -1.0, h - 1.0], [1.0, 0.0, 0.0]])
            return np.ascontiguousarray(cv2.rotate(img, cv2.ROTATE_90_CLOCKWISE)), _mapped(entry, m, 1.0)
        if self.kind == "enlarge":
            s = self.value
            out = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)), interpolation=cv2.INTER_CUBIC)
            m = np.array([[s, 0.0, 0.5 * s - 0.5], [0.0, s, 0.5 * s - 0.5]])
            return out, _mapped(entry, m, s)
        if self.kind == "reflex":
            return red_reflex(img, entry, self.value), entry
        assert self.kind == "close"
        if entry.limbus is None:
            raise BadInput(f"{entry.image}: a close-up view needs the entry's limbus")
        w, h = 640, 480
        s = self.value * h / (2.0 * entry.limbus.a)
        m = np.array([[s, 0.0, w / 2 - s * entry.limbus.cx], [0.0, s, h / 2 - s * entry.limbus.cy]])
        out = cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        return out, _mapped(entry, m, s)


def red_reflex(img: np.ndarray, entry: Entry, frac: float) -> np.ndarray:
    """``img`` with the red reflex in a dilated pupil: an orange-red disc (brightest at its centre, soft edge) of
    ``frac`` of the limbus' semi-axes about the limbus' centre; a mono image gets its brightness."""
    e = entry.limbus
    if e is None:
        return img
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    t = math.radians(e.angle_deg)
    u = ((xx - e.cx) * math.cos(t) + (yy - e.cy) * math.sin(t)) / (frac * e.a)
    v = (-(xx - e.cx) * math.sin(t) + (yy - e.cy) * math.cos(t)) / (frac * e.b)
    rho = np.sqrt(u * u + v * v)
    edge = max(1.0, 0.04 * frac * e.a)  # px of the margin's blur
    alpha = np.clip((1.0 - rho) * frac * e.a / edge + 0.5, 0.0, 1.0)[:, :, None]
    glow = (1.0 - 0.35 * np.clip(rho, 0, 1) ** 2)[:, :, None]
    colour = np.array([40.0, 105.0, 235.0], np.float32) * glow  # BGR: orange-red
    bgr = img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    out = np.clip(bgr * (1 - alpha) + colour * alpha, 0, 255).astype(np.uint8)
    return out if img.ndim == 3 else cv2.cvtColor(out, cv2.COLOR_BGR2GRAY)


def _mapped(entry: Entry, m: np.ndarray, s: float) -> Entry:
    """``entry`` through the similarity ``m`` (2x3, scale ``s``; turns by quarters and flips keep boxes exact)."""
    def pt(x: float, y: float) -> tuple[float, float]:
        return float(m[0, 0] * x + m[0, 1] * y + m[0, 2]), float(m[1, 0] * x + m[1, 1] * y + m[1, 2])

    def box(b: tuple[float, float, float, float] | None) -> tuple[float, float, float, float] | None:
        if b is None:
            return None
        (x0, y0), (x1, y1) = pt(b[0], b[1]), pt(b[2], b[3])
        return min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1)

    e = entry.limbus
    lim = None
    if e is not None:  # the major axis' direction through the linear part
        t = math.radians(e.angle_deg)
        ux, uy = m[0, 0] * math.cos(t) + m[0, 1] * math.sin(t), m[1, 0] * math.cos(t) + m[1, 1] * math.sin(t)
        lim = Ellipse(*pt(e.cx, e.cy), e.a * s, e.b * s, math.degrees(math.atan2(uy, ux)) % 180.0)
    return replace(entry, limbus=lim, iris_box=box(entry.iris_box), eye_box=box(entry.eye_box),
                   uncertainty_px=entry.uncertainty_px * s)


def parse_view(text: str) -> View:
    """``--view`` text (see ``VIEW_HELP``); BadInput naming what is wrong."""
    kind, _, value = text.partition("=")
    if kind in PLAIN_VIEWS:
        if value:
            raise BadInput(f"--view {text}: {kind} takes no value")
        return View(kind)
    if kind not in ("enlarge", "close", "reflex"):
        raise BadInput(f"--view {text}: unknown view {kind!r} (one of: {VIEW_HELP})")
    try:
        v = float(value)
    except ValueError:
        raise BadInput(f"--view {text}: {kind} needs a number, as {kind}={'3' if kind == 'enlarge' else '0.7'}") \
            from None
    if kind == "enlarge" and not (math.isfinite(v) and 1.0 < v <= 8.0):
        raise BadInput(f"--view {text}: enlarge must be in (1, 8], got {v:g}")
    if kind == "close" and not (math.isfinite(v) and 0.0 < v <= 0.95):
        raise BadInput(f"--view {text}: close must be in (0, 0.95], got {v:g}")
    if kind == "reflex" and not (math.isfinite(v) and 0.0 < v <= 0.8):
        raise BadInput(f"--view {text}: reflex must be in (0, 0.8], got {v:g}")
    return View(kind, v)

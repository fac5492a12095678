"""``irisnav annotate IMAGES... --out FILE.json``: annotate the limbus ellipse, the iris box and the
eye-region box of real eye images, looking at every one.

Each run adds the IMAGES not yet in FILE.json with a *proposed* limbus (the nearest annotated frame of
the same sequence; else the shipped detector and fit; else a Hough circle), applies the corrections
given, and writes one overlay PNG per image (``--overlays DIR``, default ``FILE.overlays/``): the
zoomed image with a coordinate grid on the left, the same with the ellipse (dotted, so the edge
beneath stays visible), the iris box (cyan) and the eye box (orange) on the right. Look at it,
correct, look again, then ``--accept`` it. Only accepted (``checked``) entries are scored or trained on.

Corrections (NAME is the image's file name; repeat the flag for several images):

    --ellipse NAME=cx,cy,a,b,angle     set the limbus ellipse (semi-axes, OpenCV RotatedRect angle)
    --points  NAME="x,y x,y ..."       refit the limbus through edge points (>= 5: ellipse, 3-4: circle)
    --refine  NAME[=deg0:deg1,...]     snap it to the strongest dark->bright edge along rays, only in the
                                       given image-angle arcs (0 = +x, 90 = down) where the limbus is visible
    --eye-box NAME=x0,y0,x1,y1         the visible eye region (inside lids / speculum)
    --iris-box NAME=x0,y0,x1,y1        the visible iris (default: the limbus box clipped to the eye box)
    --no-limbus NAME                   no limbus visible in this image
    --uncertainty NAME=PX  --note NAME=TEXT  --split NAME=train|val  --group NAME=G
    --accept NAME|all                  mark as looked at and kept

Video frames: ``--sequence NAME --frames GLOB [--fps 25] [--focal-scale 1.0]`` registers the sequence
(the glob relative to the current folder) and tags the IMAGES as its frames (frame number from the
file name's last digits).
"""

from __future__ import annotations

import argparse
import functools
import logging
import math
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from irisnav.realdata import (
    AnnotationSet,
    Entry,
    SequenceSpec,
    box_of_ellipse,
    load_annotations,
    read_image,
    visible_iris_box,
)
from services.common.errors import BadInput
from services.common.geometry import Ellipse, ellipse_from_cv, normalize_ellipse
from services.common.run import setup_logging

log = logging.getLogger("irisnav.annotate")

VIEW_PX = 760


# ------------------------------------------------------------------------------------ proposals


def hough_proposal(img: np.ndarray) -> Ellipse | None:
    gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    h, w = gray.shape
    scale = 400.0 / max(h, w) if max(h, w) > 400 else 1.0
    small = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale != 1.0 else gray
    small = cv2.GaussianBlur(small, (0, 0), 2.0)
    m = min(small.shape)
    circles = cv2.HoughCircles(small, cv2.HOUGH_GRADIENT, dp=1.0, minDist=m, param1=60, param2=15,
                               minRadius=max(4, int(0.08 * m)), maxRadius=int(0.48 * m))
    if circles is None:
        return None
    x, y, r = (float(v) / scale for v in circles[0][0])
    return Ellipse(x, y, r, r, 0.0)


@functools.cache
def _detector() -> Any:
    from services.detect.config import DetectConfig
    from services.detect.node import open_detector

    return open_detector(DetectConfig())


def pipeline_proposal(img: np.ndarray) -> Ellipse | None:
    """The shipped detector and fit (what the tracker itself would say)."""
    from services.detect.core import choose_eye
    from services.fit.config import FitConfig
    from services.fit.core import FitInputError, fit_iris

    det = _detector()
    bgr = np.asarray(img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), np.uint8)
    iris, sclera = choose_eye(det.detect(bgr), det.iris_id, det.sclera_id)
    if iris is None:
        return None
    box = (iris.x0 - 0.5, iris.y0 - 0.5, iris.x1 - 0.5, iris.y1 - 0.5)
    sbox = None if sclera is None else (sclera.x0 - 0.5, sclera.y0 - 0.5, sclera.x1 - 0.5, sclera.y1 - 0.5)
    try:
        res = fit_iris(bgr, (0, 0), box, sbox, FitConfig())
    except FitInputError:
        return None
    if res.ellipse is not None:
        return res.ellipse
    return Ellipse((box[0] + box[2]) / 2, (box[1] + box[3]) / 2, (box[2] - box[0]) / 2, (box[3] - box[1]) / 2, 0.0)


def propose(img: np.ndarray, entry: Entry, annotations: AnnotationSet) -> Ellipse | None:
    if entry.sequence is not None and entry.frame is not None:
        near = [e for e in annotations.entries if e.sequence == entry.sequence and e.limbus is not None
                and e.frame is not None and e is not entry]
        if near:
            return min(near, key=lambda e: abs((e.frame or 0) - (entry.frame or 0))).limbus
    return pipeline_proposal(img) or hough_proposal(img)


# ------------------------------------------------------------------------------------ corrections


def _fit_direct(pts: np.ndarray) -> Ellipse:
    (cx, cy), (w, h), ang = cv2.fitEllipseDirect(pts.astype(np.float32))
    return ellipse_from_cv(((cx, cy), (w, h), ang))


def fit_points(points: Sequence[tuple[float, float]]) -> Ellipse:
    """An ellipse through >= 5 edge points, or a circle through 3-4 (least squares)."""
    pts = np.asarray(points, np.float64)
    if len(pts) >= 5:
        return _fit_direct(pts)
    if len(pts) >= 3:
        a = np.column_stack([2 * pts[:, 0], 2 * pts[:, 1], np.ones(len(pts))])
        sol, *_ = np.linalg.lstsq(a, (pts ** 2).sum(axis=1), rcond=None)
        cx, cy = float(sol[0]), float(sol[1])
        r = math.sqrt(max(float(sol[2]) + cx * cx + cy * cy, 1e-9))
        return Ellipse(cx, cy, r, r, 0.0)
    raise BadInput(f"--points needs at least 3 points, got {len(pts)}")


def ellipse_radius_at(e: Ellipse, theta: float) -> float:
    """Distance from the centre to the ellipse along image angle ``theta`` (radians)."""
    t = theta - math.radians(e.angle_deg)
    return 1.0 / math.sqrt((math.cos(t) / e.a) ** 2 + (math.sin(t) / e.b) ** 2)


def working_channel(img: np.ndarray, channel: str) -> np.ndarray:
    if img.ndim == 2:
        return img.astype(np.float32)
    if channel == "gray":
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32)
    if channel == "min":
        return img.min(axis=2).astype(np.float32)
    return img[:, :, {"b": 0, "g": 1, "r": 2}[channel]].astype(np.float32)


def refine(img: np.ndarray, e: Ellipse, arcs: Sequence[tuple[float, float]], channel: str = "gray",
           search: float = 0.15, iterations: int = 3) -> tuple[Ellipse, int]:
    """Snap ``e`` to the strongest dark->bright (inside->outside) edge along rays from its centre within
    ``arcs`` (image-angle degree ranges); returns the refitted ellipse and the number of edge points used."""
    work = cv2.GaussianBlur(working_channel(img, channel), (0, 0), max(0.8, 0.006 * e.a))
    h, w = work.shape
    cur = e
    used = 0
    for it in range(iterations):
        frac = search * (0.6 ** it)
        pts: list[tuple[float, float]] = []
        for lo, hi in arcs:
            span = (hi - lo) % 360.0 or 360.0
            for d in np.arange(0.0, span, 1.5):
                th = math.radians(lo + d)
                r0 = ellipse_radius_at(cur, th)
                rs = np.linspace(r0 * (1 - frac) - 2, r0 * (1 + frac) + 2, 64)
                xs, ys = cur.cx + rs * math.cos(th), cur.cy + rs * math.sin(th)
                if xs.min() < 1 or ys.min() < 1 or xs.max() > w - 2 or ys.max() > h - 2:
                    continue
                prof = cv2.remap(work, xs.astype(np.float32).reshape(1, -1), ys.astype(np.float32).reshape(1, -1),
                                 cv2.INTER_LINEAR)[0]
                g = np.gradient(prof)
                i = int(np.argmax(g))
                if g[i] <= 0 or i == 0 or i == len(g) - 1:
                    continue
                den = g[i - 1] - 2 * g[i] + g[i + 1]
                off = 0.5 * (g[i - 1] - g[i + 1]) / den if den != 0 else 0.0
                r = rs[i] + off * (rs[1] - rs[0])
                pts.append((cur.cx + r * math.cos(th), cur.cy + r * math.sin(th)))
        if len(pts) < 6:
            raise BadInput(f"--refine found only {len(pts)} edge points in the arcs given")
        p = np.asarray(pts)
        fit = _fit_direct(p)
        for _ in range(2):  # drop outliers (lid margins, glints) and refit
            d = np.array([abs(math.hypot(x - fit.cx, y - fit.cy)
                              - ellipse_radius_at(fit, math.atan2(y - fit.cy, x - fit.cx))) for x, y in p])
            keep = d <= max(1.0, 2.5 * float(np.median(d)) * 1.4826)
            if keep.sum() < 6:
                break
            p = p[keep]
            fit = _fit_direct(p)
        cur, used = fit, len(p)
    r0, r1 = (e.a + e.b) / 2, (cur.a + cur.b) / 2
    if not 0.8 <= r1 / r0 <= 1.25 or cur.b < 0.5 * cur.a or math.hypot(cur.cx - e.cx, cur.cy - e.cy) > 0.3 * r0:
        raise BadInput(f"--refine moved the ellipse too far (radius {r0:.1f} -> {r1:.1f} px, axes {cur.a:.1f} x "
                       f"{cur.b:.1f}, centre by {math.hypot(cur.cx - e.cx, cur.cy - e.cy):.1f} px): it snapped to "
                       "another edge; give --points or narrower arcs")
    return cur, used


# ------------------------------------------------------------------------------------ overlay


def _view(entry: Entry, size: tuple[int, int]) -> tuple[int, int, int, int]:
    w, h = size
    boxes = [b for b in (None if entry.limbus is None else box_of_ellipse(entry.limbus), entry.eye_box) if b]
    if not boxes:
        return 0, 0, w, h
    x0, y0 = min(b[0] for b in boxes), min(b[1] for b in boxes)
    x1, y1 = max(b[2] for b in boxes), max(b[3] for b in boxes)
    m = 0.3 * max(x1 - x0, y1 - y0)
    return max(0, int(x0 - m)), max(0, int(y0 - m)), min(w, int(x1 + m) + 1), min(h, int(y1 + m) + 1)


def _grid_step(span_px: float) -> int:
    for s in (5, 10, 20, 25, 50, 100, 200, 250, 500):
        if span_px / s <= 12:
            return s
    return 1000


def overlay(img: np.ndarray, entry: Entry) -> np.ndarray:
    """Left: the zoomed view with a labelled grid (image coordinates); right: with the annotation."""
    bgr = img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    x0, y0, x1, y1 = _view(entry, (bgr.shape[1], bgr.shape[0]))
    z = VIEW_PX / max(x1 - x0, y1 - y0)
    crop = bgr[y0:y1, x0:x1]
    big = cv2.resize(crop, (round((x1 - x0) * z), round((y1 - y0) * z)), interpolation=cv2.INTER_CUBIC if z > 1
                     else cv2.INTER_AREA)

    def px(x: float, y: float) -> tuple[int, int]:  # image coords -> view coords (pixel centres)
        return round((x - x0 + 0.5) * z - 0.5), round((y - y0 + 0.5) * z - 0.5)

    left, right = big.copy(), big.copy()
    step = _grid_step(max(x1 - x0, y1 - y0))
    for v in range((x0 // step + 1) * step, x1, step):
        cv2.line(left, px(v, y0)[:1] + (0,), (px(v, y0)[0], left.shape[0]), (0, 255, 255), 1)
        cv2.putText(left, str(v), (px(v, y0)[0] + 2, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 255, 255), 1)
    for v in range((y0 // step + 1) * step, y1, step):
        cv2.line(left, (0, px(x0, v)[1]), (left.shape[1], px(x0, v)[1]), (0, 255, 255), 1)
        cv2.putText(left, str(v), (2, px(x0, v)[1] - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 255, 255), 1)
    e = entry.limbus
    if e is not None:
        for k in range(0, 360, 3):
            tk = math.radians(k)
            ca, sa = math.cos(math.radians(e.angle_deg)), math.sin(math.radians(e.angle_deg))
            uu, vv = e.a * math.cos(tk), e.b * math.sin(tk)
            cv2.circle(right, px(e.cx + uu * ca - vv * sa, e.cy + uu * sa + vv * ca), 1, (0, 255, 0), -1)
        c = px(e.cx, e.cy)
        cv2.drawMarker(right, c, (0, 255, 0), cv2.MARKER_CROSS, 12, 1)
        for deg in (0, 90, 180, 270):  # image-angle markers for --refine arcs
            td = math.radians(deg)
            r = ellipse_radius_at(e, td) * 1.12
            cv2.putText(right, str(deg), px(e.cx + r * math.cos(td) - 4 / z, e.cy + r * math.sin(td) + 4 / z),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 255, 0), 1)
    for box, colour in ((entry.iris_box, (255, 255, 0)), (entry.eye_box, (0, 160, 255))):
        if box is not None:
            cv2.rectangle(right, px(box[0], box[1]), px(box[2], box[3]), colour, 1)
    out = np.hstack([left, np.full((left.shape[0], 6, 3), 40, np.uint8), right])
    state = "CHECKED" if entry.checked else "proposed"
    lim = "no limbus" if e is None else f"cx {e.cx:.1f} cy {e.cy:.1f} a {e.a:.1f} b {e.b:.1f} ang {e.angle_deg:.1f}"
    bar = np.zeros((22, out.shape[1], 3), np.uint8)
    cv2.putText(bar, f"{entry.name} [{state}, {entry.split}]  {lim}  +-{entry.uncertainty_px}px  zoom {z:.2f}",
                (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
    return np.vstack([bar, out])


# ------------------------------------------------------------------------------------ CLI


def _pairs(values: Sequence[str] | None, flag: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for v in values or []:
        name, sep, rest = v.partition("=")
        if not sep and flag not in ("--refine",):
            raise BadInput(f"{flag} {v!r}: expected NAME=VALUE")
        out[name] = rest
    return out


def _numbers(text: str, n: int, flag: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(t) for t in re.split(r"[,\s]+", text.strip()) if t)
    except ValueError:
        raise BadInput(f"{flag}: {text!r} is not {n} numbers") from None
    if len(vals) != n:
        raise BadInput(f"{flag}: expected {n} numbers, got {text!r}")
    return vals


def _number_pairs(text: str, sep: str, flag: str, what: str) -> list[tuple[float, float]]:
    out = []
    for tok in text.replace(";", " ").split() if sep == "," else text.split(","):
        a, _, b = tok.partition(sep)
        try:
            out.append((float(a), float(b)))
        except ValueError:
            raise BadInput(f"{flag}: {tok!r} is not {what}") from None
    return out


def _points(text: str) -> list[tuple[float, float]]:
    """``"x,y x,y ..."`` (or ``;``-separated)."""
    return _number_pairs(text, ",", "--points", "x,y")


def _arcs(text: str) -> list[tuple[float, float]]:
    """``"deg0:deg1,deg2:deg3"``; all round when empty."""
    return _number_pairs(text, ":", "--refine", "deg0:deg1") if text else [(0.0, 360.0)]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="irisnav annotate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("images", nargs="*", type=Path, help="images to add (new ones get a proposal) and to draw")
    p.add_argument("--out", required=True, type=Path, help="the annotation JSON (created if missing)")
    p.add_argument("--overlays", type=Path, default=None, help="folder for overlay PNGs (default OUT.overlays/)")
    p.add_argument("--sequence", default=None, help="tag IMAGES as frames of this video sequence")
    p.add_argument("--frames", default=None, help="with --sequence: glob of all its frames")
    p.add_argument("--fps", type=float, default=25.0)
    p.add_argument("--focal-scale", type=float, default=1.0, help="focal length in units of the image width")
    p.add_argument("--channel", choices=["gray", "min", "r", "g", "b"], default="gray", help="image for --refine")
    for flag in ("--ellipse", "--points", "--refine", "--eye-box", "--iris-box", "--uncertainty", "--note",
                 "--split", "--group"):
        p.add_argument(flag, action="append", default=None, metavar="NAME=VALUE")
    p.add_argument("--no-limbus", action="append", default=None, metavar="NAME")
    p.add_argument("--accept", action="append", default=None, metavar="NAME|all")
    p.add_argument("--no-propose", action="store_true", help="do not run the detector for new images")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _frame_number(path: Path) -> int:
    m = re.findall(r"\d+", path.stem)
    if not m:
        raise BadInput(f"{path}: cannot read a frame number from the file name")
    return int(m[-1])


def apply(args: argparse.Namespace, ann: AnnotationSet) -> tuple[list[Entry], dict[str, np.ndarray]]:
    """Add new images, apply corrections; returns the entries touched (to draw) and their images."""
    if args.sequence:
        if args.frames:
            ann.sequences[args.sequence] = SequenceSpec(
                frames=os.path.relpath(Path(args.frames).absolute(), ann.path.parent.absolute()), fps=args.fps,
                focal_scale=args.focal_scale)
        elif args.sequence not in ann.sequences:
            raise BadInput(f"sequence {args.sequence!r} is new: give --frames GLOB")
    names = ann.by_name()
    touched: dict[str, Entry] = {}
    images: dict[str, np.ndarray] = {}

    def image_of(e: Entry) -> np.ndarray:
        if e.name not in images:
            images[e.name] = read_image(ann.resolve(e.image))
        return images[e.name]

    for path in args.images:
        entry = names.get(path.name)
        if entry is None:
            entry = Entry(image=ann.relative(path), sequence=args.sequence,
                          frame=_frame_number(path) if args.sequence else None,
                          group=args.sequence or re.sub(r"\d*_[lr]$", "", path.stem))
            if not args.no_propose:
                entry.limbus = propose(image_of(entry), entry, ann)
            ann.entries.append(entry)
            names[entry.name] = entry
        touched[entry.name] = entry

    def get(name: str, flag: str) -> Entry:
        if name not in names:
            raise BadInput(f"{flag}: {name!r} is not in {ann.path} (give its path as an IMAGE first)")
        touched[name] = names[name]
        return names[name]

    for name, v in _pairs(args.ellipse, "--ellipse").items():
        get(name, "--ellipse").limbus = normalize_ellipse(*_numbers(v, 5, "--ellipse"))
    for name, v in _pairs(args.points, "--points").items():
        get(name, "--points").limbus = fit_points(_points(v))
    for name, v in _pairs(args.refine, "--refine").items():
        e = get(name, "--refine")
        if e.limbus is None:
            raise BadInput(f"--refine {name}: no ellipse to start from")
        e.limbus, n = refine(image_of(e), e.limbus, _arcs(v), args.channel)
        log.info("%s: refined on %d edge points", name, n)
    for name in args.no_limbus or []:
        get(name, "--no-limbus").limbus = None
    for name, v in _pairs(args.eye_box, "--eye-box").items():
        get(name, "--eye-box").eye_box = _numbers(v, 4, "--eye-box")  # type: ignore[assignment]
    for name, v in _pairs(args.iris_box, "--iris-box").items():
        get(name, "--iris-box").iris_box = _numbers(v, 4, "--iris-box")  # type: ignore[assignment]
    for name, v in _pairs(args.uncertainty, "--uncertainty").items():
        get(name, "--uncertainty").uncertainty_px = _numbers(v, 1, "--uncertainty")[0]
    for name, v in _pairs(args.note, "--note").items():
        get(name, "--note").note = v
    for name, v in _pairs(args.group, "--group").items():
        get(name, "--group").group = v
    for name, v in _pairs(args.split, "--split").items():
        if v not in ("train", "val"):
            raise BadInput(f"--split {name}={v}: must be train or val")
        get(name, "--split").split = v
    # a corrected entry is un-checked: it must be looked at again
    corrected = {n for flag, v in (("--ellipse", args.ellipse), ("--points", args.points), ("--refine", args.refine),
                                   ("--eye-box", args.eye_box)) for n in _pairs(v, flag)} | set(args.no_limbus or [])
    given_iris = set(_pairs(args.iris_box, "--iris-box"))
    for name in corrected:
        names[name].checked = False
    for name in args.accept or []:
        if name in corrected:
            raise BadInput(f"--accept {name}: it was corrected in this same call; look at its new overlay first, "
                           "then accept it in another call")
        for e in (ann.entries if name == "all" else [get(name, "--accept")]):
            e.checked = True
            touched[e.name] = e
    for e in touched.values():  # the iris box follows the limbus unless given
        if e.limbus is not None and (e.name in corrected or e.iris_box is None) and e.name not in given_iris:
            img = image_of(e)
            e.iris_box = visible_iris_box(e.limbus, e.eye_box, (img.shape[1], img.shape[0]))
        elif e.limbus is None:
            e.iris_box = None
    for e in touched.values():
        image_of(e)
    return list(touched.values()), images


def _draw(entries: list[Entry], images: dict[str, np.ndarray], folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for e in entries:
        img = images[e.name]
        out = folder / f"{Path(e.name).stem}.png"
        cv2.imwrite(str(out), overlay(img, e))
        print(f"{e.name}: {'checked' if e.checked else 'proposed'}  overlay {out}")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging("annotate", args.verbose)
    try:
        ann = load_annotations(args.out, must_exist=False)
        touched, images = apply(args, ann)
        ann.save()
        _draw(touched, images, args.overlays or args.out.with_suffix(".overlays"))
        done = sum(e.checked for e in ann.entries)
        print(f"{args.out}: {len(ann.entries)} entries, {done} checked")
    except BadInput as exc:
        log.error("%s", exc)
        return 2
    return 0

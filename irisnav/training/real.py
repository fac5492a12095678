"""Training samples from annotated real images (training split only): each draw places one real eye in a
new frame at a random scale (iris from a few % of the frame height to a close-up that fills it),
rotation, position and aspect, over a plausible background, then applies what a real camera does:
white balance, gamma, contrast, blur (focus and motion), noise, JPEG, grayscale, and cut-outs by
instrument-, swab- and drape-shaped occluders and glare spots. Boxes follow the limbus ellipse (the iris
box is the ellipse's box clipped to the eye region, as the renderer gives it).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from irisnav.realdata import box_of_ellipse, load_annotations, read_image, visible_iris_box
from irisnav.training.data import GtBox, Sample
from services.common.geometry import Ellipse

Image = NDArray[np.uint8]


@dataclass(frozen=True)
class RealEye:
    image: Image  # BGR
    limbus: Ellipse | None
    eye_box: tuple[float, float, float, float] | None
    source: str  # which annotation file (draws are balanced over files)
    mask: NDArray[np.float32]  # 1 inside, feathered to 0 at the image border (pasting over a background)


def feather(shape: tuple[int, ...]) -> NDArray[np.float32]:
    h, w = shape[:2]
    fe = max(2, min(h, w) // 12)
    ys = np.minimum(np.arange(h), np.arange(h)[::-1])[:, None]
    xs = np.minimum(np.arange(w), np.arange(w)[::-1])[None, :]
    return np.clip(np.minimum(xs, ys) / fe, 0.0, 1.0).astype(np.float32)


def load_real_eyes(files: list[Path], split: str = "train", allow_empty: bool = False) -> list[RealEye]:
    """The checked entries of ``split`` (never the validation split for training) with their images."""
    eyes = []
    for f in files:
        ann = load_annotations(f)
        for e in ann.entries:
            if not e.checked or e.split != split or (e.limbus is None and e.eye_box is None):
                continue
            img = read_image(ann.resolve(e.image))
            bgr = img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
            eyes.append(RealEye(np.ascontiguousarray(bgr), e.limbus, e.eye_box, f.name, feather(bgr.shape)))
    if not eyes and not allow_empty:
        raise ValueError(f"no checked {split} entries in {', '.join(map(str, files))}")
    return eyes


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _log_u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def background(rng: np.random.Generator, h: int, w: int) -> Image:
    """Low-frequency coloured texture (skin, drape, microscope field)."""
    grey = _u(rng, 40, 210)
    base = grey * np.array([_u(rng, 0.6, 1.1), _u(rng, 0.75, 1.05), _u(rng, 0.9, 1.25)])  # BGR: skin to drape
    cell = int(rng.integers(8, 64))
    lum = cv2.resize(rng.normal(0, _u(rng, 5, 30), (max(2, h // cell), max(2, w // cell))), (w, h),
                     interpolation=cv2.INTER_CUBIC)[:, :, None]
    fine = rng.normal(0, _u(rng, 1, 6), (h, w, 1))
    return np.clip(base + lum + fine, 0, 255).astype(np.uint8)


Box4 = tuple[float, float, float, float]


def place(rng: np.random.Generator, eye: RealEye, size_hint: int) -> tuple[Image, Ellipse | None, Box4 | None]:
    """The eye warped into a new frame; its limbus and eye box there."""
    aspect = float(rng.choice([4 / 3, 16 / 9, 1.0, 5 / 4]))
    long_side = size_hint * _u(rng, 1.0, 1.4)
    w, h = (round(long_side), round(long_side / aspect)) if rng.random() < 0.85 else (round(long_side / aspect),
                                                                                       round(long_side))
    src = eye.image
    ref = eye.limbus if eye.limbus is not None else Ellipse(
        (eye.eye_box[0] + eye.eye_box[2]) / 2, (eye.eye_box[1] + eye.eye_box[3]) / 2,  # type: ignore[index]
        (eye.eye_box[2] - eye.eye_box[0]) / 5, (eye.eye_box[2] - eye.eye_box[0]) / 5, 0.0)  # type: ignore[index]
    d_out = _log_u(rng, 0.06, 0.9) * h
    s = d_out / (2 * ref.a)
    theta = _u(rng, -30, 30) if rng.random() < 0.8 else _u(rng, -90, 90)
    room_x, room_y = max(0.0, (w - d_out) / 2 * 0.95), max(0.0, (h - d_out) / 2 * 0.95)
    px, py = w / 2 + _u(rng, -1, 1) * room_x, h / 2 + _u(rng, -1, 1) * room_y
    m = cv2.getRotationMatrix2D((ref.cx, ref.cy), -theta, s)  # cv2's angle is counter-clockwise on screen
    m[:, 2] += np.array([px - ref.cx, py - ref.cy])
    warped = cv2.warpAffine(src, m, (w, h), flags=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE)
    mw = cv2.warpAffine(eye.mask, m, (w, h), flags=cv2.INTER_LINEAR, borderValue=0.0)[:, :, None]
    out = (warped * mw + background(rng, h, w) * (1 - mw)).astype(np.uint8)
    lim = None
    if eye.limbus is not None:
        c = m @ np.array([eye.limbus.cx, eye.limbus.cy, 1.0])
        lim = Ellipse(float(c[0]), float(c[1]), eye.limbus.a * s, eye.limbus.b * s,
                      (eye.limbus.angle_deg + theta) % 180.0)
    box = None
    if eye.eye_box is not None:
        x0, y0, x1, y1 = eye.eye_box
        corners = np.array([[x0, y0, 1], [x1, y0, 1], [x1, y1, 1], [x0, y1, 1]], float) @ m.T
        box = (float(corners[:, 0].min()), float(corners[:, 1].min()), float(corners[:, 0].max()),
               float(corners[:, 1].max()))
    return np.ascontiguousarray(out), lim, box


def occlude(rng: np.random.Generator, img: Image, lim: Ellipse | None) -> None:
    """Instruments, swabs, drape edges and glare spots, in place, mostly near the iris."""
    h, w = img.shape[:2]
    cx, cy, r = (w / 2, h / 2, h / 6) if lim is None else (lim.cx, lim.cy, lim.a)
    for _ in range(int(rng.integers(1, 4))):
        kind = rng.choice(["instrument", "swab", "drape", "glare"], p=[0.4, 0.15, 0.25, 0.2])
        ang = _u(rng, 0, math.pi)
        ox, oy = cx + _u(rng, -1, 1) * r, cy + _u(rng, -1, 1) * r
        if kind == "instrument":
            length, width = _u(rng, 1.0, 3.0) * r, max(2.0, _log_u(rng, 0.04, 0.25) * r)
            dx, dy = math.cos(ang), math.sin(ang)
            p0 = (ox - dx * length, oy - dy * length)
            tip = (ox + dx * _u(rng, -0.3, 0.5) * r, oy + dy * _u(rng, -0.3, 0.5) * r)
            nx, ny = -dy * width / 2, dx * width / 2
            poly = np.array([[p0[0] + nx, p0[1] + ny], [tip[0] + nx, tip[1] + ny], [tip[0] + dx * width,
                             tip[1] + dy * width], [tip[0] - nx, tip[1] - ny], [p0[0] - nx, p0[1] - ny]])
            grey = _u(rng, 60, 240)
            colour = (grey * _u(rng, 0.9, 1.1), grey, grey * _u(rng, 0.85, 1.1))
            cv2.fillPoly(img, [poly.round().astype(np.int32)], colour, cv2.LINE_AA)
            cv2.line(img, tuple(int(v) for v in (p0[0] + nx * 0.3, p0[1] + ny * 0.3)),
                     tuple(int(v) for v in (tip[0] + nx * 0.3, tip[1] + ny * 0.3)),
                     (min(255, grey + 50),) * 3, max(1, int(width / 5)), cv2.LINE_AA)  # specular streak
        elif kind == "swab":
            axes = (int(_u(rng, 0.3, 0.9) * r), int(_u(rng, 0.15, 0.4) * r))
            cv2.ellipse(img, (int(ox + r * math.cos(ang)), int(oy + r * math.sin(ang))), axes, math.degrees(ang),
                        0, 360, (int(_u(rng, 200, 255)),) * 3, -1, cv2.LINE_AA)
        elif kind == "drape":
            side = _u(rng, 0.5, 1.4) * r  # a straight-ish sheet edge this far from the centre
            nx, ny = math.cos(ang), math.sin(ang)
            ex, ey = cx + nx * side, cy + ny * side
            far = 4 * max(h, w)
            poly = np.array([[ex - ny * far, ey + nx * far], [ex + ny * far, ey - nx * far],
                             [ex + ny * far + nx * far, ey - nx * far + ny * far],
                             [ex - ny * far + nx * far, ey + nx * far + ny * far]])
            drape = tuple(float(v) for v in rng.uniform(90, 230, 3))
            cv2.fillPoly(img, [poly.round().astype(np.int32)], drape, cv2.LINE_AA)
        else:
            rad = max(1, int(_log_u(rng, 0.03, 0.2) * r))
            cv2.circle(img, (int(ox), int(oy)), rad, (255, 255, 255), -1, cv2.LINE_AA)


def recolour_iris(rng: np.random.Generator, img: Image, lim: Ellipse) -> None:
    """The iris (inside the limbus, feathered) recoloured in place: mostly darkened towards a dark brown whose
    texture and pupil stay, sometimes lightened or tinted. A lid over the limbus is inside the ellipse too and
    changes colour with it; the boxes stay right."""
    h, w = img.shape[:2]
    r = max(lim.a, lim.b)
    if r < 3:
        return
    x0, y0 = max(0, int(lim.cx - r - 2)), max(0, int(lim.cy - r - 2))
    x1, y1 = min(w, int(lim.cx + r + 3)), min(h, int(lim.cy + r + 3))
    if x1 <= x0 or y1 <= y0:
        return
    mask = np.zeros((y1 - y0, x1 - x0), np.float32)
    cv2.ellipse(mask, ((lim.cx - x0, lim.cy - y0), (2 * lim.a, 2 * lim.b), lim.angle_deg), 1.0, -1, cv2.LINE_AA)
    mask = cv2.GaussianBlur(mask, (0, 0), max(0.5, 0.04 * r))[:, :, None]
    roi = img[y0:y1, x0:x1].astype(np.float32)
    if rng.random() < 0.75:  # dark brown: BGR gains well under one, red kept highest
        k = _u(rng, 0.25, 0.65)
        gains = np.array([k * _u(rng, 0.5, 0.8), k * _u(rng, 0.7, 0.9), k], np.float32)
    else:  # lighter or another hue
        gains = rng.uniform(0.7, 1.4, 3).astype(np.float32)
    img[y0:y1, x0:x1] = np.clip(roi * (1 - mask + mask * gains), 0, 255).astype(np.uint8)


def camera(rng: np.random.Generator, img: Image) -> Image:
    """White balance, gamma, contrast, blur, noise, JPEG, grayscale."""
    f = img.astype(np.float32) / 255.0
    f *= np.array([_u(rng, 0.7, 1.3), _u(rng, 0.85, 1.15), _u(rng, 0.7, 1.3)], np.float32)
    f = np.clip(f, 0, 1) ** _log_u(rng, 0.6, 1.7)
    f = np.clip((f - 0.5) * _log_u(rng, 0.6, 1.4) + 0.5 + _u(rng, -0.15, 0.15), 0, 1)
    out = (f * 255).astype(np.uint8)
    if rng.random() < 0.5:
        out = cv2.GaussianBlur(out, (0, 0), _log_u(rng, 0.3, 2.5))
    if rng.random() < 0.15:
        k = int(rng.integers(3, 11))
        kern = np.zeros((k, k), np.float32)
        kern[k // 2, :] = 1.0 / k
        rot = cv2.getRotationMatrix2D((k / 2 - 0.5, k / 2 - 0.5), _u(rng, 0, 180), 1.0)
        kern = np.asarray(cv2.warpAffine(kern, rot, (k, k)), np.float32)
        out = cv2.filter2D(out, -1, kern / max(kern.sum(), 1e-6))
    if rng.random() < 0.7:
        out = np.clip(out + rng.normal(0, _u(rng, 1, 10), out.shape), 0, 255).astype(np.uint8)
    if rng.random() < 0.2:
        g = cv2.cvtColor(out, cv2.COLOR_BGR2GRAY)
        out = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
    if rng.random() < 0.4:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(20, 90))])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return np.ascontiguousarray(out, dtype=np.uint8)


def real_sample(rng: np.random.Generator, eyes: list[RealEye], size_hint: int) -> Sample:
    """One augmented real frame and its boxes (0 = iris, 1 = eye region), box pixel i spanning [i, i+1)."""
    sources = sorted({e.source for e in eyes})
    src = sources[int(rng.integers(len(sources)))]
    pool = [e for e in eyes if e.source == src]
    eye = pool[int(rng.integers(len(pool)))]
    img, lim, box = place(rng, eye, size_hint)
    if lim is not None and rng.random() < 0.3:
        recolour_iris(rng, img, lim)
    if rng.random() < 0.5:
        occlude(rng, img, lim)
    img = camera(rng, img)
    h, w = img.shape[:2]
    boxes: list[GtBox] = []
    if lim is not None:
        ib = visible_iris_box(lim, box, (w, h))
        full = box_of_ellipse(lim)
        full_area = (full[2] - full[0]) * (full[3] - full[1])
        if ib[2] > ib[0] and ib[3] > ib[1] and (ib[2] - ib[0]) * (ib[3] - ib[1]) > 0.15 * full_area:
            boxes.append((0, ib[0] + 0.5, ib[1] + 0.5, ib[2] + 0.5, ib[3] + 0.5))
    if box is not None:
        x0, y0, x1, y1 = max(box[0], -0.5), max(box[1], -0.5), min(box[2], w - 0.5), min(box[3], h - 0.5)
        if x1 - x0 > 2 and y1 - y0 > 2:
            boxes.append((1, x0 + 0.5, y0 + 0.5, x1 + 0.5, y1 + 0.5))
    return img, boxes


class RealSampler:
    """:func:`real_sample` over ``eyes``; its ``__qualname__`` names the annotation content, so a cached
    set is reused only for the same real data."""

    def __init__(self, eyes: list[RealEye]) -> None:
        self.eyes = eyes
        digest = hashlib.sha1()
        for e in eyes:
            digest.update(e.image.tobytes() + repr((e.limbus, e.eye_box)).encode())
        self.__qualname__ = f"real_{len(eyes)}_{digest.hexdigest()[:10]}"

    def __call__(self, rng: np.random.Generator, size_hint: int) -> Sample:
        return real_sample(rng, self.eyes, size_hint)

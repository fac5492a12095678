"""Domain-randomized samples for training the iris/sclera detector.

Each sample is a fresh camera, eye, look and set of conditions: iris 40-400 px across anywhere in the frame (now
and then partly outside), gaze up to 50 degrees off the camera, eyelids or a speculum opening or none, skin,
drapes, plain or cluttered backdrops, 0-3 lights with corneal highlights, exposure, shadow bands, vignetting,
white balance, look-alike dark discs and instrument bars (never over the iris), blur, noise, JPEG, grayscale,
and some frames with no eye at all. Labels are ``(cls, x0, y0, x1, y1)`` with ``cls`` 0 = iris, 1 = sclera (the
visible eye region), boxes in the pixel-centre frame of :class:`services.sim.truth.Box`; use
:func:`box_to_yolo` for the normalized ``cx, cy, w, h`` of YOLO label files.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from services.common.geometry import Intrinsics, conic_to_ellipse, project_circle_conic
from services.sim.appearance import (
    BACKDROP_COLORS,
    IRIS_COLORS,
    Appearance,
    Bar,
    Color,
    Disc,
    Lids,
    Light,
    Look,
    ShadowBand,
)
from services.sim.errors import SynthError
from services.sim.model import EyeState, rot_z, rotation_between
from services.sim.render import render
from services.sim.textures import make_textures
from services.sim.truth import Box, Truth

F64 = NDArray[np.float64]
Label = tuple[int, float, float, float, float]

IRIS_CLASS, SCLERA_CLASS = 0, 1
ASPECTS = (16 / 9, 4 / 3, 3 / 2, 16 / 10, 1.0, 3 / 4, 9 / 16)
P_NO_EYE = 0.08
MAX_GAZE_DEG = 50.0
MIN_IRIS_VISIBLE = 0.25  # an iris label needs this much of the limbus ellipse's area in view
MIN_BOX_PX = 4.0
FACING = np.array([0.0, 0.0, -1.0])
MAX_DETAIL = 0.6  # texture resolution cap (speed; detector inputs are small)


def random_training_sample(rng: np.random.Generator, size_hint: int = 640) -> tuple[NDArray[np.uint8], list[Label]]:
    """A random BGR image whose long side is about ``size_hint`` px, and its iris/sclera boxes."""
    if size_hint < 64:
        raise SynthError(f"size_hint must be >= 64, got {size_hint}")
    camera = _random_camera(rng, size_hint)
    iris_px = math.exp(rng.uniform(math.log(40.0), math.log(min(400.0, 1.1 * min(camera.width, camera.height)))))
    camera, eye = _random_eye(rng, camera, iris_px)
    has_eye = rng.random() >= P_NO_EYE
    if not has_eye:
        eye = _out_of_view(camera, eye)
    look = _random_look(rng)
    detail = float(np.clip(iris_px / 170.0, 0.3, MAX_DETAIL))
    textures = make_textures(look, rng, detail)
    iris_hint = _iris_hint(camera, eye)
    appearance = Appearance(
        textures=textures,
        pupil_color=tuple(float(v) for v in rng.uniform(3.0, 25.0) * rng.uniform(0.8, 1.2, 3)),  # type: ignore[arg-type]
        ambient=float(rng.uniform(0.15, 0.6)),
        lights=_random_lights(rng),
        level=float(rng.uniform(0.35, 1.5)),
        vignetting=float(rng.uniform(0.0, 0.5)),
        shadows=_random_shadows(rng, camera, iris_hint),
        lids=_random_lids(rng, look) if has_eye else None,
        backdrop_depth_mm=float(rng.uniform(0.0, 14.0)),
        contact_shadow=float(rng.uniform(0.0, 0.5)),
        discs=_random_discs(rng, camera, iris_hint),
        bars=_random_bars(rng, camera, iris_hint),
        color_gain=tuple(float(v) for v in rng.uniform(0.8, 1.2, 3)),  # type: ignore[arg-type]
        blur_sigma_px=float(rng.uniform(0.3, 2.5)) if rng.random() < 0.5 else 0.0,
        noise_sigma=float(rng.uniform(0.0, 8.0)),
        shot_noise=float(rng.uniform(0.0, 0.15)) if rng.random() < 0.3 else 0.0,
        jpeg_quality=int(rng.integers(30, 96)) if rng.random() < 0.5 else None,
        grayscale=bool(rng.random() < 0.08),
    )
    img, truth = render(camera, np.eye(4), eye, appearance, rng)
    return img, labels_from_truth(truth) if has_eye else []


def labels_from_truth(truth: Truth) -> list[Label]:
    """Detector labels of a frame: the visible iris (if enough of it shows) and the visible eye region."""
    out: list[Label] = []
    if truth.iris_box is not None and truth.iris_visible_fraction >= MIN_IRIS_VISIBLE and _big(truth.iris_box):
        out.append((IRIS_CLASS, *truth.iris_box))
    if truth.sclera_box is not None and _big(truth.sclera_box):
        out.append((SCLERA_CLASS, *truth.sclera_box))
    return out


def box_to_yolo(box: Box, width: int, height: int) -> tuple[float, float, float, float]:
    """A pixel-centre box as YOLO's normalized ``(cx, cy, w, h)`` (image edges at 0 and 1)."""
    x0, y0, x1, y1 = box
    return ((x0 + x1) / 2.0 + 0.5) / width, ((y0 + y1) / 2.0 + 0.5) / height, (x1 - x0) / width, (y1 - y0) / height


def _big(box: Box) -> bool:
    return box[2] - box[0] >= MIN_BOX_PX and box[3] - box[1] >= MIN_BOX_PX


def _random_camera(rng: np.random.Generator, size_hint: int) -> Intrinsics:
    long_side = size_hint * rng.uniform(0.75, 1.25)
    aspect = ASPECTS[int(rng.integers(0, len(ASPECTS)))]
    w, h = (long_side, long_side / aspect) if aspect >= 1 else (long_side * aspect, long_side)
    width, height = max(64, 2 * round(w / 2)), max(64, 2 * round(h / 2))
    f = (width / 2.0) / math.tan(math.radians(rng.uniform(35.0, 85.0)) / 2.0)
    cx = (width - 1) / 2.0 + rng.uniform(-0.03, 0.03) * width
    cy = (height - 1) / 2.0 + rng.uniform(-0.03, 0.03) * height
    return Intrinsics(width=width, height=height, fx=f, fy=f * rng.uniform(0.99, 1.01), cx=cx, cy=cy)


def _random_eye(rng: np.random.Generator, camera: Intrinsics, iris_px: float) -> tuple[Intrinsics, EyeState]:
    """An eye whose iris is about ``iris_px`` across, placed in view; zooms the camera in if it gets too close."""
    R = rng.uniform(11.0, 12.5)
    r = rng.uniform(5.3, 6.4)
    z = 2.0 * r * camera.fx / iris_px
    if z < 28.0:
        z = 28.0
        f = iris_px * z / (2.0 * r)
        camera = Intrinsics(camera.width, camera.height, f, f * camera.fy / camera.fx, camera.cx, camera.cy)
    inside = rng.random() < 0.8
    m = iris_px / 4.0 if inside else -iris_px / 2.0
    u = rng.uniform(min(m, camera.width / 2.0), max(camera.width - 1 - m, camera.width / 2.0))
    v = rng.uniform(min(m, camera.height / 2.0), max(camera.height - 1 - m, camera.height / 2.0))
    C = np.array([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z])
    towards = -C / np.linalg.norm(C)
    gaze = _cone_sample(rng, towards, MAX_GAZE_DEG)
    d = math.sqrt(R * R - r * r)
    head_forward = _cone_sample(rng, towards, 20.0)
    head = rotation_between(FACING, head_forward) @ rot_z(rng.uniform(-25.0, 25.0))
    pupil = rng.uniform(0.9, 0.65 * r)
    return camera, EyeState(C - d * gaze, gaze, head, R, r, pupil)


def _cone_sample(rng: np.random.Generator, axis: F64, max_deg: float) -> F64:
    """A unit vector within ``max_deg`` of ``axis`` (uniform over the cap's area)."""
    cos_max = math.cos(math.radians(max_deg))
    ct = rng.uniform(cos_max, 1.0)
    st, ph = math.sqrt(1.0 - ct * ct), rng.uniform(0.0, 2.0 * math.pi)
    return rotation_between(FACING, axis) @ np.array([st * math.cos(ph), st * math.sin(ph), -ct])


def _out_of_view(camera: Intrinsics, eye: EyeState) -> EyeState:
    """The same eye moved sideways out of the field of view (a frame with no eye; the backdrop stays)."""
    z = float(eye.eyeball_center_mm[2])
    half = math.atan2(camera.width / 2.0 + abs(camera.cx - camera.width / 2.0), camera.fx)
    x = z * math.tan(min(half + math.radians(12.0), math.radians(75.0))) + 3.0 * eye.eyeball_radius_mm
    return EyeState(np.array([x, 0.0, z]), FACING, eye.head_rotation, eye.eyeball_radius_mm, eye.iris_radius_mm,
                    eye.pupil_radius_mm)


def _iris_hint(camera: Intrinsics, eye: EyeState) -> tuple[float, float, float]:
    """Where the iris is in the image: the limbus ellipse's centre and a radius that encloses it (px)."""
    c = eye.eyeball_center_mm + eye.limbus_depth_mm * eye.gaze
    e = conic_to_ellipse(project_circle_conic(camera.K, c, eye.gaze, eye.iris_radius_mm))
    return e.cx, e.cy, e.a + 3.0


def _jitter(rng: np.random.Generator, c: Color, amount: float) -> Color:
    a = np.clip(np.asarray(c) * rng.uniform(1.0 - amount, 1.0 + amount, 3), 2.0, 255.0)
    return (float(a[0]), float(a[1]), float(a[2]))


def _random_look(rng: np.random.Generator) -> Look:
    names = list(IRIS_COLORS)
    c1, c2 = (np.asarray(IRIS_COLORS[names[int(rng.integers(0, len(names)))]]) for _ in range(2))
    iris = _jitter(rng, tuple(c1 + rng.uniform(0.0, 0.5) * (c2 - c1)), 0.2)  # type: ignore[arg-type]
    sclera = _jitter(rng, (200.0, 212.0, 228.0), 0.1)
    sclera = tuple(v * rng.uniform(0.75, 1.1) for v in sclera)  # type: ignore[assignment]
    kind = str(rng.choice(["skin", "drape", "plain", "clutter"], p=[0.45, 0.3, 0.1, 0.15]))
    palette = {
        "skin": ["skin_light", "skin_medium", "skin_dark"],
        "drape": ["drape_blue", "drape_green"],
        "plain": list(BACKDROP_COLORS),
        "clutter": list(BACKDROP_COLORS),
    }[kind]
    backdrop = _jitter(rng, BACKDROP_COLORS[palette[int(rng.integers(0, len(palette)))]], 0.25)
    return Look(
        iris_color=iris,
        iris_contrast=float(rng.uniform(0.15, 0.6)),
        collarette=float(rng.uniform(0.0, 0.4)),
        limbal_ring=float(rng.uniform(0.1, 0.7)),
        crypts=int(rng.integers(0, 21)),
        sclera_color=sclera,
        veins=int(rng.integers(0, 51)),
        vein_strength=float(rng.uniform(0.0, 0.7)),
        backdrop=kind,
        backdrop_color=backdrop,
    )


def _random_lids(rng: np.random.Generator, look: Look) -> Lids | None:
    if rng.random() >= (0.9 if look.backdrop == "skin" else 0.4):
        return None
    if rng.random() < 0.15:  # a narrow slit
        upper, lower = rng.uniform(-5.0, 12.0), rng.uniform(4.0, 14.0)
    else:
        upper, lower = rng.uniform(10.0, 38.0), rng.uniform(8.0, 32.0)
    upper = max(upper, 6.0 - lower)
    return Lids(
        half_width_deg=float(rng.uniform(35.0, 65.0)),
        upper_deg=float(upper),
        lower_deg=float(lower),
        tilt_deg=float(rng.uniform(-15.0, 15.0)),
        center_deg=(float(rng.uniform(-8.0, 8.0)), float(rng.uniform(-8.0, 8.0))),
        lash_darkening=float(rng.uniform(0.2, 0.8)),
        shadow=float(rng.uniform(0.1, 0.5)),
    )


def _random_lights(rng: np.random.Generator) -> tuple[Light, ...]:
    lights = []
    for _ in range(int(rng.integers(0, 4))):
        d = _cone_sample(rng, FACING, 70.0)
        lights.append(Light(direction=(float(d[0]), float(d[1]), float(d[2])),
                            intensity=float(rng.uniform(0.2, 0.9)),
                            specular=float(rng.uniform(0.0, 255.0)),
                            spec_width=float(rng.uniform(0.015, 0.12))))
    return tuple(lights)


def _random_shadows(rng: np.random.Generator, camera: Intrinsics, hint: tuple[float, float, float]) -> tuple[
        ShadowBand, ...]:
    bands = []
    w2, h2 = (camera.width - 1) / 2.0, (camera.height - 1) / 2.0
    for _ in range(int(rng.choice([0, 1, 2], p=[0.4, 0.4, 0.2]))):
        ang = rng.uniform(0.0, 180.0)
        a = math.radians(ang)
        through_eye = (hint[0] - w2) * math.cos(a) + (hint[1] - h2) * math.sin(a)
        offset = through_eye + rng.normal(0.0, 2.0 * hint[2]) if rng.random() < 0.6 else rng.uniform(-w2, w2)
        bands.append(ShadowBand(angle_deg=float(ang), offset_px=float(offset),
                                width_px=float(rng.uniform(0.05, 0.6) * camera.width),
                                softness_px=float(rng.uniform(3.0, 0.2 * camera.width)),
                                depth=float(rng.uniform(0.2, 0.85))))
    return tuple(bands)


def _dark(rng: np.random.Generator, hi: float) -> Color:
    base = rng.uniform(5.0, hi)
    return _jitter(rng, (base, base, base), 0.25)


def _random_discs(rng: np.random.Generator, camera: Intrinsics, hint: tuple[float, float, float]) -> tuple[Disc, ...]:
    discs: list[Disc] = []
    if rng.random() >= 0.6:
        return ()
    for _ in range(int(rng.integers(1, 6))):
        r = hint[2] * rng.uniform(0.3, 1.6)
        c = (rng.uniform(0.0, camera.width), rng.uniform(0.0, camera.height))
        if math.hypot(c[0] - hint[0], c[1] - hint[1]) > hint[2] + r + 2.0:
            discs.append(Disc((float(c[0]), float(c[1])), float(r), _dark(rng, 60.0)))
    return tuple(discs)


def _random_bars(rng: np.random.Generator, camera: Intrinsics, hint: tuple[float, float, float]) -> tuple[Bar, ...]:
    bars: list[Bar] = []
    if rng.random() >= 0.45:
        return ()
    for _ in range(int(rng.integers(1, 4))):
        p0 = np.array([rng.uniform(0.0, camera.width), rng.uniform(0.0, camera.height)])
        ang = rng.uniform(0.0, 2.0 * math.pi)
        p1 = p0 + rng.uniform(0.2, 0.9) * max(camera.width, camera.height) * np.array([math.cos(ang), math.sin(ang)])
        hw = max(2.0, hint[2] * rng.uniform(0.08, 0.35))
        if _segment_distance(np.array(hint[:2]), p0, p1) > hint[2] + hw + 2.0:
            bars.append(Bar((float(p0[0]), float(p0[1])), (float(p1[0]), float(p1[1])), float(hw), _dark(rng, 90.0),
                            float(rng.uniform(0.0, 80.0))))
    return tuple(bars)


def _segment_distance(p: F64, a: F64, b: F64) -> float:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))

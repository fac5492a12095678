"""Heavily randomized synthetic eye frames for detector training, drawn with irisnav.synth's renderer.

Per frame: the frame's size and aspect, the iris' size (from a few pixels, as a 40 px iris in a 1080p frame is
after the letterbox, to close-ups filling a third of the frame), where the eye is (off-centre, partly out of
the frame, or absent), the gaze and head roll, the eyelids (none, open, or covering much of the iris), the iris
colour (dark brown to light blue), sclera tint, backdrop (drape, skin, plain, clutter), lights and highlights,
shadow bands crossing the eye, look-alike dark discs and instrument-like bars, white balance, exposure, blur,
noise, JPEG, and grey frames. Boxes are the renderer's exact visible iris and eye-region boxes.
"""

from __future__ import annotations

import math

import numpy as np

from irisnav.synth.appearance import (
    BACKDROP_COLORS,
    BACKDROP_KINDS,
    IRIS_COLORS,
    Appearance,
    Bar,
    Disc,
    Lids,
    Light,
    Look,
    ShadowBand,
)
from irisnav.synth.errors import SynthError
from irisnav.synth.model import EyeState, rot_x, rot_y, rot_z
from irisnav.synth.render import render
from irisnav.synth.textures import make_textures
from services.common.geometry import Intrinsics

Box5 = tuple[int, float, float, float, float]
ASPECTS = (16 / 9, 4 / 3, 1.0, 3 / 2, 3 / 4)
IRIS_MM = 6.0


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _log_u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _jitter(rng: np.random.Generator, c: tuple[float, float, float], amount: float) -> tuple[float, float, float]:
    return tuple(float(np.clip(v * (1.0 + rng.uniform(-amount, amount)), 0.0, 255.0)) for v in c)  # type: ignore[return-value]


def random_look(rng: np.random.Generator) -> Look:
    names = list(IRIS_COLORS)
    a, b = IRIS_COLORS[names[rng.integers(len(names))]], IRIS_COLORS[names[rng.integers(len(names))]]
    w = _u(rng, 0.0, 1.0)
    iris = _jitter(rng, tuple(w * x + (1 - w) * y for x, y in zip(a, b, strict=True)), 0.25)  # type: ignore[arg-type]
    kind = BACKDROP_KINDS[rng.integers(len(BACKDROP_KINDS))]
    back = list(BACKDROP_COLORS.values())[rng.integers(len(BACKDROP_COLORS))]
    tint = (_u(rng, 150, 235), _u(rng, 165, 235), _u(rng, 185, 245))  # white to yellowish / reddish
    return Look(iris_color=iris, iris_contrast=_u(rng, 0.1, 0.6), collarette=_u(rng, 0.0, 0.4),
                limbal_ring=_u(rng, 0.1, 0.7), crypts=int(rng.integers(0, 25)), sclera_color=tint,
                veins=int(rng.integers(0, 45)), vein_strength=_u(rng, 0.1, 0.8), backdrop=kind,
                backdrop_color=_jitter(rng, back, 0.35))


def random_camera(rng: np.random.Generator, size_hint: int) -> Intrinsics:
    aspect = ASPECTS[rng.integers(len(ASPECTS))]
    long_side = round(size_hint * _u(rng, 1.0, 1.4))
    w, h = (long_side, round(long_side / aspect)) if aspect >= 1 else (round(long_side * aspect), long_side)
    f = long_side * _u(rng, 0.8, 2.2)
    return Intrinsics(width=w, height=h, fx=f, fy=f, cx=(w - 1) / 2.0, cy=(h - 1) / 2.0)


def random_eye(rng: np.random.Generator, cam: Intrinsics, absent: bool) -> EyeState:
    """An eye whose iris is 2 % to 40 % of the frame's long side (half of them 8 % or more), mostly well
    inside the frame but a fifth reaching past its border (or, if ``absent``, beside it)."""
    long_side = max(cam.width, cam.height)
    iris_px = long_side * (_log_u(rng, 0.02, 0.4) if rng.random() < 0.5 else _log_u(rng, 0.08, 0.4))
    z = cam.fx * 2 * IRIS_MM / iris_px
    if absent:  # far enough outside the frame that not even the eyeball silhouette shows
        side = rng.choice([-1.0, 1.0])
        u, v = cam.cx + side * (cam.width / 2 + 3.5 * iris_px), _u(rng, 0, cam.height)
    else:
        lo, hi = (-0.05, 1.05) if rng.random() < 0.2 else (0.15, 0.85)
        u, v = _u(rng, lo, hi) * cam.width, _u(rng, lo, hi) * cam.height
    center = np.array([(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z + 10.4])
    to_cam = -center / np.linalg.norm(center)
    wide = rng.random() < 0.2  # most eyes look near the camera; a fifth far away (little iris showing)
    turn = rot_y(_u(rng, -40, 40) if wide else _u(rng, -28, 28)) @ rot_x(_u(rng, -35, 35) if wide else _u(rng, -22, 22))
    head = rot_z(_u(rng, -35, 35))
    return EyeState(eyeball_center_mm=center, gaze=turn @ to_cam, head_rotation=head,
                    iris_radius_mm=_u(rng, 5.4, 6.6), pupil_radius_mm=_u(rng, 1.0, 3.8))


def random_lids(rng: np.random.Generator) -> Lids | None:
    r = rng.random()
    if r < 0.2:
        return None
    narrow = r > 0.8  # much of the iris covered
    return Lids(half_width_deg=_u(rng, 40, 62), upper_deg=_u(rng, 2, 12) if narrow else _u(rng, 12, 32),
                lower_deg=_u(rng, 2, 12) if narrow else _u(rng, 10, 28), tilt_deg=_u(rng, -12, 12),
                center_deg=(_u(rng, -6, 6), _u(rng, -6, 6)), lash_darkening=_u(rng, 0.2, 0.85),
                shadow=_u(rng, 0.0, 0.6))


def random_lights(rng: np.random.Generator) -> tuple[Light, ...]:
    lights = []
    for _ in range(int(rng.integers(1, 4))):
        d = (_u(rng, -0.8, 0.8), _u(rng, -0.8, 0.8), -1.0)
        lights.append(Light(direction=d, intensity=_u(rng, 0.2, 0.8), specular=_u(rng, 0, 255) if rng.random() < 0.85
                            else 0.0, spec_width=_log_u(rng, 0.01, 0.12)))
    return tuple(lights)


def random_distractors(rng: np.random.Generator, cam: Intrinsics,
                       iris_px: float) -> tuple[tuple[Disc, ...], tuple[Bar, ...]]:
    w, h = cam.width, cam.height
    discs = tuple(Disc((_u(rng, 0, w), _u(rng, 0, h)), iris_px * _log_u(rng, 0.15, 0.8),
                       (_u(rng, 8, 70), _u(rng, 8, 70), _u(rng, 8, 70)))
                  for _ in range(int(rng.integers(0, 4)) if rng.random() < 0.5 else 0))
    bars = tuple(Bar((_u(rng, -0.2, 1.2) * w, _u(rng, -0.2, 1.2) * h), (_u(rng, 0, w), _u(rng, 0, h)),
                     iris_px * _log_u(rng, 0.05, 0.35), (_u(rng, 15, 90), _u(rng, 15, 90), _u(rng, 15, 90)),
                     shine=_u(rng, 0, 120))
                 for _ in range(int(rng.integers(0, 3)) if rng.random() < 0.4 else 0))
    return discs, bars


def random_shadows(rng: np.random.Generator, cam: Intrinsics, iris_px: float) -> tuple[ShadowBand, ...]:
    if rng.random() < 0.45:
        return ()
    diag = math.hypot(cam.width, cam.height)
    return tuple(ShadowBand(angle_deg=_u(rng, 0, 180), offset_px=_u(rng, -0.4, 0.4) * diag,
                            width_px=iris_px * _log_u(rng, 0.3, 6.0), softness_px=_log_u(rng, 1.0, 0.3 * diag),
                            depth=_u(rng, 0.2, 0.85))
                 for _ in range(int(rng.integers(1, 3))))


def random_appearance(rng: np.random.Generator, cam: Intrinsics, iris_px: float) -> Appearance:
    detail = float(np.clip(iris_px / 170.0 * 1.3, 0.25, 1.0))
    discs, bars = random_distractors(rng, cam, iris_px)
    return Appearance(
        textures=make_textures(random_look(rng), rng, detail),
        pupil_color=_jitter(rng, (14.0, 13.0, 16.0), 0.5),
        ambient=_u(rng, 0.1, 0.6),
        lights=random_lights(rng),
        level=_log_u(rng, 0.45, 1.6),
        vignetting=_u(rng, 0.0, 0.5),
        shadows=random_shadows(rng, cam, iris_px),
        lids=random_lids(rng),
        backdrop_depth_mm=_u(rng, 2.0, 14.0),
        contact_shadow=_u(rng, 0.0, 0.6),
        discs=discs,
        bars=bars,
        color_gain=(_u(rng, 0.85, 1.15), _u(rng, 0.9, 1.1), _u(rng, 0.85, 1.15)),
        blur_sigma_px=_log_u(rng, 0.05, 0.02 * iris_px + 1.0) if rng.random() < 0.6 else 0.0,
        noise_sigma=_log_u(rng, 0.5, 8.0),
        shot_noise=_u(rng, 0.0, 0.3),
        jpeg_quality=int(rng.integers(25, 95)) if rng.random() < 0.5 else None,
        grayscale=bool(rng.random() < 0.08),
    )


def random_eye_frame(rng: np.random.Generator, size_hint: int) -> tuple[np.ndarray, list[Box5]]:
    """One random frame (BGR uint8, about ``size_hint`` to 1.4x on its long side) and its boxes (0 = iris,
    1 = sclera), in the renderer's convention (pixel centres at integers). About 7 % have no eye."""
    for _ in range(20):  # a random pose can put the eyeball behind or across the camera plane: draw again
        cam = random_camera(rng, size_hint)
        eye = random_eye(rng, cam, absent=rng.random() < 0.07)
        z = float(eye.eyeball_center_mm[2]) - 10.4
        iris_px = cam.fx * 2 * eye.iris_radius_mm / z
        app = random_appearance(rng, cam, iris_px)
        try:
            img, truth = render(cam, np.eye(4), eye, app, rng)
        except SynthError:
            continue
        boxes: list[Box5] = []
        if truth.iris_box is not None and truth.iris_visible_fraction > 0.15:
            boxes.append((0, *truth.iris_box))
        if truth.sclera_box is not None:
            boxes.append((1, *truth.sclera_box))
        return img, boxes
    raise SynthError("no renderable random eye in 20 draws")


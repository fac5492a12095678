"""Heavily randomized synthetic eye frames for detector training, drawn with services.sim's renderer.

Per frame: the frame's size and aspect, the iris' size (from a few pixels, as a 40 px iris in a 1080p frame is
after the letterbox, to close-ups filling a third of the frame), where the eye is (off-centre, partly out of
the frame, or absent), the gaze and head roll, the eyelids (none, open, or covering much of the iris), the iris
colour (dark brown to light blue), sclera tint, backdrop (drape, skin, plain, clutter), lights and highlights,
shadow bands crossing the eye, look-alike dark discs and instrument-like bars, white balance, exposure, blur,
noise, JPEG, and grey frames. Boxes are the renderer's exact visible iris and eye-region boxes.

That classic randomization makes about half of the frames; :func:`random_eye_frame` mixes in two more domains
(see :data:`DOMAIN_WEIGHTS`): the surgical microscope (:func:`random_surgical_frame`: an eye filling much of the
view, dilated pupil, red vessel-rich sclera inside a speculum, drape sheets, swabs and instruments across the limbus,
ring and spot reflections, vignetting, warm tint) and mono NIR eye and iris cameras (:func:`random_nir_frame`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from services.common.anatomy import EYEBALL_RADIUS_MM
from services.common.geometry import Intrinsics
from services.common.transforms import rot_x, rot_y, rot_z
from services.sim.appearance import (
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
from services.sim.domains import (
    DILATED_PUPIL,
    microscope_appearance,
    microscope_look,
    nir_appearance,
    nir_look,
    surgical_props,
)
from services.sim.errors import SynthError
from services.sim.model import EyeState
from services.sim.render import render
from services.sim.textures import make_textures
from services.sim.truth import Truth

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


Frame = tuple[np.ndarray, list[Box5]]

#: the share of each domain among :func:`random_eye_frame`'s frames
DOMAIN_WEIGHTS: dict[str, float] = {"visible": 0.5, "surgical": 0.3, "nir": 0.2}


def _boxes(truth: Truth) -> list[Box5]:
    boxes: list[Box5] = []
    if truth.iris_box is not None and truth.iris_visible_fraction > 0.15:
        boxes.append((0, *truth.iris_box))
    if truth.sclera_box is not None:
        boxes.append((1, *truth.sclera_box))
    return boxes


def random_domain(rng: np.random.Generator) -> str:
    """A domain name of :data:`DOMAIN_WEIGHTS`, drawn with its weight."""
    r, acc = float(rng.random()), 0.0
    for name, w in DOMAIN_WEIGHTS.items():
        acc += w
        if r < acc:
            return name
    return "visible"


def random_eye_frame(rng: np.random.Generator, size_hint: int) -> Frame:
    """One random frame (BGR uint8, about ``size_hint`` to 1.4x on its long side) and its boxes (0 = iris,
    1 = sclera), in the renderer's convention (pixel centres at integers), from a domain drawn with
    :data:`DOMAIN_WEIGHTS` (the classic randomization, the surgical microscope, mono NIR)."""
    return random_domain_frame(rng, size_hint, random_domain(rng))


def random_domain_frame(rng: np.random.Generator, size_hint: int, domain: str) -> Frame:
    """A random frame of one domain of :data:`DOMAIN_WEIGHTS`."""
    if domain == "surgical":
        return random_surgical_frame(rng, size_hint)
    if domain == "nir":
        return random_nir_frame(rng, size_hint)
    if domain == "visible":
        return random_visible_frame(rng, size_hint)
    raise SynthError(f"unknown domain {domain!r}; known: {', '.join(DOMAIN_WEIGHTS)}")


def _rendered(rng: np.random.Generator, what: str,
              draw: Callable[[], tuple[Intrinsics, EyeState, Appearance]]) -> Frame:
    """Render ``draw()``'s camera, eye and appearance with their boxes; a random pose can put the eyeball behind or
    across the camera plane: then draw again (at most 20 times)."""
    for _ in range(20):
        cam, eye, app = draw()
        try:
            img, truth = render(cam, np.eye(4), eye, app, rng)
        except SynthError:
            continue
        return img, _boxes(truth)
    raise SynthError(f"no renderable {what} eye in 20 draws")


def random_visible_frame(rng: np.random.Generator, size_hint: int) -> Frame:
    """The classic randomization (see the module's docstring). About 7 % have no eye."""
    def draw() -> tuple[Intrinsics, EyeState, Appearance]:
        cam = random_camera(rng, size_hint)
        eye = random_eye(rng, cam, absent=rng.random() < 0.07)
        z = float(eye.eyeball_center_mm[2]) - 10.4
        iris_px = cam.fx * 2 * eye.iris_radius_mm / z
        return cam, eye, random_appearance(rng, cam, iris_px)

    return _rendered(rng, "random", draw)


def _camera(w: int, h: int, f: float) -> Intrinsics:
    return Intrinsics(width=w, height=h, fx=f, fy=f, cx=(w - 1) / 2.0, cy=(h - 1) / 2.0)


def _eye_facing(rng: np.random.Generator, cam: Intrinsics, uv: tuple[float, float], iris_px: float, r_mm: float,
                turn_deg: tuple[float, float], roll_deg: float, pupil_mm: float,
                ball_mm: float = EYEBALL_RADIUS_MM) -> EyeState:
    """An eye whose iris (``iris_px`` across when facing the camera) is centred near ``uv``, its gaze turned
    from the camera by up to ``turn_deg`` (about y, about x) and its head rolled by ``roll_deg``."""
    z = cam.fx * 2 * r_mm / iris_px
    d = math.sqrt(ball_mm**2 - r_mm**2)
    center = np.array([(uv[0] - cam.cx) * z / cam.fx, (uv[1] - cam.cy) * z / cam.fy, z + d])
    to_cam = -center / np.linalg.norm(center)
    turn = rot_y(_u(rng, -turn_deg[0], turn_deg[0])) @ rot_x(_u(rng, -turn_deg[1], turn_deg[1]))
    gaze = turn @ to_cam
    center = center - d * (gaze - to_cam)  # keep the iris centre (not the eyeball's) near uv
    return EyeState(eyeball_center_mm=center, gaze=gaze, head_rotation=rot_z(roll_deg), eyeball_radius_mm=ball_mm,
                    iris_radius_mm=r_mm, pupil_radius_mm=pupil_mm)


def random_surgical_frame(rng: np.random.Generator, size_hint: int) -> Frame:
    """A surgical-microscope frame: the iris 20 % to 90 % of the frame height across (log-uniform), the eye
    inside a speculum amid drape sheets, swabs and instruments over the limbus; the sclera box is the exposed
    eyeball."""
    def draw() -> tuple[Intrinsics, EyeState, Appearance]:
        aspect = 16 / 9 if rng.random() < 0.7 else 4 / 3
        w = round(size_hint * _u(rng, 1.0, 1.4))
        h = round(w / aspect)
        cam = _camera(w, h, w * _u(rng, 1.0, 2.2))
        iris_px = h * _log_u(rng, 0.2, 0.9)
        spread = 1.0 - iris_px / h  # close-ups stay near the centre
        uv = (cam.cx + _u(rng, -0.3, 0.3) * spread * w, cam.cy + _u(rng, -0.3, 0.3) * spread * h)
        r_mm = _u(rng, 5.5, 6.4)
        roll = _u(rng, -180.0, 180.0)
        eye = _eye_facing(rng, cam, uv, iris_px, r_mm, (25.0, 25.0) if rng.random() < 0.4 else (12.0, 12.0), roll,
                          r_mm * _u(rng, *DILATED_PUPIL), _u(rng, 13.0, 20.0))  # a big ball: more sclera
        look = microscope_look(rng)
        textures = make_textures(look, rng, float(np.clip(iris_px / 170.0 * 1.3, 0.25, 1.0)))
        props = surgical_props(rng, w, h, uv, iris_px / 2.0, roll, look)
        return cam, eye, microscope_appearance(textures, rng, props)

    return _rendered(rng, "surgical", draw)


def random_nir_frame(rng: np.random.Generator, size_hint: int) -> Frame:
    """A mono NIR frame (BGR with equal channels) of a head-mounted eye camera or an iris camera: the iris 15 %
    to 60 % of the frame height across, often seen off-axis, eyelids over part of the limbus, LED glints."""
    def draw() -> tuple[Intrinsics, EyeState, Appearance]:
        aspect = 4 / 3 if rng.random() < 0.7 else (1.0 if rng.random() < 0.5 else 16 / 9)
        w = round(size_hint * _u(rng, 1.0, 1.4))
        h = round(w / aspect)
        cam = _camera(w, h, w * _u(rng, 0.7, 1.6))
        iris_px = h * _log_u(rng, 0.15, 0.6)
        uv = (_u(rng, 0.2, 0.8) * w, _u(rng, 0.2, 0.8) * h)
        r_mm = _u(rng, 5.5, 6.4)
        eye = _eye_facing(rng, cam, uv, iris_px, r_mm, (40.0, 35.0) if rng.random() < 0.5 else (20.0, 15.0),
                          _u(rng, -30.0, 30.0), _u(rng, 1.2, 3.6))
        textures = make_textures(nir_look(rng), rng, float(np.clip(iris_px / 170.0 * 1.3, 0.25, 1.0)))
        return cam, eye, nir_appearance(textures, rng)

    return _rendered(rng, "NIR", draw)


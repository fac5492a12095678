"""Looks of other imaging domains, built from the renderer's own parts (Look, Lids, Light, Bar, vignetting, ...).

- the **surgical microscope** view (:func:`microscope_look`, :func:`microscope_appearance`,
  :func:`surgical_props`): a red, vessel-rich sclera inside a speculum, no skin but plastic/paper drape sheets
  with folds around the exposed eyeball, wire speculum arms, cotton swabs and thin metal instruments (knife,
  cannula) crossing the limbus, a coaxial ring light's ring reflection and one or two saturated spots on the
  cornea, strong circular vignetting and a warm, pinkish white balance. The pupil is dilated (set the
  :class:`~services.sim.model.EyeState`'s ``pupil_radius_mm`` to 0.5-0.8 of the iris radius, see
  :data:`DILATED_PUPIL`);
- the **mono NIR** view of infrared eye cameras and iris cameras (:func:`nir_look`, :func:`nir_appearance`):
  grayscale, the iris mid grey and textured (brighter than in visible light), the pupil dark, the sclera only a
  little brighter than the iris, bright skin, dark lashes and small saturated glints of the IR LEDs.

Every function takes an ``rng`` and is deterministic given its state; image-space props are in pixels of the frame.
"""

from __future__ import annotations

import math

import numpy as np

from services.sim.appearance import Appearance, Bar, Color, Lids, Light, Look, Textures

#: the pupil radius of a dilated (surgical) eye, as fractions of the iris radius
DILATED_PUPIL = (0.5, 0.8)

#: BGR iris colours seen through the microscope (blue, green, grey, hazel, brown)
MICROSCOPE_IRIS_COLORS: tuple[Color, ...] = (
    (140.0, 125.0, 105.0), (165.0, 150.0, 130.0), (105.0, 120.0, 95.0), (120.0, 120.0, 115.0),
    (70.0, 95.0, 115.0), (45.0, 65.0, 95.0),
)
#: BGR drape colours: light purple, lilac, blue-grey, grey, pale blue
DRAPE_COLORS: tuple[Color, ...] = (
    (125.0, 100.0, 115.0), (150.0, 128.0, 140.0), (110.0, 102.0, 96.0), (85.0, 85.0, 90.0),
    (140.0, 120.0, 100.0), (65.0, 66.0, 72.0),
)
METAL: Color = (165.0, 165.0, 170.0)
HANDLE_COLORS: tuple[Color, ...] = ((185.0, 130.0, 160.0), (200.0, 200.0, 205.0), (120.0, 160.0, 90.0),
                                   (200.0, 150.0, 100.0))
STICK_COLORS: tuple[Color, ...] = ((150.0, 195.0, 220.0), (225.0, 228.0, 232.0))


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _pick(rng: np.random.Generator, items: tuple[Color, ...], jitter: float = 0.12) -> Color:
    c = items[int(rng.integers(len(items)))]
    return tuple(float(np.clip(v * (1.0 + rng.uniform(-jitter, jitter)), 0.0, 255.0)) for v in c)  # type: ignore[return-value]


# ------------------------------------------------------------------------------------------- surgical microscope


def microscope_look(rng: np.random.Generator) -> Look:
    """An eye under the microscope: a blue/green/brown iris, a pink-red sclera full of branching vessels and
    red patches, drape sheets around it."""
    red = _u(rng, 0.0, 1.0)  # 0 = pink-white, 1 = quite red
    sclera = (_u(rng, 195, 235) - 20 * red, _u(rng, 185, 225) - 35 * red, _u(rng, 215, 250))
    return Look(iris_color=_pick(rng, MICROSCOPE_IRIS_COLORS, 0.2), iris_contrast=_u(rng, 0.2, 0.45),
                collarette=_u(rng, 0.1, 0.4), limbal_ring=_u(rng, 0.3, 0.7), crypts=int(rng.integers(5, 25)),
                sclera_color=sclera, veins=int(rng.integers(10, 40)), vein_strength=_u(rng, 0.4, 0.8),
                vein_color=(_u(rng, 30, 65), _u(rng, 25, 55), _u(rng, 120, 175)),
                vessel_branches=int(rng.integers(15, 45)), vessel_strength=_u(rng, 0.55, 0.9),
                sclera_blotch=_u(rng, 0.1, 0.45), backdrop="surgical", backdrop_color=_pick(rng, DRAPE_COLORS))


def speculum_lids(rng: np.random.Generator) -> Lids:
    """The opening held by a lid speculum: wide, no lashes, hardly a lid shadow (the drape shows outside it)."""
    return Lids(half_width_deg=_u(rng, 55, 75), upper_deg=_u(rng, 26, 46), lower_deg=_u(rng, 26, 46),
                tilt_deg=_u(rng, -15, 15), center_deg=(_u(rng, -8, 8), _u(rng, -8, 8)),
                lash_darkening=_u(rng, 0.1, 0.45), shadow=_u(rng, 0.1, 0.45))


def microscope_lights(rng: np.random.Generator) -> tuple[Light, ...]:
    """The coaxial illumination: a broad, bright key light, a ring light's ring reflection and one or two
    saturated spot reflections on the cornea."""
    key = Light(direction=(_u(rng, -0.15, 0.15), _u(rng, -0.15, 0.15), -1.0), intensity=_u(rng, 0.35, 0.65),
                specular=255.0, spec_width=_u(rng, 0.012, 0.035))
    ring = Light(direction=(_u(rng, -0.08, 0.08), _u(rng, -0.08, 0.08), -1.0), intensity=0.0,
                 specular=_u(rng, 120.0, 255.0), spec_width=_u(rng, 0.006, 0.02), ring_deg=_u(rng, 6.0, 22.0))
    lights = [key, ring] if rng.random() < 0.8 else [key]
    if rng.random() < 0.6:
        lights.append(Light(direction=(_u(rng, -0.35, 0.35), _u(rng, -0.35, 0.35), -1.0), intensity=_u(rng, 0.0, 0.2),
                            specular=255.0, spec_width=_u(rng, 0.008, 0.03)))
    return tuple(lights)


def _polyline_bars(pts: list[tuple[float, float]], half_width: float, color: Color, shine: float) -> list[Bar]:
    return [Bar(p, q, half_width, color, shine=shine) for p, q in zip(pts[:-1], pts[1:], strict=True)]


def _unit(angle: float) -> tuple[float, float]:
    return math.cos(angle), math.sin(angle)


def speculum_wires(rng: np.random.Generator, center: tuple[float, float], iris_r: float, roll_deg: float,
                   scale: float) -> list[Bar]:
    """One or two wire speculum blades: a bent wire (sometimes a loop) holding each lid, beyond the exposed eyeball
    along the head's vertical (``roll_deg``), with an arm leaving the view. ``scale`` is the frame's short side."""
    bars: list[Bar] = []
    hw = max(1.2, _u(rng, 0.005, 0.011) * scale)
    color = _pick(rng, (METAL,), 0.2)
    for side in ((-1.0, 1.0) if rng.random() < 0.7 else (float(rng.choice([-1.0, 1.0])),)):
        phi = math.radians(roll_deg + 90.0 * side + _u(rng, -20, 20))
        ux, uy = _unit(phi)
        vx, vy = -uy, ux
        d = iris_r * _u(rng, 1.6, 2.8)
        half = iris_r * _u(rng, 1.2, 2.2)
        bend = iris_r * _u(rng, 0.2, 0.6)
        gap = iris_r * _u(rng, 0.12, 0.3)
        loop: list[tuple[float, float]] = []
        for k in range(7):  # outer arc, out and back along the inner arc: a U-shaped blade
            s = -1.0 + 2.0 * k / 6
            off = d - bend * (1.0 - s * s)
            loop.append((center[0] + off * ux + s * half * vx, center[1] + off * uy + s * half * vy))
        for k in range(6, -1, -1) if rng.random() < 0.4 else ():
            s = -1.0 + 2.0 * k / 6
            off = d + gap - bend * 0.8 * (1.0 - s * s)
            loop.append((center[0] + off * ux + s * half * 0.9 * vx, center[1] + off * uy + s * half * 0.9 * vy))
        bars += _polyline_bars(loop, hw, color, _u(rng, 60, 110))
        end = loop[0] if rng.random() < 0.5 else loop[6]
        arm_dir = phi + _u(rng, -0.6, 0.6)
        far = (end[0] + 4.0 * scale * math.cos(arm_dir), end[1] + 4.0 * scale * math.sin(arm_dir))
        bars.append(Bar(end, far, hw * 1.1, color, shine=_u(rng, 40, 90)))
    return bars


def instrument(rng: np.random.Generator, tip: tuple[float, float], angle: float, scale: float) -> list[Bar]:
    """A thin metal instrument (knife, cannula, forceps arm) whose tip is at ``tip`` and whose shaft leaves the
    view at ``angle``, usually ending in a plastic or metal handle."""
    hw = max(1.2, _u(rng, 0.005, 0.014) * scale)
    ux, uy = _unit(angle)
    length = _u(rng, 0.15, 0.45) * scale
    mid = (tip[0] + length * ux, tip[1] + length * uy)
    metal = _pick(rng, (METAL,), 0.2)
    blade = rng.random() < 0.4  # a flat knife blade: wider, shinier, pointed
    bars = [Bar(mid, tip, hw * (_u(rng, 1.8, 3.0) if blade else 1.0), metal, shine=_u(rng, 50, 110),
                taper=_u(rng, 0.6, 0.95) if blade else _u(rng, 0.0, 0.5))]
    far = (tip[0] + 5.0 * scale * ux, tip[1] + 5.0 * scale * uy)
    if rng.random() < 0.75:
        bars.insert(0, Bar(far, mid, hw * _u(rng, 3.0, 7.0), _pick(rng, HANDLE_COLORS), shine=_u(rng, 10, 50),
                           taper=_u(rng, 0.0, 0.3)))
    else:
        bars.insert(0, Bar(far, mid, hw * 1.3, metal, shine=_u(rng, 40, 90)))
    return bars


def swab(rng: np.random.Generator, tip: tuple[float, float], angle: float, scale: float) -> list[Bar]:
    """A cotton swab: a white, fibrous cotton tip at ``tip`` on a wooden or paper stick leaving the view."""
    ux, uy = _unit(angle)
    r = _u(rng, 0.04, 0.1) * scale
    head = _u(rng, 2.0, 4.0) * r
    back = (tip[0] + head * ux, tip[1] + head * uy)
    far = (tip[0] + 5.0 * scale * ux, tip[1] + 5.0 * scale * uy)
    white = (_u(rng, 215, 245), _u(rng, 220, 248), _u(rng, 225, 250))
    return [Bar(back, far, r * _u(rng, 0.25, 0.4),
                _pick(rng, STICK_COLORS), shine=_u(rng, 10, 40)),
            Bar(back, tip, r, white, shine=_u(rng, 0, 15), taper=_u(rng, 0.0, 0.3), grain=_u(rng, 0.04, 0.1))]


def sponge(rng: np.random.Generator, tip: tuple[float, float], angle: float, scale: float) -> list[Bar]:
    """A triangular cellulose sponge (a white, fibrous wedge whose point is at ``tip``) on a handle."""
    ux, uy = _unit(angle)
    r = _u(rng, 0.06, 0.14) * scale
    back = (tip[0] + _u(rng, 2.0, 3.5) * r * ux, tip[1] + _u(rng, 2.0, 3.5) * r * uy)
    far = (tip[0] + 5.0 * scale * ux, tip[1] + 5.0 * scale * uy)
    white = (_u(rng, 225, 250), _u(rng, 228, 252), _u(rng, 228, 252))
    return [Bar(back, far, r * _u(rng, 0.15, 0.3), _pick(rng, HANDLE_COLORS), shine=_u(rng, 10, 40)),
            Bar(back, tip, r, white, shine=_u(rng, 0, 10), taper=_u(rng, 0.85, 0.97), grain=_u(rng, 0.03, 0.08))]


def drape_flap(rng: np.random.Generator, center: tuple[float, float], iris_r: float, look: Look,
               angle: float | None = None, edge: float | None = None) -> Bar:
    """A translucent plastic drape flap whose edge crosses the limbus or the sclera near it, on the side of
    ``angle`` (rad, image frame), ``edge`` iris radii from the iris centre (both random if None)."""
    a = _u(rng, 0.0, 2.0 * math.pi) if angle is None else angle
    width = iris_r * _u(rng, 1.2, 3.0)
    edge = iris_r * (_u(rng, 0.5, 1.8) if edge is None else edge)  # distance of the flap's edge from the centre
    cx, cy = center[0] + (edge + width) * math.cos(a), center[1] + (edge + width) * math.sin(a)
    vx, vy = -math.sin(a) * 4.0 * iris_r, math.cos(a) * 4.0 * iris_r
    gain = _u(rng, 0.9, 1.4)
    tint = tuple(float(np.clip((0.5 * c + 70.0) * gain, 0.0, 255.0)) for c in look.backdrop_color)
    return Bar((cx - vx, cy - vy), (cx + vx, cy + vy), width, tint, shine=_u(rng, 0, 60),  # type: ignore[arg-type]
               opacity=_u(rng, 0.45, 0.85))


def surgical_props(rng: np.random.Generator, width: int, height: int, iris_center: tuple[float, float],
                   iris_r: float, roll_deg: float, look: Look | None = None) -> tuple[Bar, ...]:
    """Drape flaps (with ``look``'s drape colour), speculum wires, swabs, sponges and instruments around and over an
    iris centred at ``iris_center`` (px) of radius ``iris_r`` (px): flaps, instruments, swabs and sponges reach the
    limbus or the cornea, drawn in this order (drape and speculum below)."""
    scale = float(min(width, height))
    bars: list[Bar] = []
    if look is not None:
        bars += [drape_flap(rng, iris_center, iris_r, look) for _ in range(int(rng.integers(1, 3)) if rng.random() < 0.4
                                                                           else 0)]
    if rng.random() < 0.85:
        bars += speculum_wires(rng, iris_center, iris_r, roll_deg, scale)
    cx, cy = iris_center
    for _ in range(int(rng.integers(0, 3))):
        a = _u(rng, 0.0, 2.0 * math.pi)
        d = iris_r * _u(rng, 0.9, 1.8)
        make = swab if rng.random() < 0.7 else sponge
        bars += make(rng, (cx + d * math.cos(a), cy + d * math.sin(a)), a + _u(rng, -0.7, 0.7), scale)
    for _ in range(int(rng.integers(0, 3)) if rng.random() < 0.8 else 0):
        a = _u(rng, 0.0, 2.0 * math.pi)
        d = iris_r * _u(rng, 0.0, 1.3)
        bars += instrument(rng, (cx + d * math.cos(a), cy + d * math.sin(a)), a + _u(rng, -0.5, 0.5), scale)
    return tuple(bars)


def microscope_appearance(textures: Textures, rng: np.random.Generator, props: tuple[Bar, ...] = (),
                          lids: Lids | None = None, lights: tuple[Light, ...] | None = None,
                          pupil_color: Color | None = None) -> Appearance:
    """The microscope's optics and sensor around ``textures`` (from a :func:`microscope_look`): coaxial lights,
    strong circular vignetting, a warm pinkish white balance, a little blur, noise and compression."""
    return Appearance(
        textures=textures,
        pupil_color=pupil_color or (_u(rng, 22, 50), _u(rng, 20, 45), _u(rng, 20, 55)),
        ambient=_u(rng, 0.3, 0.5),
        lights=lights if lights is not None else microscope_lights(rng),
        level=_u(rng, 0.75, 1.15),
        vignetting=_u(rng, 0.6, 0.95),
        vignetting_exponent=_u(rng, 1.5, 3.0),
        lids=lids if lids is not None else speculum_lids(rng),
        backdrop_depth_mm=_u(rng, 1.0, 4.0),
        contact_shadow=0.0,
        bars=props,
        color_gain=(_u(rng, 0.93, 1.02), _u(rng, 0.88, 0.98), _u(rng, 0.97, 1.05)),
        blur_sigma_px=_u(rng, 0.3, 1.5),
        noise_sigma=_u(rng, 1.0, 4.0),
        jpeg_quality=int(rng.integers(50, 95)) if rng.random() < 0.6 else None,
    )


# ----------------------------------------------------------------------------------------------------- mono NIR


def nir_look(rng: np.random.Generator) -> Look:
    """An eye in near infrared: a mid-grey textured iris (melanin reflects NIR), a sclera only a little brighter,
    faint veins, bright skin around."""
    iris = _u(rng, 95.0, 145.0)
    sclera = min(235.0, iris * _u(rng, 1.25, 1.6))
    skin = min(225.0, max(sclera, iris * _u(rng, 1.25, 1.75)))
    return Look(iris_color=(iris, iris, iris), iris_contrast=_u(rng, 0.15, 0.4), collarette=_u(rng, 0.1, 0.35),
                limbal_ring=_u(rng, 0.2, 0.55), crypts=int(rng.integers(5, 25)), sclera_color=(sclera, sclera, sclera),
                veins=int(rng.integers(0, 12)), vein_strength=_u(rng, 0.05, 0.2), vein_color=(0.6 * sclera,) * 3,
                backdrop="skin", backdrop_color=(skin, skin, skin))


def nir_lids(rng: np.random.Generator) -> Lids:
    """Eyelids of an eye camera's view: often covering the top (and bottom) of the limbus, dark lashes."""
    narrow = rng.random() < 0.35
    return Lids(half_width_deg=_u(rng, 40, 60), upper_deg=_u(rng, 5, 14) if narrow else _u(rng, 12, 30),
                lower_deg=_u(rng, 6, 14) if narrow else _u(rng, 12, 28), tilt_deg=_u(rng, -15, 15),
                center_deg=(_u(rng, -6, 6), _u(rng, -6, 6)), lash_darkening=_u(rng, 0.55, 0.9),
                shadow=_u(rng, 0.15, 0.5))


def nir_lights(rng: np.random.Generator) -> tuple[Light, ...]:
    """IR LEDs near the camera: one to several small saturated glints, little diffuse light each."""
    n = int(rng.integers(1, 7))
    return tuple(Light(direction=(_u(rng, -0.35, 0.35), _u(rng, -0.35, 0.35), -1.0), intensity=_u(rng, 0.2, 0.5) / n,
                       specular=255.0, spec_width=_u(rng, 0.01, 0.03)) for _ in range(n))


def nir_appearance(textures: Textures, rng: np.random.Generator, lids: Lids | None = None,
                   lights: tuple[Light, ...] | None = None) -> Appearance:
    """The mono NIR camera around ``textures`` (from a :func:`nir_look`): grayscale, dark pupil, LED glints,
    eyelids, some blur and noise."""
    dark = _u(rng, 6.0, 22.0)
    return Appearance(
        textures=textures,
        pupil_color=(dark, dark, dark),
        ambient=_u(rng, 0.5, 0.75),
        lights=lights if lights is not None else nir_lights(rng),
        level=_u(rng, 0.75, 1.1),
        vignetting=_u(rng, 0.0, 0.45),
        lids=lids if lids is not None else (nir_lids(rng) if rng.random() < 0.9 else None),
        backdrop_depth_mm=_u(rng, 2.0, 6.0),
        contact_shadow=_u(rng, 0.0, 0.3),
        blur_sigma_px=_u(rng, 0.0, 1.2),
        noise_sigma=_u(rng, 1.0, 5.0),
        shot_noise=_u(rng, 0.0, 0.2),
        jpeg_quality=int(rng.integers(60, 95)) if rng.random() < 0.3 else None,
        grayscale=True,
    )

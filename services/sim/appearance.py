"""How a rendered eye looks: textures, lights, shadows, eyelids, distractors and camera artefacts.

Colours are BGR on a 0..255 scale (linear; no gamma). Image-space quantities (shadow bands, distractors) are in
pixels of the rendered image, OpenCV convention (pixel centres at integer coordinates).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from services.sim.errors import SynthError

Color = tuple[float, float, float]

#: BGR base colours of irises, dark brown to light blue
IRIS_COLORS: dict[str, Color] = {
    "dark_brown": (18.0, 28.0, 48.0),
    "brown": (30.0, 55.0, 95.0),
    "hazel": (45.0, 95.0, 120.0),
    "green": (70.0, 120.0, 95.0),
    "grey": (125.0, 120.0, 110.0),
    "blue": (160.0, 120.0, 80.0),
    "light_blue": (200.0, 165.0, 120.0),
}

#: BGR base colours of backdrops
BACKDROP_COLORS: dict[str, Color] = {
    "drape_blue": (150.0, 105.0, 45.0),
    "drape_green": (95.0, 125.0, 60.0),
    "skin_light": (150.0, 175.0, 220.0),
    "skin_medium": (100.0, 135.0, 185.0),
    "skin_dark": (55.0, 75.0, 110.0),
    "grey": (120.0, 120.0, 120.0),
}

BACKDROP_KINDS = ("drape", "skin", "plain", "clutter")
#: backdrops outside the classic randomization: ``surgical`` is a microscope view's plastic/paper drape sheets with
#: folds and sheen (light purple, blue or grey)
EXTRA_BACKDROP_KINDS = ("surgical",)

IRIS_EXTENT = 1.1  # the iris map spans +-1.1 iris radii
SCLERA_EXTENT = 2.0  # the sclera map spans +-2 in stereographic coordinates (127 degrees from the gaze pole)


@dataclass(frozen=True)
class Look:
    """The parameters of one eye's textures (what stays the same from frame to frame)."""

    iris_color: Color = IRIS_COLORS["brown"]
    iris_contrast: float = 0.35  # strength of the radial fibre texture
    collarette: float = 0.25  # brightness change of the collarette ring
    limbal_ring: float = 0.45  # darkening of the iris towards the limbus
    crypts: int = 12  # dark crypts in the iris
    sclera_color: Color = (200.0, 212.0, 228.0)
    veins: int = 25
    vein_strength: float = 0.4
    backdrop: str = "drape"
    backdrop_color: Color = BACKDROP_COLORS["drape_blue"]
    vein_color: Color = (80.0, 80.0, 180.0)
    vessel_branches: int = 0  # branching vessel trees over the whole sclera, up to the limbus (surgical eyes)
    vessel_strength: float = 0.8  # opacity of those vessels
    sclera_blotch: float = 0.0  # patchy redness (0 = none, 1 = patches of the vessel colour)

    def __post_init__(self) -> None:
        kinds = BACKDROP_KINDS + EXTRA_BACKDROP_KINDS
        if self.backdrop not in kinds:
            raise SynthError(f"Look.backdrop must be one of {kinds}, got {self.backdrop!r}")
        if self.vessel_branches < 0 or not (0.0 <= self.sclera_blotch <= 1.0) or not (
                0.0 <= self.vessel_strength <= 1.0):
            raise SynthError("Look.vessel_branches must be >= 0, sclera_blotch and vessel_strength in [0, 1]")
        for name in ("iris_color", "sclera_color", "backdrop_color", "vein_color"):
            _check_color(f"Look.{name}", getattr(self, name))


@dataclass(frozen=True, eq=False)
class Textures:
    """Texture maps, float32 BGR on 0..255.

    - ``iris``: square map of the iris plane in the eye's frame, ``x, y`` in units of the iris radius spanning
      ``[-IRIS_EXTENT, IRIS_EXTENT]`` (texel centres at the ends);
    - ``sclera``: square map of the eyeball's surface in the stereographic projection from the back pole
      (``X, Y = x, y / (1 - z)`` of the unit direction in the eye frame, ``z`` pointing into the eye), spanning
      ``[-SCLERA_EXTENT, SCLERA_EXTENT]``; the gaze pole is at the centre, the equator at radius 1;
    - ``backdrop``: the plane behind the eye (drape, skin, ...), ``backdrop_mm_per_texel`` mm per texel.
    """

    iris: NDArray[np.float32]
    sclera: NDArray[np.float32]
    backdrop: NDArray[np.float32]
    backdrop_mm_per_texel: float


@dataclass(frozen=True)
class Light:
    """A distant light. ``direction`` (camera frame) points from the eye towards the light."""

    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    intensity: float = 0.65
    specular: float = 220.0  # peak brightness added by its corneal reflection (0 = none)
    spec_width: float = 0.03  # angular width of the reflection lobe (rad); larger = bigger, softer highlight
    ring_deg: float = 0.0  # > 0: a ring light, its reflection lobe a ring this far (deg) around ``direction``

    def __post_init__(self) -> None:
        if not (0.0 <= self.ring_deg < 90.0):
            raise SynthError(f"Light.ring_deg must be in [0, 90), got {self.ring_deg}")
        d = np.asarray(self.direction, dtype=np.float64)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-9:
            raise SynthError(f"Light.direction must be a non-zero 3-vector, got {self.direction!r}")
        if self.spec_width <= 0:
            raise SynthError(f"Light.spec_width must be > 0, got {self.spec_width}")


@dataclass(frozen=True)
class ShadowBand:
    """A soft dark band across the image: points at signed distance ``s`` from its centre line
    (``s = (x - (W-1)/2) cos(angle) + (y - (H-1)/2) sin(angle) - offset_px``) are darkened by ``depth`` in the core
    ``|s| < width_px / 2``, fading over ``softness_px``."""

    angle_deg: float
    offset_px: float
    width_px: float
    softness_px: float = 20.0
    depth: float = 0.4

    def __post_init__(self) -> None:
        if self.width_px < 0 or self.softness_px <= 0 or not (0.0 <= self.depth <= 1.0):
            raise SynthError(f"ShadowBand needs width_px >= 0, softness_px > 0, 0 <= depth <= 1: {self}")


@dataclass(frozen=True)
class Disc:
    """A dark disc distractor (a look-alike pupil or iris) in image space."""

    center_px: tuple[float, float]
    radius_px: float
    color: Color = (25.0, 25.0, 28.0)

    def __post_init__(self) -> None:
        if self.radius_px <= 0:
            raise SynthError(f"Disc.radius_px must be > 0, got {self.radius_px}")
        _check_color("Disc.color", self.color)


@dataclass(frozen=True)
class Bar:
    """An instrument-like bar (a capsule from ``p0_px`` to ``p1_px``) in image space, with a shine along it."""

    p0_px: tuple[float, float]
    p1_px: tuple[float, float]
    half_width_px: float
    color: Color = (45.0, 45.0, 50.0)
    shine: float = 60.0
    taper: float = 0.0  # the half width shrinks linearly to ``(1 - taper) * half_width_px`` at ``p1_px`` (a tip)
    grain: float = 0.0  # relative strength of a fibrous brightness texture (cotton, paper; 0 = smooth metal)
    opacity: float = 1.0  # < 1: a translucent sheet (a plastic drape flap)

    def __post_init__(self) -> None:
        if self.half_width_px <= 0 or not (0.0 <= self.taper < 1.0) or self.grain < 0 or not (
                0.0 < self.opacity <= 1.0):
            raise SynthError(f"Bar needs half_width_px > 0, 0 <= taper < 1, grain >= 0, 0 < opacity <= 1: {self}")
        _check_color("Bar.color", self.color)


@dataclass(frozen=True)
class Lids:
    """An eyelid (or speculum) opening, fixed in the head frame.

    A point of the eyeball is seen when its direction from the eyeball centre, in the head's frontal tangent
    plane (``X = x / -z``, ``Y = y / -z`` of the direction in head coordinates, so ``X = tan(azimuth)``, ``Y``
    positive downwards), shifted by ``tan(center_deg)`` and turned by ``tilt_deg``, lies between the upper margin
    ``Y = -tan(upper_deg) (1 - (X / tan(half_width_deg))^2)`` and the lower margin
    ``Y = tan(lower_deg) (1 - (X / tan(half_width_deg))^2)``.
    """

    half_width_deg: float = 55.0
    upper_deg: float = 25.0
    lower_deg: float = 20.0
    tilt_deg: float = 0.0
    center_deg: tuple[float, float] = (0.0, 0.0)
    lash_darkening: float = 0.55  # darkening of the lid margin (lashes)
    shadow: float = 0.35  # darkening of the eye just below the upper lid

    def __post_init__(self) -> None:
        if not (0.0 < self.half_width_deg < 85.0) or not (-80.0 < self.upper_deg < 85.0) or not (
            -80.0 < self.lower_deg < 85.0
        ) or self.upper_deg + self.lower_deg <= 0:
            raise SynthError(f"Lids need 0 < half_width_deg < 85, |upper/lower_deg| < 80 and an opening: {self}")


@dataclass(frozen=True, eq=False)
class Appearance:
    """Everything about a frame's look that is not geometry."""

    textures: Textures
    pupil_color: Color = (14.0, 13.0, 16.0)
    ambient: float = 0.35
    lights: tuple[Light, ...] = (Light(),)
    level: float = 1.0  # global exposure gain
    vignetting: float = 0.15  # darkening at the image corners
    vignetting_exponent: float = 1.0  # falloff ``1 - vignetting * r2 ** exponent`` (r2: squared corner radius)
    shadows: tuple[ShadowBand, ...] = ()
    lids: Lids | None = None
    backdrop_depth_mm: float = 12.0  # backdrop plane this far behind the eyeball centre (head z)
    contact_shadow: float = 0.35  # darkening of the backdrop next to the eyeball
    discs: tuple[Disc, ...] = ()
    bars: tuple[Bar, ...] = ()
    color_gain: Color = (1.0, 1.0, 1.0)  # white balance, per BGR channel
    blur_sigma_px: float = 0.0
    noise_sigma: float = 1.5  # read noise, DN
    shot_noise: float = 0.0  # signal-dependent noise variance per DN of signal
    jpeg_quality: int | None = None
    grayscale: bool = False

    def __post_init__(self) -> None:
        if self.level <= 0 or self.ambient < 0:
            raise SynthError(f"Appearance.level must be > 0 and ambient >= 0, got {self.level}, {self.ambient}")
        if self.blur_sigma_px < 0 or self.noise_sigma < 0 or self.shot_noise < 0:
            raise SynthError("Appearance.blur_sigma_px, noise_sigma and shot_noise must be >= 0")
        if self.jpeg_quality is not None and not (1 <= self.jpeg_quality <= 100):
            raise SynthError(f"Appearance.jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        if not (0.0 <= self.contact_shadow <= 1.0) or not (0.0 <= self.vignetting <= 1.0):
            raise SynthError("Appearance.contact_shadow and vignetting must be in [0, 1]")
        if self.vignetting_exponent <= 0:
            raise SynthError(f"Appearance.vignetting_exponent must be > 0, got {self.vignetting_exponent}")
        _check_color("Appearance.pupil_color", self.pupil_color)


def _check_color(name: str, c: object) -> None:
    a = np.asarray(c, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a < 0):
        raise SynthError(f"{name} must be 3 non-negative BGR numbers, got {c!r}")


def flat_textures(iris: float = 60.0, sclera: float = 200.0, backdrop: float = 230.0) -> Textures:
    """Uniform grey textures (no detail at all)."""

    def flat(v: float) -> NDArray[np.float32]:
        return np.full((32, 32, 3), v, np.float32)

    return Textures(iris=flat(iris), sclera=flat(sclera), backdrop=flat(backdrop), backdrop_mm_per_texel=0.4)


def ideal_appearance(
    iris: float = 60.0, sclera: float = 200.0, backdrop: float = 230.0, **changes: object
) -> Appearance:
    """A measuring look: flat iris (pupil included), sclera and backdrop greys, uniform light, no noise.

    In such a frame a pixel's value ``p`` inside the eyeball tells the iris coverage directly,
    ``(sclera - p) / (sclera - iris)`` (the dark pupillary ruff aside), which tests use to check that the
    rendered limbus is the truth ellipse. ``changes`` override any :class:`Appearance` field.
    """
    base = Appearance(textures=flat_textures(iris, sclera, backdrop), pupil_color=(iris, iris, iris), ambient=1.0,
                      lights=(), vignetting=0.0, noise_sigma=0.0, contact_shadow=0.0)
    return replace(base, **changes)  # type: ignore[arg-type]

"""Named, deterministic scenes: frame index -> camera, camera pose, eye pose and appearance.

Every scene has a static camera at the world origin (world frame = camera frame) and an eye turned by a scenario.
For closed-loop simulation take a frame's :class:`FrameSpec` from :meth:`Scene.spec`, replace its ``T_cam_world``
with the simulated arm's camera pose and call :func:`services.sim.render.render` with it.

The paper's experiments (1920x1080 at about 100 mm, 640x360 at about 50 mm, the eye model turning -30 to +30
degrees about the camera's y axis over 300 frames at 30 Hz, and the same after a 30 degree turn about x) are
``paper1080``, ``paper360`` and ``tilt1080``: a full model eyeball lying on a blue surgical drape (the paper used an
eye model, so no eyelids), lit from above the camera, with a mild lighting drift and a soft shadow crossing it.

The closed-loop arm scenarios (:data:`ARM_SCENARIOS`, :func:`get_arm_scenario`) are scenes too: their world is the
eye rig's frame, with a reference camera at the origin looking along +z at the eye 210 mm away, and the eye turning
about the rig's x axis (the paper's motor axis, "the world x axis"). :class:`ArmScenario` adds where the arm's
camera starts in that frame and, for the step protocol, the :class:`EyeSteps` schedule the arm benchmark measures.
The eye-motion scripts of ``irisnav bench closedloop`` (:data:`EYE_SCRIPTS`: sweeps, saccades, tremor, blinks, a
shadow crossing; :class:`EyeScript`) are closed-loop scenarios on the same rig: ``eye-NAME`` (60 s at 30 frames/s)
or ``eye-NAME@SECONDSs[@FPSfps]``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import cached_property, partial
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from services.common.anatomy import IRIS_RADIUS_MM, LIMBUS_DEPTH_MM, STANDOFF_MM
from services.common.geometry import Intrinsics
from services.common.transforms import rot_x, rot_y, rotation_between
from services.sim.appearance import (
    BACKDROP_COLORS,
    IRIS_COLORS,
    Appearance,
    Bar,
    Disc,
    Lids,
    Light,
    Look,
    ShadowBand,
    Textures,
)
from services.sim.domains import (
    drape_flap,
    instrument,
    microscope_appearance,
    microscope_look,
    nir_appearance,
    nir_look,
    speculum_wires,
    swab,
)
from services.sim.errors import SynthError
from services.sim.model import EyeState
from services.sim.render import render
from services.sim.textures import make_textures
from services.sim.truth import Truth

F64 = NDArray[np.float64]

FPS = 30.0
PAPER_FRAMES = 300
FX_1080 = 1400.0  # focal length (px) of the 1920x1080 camera; other sizes keep its horizontal field of view
FACING = np.array([0.0, 0.0, -1.0])
OVERHEAD_LIGHT = Light(direction=(0.1, -0.5, -1.0), intensity=0.65, specular=230.0, spec_width=0.03)


@dataclass(frozen=True, eq=False)
class FrameSpec:
    """Everything :func:`render` needs for one frame, except the noise rng."""

    camera: Intrinsics
    T_cam_world: F64
    eye: EyeState
    appearance: Appearance


def camera_for(width: int, height: int) -> Intrinsics:
    """An ideal camera of this size with the horizontal field of view of ``FX_1080`` at 1920 px (~69 degrees)."""
    f = FX_1080 * width / 1920.0
    return Intrinsics(width=width, height=height, fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0)


@dataclass(frozen=True, eq=False)
class Scene:
    """A scene: ``gaze(t)``, ``appearance(textures, t, camera)`` for ``t`` in [0, 1] over the frames."""

    name: str
    description: str
    camera: Intrinsics
    eyeball_center_mm: tuple[float, float, float]
    gaze: Callable[[float], F64]
    look: Look
    appearance: Callable[[Textures, float, Intrinsics], Appearance]
    frames: int = PAPER_FRAMES
    fps: float = FPS
    seed: int = 0
    pupil_radius_mm: Callable[[float], float] = field(default=lambda t: 2.0)

    @cached_property
    def textures(self) -> Textures:
        return make_textures(self.look, np.random.default_rng([self.seed, 0x7E47]))

    def time(self, i: int, frames: int | None = None) -> float:
        """The scenario time ``t`` in [0, 1] of frame ``i`` (0 at the first frame, 1 at the last)."""
        n = self.frames if frames is None else frames
        if n < 1:
            raise SynthError(f"frames must be >= 1, got {n}")
        if not (0 <= i < n):
            raise SynthError(f"frame index {i} is outside 0..{n - 1}")
        return i / (n - 1) if n > 1 else 0.5

    def spec(self, i: int, frames: int | None = None) -> FrameSpec:
        t = self.time(i, frames)
        eye = EyeState(
            eyeball_center_mm=np.asarray(self.eyeball_center_mm, dtype=np.float64),
            gaze=self.gaze(t),
            pupil_radius_mm=self.pupil_radius_mm(t),
        )
        return FrameSpec(self.camera, np.eye(4), eye, self.appearance(self.textures, t, self.camera))

    def frame_rng(self, i: int) -> np.random.Generator:
        """The noise generator of frame ``i`` (independent of the other frames, so frames render in any order)."""
        return np.random.default_rng([self.seed, i])

    def render(self, i: int, frames: int | None = None) -> tuple[NDArray[np.uint8], Truth]:
        s = self.spec(i, frames)
        return render(s.camera, s.T_cam_world, s.eye, s.appearance, self.frame_rng(i), frame=i)


# ------------------------------------------------------------------------------------------------- scenarios


def yaw_sweep(tilt_x_deg: float = 0.0, half_range_deg: float = 30.0) -> Callable[[float], F64]:
    """Gaze ``R_y(angle) R_x(tilt) (0, 0, -1)`` with ``angle`` going linearly from -range to +range."""

    def gaze(t: float) -> F64:
        return rot_y(-half_range_deg + 2.0 * half_range_deg * t) @ rot_x(tilt_x_deg) @ FACING

    return gaze


def pitch_sweep(half_range_deg: float = 30.0) -> Callable[[float], F64]:
    """Gaze ``R_x(angle) (0, 0, -1)`` with ``angle`` going linearly from -range to +range."""

    def gaze(t: float) -> F64:
        return rot_x(-half_range_deg + 2.0 * half_range_deg * t) @ FACING

    return gaze


def yaw_angle_deg(t: float, half_range_deg: float = 30.0) -> float:
    """The turn about the camera's y axis of :func:`yaw_sweep` at time ``t``."""
    return -half_range_deg + 2.0 * half_range_deg * t


def figure_eight(center: F64, yaw_deg: float, pitch_deg: float) -> Callable[[float], F64]:
    """Gaze turning in a figure of eight around the direction from the eye to the camera."""
    towards = -center / np.linalg.norm(center)
    base = rotation_between(FACING, towards)

    def gaze(t: float) -> F64:
        yaw = yaw_deg * math.sin(2.0 * math.pi * t)
        pitch = pitch_deg * math.sin(4.0 * math.pi * t)
        return base @ rot_y(yaw) @ rot_x(pitch) @ FACING

    return gaze


def paper_lighting(textures: Textures, t: float, camera: Intrinsics, **overrides: object) -> Appearance:
    """The paper's conditions: a mild drift of the light level and a soft shadow crossing the eye once."""
    scale = camera.width / 1920.0
    shadow = ShadowBand(angle_deg=10.0, offset_px=(-700.0 + 1400.0 * t) * scale, width_px=160.0 * scale,
                        softness_px=70.0 * scale, depth=0.35)
    base = Appearance(
        textures=textures,
        lights=(OVERHEAD_LIGHT,),
        level=1.0 + 0.12 * math.sin(2.0 * math.pi * (1.3 * t + 0.1)),
        shadows=(shadow,),
        noise_sigma=1.5,
    )
    return replace(base, **overrides)  # type: ignore[arg-type]


def _strong_shadow(textures: Textures, t: float, camera: Intrinsics) -> Appearance:
    s = camera.width / 1920.0
    sweep = math.sin(2.0 * math.pi * t)  # sweeps across the eye and back
    bands = (
        ShadowBand(angle_deg=-20.0, offset_px=520.0 * s * sweep, width_px=220.0 * s, softness_px=22.0 * s, depth=0.75),
    )
    return paper_lighting(textures, t, camera, shadows=bands, level=0.9 + 0.25 * math.sin(2.0 * math.pi * 2.0 * t))


def _distractors(textures: Textures, t: float, camera: Intrinsics) -> Appearance:
    s = camera.width / 1280.0
    cx, cy = camera.cx, camera.cy
    discs = (
        Disc((cx - 330.0 * s, cy + 40.0 * s), 52.0 * s, (22.0, 22.0, 26.0)),
        Disc((cx + 360.0 * s, cy - 120.0 * s), 38.0 * s, (30.0, 26.0, 24.0)),
        Disc((cx + 300.0 * s, cy + 190.0 * s), 70.0 * s, (18.0, 20.0, 30.0)),
    )
    wobble = 25.0 * s * math.sin(2.0 * math.pi * t)
    bars = (
        Bar((cx - 420.0 * s, cy - 260.0 * s), (cx - 40.0 * s + wobble, cy - 118.0 * s), 13.0 * s, (50.0, 50.0, 55.0)),
        Bar((cx + 450.0 * s, cy + 330.0 * s), (cx + 60.0 * s, cy + 122.0 * s - wobble), 10.0 * s, (38.0, 40.0, 42.0)),
    )
    return paper_lighting(textures, t, camera, discs=discs, bars=bars)


def _eyelids(textures: Textures, t: float, camera: Intrinsics) -> Appearance:
    lids = Lids(half_width_deg=50.0, upper_deg=21.0, lower_deg=19.0, tilt_deg=4.0)
    return paper_lighting(textures, t, camera, lids=lids, backdrop_depth_mm=4.0)


def _dark_iris(textures: Textures, t: float, camera: Intrinsics) -> Appearance:
    return paper_lighting(textures, t, camera, level=0.55 + 0.08 * math.sin(2.0 * math.pi * t), noise_sigma=2.5,
                          blur_sigma_px=0.6)


def _offcentre(textures: Textures, t: float, camera: Intrinsics) -> Appearance:
    return paper_lighting(textures, t, camera, blur_sigma_px=0.5)


def _point(v: F64) -> tuple[float, float, float]:
    """A 3-vector as the scene's (x, y, z) tuple."""
    return (float(v[0]), float(v[1]), float(v[2]))


def _figure_eight1080(name: str, description: str, center: F64, turn_deg: tuple[float, float], look: Look,
                      appearance: Callable[[Textures, float, Intrinsics], Appearance], seed: int) -> Scene:
    """A 1920x1080 scene whose eyeball sits at ``center`` (mm, off the optical axis), its gaze in a figure of eight
    of ``turn_deg`` (yaw, pitch) around the direction to the camera."""
    return Scene(name, description, camera_for(1920, 1080), _point(center), figure_eight(center, *turn_deg), look,
                 appearance, seed=seed)


def _eyeball_at(distance_mm: float) -> tuple[float, float, float]:
    """Eyeball centre on the optical axis, with the iris ``distance_mm`` from the camera when facing it."""
    return (0.0, 0.0, distance_mm + LIMBUS_DEPTH_MM)


PAPER_LOOK = Look()
OFFCENTRE_CENTER = np.array([38.0, -22.0, 125.0])


def _paper1080() -> Scene:
    return Scene("paper1080", "paper protocol, 1920x1080, iris ~100 mm away, eye turning -30..+30 deg about y",
                 camera_for(1920, 1080), _eyeball_at(100.0), yaw_sweep(), PAPER_LOOK, paper_lighting, seed=1080)


def _paper360() -> Scene:
    return Scene("paper360", "paper protocol, 640x360, iris ~50 mm away, eye turning -30..+30 deg about y",
                 camera_for(640, 360), _eyeball_at(50.0), yaw_sweep(), PAPER_LOOK, paper_lighting, seed=360)


def _tilt1080() -> Scene:
    return Scene("tilt1080", "as paper1080 after a 30 deg turn about the camera x axis (the paper's 3D table)",
                 camera_for(1920, 1080), _eyeball_at(100.0), yaw_sweep(tilt_x_deg=30.0), PAPER_LOOK, paper_lighting,
                 seed=1081)


def _shadow1080() -> Scene:
    return Scene("shadow1080", "strong, sharp-edged dark shadow band sweeping across the eye and back",
                 camera_for(1920, 1080), _eyeball_at(100.0), yaw_sweep(), PAPER_LOOK, _strong_shadow, seed=1082)


def _distractors720() -> Scene:
    look = Look(backdrop="drape", backdrop_color=BACKDROP_COLORS["drape_green"])
    return Scene("distractors720", "1280x720, dark discs and instrument bars around and over the eyeball",
                 camera_for(1280, 720), _eyeball_at(80.0), yaw_sweep(), look, _distractors, seed=720)


def _eyelids720() -> Scene:
    look = Look(iris_color=IRIS_COLORS["hazel"], backdrop="skin", backdrop_color=BACKDROP_COLORS["skin_medium"])
    return Scene("eyelids720", "1280x720, eyelids covering the top and bottom of the limbus, skin around",
                 camera_for(1280, 720), _eyeball_at(80.0), yaw_sweep(), look, _eyelids, seed=721)


def _offcentre1080() -> Scene:
    return _figure_eight1080("offcentre1080", "1920x1080, eye off the optical axis, gaze in a figure of eight up to "
                             "40 deg", OFFCENTRE_CENTER, (36.0, 18.0), Look(iris_color=IRIS_COLORS["blue"]), _offcentre,
                             1083)


def _darkiris720() -> Scene:
    look = Look(iris_color=(12.0, 15.0, 22.0), iris_contrast=0.25, collarette=0.1, limbal_ring=0.3)
    return Scene("darkiris720", "1280x720, a very dark iris (hardly darker than the pupil) in dim, noisy light",
                 camera_for(1280, 720), _eyeball_at(80.0), yaw_sweep(), look, _dark_iris, seed=722,
                 pupil_radius_mm=lambda t: 2.4 + 0.6 * math.sin(2.0 * math.pi * t))


def _arm1080() -> Scene:
    return Scene("arm1080", "closed loop: eye turning -30..+30 deg about the world x axis, camera starting 209 mm "
                 "from the iris (the arm simulator replaces T_cam_world)", camera_for(1920, 1080), _eyeball_at(209.0),
                 pitch_sweep(), PAPER_LOOK, paper_lighting, seed=1084)


# ------------------------------------------------------------------------------------- generality checks
# Scenes that no part of the pipeline was tuned on (the detector trains on random frames, the fit and pose were
# developed on the scenes above): other resolutions, gaze to 40 degrees, a far eye, glare, dim and warm light.


def _warm_two_lights(textures: Textures, t: float, camera: Intrinsics) -> Appearance:
    lights = (Light(direction=(-0.6, -0.3, -1.0), intensity=0.5, specular=200.0, spec_width=0.05),
              Light(direction=(0.5, 0.2, -1.0), intensity=0.3, specular=150.0, spec_width=0.02))
    return paper_lighting(textures, t, camera, lights=lights, level=0.7 + 0.6 * t, color_gain=(0.85, 1.0, 1.15),
                          jpeg_quality=85)


def _dim_noisy(textures: Textures, t: float, camera: Intrinsics) -> Appearance:
    return paper_lighting(textures, t, camera, level=0.6, noise_sigma=3.5, shot_noise=0.15, vignetting=0.4)


def _far_blur(textures: Textures, t: float, camera: Intrinsics) -> Appearance:
    return paper_lighting(textures, t, camera, blur_sigma_px=0.9, noise_sigma=2.0)


def _glare(textures: Textures, t: float, camera: Intrinsics) -> Appearance:
    s = camera.width / 1920.0
    lights = tuple(Light(direction=d, intensity=0.45, specular=255.0, spec_width=0.08)
                   for d in ((0.0, -0.4, -1.0), (0.35, 0.1, -1.0), (-0.3, 0.25, -1.0)))
    band = ShadowBand(angle_deg=55.0, offset_px=(-500.0 + 1000.0 * t) * s, width_px=120.0 * s, softness_px=8.0 * s,
                      depth=0.6)
    return paper_lighting(textures, t, camera, lights=lights, level=1.35, shadows=(band,))


def _lids_shadow(textures: Textures, t: float, camera: Intrinsics) -> Appearance:
    lids = Lids(half_width_deg=48.0, upper_deg=16.0, lower_deg=22.0, tilt_deg=-8.0, lash_darkening=0.7, shadow=0.4)
    return replace(_strong_shadow(textures, t, camera), lids=lids, backdrop_depth_mm=4.0)


FAR_CENTER = np.array([-20.0, 12.0, 260.0 + LIMBUS_DEPTH_MM])
LIDS_CENTER = np.array([-30.0, 18.0, 118.0])


def _yaw40_960() -> Scene:
    look = Look(iris_color=IRIS_COLORS["dark_brown"], backdrop="skin", backdrop_color=BACKDROP_COLORS["skin_dark"])
    return Scene("yaw40_960", "check: 960x540, eye turning -40..+40 deg about y, dark brown iris on dark skin, two "
                 "warm lights brightening over the clip, JPEG", camera_for(960, 540), _eyeball_at(90.0),
                 yaw_sweep(half_range_deg=40.0), look, _warm_two_lights, seed=960)


def _pitch40_1280() -> Scene:
    look = Look(iris_color=IRIS_COLORS["green"], backdrop="drape", backdrop_color=BACKDROP_COLORS["drape_green"])
    return Scene("pitch40_1280", "check: 1280x720, eye turning -40..+40 deg about x (up and down), dim noisy light",
                 camera_for(1280, 720), _eyeball_at(85.0), pitch_sweep(half_range_deg=40.0), look, _dim_noisy,
                 seed=1280)


def _far1080() -> Scene:
    return _figure_eight1080("far1080", "check: 1920x1080, a far, off-axis eye (iris ~60 px across), slightly "
                             "blurred", FAR_CENTER, (30.0, 15.0), Look(iris_color=IRIS_COLORS["light_blue"]), _far_blur,
                             1085)


def _glare720() -> Scene:
    look = Look(iris_color=IRIS_COLORS["grey"], backdrop="plain", backdrop_color=BACKDROP_COLORS["grey"])
    return Scene("glare720", "check: 1280x720, over-exposed with three large corneal reflections and a sharp "
                 "shadow crossing", camera_for(1280, 720), _eyeball_at(80.0), yaw_sweep(), look, _glare, seed=723)


def _lidsoff1080() -> Scene:
    look = Look(iris_color=IRIS_COLORS["hazel"], backdrop="skin", backdrop_color=BACKDROP_COLORS["skin_light"])
    return _figure_eight1080("lidsoff1080", "check: 1920x1080, off-axis eye behind tilted eyelids with a strong "
                             "shadow sweeping across", LIDS_CENTER, (30.0, 12.0), look, _lids_shadow, 1086)


# ------------------------------------------------------------------------------------------- other domains
# The surgical microscope and mono NIR eye cameras (services.sim.domains): what the detector meets on real data.

SURGERY_CENTER = np.array([6.0, -4.0, 51.0 + LIMBUS_DEPTH_MM])  # iris ~324 px (30 % of 1080) across at fx 1400
SURGERY_PUPIL_MM = 0.65 * IRIS_RADIUS_MM  # dilated


def _surgery_appearance(seed: int, look: Look) -> Callable[[Textures, float, Intrinsics], Appearance]:
    """The microscope look with fixed props around the (nearly still) iris: a drape flap over the top of the limbus,
    the speculum, a swab below the iris and a knife at the limbus, whose tips wobble a little."""

    def appearance(textures: Textures, t: float, camera: Intrinsics) -> Appearance:
        uv = camera.project(SURGERY_CENTER[None, :] - np.array([[0.0, 0.0, LIMBUS_DEPTH_MM]]))[0]
        c = (float(uv[0]), float(uv[1]))
        r_px = camera.fx * IRIS_RADIUS_MM / 51.0
        scale = float(min(camera.width, camera.height))
        rng = np.random.default_rng([seed, 1])
        wobble = 0.04 * r_px * math.sin(2.0 * math.pi * t)
        flap = drape_flap(np.random.default_rng([seed, 2]), c, r_px, look, angle=-1.65, edge=0.55)
        props = (flap, *speculum_wires(np.random.default_rng([seed, 3]), c, r_px, 0.0, scale),
                 *swab(np.random.default_rng([seed, 4]), (c[0] - 0.3 * r_px, c[1] + 1.45 * r_px + wobble), 2.6, scale),
                 *instrument(np.random.default_rng([seed, 5]), (c[0] + 0.75 * r_px + wobble, c[1] + 0.8 * r_px), 0.35,
                             scale))
        app = microscope_appearance(textures, rng, props, lids=Lids(half_width_deg=62.0, upper_deg=40.0,
                                                                     lower_deg=48.0, tilt_deg=-6.0,
                                                                     lash_darkening=0.3, shadow=0.3))
        return replace(app, level=1.12, noise_sigma=2.0, jpeg_quality=None)

    return appearance


def _surgery1080() -> Scene:
    seed = 1087

    def gaze(t: float) -> F64:  # looking up a little, a slow small drift (the eye barely moves under surgery)
        base = rotation_between(FACING, -SURGERY_CENTER / np.linalg.norm(SURGERY_CENTER))
        return base @ rot_x(12.0 + 1.5 * math.sin(4.0 * math.pi * t)) @ rot_y(3.0 * math.sin(2.0 * math.pi * t)) \
            @ FACING

    look = microscope_look(np.random.default_rng([seed, 0]))
    return Scene("surgery1080", "1920x1080 surgical microscope view: dilated pupil, red vessel-rich sclera inside a "
                 "speculum, drape, swab and knife over the limbus, ring and spot reflections, vignetting; iris ~30 "
                 "% of the frame height, slow small eye motion", camera_for(1920, 1080),
                 _point(SURGERY_CENTER), gaze,
                 look, _surgery_appearance(seed, look), seed=seed,
                 pupil_radius_mm=lambda t: SURGERY_PUPIL_MM + 0.1 * math.sin(2.0 * math.pi * t))


NIR_CENTER = np.array([3.0, -2.0, 34.0 + LIMBUS_DEPTH_MM])  # iris ~100 px across at fx 280


def _nir_appearance(seed: int) -> Callable[[Textures, float, Intrinsics], Appearance]:
    lids = Lids(half_width_deg=52.0, upper_deg=22.0, lower_deg=24.0, tilt_deg=6.0, lash_darkening=0.75, shadow=0.35)
    lights = tuple(Light(direction=d, intensity=0.12, specular=255.0, spec_width=0.02)
                   for d in ((0.25, 0.15, -1.0), (-0.2, 0.2, -1.0), (0.05, -0.25, -1.0)))

    def appearance(textures: Textures, t: float, camera: Intrinsics) -> Appearance:
        app = nir_appearance(textures, np.random.default_rng([seed, 1]), lids=lids, lights=lights)
        return replace(app, level=0.95 + 0.05 * math.sin(2.0 * math.pi * t), blur_sigma_px=0.6, noise_sigma=3.0,
                       shot_noise=0.1, jpeg_quality=None)

    return appearance


def _nir384() -> Scene:
    seed = 384
    base = rotation_between(FACING, -NIR_CENTER / np.linalg.norm(NIR_CENTER)) @ rot_y(12.0) @ rot_x(-8.0)

    def gaze(t: float) -> F64:  # an eye camera below and beside the eye: off-axis, the eye looking around
        return base @ rot_y(14.0 * math.sin(2.0 * math.pi * t)) @ rot_x(8.0 * math.sin(4.0 * math.pi * t)) @ FACING

    return Scene("nir384", "384x288 mono NIR eye camera: grey textured iris brighter than in visible light, dark "
                 "pupil, weak sclera contrast, bright skin, dark lashes, LED glints, off-axis view, eyelids over the "
                 "limbus", camera_for(384, 288), _point(NIR_CENTER), gaze,
                 nir_look(np.random.default_rng([seed, 0])), _nir_appearance(seed), seed=seed,
                 pupil_radius_mm=lambda t: 2.6 + 0.4 * math.sin(2.0 * math.pi * t))


NIR_IRIS_FX = 1600.0  # an iris camera's long lens
NIR_IRIS_CENTER = np.array([1.5, 0.8, NIR_IRIS_FX * IRIS_RADIUS_MM / 110.0 + LIMBUS_DEPTH_MM])  # iris ~220 px across


def _niriris640() -> Scene:
    seed = 640
    base = rotation_between(FACING, -NIR_IRIS_CENTER / np.linalg.norm(NIR_IRIS_CENTER))
    lids = Lids(half_width_deg=50.0, upper_deg=17.0, lower_deg=24.0, tilt_deg=-3.0, lash_darkening=0.8, shadow=0.35)
    lights = tuple(Light(direction=d, intensity=0.12, specular=255.0, spec_width=0.015)
                   for d in ((0.12, 0.05, -1.0), (-0.12, 0.05, -1.0)))

    def appearance(textures: Textures, t: float, camera: Intrinsics) -> Appearance:
        app = nir_appearance(textures, np.random.default_rng([seed, 1]), lids=lids, lights=lights)
        return replace(app, level=0.9 + 0.05 * math.sin(2.0 * math.pi * t), blur_sigma_px=0.9, noise_sigma=2.5,
                       shot_noise=0.1, jpeg_quality=None)

    def gaze(t: float) -> F64:  # an enrolment still: the eye near the camera's axis, small fixation shifts
        return base @ rot_y(6.0 * math.sin(2.0 * math.pi * t)) @ rot_x(4.0 * math.sin(4.0 * math.pi * t)) @ FACING

    camera = Intrinsics(width=640, height=480, fx=NIR_IRIS_FX, fy=NIR_IRIS_FX, cx=319.5, cy=239.5)
    return Scene("niriris640", "640x480 NIR iris camera (enrolment stills): the iris ~220 px across, two LED glints "
                 "by the pupil, lids over the top and bottom of the limbus, near the camera's axis",
                 camera, _point(NIR_IRIS_CENTER), gaze, nir_look(np.random.default_rng([seed, 0])), appearance,
                 seed=seed, pupil_radius_mm=lambda t: 2.2 + 0.5 * math.sin(2.0 * math.pi * t))


# ------------------------------------------------------------------------------------- closed-loop arm scenarios

ARM_FPS = 20.0
ARM_STANDOFF_MM = STANDOFF_MM  # the arm holds the camera at the stand-off
#: 640x480 with a long lens: the iris is ~84 px across at the 210 mm stand-off (see ``arm_camera``)
ARM_FX = 1500.0


def arm_camera() -> Intrinsics:
    """The arm scenarios' camera: small frames (cheap to render, send and detect at 20 frames/s on two cores) with
    a focal length that keeps the iris ~84 px across at 210 mm, as large as in the paper's 1080p protocol."""
    return Intrinsics(width=640, height=480, fx=ARM_FX, fy=ARM_FX, cx=319.5, cy=239.5)


def smoothstep(u: float) -> float:
    u = min(1.0, max(0.0, u))
    return u * u * (3.0 - 2.0 * u)


@dataclass(frozen=True)
class Step:
    """One step of :class:`EyeSteps`: the eye ramps from ``from_deg`` to ``eye_deg`` over ``[start_s, ramp_end_s]``
    and holds until ``end_s`` (scenario seconds)."""

    eye_deg: float
    from_deg: float
    start_s: float
    ramp_end_s: float
    end_s: float


@dataclass(frozen=True)
class EyeSteps:
    """The paper's protocol: the eye's turn about the world x axis, held at each angle of ``angles_deg`` in turn.

    The eye rests at ``start_deg`` for ``acquire_s`` (the arm acquires it), then for every angle ramps there at
    ``ramp_deg_s`` on average (a smoothstep, like a motor; an instant jump of 10 degrees would move the arm's target
    by ~38 mm, which the arm refuses as a jump) and holds for ``hold_s``.
    """

    angles_deg: tuple[float, ...]
    hold_s: float
    acquire_s: float = 3.0
    ramp_deg_s: float = 20.0
    start_deg: float = 0.0

    def __post_init__(self) -> None:
        if not self.angles_deg:
            raise SynthError("EyeSteps.angles_deg is empty")
        if self.hold_s <= 0 or self.acquire_s < 0 or self.ramp_deg_s <= 0:
            raise SynthError(f"EyeSteps needs hold_s > 0, acquire_s >= 0, ramp_deg_s > 0: {self}")

    def steps(self) -> list[Step]:
        out, t, prev = [], self.acquire_s, self.start_deg
        for angle in self.angles_deg:
            ramp = abs(angle - prev) / self.ramp_deg_s
            out.append(Step(angle, prev, t, t + ramp, t + ramp + self.hold_s))
            t, prev = t + ramp + self.hold_s, angle
        return out

    @property
    def duration_s(self) -> float:
        return self.steps()[-1].end_s

    def angle_at(self, t_s: float) -> float:
        angle = self.start_deg
        for s in self.steps():
            if t_s < s.start_s:
                break
            angle = s.from_deg + (s.eye_deg - s.from_deg) * smoothstep(
                (t_s - s.start_s) / max(s.ramp_end_s - s.start_s, 1e-9))
        return angle


@dataclass(frozen=True)
class EyeSweep:
    """The continuous version: ``amplitude_deg * sin(2 pi (t - acquire_s) / period_s)`` after a rest at 0."""

    amplitude_deg: float
    period_s: float
    cycles: int = 2
    acquire_s: float = 3.0

    def __post_init__(self) -> None:
        if self.period_s <= 0 or self.cycles < 1 or self.acquire_s < 0:
            raise SynthError(f"EyeSweep needs period_s > 0, cycles >= 1, acquire_s >= 0: {self}")

    @property
    def duration_s(self) -> float:
        return self.acquire_s + self.cycles * self.period_s

    def angle_at(self, t_s: float) -> float:
        if t_s <= self.acquire_s:
            return 0.0
        return self.amplitude_deg * math.sin(2.0 * math.pi * (t_s - self.acquire_s) / self.period_s)


@dataclass(frozen=True, eq=False)
class ArmScenario:
    """A closed-loop scene: the eye rig (``scene``'s world frame), where the arm's camera starts in it, and the
    eye's motion. Frame ``i`` is at scenario time ``i / scene.fps`` seconds.

    The arm's camera starts ``camera_start_view_deg`` around the eye (about the rig's x axis, through the eyeball
    centre) from the reference camera, and ``camera_start_offset_mm`` off that in its own frame: an oblique view
    with the eye near the image centre, so the arm has to move (and turn) to face it. Only the optical axis
    counts (the arm's camera keeps its own roll).
    """

    scene: Scene
    motion: EyeSteps | EyeSweep | EyeScript | None
    camera_start_view_deg: float = 8.0
    camera_start_offset_mm: tuple[float, float, float] = (5.0, -4.0, -15.0)
    standoff_mm: float = ARM_STANDOFF_MM

    def T_world_camera_start(self) -> F64:
        """The arm's initial camera pose in the rig frame (camera -> rig)."""
        E = np.asarray(self.scene.eyeball_center_mm, dtype=np.float64)
        R = rot_x(self.camera_start_view_deg)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = E + R @ (np.asarray(self.camera_start_offset_mm, dtype=np.float64) - E)
        return T

    def eye_deg(self, i: int) -> float:
        """The eye's turn about the rig's x axis in frame ``i`` (from the rendered gaze)."""
        g = self.scene.spec(i).eye.gaze
        return math.degrees(math.atan2(float(g[1]), float(-g[2])))


def _arm_scene(name: str, description: str, motion: EyeSteps | EyeSweep, seed: int) -> Scene:
    frames = round(motion.duration_s * ARM_FPS) + 1
    span_s = (frames - 1) / ARM_FPS

    def gaze(t: float) -> F64:
        return rot_x(motion.angle_at(t * span_s)) @ FACING

    return Scene(name, description, arm_camera(), _eyeball_at(ARM_STANDOFF_MM), gaze, PAPER_LOOK, paper_lighting,
                 frames=frames, fps=ARM_FPS, seed=seed)


PAPER_ARM_ANGLES = (-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0)


def _arm640steps() -> ArmScenario:
    motion = EyeSteps(PAPER_ARM_ANGLES, hold_s=4.5, acquire_s=4.0)
    return ArmScenario(_arm_scene("arm640steps", "closed loop, the paper's arm protocol: eye turned about the world "
                                  "x axis to -30..+30 deg, held at 10 deg steps, 640x480", motion, 640), motion)


def _arm640short() -> ArmScenario:
    motion = EyeSteps((10.0, -10.0), hold_s=3.5, acquire_s=3.0)
    return ArmScenario(_arm_scene("arm640short", "closed loop, short: eye held at 0, +10 and -10 deg about the world "
                                  "x axis, 640x480 (tests)", motion, 641), motion)


def _arm640sweep() -> ArmScenario:
    motion = EyeSweep(amplitude_deg=30.0, period_s=20.0, cycles=2)
    return ArmScenario(_arm_scene("arm640sweep", "closed loop, continuous: eye swinging -30..+30 deg about the world "
                                  "x axis (20 s period, loops seamlessly), 640x480", motion, 642), motion)


# ------------------------------------------------------------------------- closed-loop eye-motion scripts
# What ``irisnav bench closedloop`` plays on the arm scenarios' rig: named eye movements (turns about the rig's x
# axis, as in arm640*, and about its y axis), blinks and shadows, each with a fixed seed. ``eye-NAME`` is a script
# at its default length and frame rate; ``eye-NAME@SECONDSs`` and ``eye-NAME@SECONDSs@FPSfps`` another (the
# scenario name capture's ``synthetic-arm:`` is given).

SCRIPT_FPS = 30.0
SCRIPT_SECONDS = 60.0
#: the eye rests this long at the start of every script while the arm acquires it
SCRIPT_ACQUIRE_S = 4.0
#: peak speed of a minimum-jerk move over its mean speed
MIN_JERK_PEAK = 1.875


def min_jerk(u: float) -> float:
    """The minimum-jerk profile from 0 to 1 over ``u`` in [0, 1] (zero speed and acceleration at both ends)."""
    u = min(1.0, max(0.0, u))
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def script_gaze(x_deg: float, y_deg: float) -> F64:
    """The gaze after turning the eye by ``x_deg`` about the rig's x axis, then ``y_deg`` about its y axis."""
    return rot_y(y_deg) @ rot_x(x_deg) @ FACING


def gaze_angle_deg(a: tuple[float, float], b: tuple[float, float]) -> float:
    """The angle between the gazes of two (x_deg, y_deg) turns."""
    c = float(np.dot(script_gaze(*a), script_gaze(*b)))
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


@dataclass(frozen=True)
class Move:
    """A minimum-jerk turn of the eye to ``x_deg`` (about the rig's x axis) and ``y_deg`` (about its y axis), from
    ``start_s`` for ``duration_s`` scenario seconds."""

    start_s: float
    duration_s: float
    x_deg: float
    y_deg: float

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s


@dataclass(frozen=True)
class Wave:
    """``amplitude_deg * sin(2 pi (t - start_s) / period_s)`` about the rig's ``axis`` for ``cycles`` whole periods
    from ``start_s`` (0 outside them: it starts and ends at rest), added to the moves."""

    axis: Literal["x", "y"]
    amplitude_deg: float
    period_s: float
    start_s: float
    cycles: int = 1

    @property
    def end_s(self) -> float:
        return self.start_s + self.cycles * self.period_s

    def at(self, t_s: float) -> float:
        if not self.start_s <= t_s <= self.end_s:
            return 0.0
        return self.amplitude_deg * math.sin(2.0 * math.pi * (t_s - self.start_s) / self.period_s)


@dataclass(frozen=True)
class Blink:
    """The upper lid closing over ``close_s`` from ``start_s``, shut for ``shut_s``, reopening over ``open_s``."""

    start_s: float
    close_s: float = 0.09
    shut_s: float = 0.06
    open_s: float = 0.15

    @property
    def end_s(self) -> float:
        return self.start_s + self.close_s + self.shut_s + self.open_s

    def closure(self, t_s: float) -> float:
        """0 open .. 1 shut at ``t_s``."""
        u = t_s - self.start_s
        if u <= 0.0 or t_s >= self.end_s:
            return 0.0
        if u < self.close_s:
            return smoothstep(u / self.close_s)
        if u < self.close_s + self.shut_s:
            return 1.0
        return 1.0 - smoothstep((u - self.close_s - self.shut_s) / self.open_s)


@dataclass(frozen=True)
class Crossing:
    """A shadow band crossing the whole image over ``[start_s, start_s + duration_s]``: its centre line (at
    ``angle_deg``, see :class:`ShadowBand`) moves from one side to the other (``reverse``: the other way)."""

    start_s: float
    duration_s: float
    angle_deg: float
    reverse: bool = False

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def progress(self, t_s: float) -> float | None:
        """How far across (0..1) at ``t_s``, None outside the crossing."""
        if not self.start_s <= t_s <= self.end_s:
            return None
        u = (t_s - self.start_s) / self.duration_s
        return 1.0 - u if self.reverse else u


@dataclass(frozen=True)
class EyeScript:
    """A scripted eye (scenario seconds): at rest at ``start_deg`` (x, y turn), then the ``moves`` in order (each
    from where the eye is), with the ``waves`` (sweeps, tremor) added on top; ``blinks`` close the lids and
    ``crossings`` pass shadows over the eye. For the first ``acquire_s`` the eye rests (the arm acquires it)."""

    name: str
    duration_s: float
    moves: tuple[Move, ...] = ()
    waves: tuple[Wave, ...] = ()
    blinks: tuple[Blink, ...] = ()
    crossings: tuple[Crossing, ...] = ()
    acquire_s: float = SCRIPT_ACQUIRE_S
    start_deg: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not (self.duration_s > 0 and 0 <= self.acquire_s < self.duration_s):
            raise SynthError(f"EyeScript {self.name} needs duration_s > acquire_s >= 0: {self.duration_s}, "
                             f"{self.acquire_s}")
        end = 0.0
        for m in self.moves:
            if m.duration_s <= 0 or m.start_s < end:
                raise SynthError(f"EyeScript {self.name}: moves must have durations > 0 and not overlap: {m}")
            end = m.end_s
        events: tuple[Move | Wave | Blink | Crossing, ...] = (*self.moves, *self.waves, *self.blinks, *self.crossings)
        late = [e for e in events if e.end_s > self.duration_s + 1e-9]
        if late:
            raise SynthError(f"EyeScript {self.name}: {late[0]} ends after the script ({self.duration_s:g} s)")

    def angles_at(self, t_s: float) -> tuple[float, float]:
        """The eye's (x, y) turn in degrees at ``t_s``."""
        x, y = self.start_deg
        for m in self.moves:
            if t_s <= m.start_s:
                break
            u = min_jerk((t_s - m.start_s) / m.duration_s)
            x, y = x + (m.x_deg - x) * u, y + (m.y_deg - y) * u
        for w in self.waves:
            if w.axis == "x":
                x += w.at(t_s)
            else:
                y += w.at(t_s)
        return x, y

    def angle_at(self, t_s: float) -> float:
        """The turn about the rig's x axis (as :class:`EyeSteps` and :class:`EyeSweep` give it)."""
        return self.angles_at(t_s)[0]

    def gaze_at(self, t_s: float) -> F64:
        return script_gaze(*self.angles_at(t_s))

    def lid_closure(self, t_s: float) -> float:
        """0 (open) .. 1 (shut)."""
        return max((b.closure(t_s) for b in self.blinks), default=0.0)


def _fixations(rng: np.random.Generator, start_s: float, end_s: float, low_s: float, high_s: float) -> list[float]:
    """Times from ``start_s`` on, ``low_s``..``high_s`` apart, up to ``end_s``."""
    out, t = [], start_s + float(rng.uniform(low_s, high_s))
    while t < end_s:
        out.append(t)
        t += float(rng.uniform(low_s, high_s))
    return out


#: the sweeps: +-30 deg at a peak of 10 deg/s
SWEEP_AMPLITUDE_DEG = 30.0
SWEEP_PERIOD_S = 2.0 * math.pi * SWEEP_AMPLITUDE_DEG / 10.0


def sweep_script(duration_s: float, seed: int) -> EyeScript:
    """slow sinusoidal sweeps of +-30 deg (10 deg/s at the centre, 18.8 s a sweep), about the rig's x axis, then
    its y axis, in turn, as many as fit; then rest to the end"""
    del seed  # nothing random
    n = max(1, math.floor((duration_s - SCRIPT_ACQUIRE_S - 1.0) / SWEEP_PERIOD_S))
    waves = tuple(Wave("x" if k % 2 == 0 else "y", SWEEP_AMPLITUDE_DEG, SWEEP_PERIOD_S,
                       SCRIPT_ACQUIRE_S + k * SWEEP_PERIOD_S) for k in range(n))
    return EyeScript("sweep", max(duration_s, waves[-1].end_s + 1.0), waves=waves)


#: saccades: amplitude, peak speed, fixation and the box the eye stays in (deg about x and y)
SACCADE_DEG = (10.0, 20.0)
SACCADE_PEAK_DEG_S = (300.0, 500.0)
SACCADE_FIXATION_S = (1.0, 2.0)
SACCADE_BOX_DEG = 20.0


def _saccade_target(rng: np.random.Generator, pos: tuple[float, float]) -> tuple[float, float]:
    """A point 10-20 deg (gaze angle) from ``pos`` in a random direction, inside the box."""
    for _ in range(200):
        amp, theta = float(rng.uniform(*SACCADE_DEG)), float(rng.uniform(0.0, 2.0 * math.pi))
        to = (pos[0] + amp * math.cos(theta), pos[1] + amp * math.sin(theta))
        if max(abs(to[0]), abs(to[1])) <= SACCADE_BOX_DEG and \
                SACCADE_DEG[0] <= gaze_angle_deg(pos, to) <= SACCADE_DEG[1]:
            return to
    raise SynthError(f"no saccade target from {pos}")  # pragma: no cover - the box always has room


def saccade_script(duration_s: float, seed: int) -> EyeScript:
    """saccade-like jumps of 10-20 deg in random directions (the eye within +-20 deg about x and y), each a
    minimum-jerk movement peaking at 300-500 deg/s (40-120 ms), then a fixation of 1-2 s"""
    rng = np.random.default_rng([seed, 0x5ACC])
    duration_s = max(duration_s, SCRIPT_ACQUIRE_S + 4.0)
    moves: list[Move] = []
    pos, t = (0.0, 0.0), SCRIPT_ACQUIRE_S
    while True:
        to = _saccade_target(rng, pos)
        move_s = MIN_JERK_PEAK * gaze_angle_deg(pos, to) / float(rng.uniform(*SACCADE_PEAK_DEG_S))
        if t + move_s + SACCADE_FIXATION_S[0] > duration_s:
            break
        moves.append(Move(t, move_s, *to))
        pos, t = to, t + move_s + float(rng.uniform(*SACCADE_FIXATION_S))
    return EyeScript("saccades", duration_s, moves=tuple(moves))


TREMOR_FIXATION_DEG = (6.0, -4.0)
#: ocular drift and tremor: (axis, amplitude deg, period s); their speeds add up to < 1.5 deg/s
TREMOR_WAVES: tuple[tuple[Literal["x", "y"], float, float], ...] = (("x", 0.1, 1.4), ("y", 0.08, 0.75))
MICROSACCADE_DEG = (0.1, 0.5)
MICROSACCADE_S = 0.025
MICROSACCADE_EVERY_S = (1.0, 2.5)


def tremor_script(duration_s: float, seed: int) -> EyeScript:
    """fixation with tremor: a slow turn to (6, -4) deg, then drift and tremor (0.1 and 0.08 deg sines) and
    microsaccades of 0.1-0.5 deg (25 ms) every 1-2.5 s, back towards the fixation point"""
    rng = np.random.default_rng([seed, 0x7EE])
    duration_s = max(duration_s, SCRIPT_ACQUIRE_S + 6.0)
    settle_s = SCRIPT_ACQUIRE_S + 2.0
    moves = [Move(SCRIPT_ACQUIRE_S, 2.0, *TREMOR_FIXATION_DEG)]
    pos = TREMOR_FIXATION_DEG
    for t in _fixations(rng, settle_s + 1.0, duration_s - MICROSACCADE_S - 0.5, *MICROSACCADE_EVERY_S):
        amp, theta = float(rng.uniform(*MICROSACCADE_DEG)), float(rng.uniform(0.0, 2.0 * math.pi))
        off = (pos[0] - TREMOR_FIXATION_DEG[0], pos[1] - TREMOR_FIXATION_DEG[1])
        if math.hypot(*off) > 0.3:  # wandered off: back towards the fixation point
            theta = math.atan2(-off[1], -off[0]) + float(rng.uniform(-0.5, 0.5))
        pos = (pos[0] + amp * math.cos(theta), pos[1] + amp * math.sin(theta))
        moves.append(Move(t, MICROSACCADE_S, *pos))
    span = duration_s - settle_s - 0.5
    waves = tuple(Wave(axis, amp, period, settle_s, max(1, math.floor(span / period)))
                  for axis, amp, period in TREMOR_WAVES)
    return EyeScript("tremor", duration_s, moves=tuple(moves), waves=waves)


BLINK_FIXATION_DEG = (-5.0, 3.0)
BLINK_EVERY_S = (3.0, 5.0)
#: the blink script's lids, open: the whole limbus in view at its fixation
BLINK_LIDS = Lids(half_width_deg=58.0, upper_deg=38.0, lower_deg=36.0, lash_darkening=0.55, shadow=0.3)
BLINK_LOOK = Look(backdrop="skin", backdrop_color=BACKDROP_COLORS["skin_medium"])
#: the opening left when shut (deg)
LIDS_SHUT_DEG = 0.5


def blink_script(duration_s: float, seed: int) -> EyeScript:
    """fixation at (-5, 3) deg after a slow turn, blinking every 3-5 s: the upper lid closes over 90 ms, stays shut
    60 ms and reopens over 150 ms"""
    rng = np.random.default_rng([seed, 0xB11])
    duration_s = max(duration_s, SCRIPT_ACQUIRE_S + 6.0)
    start = SCRIPT_ACQUIRE_S + 2.0
    blinks = tuple(Blink(t) for t in _fixations(rng, start, duration_s - 1.0, *BLINK_EVERY_S))
    return EyeScript("blink", duration_s, moves=(Move(SCRIPT_ACQUIRE_S, 2.0, *BLINK_FIXATION_DEG),), blinks=blinks)


def lids_at(lids: Lids, closure: float) -> Lids:
    """``lids`` with the upper margin lowered by ``closure`` (0 open .. 1 shut) towards the lower one."""
    shut = -lids.lower_deg + LIDS_SHUT_DEG
    return replace(lids, upper_deg=lids.upper_deg + (shut - lids.upper_deg) * closure)


SHADOW_HOLD_S = 4.0
SHADOW_TURN_DEG_S = 5.0  # mean speed of the turns between holds
SHADOW_RANGE_DEG = (12.0, 6.0)
SHADOW_CROSS_S = 2.5
SHADOW_EVERY_S = 3.5
#: the band, in pixels of the 640-wide arm camera (the iris is ~84 px across)
SHADOW_BAND = ShadowBand(angle_deg=0.0, offset_px=0.0, width_px=110.0, softness_px=18.0, depth=0.7)


def shadow_script(duration_s: float, seed: int) -> EyeScript:
    """sharp-edged shadow bands (70 % dark, 110 px wide) crossing the image one after another (2.5 s each, every
    3.5 s, at random angles) while the eye holds for 4 s and turns slowly (5 deg/s) to the next point within
    +-12 deg about x and +-6 about y"""
    rng = np.random.default_rng([seed, 0x5AD])
    duration_s = max(duration_s, SCRIPT_ACQUIRE_S + SHADOW_CROSS_S + 2.0)
    moves: list[Move] = []
    pos, t = (0.0, 0.0), SCRIPT_ACQUIRE_S + SHADOW_HOLD_S
    while True:
        to = (float(rng.uniform(-1.0, 1.0)) * SHADOW_RANGE_DEG[0], float(rng.uniform(-1.0, 1.0)) * SHADOW_RANGE_DEG[1])
        move_s = max(0.5, gaze_angle_deg(pos, to) / SHADOW_TURN_DEG_S)
        if t + move_s + 1.0 > duration_s:
            break
        moves.append(Move(t, move_s, *to))
        pos, t = to, t + move_s + SHADOW_HOLD_S
    crossings: list[Crossing] = []
    t = SCRIPT_ACQUIRE_S
    while t + SHADOW_CROSS_S <= duration_s:
        crossings.append(Crossing(t, SHADOW_CROSS_S, float(rng.uniform(-80.0, 80.0)), bool(rng.integers(2))))
        t += SHADOW_EVERY_S
    return EyeScript("shadow", duration_s, moves=tuple(moves), crossings=tuple(crossings))


def crossing_band(c: Crossing, u: float, camera: Intrinsics) -> ShadowBand:
    """The band of crossing ``c`` at progress ``u``: from beyond one image corner to beyond the opposite one."""
    s = camera.width / 640.0
    reach = 0.5 * math.hypot(camera.width, camera.height) + s * (SHADOW_BAND.width_px / 2 + SHADOW_BAND.softness_px)
    return replace(SHADOW_BAND, angle_deg=c.angle_deg, offset_px=-reach + 2.0 * reach * u,
                   width_px=s * SHADOW_BAND.width_px, softness_px=s * SHADOW_BAND.softness_px)


#: the scripts: name -> (builder(duration_s, seed), seed)
EYE_SCRIPTS: dict[str, tuple[Callable[[float, int], EyeScript], int]] = {
    "sweep": (sweep_script, 650),
    "saccades": (saccade_script, 651),
    "tremor": (tremor_script, 652),
    "blink": (blink_script, 653),
    "shadow": (shadow_script, 654),
}
SCRIPT_PREFIX = "eye-"
_SCRIPT_NAME = re.compile(r"^eye-(?P<script>[a-z]+)(?:@(?P<seconds>\d+(?:\.\d+)?)s)?(?:@(?P<fps>\d+(?:\.\d+)?)fps)?$")
MAX_SCRIPT_SECONDS = 3600.0
MAX_SCRIPT_FPS = 240.0


def eye_script(name: str, duration_s: float = SCRIPT_SECONDS) -> EyeScript:
    """Script ``name`` (of :data:`EYE_SCRIPTS`) lasting ``duration_s`` (or its shortest, if longer)."""
    if name not in EYE_SCRIPTS:
        raise SynthError(f"unknown eye-motion script {name!r}; known: {', '.join(EYE_SCRIPTS)}")
    if not 0 < duration_s <= MAX_SCRIPT_SECONDS:
        raise SynthError(f"a script lasts 0..{MAX_SCRIPT_SECONDS:g} s, got {duration_s:g}")
    build, seed = EYE_SCRIPTS[name]
    return build(duration_s, seed)


def script_scenario_name(script: str, duration_s: float | None = None, fps: float | None = None) -> str:
    """The closed-loop scenario name of a script: ``eye-NAME``, ``eye-NAME@SECONDSs[@FPSfps]``."""
    name = f"{SCRIPT_PREFIX}{script}"
    if duration_s is not None:
        name += f"@{round(duration_s, 3):g}s"
    if fps is not None:
        name += f"{'' if duration_s is not None else f'@{SCRIPT_SECONDS:g}s'}@{round(fps, 3):g}fps"
    return name


def _script_appearance(script: EyeScript, span_s: float) -> Callable[[Textures, float, Intrinsics], Appearance]:
    """The arm scenarios' lighting (paper_lighting), with the script's lids and shadow crossings at time ``t``."""

    def appearance(textures: Textures, t: float, camera: Intrinsics) -> Appearance:
        app = paper_lighting(textures, t, camera)
        t_s = t * span_s
        if script.blinks:
            app = replace(app, lids=lids_at(BLINK_LIDS, script.lid_closure(t_s)), backdrop_depth_mm=4.0)
        if script.crossings:
            bands = [crossing_band(c, u, camera) for c in script.crossings if (u := c.progress(t_s)) is not None]
            app = replace(app, shadows=tuple(bands))
        return app

    return appearance


def script_scenario(script: str, duration_s: float = SCRIPT_SECONDS, fps: float = SCRIPT_FPS) -> ArmScenario:
    """The closed-loop scenario of an eye-motion script: the arm scenarios' rig, camera and start, at ``fps``."""
    if not 0 < fps <= MAX_SCRIPT_FPS:
        raise SynthError(f"a script's frame rate is 0..{MAX_SCRIPT_FPS:g} frames/s, got {fps:g}")
    motion = eye_script(script, duration_s)
    frames = round(motion.duration_s * fps) + 1
    span_s = (frames - 1) / fps

    def gaze(t: float) -> F64:
        return motion.gaze_at(t * span_s)

    doc = (EYE_SCRIPTS[script][0].__doc__ or "").split("\n\n")[0]
    name = script_scenario_name(script) if (duration_s, fps) == (SCRIPT_SECONDS, SCRIPT_FPS) else \
        script_scenario_name(script, duration_s, fps)
    scene = Scene(name, f"closed loop, eye-motion script {script} ({motion.duration_s:g} s at {fps:g} frames/s, "
                  f"640x480): {' '.join(doc.split())}", arm_camera(), _eyeball_at(ARM_STANDOFF_MM), gaze,
                  BLINK_LOOK if motion.blinks else PAPER_LOOK, _script_appearance(motion, span_s), frames=frames,
                  fps=fps, seed=EYE_SCRIPTS[script][1])
    return ArmScenario(scene, motion)


def _script_scene(script: str) -> Scene:
    return script_scenario(script).scene


def parse_script_scenario(name: str) -> ArmScenario | None:
    """The scenario of a script name (``eye-NAME[@SECONDSs][@FPSfps]``), None if ``name`` is not one."""
    m = _SCRIPT_NAME.match(name)
    if m is None:
        return None
    seconds, fps = m.group("seconds"), m.group("fps")
    return script_scenario(m.group("script"), float(seconds) if seconds else SCRIPT_SECONDS,
                           float(fps) if fps else SCRIPT_FPS)


#: the closed-loop scenarios (``synthetic-arm:NAME`` in capture); values build a fresh :class:`ArmScenario`
ARM_SCENARIOS: dict[str, Callable[[], ArmScenario]] = {
    "arm640steps": _arm640steps,
    "arm640short": _arm640short,
    "arm640sweep": _arm640sweep,
    "arm1080": lambda: ArmScenario(_arm1080(), None),
    **{script_scenario_name(s): partial(script_scenario, s) for s in EYE_SCRIPTS},
}


def get_arm_scenario(name: str) -> ArmScenario:
    """The closed-loop scenario called ``name`` (or a script's ``eye-NAME@SECONDSs[@FPSfps]``); raises SynthError
    naming the known ones otherwise."""
    if name in ARM_SCENARIOS:
        return ARM_SCENARIOS[name]()
    scenario = parse_script_scenario(name)
    if scenario is None:
        raise SynthError(f"unknown closed-loop scenario {name!r}; known: {', '.join(ARM_SCENARIOS)} (a script "
                         f"also as {SCRIPT_PREFIX}NAME@SECONDSs or {SCRIPT_PREFIX}NAME@SECONDSs@FPSfps)")
    return scenario


#: every named scene; values build a fresh :class:`Scene` (textures are made on first use)
SCENES: dict[str, Callable[[], Scene]] = {
    "paper1080": _paper1080,
    "paper360": _paper360,
    "tilt1080": _tilt1080,
    "shadow1080": _shadow1080,
    "distractors720": _distractors720,
    "eyelids720": _eyelids720,
    "offcentre1080": _offcentre1080,
    "darkiris720": _darkiris720,
    "arm1080": _arm1080,
    "yaw40_960": _yaw40_960,
    "pitch40_1280": _pitch40_1280,
    "far1080": _far1080,
    "glare720": _glare720,
    "lidsoff1080": _lidsoff1080,
    "surgery1080": _surgery1080,
    "nir384": _nir384,
    "niriris640": _niriris640,
    "arm640steps": lambda: _arm640steps().scene,
    "arm640short": lambda: _arm640short().scene,
    "arm640sweep": lambda: _arm640sweep().scene,
    **{script_scenario_name(s): partial(_script_scene, s) for s in EYE_SCRIPTS},
}


def get_scene(name: str) -> Scene:
    """The scene called ``name``; raises SynthError naming the known scenes otherwise."""
    if name not in SCENES:
        raise SynthError(f"unknown scene {name!r}; known scenes: {', '.join(SCENES)}")
    return SCENES[name]()

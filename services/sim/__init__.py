"""Synthetic eye renderer: pure, deterministic, with exact analytic ground truth.

- :func:`render` (camera, camera pose, eye in the world, appearance, rng) -> (BGR image, :class:`Truth`);
- :func:`get_scene` / :data:`SCENES`: the named scenes (the paper's protocols and robustness tests);
  ``scene.spec(i)`` gives a frame's inputs (swap its ``T_cam_world`` for closed-loop simulation),
  ``scene.render(i)`` the frame;
- :func:`write_scene`: ``SCENE.mp4``, ``SCENE.camera.yaml``, ``SCENE.truth.jsonl`` (``irisnav render``);
- :mod:`services.sim.domains`: the surgical-microscope and mono NIR looks (scenes ``surgery1080``, ``nir384``).
"""

from services.sim.appearance import Appearance, Bar, Disc, Lids, Light, Look, ShadowBand, Textures, ideal_appearance
from services.sim.errors import SynthError
from services.sim.model import EyeState
from services.sim.render import render
from services.sim.scenes import SCENES, FrameSpec, Scene, camera_for, get_scene
from services.sim.textures import make_textures
from services.sim.truth import Box, Truth
from services.sim.video import ScenePaths, write_scene

__all__ = [
    "SCENES",
    "Appearance",
    "Bar",
    "Box",
    "Disc",
    "EyeState",
    "FrameSpec",
    "Light",
    "Lids",
    "Look",
    "Scene",
    "ScenePaths",
    "ShadowBand",
    "SynthError",
    "Textures",
    "Truth",
    "camera_for",
    "get_scene",
    "ideal_appearance",
    "make_textures",
    "render",
    "write_scene",
]

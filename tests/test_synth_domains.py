"""The surgical-microscope and mono NIR domains: the named scenes, the randomizer's domains and its mix."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import replace

import numpy as np
import pytest

from irisnav.training import randomize
from services.sim.appearance import Appearance, Look
from services.sim.domains import DILATED_PUPIL, microscope_look, nir_appearance, nir_look, surgical_props
from services.sim.model import EyeState
from services.sim.render import render
from services.sim.scenes import SCENES, camera_for, get_scene, paper_lighting
from services.sim.textures import make_textures
from services.sim.truth import Truth

NDArrayU8 = np.ndarray


def _inside(box: tuple[float, float, float, float], w: int, h: int) -> bool:
    return -0.5 <= box[0] < box[2] <= w - 0.5 and -0.5 <= box[1] < box[3] <= h - 0.5


@pytest.mark.parametrize(("name", "size"), [("surgery1080", (1920, 1080)), ("nir384", (384, 288))])
def test_the_two_domain_scenes_render_at_their_size_with_the_truth_inside_the_frame(name: str,
                                                                                  size: tuple[int, int]) -> None:
    assert name in SCENES
    scene = get_scene(name)
    w, h = size
    assert (scene.camera.width, scene.camera.height) == size
    gazes = []
    for i in (0, 150, 299):
        img, t = scene.render(i)
        assert img.shape == (h, w, 3) and img.dtype == np.uint8
        e = t.iris
        assert a_inside(e.cx, e.a, w) and a_inside(e.cy, e.a, h)
        assert t.iris_box is not None and t.sclera_box is not None
        assert _inside(t.iris_box, w, h) and _inside(t.sclera_box, w, h)
        assert t.iris_visible_fraction > 0.5
        gazes.append(np.asarray(t.normal))
        if name == "nir384":  # mono: equal channels
            assert np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 1], img[..., 2])
        else:
            assert 0.27 <= 2.0 * e.a / h <= 0.33  # the iris ~30 % of the frame height across
            assert t.pupil_radius_mm / t.iris_radius_mm >= DILATED_PUPIL[0] - 0.05  # dilated
            assert not np.array_equal(img[..., 0], img[..., 2])
    turn = max(math.degrees(math.acos(min(1.0, float(a @ b)))) for a in gazes for b in gazes)
    assert turn < (10.0 if name == "surgery1080" else 40.0)  # the surgical eye hardly moves


def test_the_nir_iris_camera_scene_is_a_mono_close_up_with_lids_over_the_limbus() -> None:
    """niriris640: an iris camera's enrolment stills (a long lens, LED glints): mono, the iris ~220 px across in a
    640x480 frame, near the camera's axis, the lids over the top and bottom of the limbus."""
    scene = get_scene("niriris640")
    assert (scene.camera.width, scene.camera.height) == (640, 480)
    for i in (0, 150, 299):
        img, t = scene.render(i)
        assert np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 1], img[..., 2])
        assert 200.0 <= 2.0 * t.iris.a <= 240.0
        assert 0.6 < t.iris_visible_fraction < 0.9  # the lids hide part of the limbus
        los = -np.asarray(t.center_mm) / np.linalg.norm(t.center_mm)
        assert math.degrees(math.acos(float(np.asarray(t.normal) @ los))) < 10.0  # near the camera's axis


def a_inside(c: float, r: float, side: int) -> bool:
    return c - r >= -0.5 and c + r <= side - 0.5


def test_surgical_random_frames_have_iris_boxes_from_a_fifth_of_the_height_to_close_ups() -> None:
    sizes, with_iris = [], 0
    for i in range(10):
        img, boxes = randomize.random_surgical_frame(np.random.default_rng([11, i]), 320)
        h, w = img.shape[:2]
        iris = [b for b in boxes if b[0] == 0]
        eye = [b for b in boxes if b[0] == 1]
        assert eye, "the exposed eyeball is always in view"
        assert all(_inside(b[1:], w, h) for b in boxes)
        if iris:
            with_iris += 1
            _, x0, y0, x1, y1 = iris[0]
            sizes.append(max(x1 - x0, y1 - y0) / h)
            _, s0, t0, s1, t1 = eye[0]
            assert s0 <= x0 + 0.51 and t0 <= y0 + 0.51 and x1 <= s1 + 0.51 and y1 <= t1 + 0.51
    assert with_iris >= 8
    assert min(sizes) >= 0.14 and max(sizes) <= 0.95  # 20 % .. 90 % of the height, less the foreshortening
    assert max(sizes) / min(sizes) > 1.6


def test_surgical_props_reach_the_limbus() -> None:
    """Instruments and swabs come within the limbus' reach in most draws (the speculum stays outside)."""
    near = 0
    for i in range(20):
        rng = np.random.default_rng([12, i])
        bars = surgical_props(rng, 640, 360, (320.0, 180.0), 60.0, 0.0, microscope_look(rng))
        d = [_segment_distance((320.0, 180.0), b.p0_px, b.p1_px) - b.half_width_px for b in bars]
        near += any(v < 1.3 * 60.0 for v in d)
    assert near >= 12


def _segment_distance(p: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
    pa, ba = np.subtract(p, a), np.subtract(b, a)
    t = float(np.clip(pa @ ba / max(float(ba @ ba), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(pa - t * ba))


def _frontal_means(app: Appearance, look: Look, seed: int) -> tuple[float, float, float]:
    """Mean grey of the pupil, the iris and the sclera next to it (from the truth ellipse) of a frontal eye."""
    cam = camera_for(640, 480)
    eye = EyeState(eyeball_center_mm=np.array([0.0, 0.0, 70.0]), gaze=np.array([0.0, 0.0, -1.0]),
                   pupil_radius_mm=2.5)
    img, t = render(cam, np.eye(4), eye, replace(app, lids=None, vignetting=0.0, shadows=()),
                    np.random.default_rng(seed))
    return _ring_means(img, t, look)


def _ring_means(img: NDArrayU8, t: Truth, look: Look) -> tuple[float, float, float]:
    grey = img.astype(np.float64).mean(axis=2)
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    rho = np.hypot(xx - t.iris.cx, yy - t.iris.cy) / t.iris.a  # in iris radii (frontal: a circle)
    p = t.pupil_radius_mm / t.iris_radius_mm
    pupil = grey[rho < 0.8 * p].mean()
    iris = grey[(rho > p + 0.1) & (rho < 0.8)].mean()
    sclera = grey[(rho > 1.15) & (rho < 1.5)].mean()
    return float(pupil), float(iris), float(sclera)


def test_nir_frames_are_mono_with_an_iris_brighter_than_the_pupil_and_weak_sclera_contrast() -> None:
    for i in range(4):  # the randomizer's NIR frames are mono BGR
        img, boxes = randomize.random_nir_frame(np.random.default_rng([13, i]), 256)
        assert img.ndim == 3 and img.shape[2] == 3
        assert np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 1], img[..., 2])
        assert boxes
    visible = _frontal_means(paper_lighting(make_textures(Look(), np.random.default_rng(1), 0.6), 0.5,
                                            camera_for(640, 480)), Look(), 1)
    vis_contrast = (visible[2] - visible[1]) / (visible[2] + visible[1])
    for i in range(4):
        rng = np.random.default_rng([14, i])
        look = nir_look(rng)
        app = nir_appearance(make_textures(look, rng, 0.6), rng)
        pupil, iris, sclera = _frontal_means(app, look, i)
        assert iris > pupil + 40.0  # a mid-grey iris over a dark pupil
        assert iris > visible[1] + 25.0  # brighter than the visible-light iris
        assert sclera > iris  # the sclera still a little brighter ...
        assert (sclera - iris) / (sclera + iris) < 0.6 * vis_contrast  # ... but with far less contrast


def test_the_randomizer_mixes_the_three_domains_as_stated(monkeypatch: pytest.MonkeyPatch) -> None:
    counts: Counter[str] = Counter()

    def spy(name: str) -> object:
        real = getattr(randomize, name)

        def wrapped(rng: np.random.Generator, size_hint: int) -> randomize.Frame:
            counts[name] += 1
            img, boxes = real(rng, size_hint)
            if name == "random_nir_frame":
                assert np.array_equal(img[..., 0], img[..., 2])
            return img, boxes

        return wrapped

    for name in ("random_visible_frame", "random_surgical_frame", "random_nir_frame"):
        monkeypatch.setattr(randomize, name, spy(name))
    for i in range(60):
        img, boxes = randomize.random_eye_frame(np.random.default_rng([15, i]), 128)
        assert img.dtype == np.uint8 and img.ndim == 3
        assert all(_inside(b[1:], img.shape[1], img.shape[0]) for b in boxes)
    assert sum(counts.values()) == 60
    assert 20 <= counts["random_visible_frame"] <= 40  # ~50 %
    assert 9 <= counts["random_surgical_frame"] <= 27  # ~30 %
    assert 5 <= counts["random_nir_frame"] <= 20  # ~20 %
    assert randomize.DOMAIN_WEIGHTS == {"visible": 0.5, "surgical": 0.3, "nir": 0.2}

"""Synthetic scenes: the paper's protocols move the eye as the paper says; every scene renders sanely."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.common.transforms import look_at
from services.sim.errors import SynthError
from services.sim.scenes import SCENES, get_scene


def yaw_deg(normal: tuple[float, float, float]) -> float:
    """The turn about the camera y axis that takes (0, 0, -1) to ``normal``'s direction in the x-z plane."""
    return math.degrees(math.atan2(-normal[0], -normal[2]))


def test_paper1080_turns_from_minus_30_to_plus_30_about_y_around_a_centred_eye() -> None:
    scene = get_scene("paper1080")
    assert (scene.camera.width, scene.camera.height, scene.frames, scene.fps) == (1920, 1080, 300, 30.0)
    angles = []
    for i in (0, 150, 299):
        t = scene.spec(i).eye
        angles.append(yaw_deg(tuple(t.gaze)))
        assert abs(t.gaze[1]) < 1e-12
        assert np.allclose(t.eyeball_center_mm[:2], 0.0)
    assert angles[0] == pytest.approx(-30.0, abs=1e-9)
    assert angles[1] == pytest.approx(0.0, abs=0.11)  # frame 150 of 0..299
    assert angles[2] == pytest.approx(30.0, abs=1e-9)
    _, truth = scene.render(150)
    assert truth.center_mm[2] == pytest.approx(100.0, abs=0.1)  # the iris about 100 mm from the camera


def test_paper360_is_the_same_motion_at_half_the_distance_with_the_same_field_of_view() -> None:
    big, small = get_scene("paper1080"), get_scene("paper360")
    assert (small.camera.width, small.camera.height) == (640, 360)
    fov = [2.0 * math.atan(c.width / 2.0 / c.fx) for c in (big.camera, small.camera)]
    assert fov[0] == pytest.approx(fov[1], abs=1e-12)
    assert math.degrees(fov[0]) == pytest.approx(68.9, abs=0.2)
    for i in (0, 75, 299):
        assert np.allclose(small.spec(i).eye.gaze, big.spec(i).eye.gaze, atol=1e-12)
    assert small.render(150)[1].center_mm[2] == pytest.approx(50.0, abs=0.1)


def test_tilt1080_reproduces_the_ground_truth_column_of_the_papers_table() -> None:
    """Frames at 5 degree steps give the paper's ground-truth normals (to the 3 decimals printed there)."""
    paper = {-30: (0.433, 0.5, -0.750), -15: (0.224, 0.5, -0.836), 0: (0.0, 0.5, -0.866), 10: (-0.150, 0.5, -0.852),
             25: (-0.365, 0.5, -0.784), 30: (-0.433, 0.5, -0.750)}
    scene = get_scene("tilt1080")
    for i in range(13):
        angle = -30 + 5 * i
        n = scene.spec(i, frames=13).eye.gaze
        if angle in paper:
            assert np.allclose(n, paper[angle], atol=1.1e-3)  # the paper truncates some digits
        assert n[1] == pytest.approx(0.5, abs=1e-12)


@pytest.mark.parametrize("name", list(SCENES))
def test_every_scene_renders_a_visible_eye(name: str) -> None:
    scene = get_scene(name)
    img, t = scene.render(1, frames=3)
    assert img.shape == (scene.camera.height, scene.camera.width, 3) and img.dtype == np.uint8
    assert t.frame == 1
    assert t.iris_visible_fraction > 0.5
    assert t.iris_box is not None and t.sclera_box is not None and t.sclera_center_px is not None
    ib, sb = t.iris_box, t.sclera_box
    assert sb[0] <= ib[0] + 0.51 and sb[1] <= ib[1] + 0.51 and ib[2] <= sb[2] + 0.51 and ib[3] <= sb[3] + 0.51
    assert -0.5 <= sb[0] < sb[2] <= scene.camera.width - 0.5 and -0.5 <= sb[1] < sb[3] <= scene.camera.height - 0.5
    x0, y0, x1, y1 = (round(v + 0.5) for v in ib)
    iris_mean = img[y0:y1, x0:x1].mean()
    assert iris_mean < img.mean() + 40  # the iris is no bright blob


def test_eyelids720_hides_part_of_the_limbus_and_offcentre1080_is_off_axis() -> None:
    lids = get_scene("eyelids720")
    fractions = [lids.render(i, frames=5)[1].iris_visible_fraction for i in (0, 2, 4)]
    assert all(0.5 < f < 0.97 for f in fractions)
    off = get_scene("offcentre1080")
    gazes = [off.spec(i, frames=41).eye for i in range(41)]
    to_cam = [-e.eyeball_center_mm / np.linalg.norm(e.eyeball_center_mm) for e in gazes]
    angles = [math.degrees(math.acos(float(e.gaze @ c))) for e, c in zip(gazes, to_cam, strict=True)]
    assert 35.0 < max(angles) <= 40.5
    assert math.degrees(math.atan2(np.linalg.norm(gazes[0].eyeball_center_mm[:2]), gazes[0].eyeball_center_mm[2])) > 15


def test_frames_render_in_any_order_and_identically_from_a_fresh_scene() -> None:
    a = get_scene("paper360").render(12)[0]
    scene = get_scene("paper360")
    scene.render(40)
    assert scene.render(12)[0].tobytes() == a.tobytes()
    assert scene.render(13)[0].tobytes() != a.tobytes()


def test_closed_loop_camera_pose_override() -> None:
    """An arm simulator moves the camera: render what it sees, truth in its frame."""
    scene = get_scene("arm1080")
    spec = scene.spec(0)
    iris_world = spec.eye.eyeball_center_mm + spec.eye.limbus_depth_mm * spec.eye.gaze
    cam_pos = iris_world + 209.0 * spec.eye.gaze  # on the gaze axis, 209 mm out
    T = look_at(cam_pos, iris_world)
    from services.sim.render import render

    img, t = render(spec.camera, T, spec.eye, spec.appearance, scene.frame_rng(0))
    assert np.allclose(t.center_mm, [0.0, 0.0, 209.0], atol=1e-9)
    assert np.allclose(t.normal, [0.0, 0.0, -1.0], atol=1e-12)
    assert np.allclose(t.iris_center_px, (spec.camera.cx, spec.camera.cy), atol=1e-9)
    assert t.iris.a == pytest.approx(t.iris.b, rel=1e-3)
    assert np.allclose(look_at(np.zeros(3), np.array([0.0, 0.0, 100.0])), np.eye(4))


def test_unknown_scene_and_bad_frame_numbers_are_refused() -> None:
    with pytest.raises(SynthError, match="paper1080"):
        get_scene("paper1081")
    scene = get_scene("paper360")
    with pytest.raises(SynthError, match="frames"):
        scene.spec(0, frames=0)
    with pytest.raises(SynthError, match="outside"):
        scene.spec(300)

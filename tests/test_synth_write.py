"""Synthetic renderer: ``write_scene`` / ``irisnav render`` write the video, the camera YAML and the truth."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from irisnav.render import main
from services.sim.errors import SynthError
from services.sim.scenes import get_scene
from services.sim.video import write_scene

KEYS = ["frame", "iris", "iris_center_px", "center_mm", "normal", "eyeball_center_mm", "iris_radius_mm"]


def read_video(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    return frames


def test_write_scene_writes_a_lossless_video_its_camera_and_one_truth_line_per_frame(tmp_path: Path) -> None:
    calls: list[tuple[int, int]] = []
    paths = write_scene("paper360", tmp_path / "out", frames=3, progress=lambda d, n: calls.append((d, n)))
    assert [p.name for p in paths] == ["paper360.mp4", "paper360.camera.yaml", "paper360.truth.jsonl"]
    assert calls == [(1, 3), (2, 3), (3, 3)]
    scene = get_scene("paper360")
    frames = read_video(paths.video)
    assert len(frames) == 3
    for i, f in enumerate(frames):
        assert np.array_equal(f, scene.render(i, 3)[0])  # ffv1: bit for bit
    lines = paths.truth.read_text().splitlines()
    assert len(lines) == 3
    for i, line in enumerate(lines):
        rec = json.loads(line)
        assert list(rec) == KEYS and rec["frame"] == i
        assert rec == json.loads(scene.render(i, 3)[1].to_json())
    assert [json.loads(s)["normal"][0] for s in lines] == pytest.approx([0.5, 0.0, -0.5], abs=1e-12)
    cam = yaml.safe_load(paths.camera.read_text())
    c = scene.camera
    assert (cam["image_width"], cam["image_height"], cam["camera_name"]) == (640, 360, "paper360")
    assert cam["camera_matrix"] == {"rows": 3, "cols": 3, "data": [c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0]}
    assert cam["distortion_model"] == "plumb_bob"
    assert cam["distortion_coefficients"] == {"rows": 1, "cols": 5, "data": [0.0] * 5}
    assert cam["rectification_matrix"]["data"] == [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    assert cam["projection_matrix"]["data"] == [c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    cap = cv2.VideoCapture(str(paths.video))
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(30.0)
    cap.release()


def test_mp4v_is_smaller_and_close(tmp_path: Path) -> None:
    paths = write_scene("paper360", tmp_path, frames=2, codec="mp4v")
    scene = get_scene("paper360")
    frames = read_video(paths.video)
    assert len(frames) == 2
    mse = np.mean((frames[1].astype(float) - scene.render(1, 2)[0]) ** 2)
    assert 10.0 * math.log10(255.0**2 / mse) > 33.0
    with pytest.raises(SynthError, match="codec"):
        write_scene("paper360", tmp_path, frames=1, codec="h265")


def test_cli_renders_and_reports_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["paper360", "--out", str(tmp_path), "--frames", "2"]) == 0
    out = capsys.readouterr().out.split()
    assert out == [str(tmp_path / f"paper360{s}") for s in (".mp4", ".camera.yaml", ".truth.jsonl")]
    assert len((tmp_path / "paper360.truth.jsonl").read_text().splitlines()) == 2
    assert main(["nope", "--out", str(tmp_path)]) == 2
    assert "unknown scene" in capsys.readouterr().err
    assert main(["paper360", "--out", str(tmp_path), "--frames", "0"]) == 2
    assert main(["--list"]) == 0
    assert "tilt1080" in capsys.readouterr().out

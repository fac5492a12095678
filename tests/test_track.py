"""`irisnav track` as a user runs it: both modes on the same rendered clip give the same numbers,
every frame is reported once in order, and the poses are accurate against the renderer's truth."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.sim import write_scene

PY = sys.executable
FRAMES = 24


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, list[dict]]:
    out = tmp_path_factory.mktemp("clip")
    paths = write_scene("paper360", out, frames=FRAMES)
    truth = [json.loads(line) for line in paths.truth.read_text().splitlines()]
    return paths.video, paths.camera, truth


def _track(video: Path, camera: Path, out: Path, mode: str) -> list[dict]:
    # the clip squeezes the protocol's 60 deg turn into 24 frames (75 deg/s): judge the raw poses,
    # not the temporal filter's lag; the settings file also checks that [pose] reaches both modes
    cfg = out.with_suffix(".toml")
    cfg.write_text("[pose]\nfilter_enabled = false\n")
    r = subprocess.run([PY, "-m", "irisnav", "track", str(video), "--camera", str(camera), "--iris-radius-mm", "5.9",
                        "--out", str(out), "--mode", mode, "--config", str(cfg)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "done in" in r.stderr, "a progress report is shown"
    return [json.loads(line) for line in out.read_text().splitlines()]


def test_inproc_and_pipeline_modes_agree_and_are_accurate(clip, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    video, camera, truth = clip
    inproc = _track(video, camera, tmp_path / "inproc.jsonl", "inproc")
    pipeline = _track(video, camera, tmp_path / "pipeline.jsonl", "pipeline")
    assert [r["frame"] for r in inproc] == list(range(FRAMES))
    assert [r["frame"] for r in pipeline] == list(range(FRAMES))
    for a, b in zip(inproc, pipeline, strict=True):
        assert set(a) == {"frame", "tracked", "iris", "sclera_center", "center_mm", "normal", "confidence",
                          "latency_ms"}
        assert {k: v for k, v in a.items() if k != "latency_ms"} == {k: v for k, v in b.items() if k != "latency_ms"}
        assert b["latency_ms"] > 0
    gaze_errors = []
    for r, t in zip(inproc, truth, strict=True):
        assert r["tracked"], f"frame {r['frame']} lost"
        e = r["iris"]
        assert e["a"] >= e["b"] > 0 and 0 <= e["angle_deg"] < 180
        assert math.hypot(e["cx"] - t["iris"]["cx"], e["cy"] - t["iris"]["cy"]) < 1.0
        gaze_err = math.degrees(math.acos(min(1.0, float(np.dot(r["normal"], t["normal"])))))
        # near frontal the normal is ill-conditioned (cos theta = b/a): a few degrees at 360p
        assert gaze_err < 3.0, f"frame {r['frame']}: gaze error {gaze_err:.2f} deg"
        gaze_errors.append(gaze_err)
        assert np.linalg.norm(np.subtract(r["center_mm"], t["center_mm"])) < 2.0
        assert 0.0 <= r["confidence"] <= 1.0
    assert float(np.mean(gaze_errors)) < 1.0, gaze_errors


def test_track_bad_input_names_the_file(tmp_path: Path, clip) -> None:  # type: ignore[no-untyped-def]
    video, camera, _ = clip
    r = subprocess.run([PY, "-m", "irisnav", "track", str(tmp_path / "nope.mp4"), "--camera", str(camera),
                        "--out", str(tmp_path / "o.jsonl")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "nope.mp4 does not exist" in r.stderr and "Traceback" not in r.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text("image_width: 640\n")
    r = subprocess.run([PY, "-m", "irisnav", "track", str(video), "--camera", str(bad), "--out",
                        str(tmp_path / "o.jsonl")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "bad.yaml" in r.stderr and "Traceback" not in r.stderr


def test_track_refuses_a_calibration_for_another_image_size(tmp_path: Path, clip) -> None:  # type: ignore[no-untyped-def]
    """Every frame would be refused by detect (size_mismatch) and the run would end without a line: it is an error
    naming the calibration file and both sizes, before any stage starts."""
    video, camera, _ = clip
    other = tmp_path / "other.yaml"
    text = camera.read_text()
    assert "image_width: 640" in text and "image_height: 360" in text
    other.write_text(text.replace("image_height: 360", "image_height: 480"))
    for mode in ("inproc", "pipeline"):
        out = tmp_path / f"{mode}.jsonl"
        r = subprocess.run([PY, "-m", "irisnav", "track", str(video), "--camera", str(other), "--out", str(out),
                            "--mode", mode], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, r.stderr[-2000:]
        assert "other.yaml is for 640x480 images" in r.stderr and "is 640x360" in r.stderr
        assert "Traceback" not in r.stderr

"""Write a scene to disk: ``SCENE.mp4``, ``SCENE.camera.yaml`` (ROS camera_info) and ``SCENE.truth.jsonl``."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import cv2

from services.common.calibration import ros_camera_info_yaml
from services.sim.errors import SynthError
from services.sim.scenes import get_scene

log = logging.getLogger("services.sim")

#: codec name -> FFmpeg fourcc. ``ffv1`` is lossless (decoded frames equal the rendered ones bit for bit) and is
#: the default: the tracker's sub-pixel accuracy is measured on these videos. ``mp4v`` (MPEG-4 part 2, the only
#: lossy codec OpenCV's bundled FFmpeg writes into .mp4) is about 50 times smaller but loses detail.
CODECS: dict[str, str] = {"ffv1": "FFV1", "mp4v": "mp4v"}
DEFAULT_CODEC = "ffv1"


class ScenePaths(NamedTuple):
    video: Path
    camera: Path
    truth: Path


def open_video_writer(path: Path, codec: str, fps: float, size: tuple[int, int]) -> cv2.VideoWriter:
    """An OpenCV FFmpeg writer for ``path``; raises SynthError if the codec is unknown or will not open."""
    if codec not in CODECS:
        raise SynthError(f"unknown codec {codec!r}; choose one of {', '.join(CODECS)}")
    writer = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter.fourcc(*CODECS[codec]), fps, size)
    if not writer.isOpened():
        raise SynthError(f"cannot open a {codec} video writer for {path}")
    return writer


def write_scene(
    name: str,
    out_dir: Path,
    frames: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    codec: str = DEFAULT_CODEC,
) -> ScenePaths:
    """Render scene ``name`` into ``out_dir``; ``frames`` overrides its frame count (same motion, fewer frames).

    ``progress(done, total)`` is called after each frame. Returns the three paths written.
    """
    scene = get_scene(name)
    n = scene.frames if frames is None else frames
    if n < 1:
        raise SynthError(f"frames must be >= 1, got {n}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = ScenePaths(out_dir / f"{name}.mp4", out_dir / f"{name}.camera.yaml", out_dir / f"{name}.truth.jsonl")
    paths.camera.write_text(ros_camera_info_yaml(scene.camera, name))
    writer = open_video_writer(paths.video, codec, scene.fps, (scene.camera.width, scene.camera.height))
    try:
        with paths.truth.open("w") as truth_file:
            for i in range(n):
                img, truth = scene.render(i, n)
                writer.write(img)
                truth_file.write(truth.to_json() + "\n")
                if progress is not None:
                    progress(i + 1, n)
    finally:
        writer.release()
    log.info("rendered %s: %d frames -> %s", name, n, paths.video)
    return paths

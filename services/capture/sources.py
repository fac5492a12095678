"""Frame sources: ``video:PATH``, ``images:DIR``, ``camera:INDEX|URL``, ``synthetic:SCENE``, ``pattern:WxH``, and
``synthetic-arm:SCENARIO`` (closed-loop simulation: renders what the camera on the arm sees, see
:mod:`services.capture.closedloop`).

Opening a source checks it can deliver a first frame, so a missing or unreadable input is one
clear :class:`BadInput` naming it, before anything is published.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Protocol, cast, runtime_checkable

import cv2
import numpy as np

from schemas import ArmState, CameraCalibration
from services.common.errors import BadInput
from services.common.images import Frame

log = logging.getLogger("irisnav.capture")
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm"}


class Source(Protocol):
    name: str
    #: the source's own frame rate, if it has one
    fps: float | None
    #: calibration the source knows itself (synthetic); files come with --calibration
    calibration: CameraCalibration | None

    def read(self) -> Frame | None:
        """The next frame, or None at the end."""
        ...

    def rewind(self) -> bool:
        """Start again from the first frame; False if the source cannot."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class ArmFollower(Protocol):
    """A source whose view depends on the arm: the shell hands it every ``arm/state`` and reads frames only once it
    is ``following``."""

    @property
    def following(self) -> bool: ...

    def follow(self, state: ArmState) -> None: ...


class IndexedSource:
    """Base of the sources that play a fixed sequence by index: ``_i`` is the next frame's, so rewinding always
    works, and there is nothing to release on close."""

    _i: int = 0

    def rewind(self) -> bool:
        self._i = 0
        return True

    def close(self) -> None:
        pass


class VideoSource:
    """A video file, a V4L2 device index, or a stream URL through OpenCV's VideoCapture."""

    def __init__(self, name: str, target: str | int, is_file: bool) -> None:
        self.name = name
        self.calibration: CameraCalibration | None = None
        self._target = target
        self._is_file = is_file
        self._cap = cv2.VideoCapture(target)
        if not self._cap.isOpened():
            raise BadInput(f"cannot open {name}")
        ok, first = self._cap.read()
        if not ok or first is None:
            self._cap.release()
            raise BadInput(f"{name} delivers no frames (unreadable or empty)")
        self._pending: Frame | None = cast(Frame, first)
        fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = fps if 0.5 < fps < 1000 else None

    def read(self) -> Frame | None:
        if self._pending is not None:
            f, self._pending = self._pending, None
            return f
        ok, frame = self._cap.read()
        return cast(Frame, frame) if ok else None

    def rewind(self) -> bool:
        if not self._is_file:
            return False
        self._cap.release()
        self._cap = cv2.VideoCapture(self._target)
        return self._cap.isOpened()

    def close(self) -> None:
        self._cap.release()


class ImageFolderSource(IndexedSource):
    def __init__(self, folder: Path, fps: float | None = None) -> None:
        self.name = f"image folder {folder}"
        self.calibration: CameraCalibration | None = None
        self.fps = fps
        if not folder.is_dir():
            raise BadInput(f"image folder {folder} does not exist")
        self._files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self._files:
            raise BadInput(f"image folder {folder} has no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
        self._i = 0
        if cv2.imread(str(self._files[0]), cv2.IMREAD_COLOR) is None:
            raise BadInput(f"image {self._files[0]} cannot be read")

    def read(self) -> Frame | None:
        while self._i < len(self._files):
            p = self._files[self._i]
            self._i += 1
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is not None:
                return cast(Frame, img)
            log.warning("skipping unreadable image %s", p)
        return None


class PatternSource(IndexedSource):
    """``pattern:WIDTHxHEIGHT``: a few noise frames in a cycle (transport benchmarks, tests)."""

    def __init__(self, size: str) -> None:
        try:
            w, h = (int(v) for v in size.lower().split("x"))
        except ValueError:
            raise BadInput(f"pattern size {size!r} must be WIDTHxHEIGHT, e.g. 1920x1080") from None
        if not (0 < w <= 8192 and 0 < h <= 8192):
            raise BadInput(f"pattern size {size!r} is out of range")
        rng = np.random.default_rng(0)
        self._frames = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(4)]
        self._i = 0
        self.name = f"test pattern {w}x{h}"
        self.fps: float | None = None
        self.calibration: CameraCalibration | None = None

    def read(self) -> Frame | None:
        f: Frame = self._frames[self._i % len(self._frames)]
        self._i += 1
        return f


def open_source(spec: str) -> Source:
    kind, _, arg = spec.partition(":")
    if not arg:
        raise BadInput(f"source {spec!r} must be video:PATH, images:DIR, camera:INDEX|URL, synthetic:SCENE "
                       "or synthetic-arm:SCENARIO")
    if kind == "video":
        p = Path(arg)
        if not p.is_file():
            raise BadInput(f"video file {p} does not exist")
        return VideoSource(f"video file {p}", str(p), is_file=True)
    if kind == "images":
        return ImageFolderSource(Path(arg))
    if kind == "camera":
        target: str | int = int(arg) if arg.isdigit() else arg
        return VideoSource(f"camera {arg}", target, is_file=False)
    if kind == "pattern":
        return PatternSource(arg)
    if kind == "synthetic":
        from services.capture.synthetic import SyntheticSource

        return SyntheticSource(arg)
    if kind == "synthetic-arm":
        from services.capture.closedloop import ArmFollowingSource

        return ArmFollowingSource(arg)
    raise BadInput(f"unknown source kind {kind!r} in {spec!r} (video, images, camera, synthetic, synthetic-arm)")

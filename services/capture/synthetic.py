"""``synthetic:SCENE``: the synthetic eye renderer as a camera, with exact truth for every frame."""

from __future__ import annotations

from schemas import CameraCalibration, EllipseMsg, EyeTruth, Header
from services.capture.sources import IndexedSource
from services.common.calibration import calibration_of
from services.common.errors import BadInput
from services.common.images import Frame

try:  # the renderer is part of the irisnav tools package
    from services.sim import SynthError, Truth, get_scene
except ImportError as exc:  # pragma: no cover - broken install
    raise ImportError(f"synthetic source needs services.sim: {exc}") from exc


def truth_message(t: Truth, header: Header) -> EyeTruth:
    e = t.iris
    return EyeTruth(header=header, iris=EllipseMsg(e.cx, e.cy, e.a, e.b, e.angle_deg),
                    iris_center_px=(float(t.iris_center_px[0]), float(t.iris_center_px[1])),
                    center_mm=tuple(float(v) for v in t.center_mm),  # type: ignore[arg-type]
                    normal=tuple(float(v) for v in t.normal),  # type: ignore[arg-type]
                    eyeball_center_mm=tuple(float(v) for v in t.eyeball_center_mm),  # type: ignore[arg-type]
                    iris_radius_mm=float(t.iris_radius_mm))


class SyntheticSource(IndexedSource):
    """Renders the scene's frames in order (its own frame count; rewinds for --loop)."""

    def __init__(self, scene_name: str) -> None:
        try:
            self.scene = get_scene(scene_name)
        except SynthError as exc:
            raise BadInput(str(exc)) from None
        self.name = f"synthetic scene {scene_name}"
        self.fps: float | None = self.scene.fps
        cam = self.scene.camera
        self.calibration: CameraCalibration | None = calibration_of(cam.width, cam.height, cam.fx, cam.fy,
                                                                    cam.cx, cam.cy)
        self.last_truth: Truth | None = None
        self._i = 0

    def read(self) -> Frame | None:
        if self._i >= self.scene.frames:
            return None
        img, truth = self.scene.render(self._i)
        self._i += 1
        self.last_truth = truth
        return img

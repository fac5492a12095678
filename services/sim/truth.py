"""Ground truth of a rendered frame, in the camera frame (mm) and image pixels (OpenCV convention)."""

from __future__ import annotations

import json
from dataclasses import dataclass

from services.common.geometry import Ellipse

#: (x0, y0, x1, y1): an axis-aligned box in the continuous pixel frame of the ellipses (pixel centres at
#: integers, so the whole image is [-0.5, W - 0.5] x [-0.5, H - 0.5])
Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class Truth:
    """What a frame shows, exactly.

    ``iris`` is the limbus ellipse (projection of the 3D limbus circle), ``iris_center_px`` the projection of the
    3D iris centre (not the ellipse centre), ``center_mm`` the 3D iris centre, ``normal`` the unit gaze normal
    (out of the eye). ``iris_box`` / ``sclera_box`` box the visible iris and the visible eye region (eyeball
    silhouette inside the eyelid opening), clipped to the image, or ``None`` when nothing of it is in view;
    ``sclera_center_px`` is the centroid of that visible eye region. ``iris_visible_fraction`` is the part of
    the limbus ellipse's area that is in the image and not under an eyelid (0 when the iris faces away).
    """

    frame: int
    iris: Ellipse
    iris_center_px: tuple[float, float]
    center_mm: tuple[float, float, float]
    normal: tuple[float, float, float]
    eyeball_center_mm: tuple[float, float, float]
    iris_radius_mm: float
    pupil_radius_mm: float
    iris_visible_fraction: float
    iris_box: Box | None
    sclera_box: Box | None
    sclera_center_px: tuple[float, float] | None

    def render_line(self) -> dict[str, object]:
        """The docs/ARCHITECTURE.md §9 render line, as a dict."""
        e = self.iris
        return {
            "frame": self.frame,
            "iris": {"cx": e.cx, "cy": e.cy, "a": e.a, "b": e.b, "angle_deg": e.angle_deg},
            "iris_center_px": list(self.iris_center_px),
            "center_mm": list(self.center_mm),
            "normal": list(self.normal),
            "eyeball_center_mm": list(self.eyeball_center_mm),
            "iris_radius_mm": self.iris_radius_mm,
        }

    def to_json(self) -> str:
        """One line of ``SCENE.truth.jsonl`` (no newline)."""
        return json.dumps(self.render_line())

"""What the recorder draws: irisnav messages -> Rerun entities (path, archetype). No I/O.

Entity tree (units: mm and pixels; ``world`` is the robot base frame, z up)::

    world                         view coordinates
    world/camera                  the camera pose (from arm state), a pinhole frustum below it
    world/camera/image            pinhole (K, resolution; OpenCV axes) and the frame (JPEG)
    world/camera/image/regions    detection boxes, labelled with class and score
    world/camera/image/iris       the fitted iris ellipse as a closed line strip
    world/camera/image/sclera_center
    world/camera/image/truth_iris the true limbus ellipse (synthetic sources only)
    world/camera/eye/...          iris centre, gaze arrow, eyeball centre, stand-off point (camera frame)
    world/camera/truth/...        the true iris centre and gaze (synthetic sources only)
    world/arm/tcp, world/arm/target   the arm's TCP and its target (base frame)
    metrics/...                   time series: latency, confidence, residual, arm distance/error, skips
    log                           warnings as a text log
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from schemas import (
    ArmState,
    CameraCalibration,
    CompressedImage,
    EllipseMsg,
    EyePose,
    EyeTruth,
    Header,
    IrisFit,
    Pose,
    RawImage,
    Regions,
)
from services.common.geometry import Ellipse, ellipse_points
from services.common.images import frame_to_jpeg, image_to_array

WORLD = "world"
CAMERA = "world/camera"
IMAGE = "world/camera/image"
REGIONS = "world/camera/image/regions"
IRIS = "world/camera/image/iris"
SCLERA = "world/camera/image/sclera_center"
TRUTH_IRIS = "world/camera/image/truth_iris"
EYE = "world/camera/eye"
TRUTH = "world/camera/truth"
ARM_TCP = "world/arm/tcp"
ARM_TARGET = "world/arm/target"
METRICS = "metrics"
LOG = "log"

#: depth at which the camera frustum's image plane is drawn, mm
FRUSTUM_MM = 40.0
ELLIPSE_POINTS = 72
BOX_COLORS = {"iris": (60, 200, 90), "sclera": (240, 160, 40)}
GAZE_COLOR = (80, 140, 255)
TRUTH_COLOR = (255, 255, 255)
OTHER_COLOR = (170, 170, 170)

Entity = tuple[str, Any]


def static_entities() -> list[Entity]:
    return [(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP)]


def scalar(path: str, value: float) -> Entity:
    return (f"{METRICS}/{path}", rr.Scalars([float(value)]))


def text(message: str, level: str = "WARN") -> Entity:
    return (LOG, rr.TextLog(message, level=level))


def calibration_entities(cal: CameraCalibration) -> list[Entity]:
    K = np.asarray(cal.K, dtype=np.float64).reshape(3, 3)
    return [(IMAGE, rr.Pinhole(image_from_camera=K, resolution=[cal.width, cal.height],
                               camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=FRUSTUM_MM))]


def jpeg_bytes(msg: RawImage | CompressedImage, quality: int) -> tuple[bytes, str]:
    """The frame as compressed bytes and media type (a JPEG/PNG message is passed through)."""
    if isinstance(msg, CompressedImage):
        return bytes(msg.data), f"image/{msg.format}"
    return frame_to_jpeg(image_to_array(msg), msg.header, quality).data, "image/jpeg"


def frame_entities(msg: RawImage | CompressedImage, quality: int) -> list[Entity]:
    data, media = jpeg_bytes(msg, quality)
    return [(IMAGE, rr.EncodedImage(contents=data, media_type=media))]


def regions_entities(msg: Regions) -> list[Entity]:
    if not msg.boxes:
        return [(REGIONS, rr.Clear(recursive=False))]
    boxes = np.array([[b.x0, b.y0, b.x1, b.y1] for b in msg.boxes], dtype=np.float32)
    return [(REGIONS, rr.Boxes2D(array=boxes, array_format=rr.Box2DFormat.XYXY,
                                 labels=[f"{b.label} {b.score:.2f}" for b in msg.boxes],
                                 class_ids=[b.class_id for b in msg.boxes],
                                 colors=[BOX_COLORS.get(b.label, OTHER_COLOR) for b in msg.boxes]))]


def ellipse_strip(e: EllipseMsg, n: int = ELLIPSE_POINTS) -> NDArray[np.float64]:
    """A closed polyline on the ellipse, shape (n + 1, 2) (first point repeated)."""
    pts = ellipse_points(Ellipse(e.cx, e.cy, e.a, e.b, e.angle_deg), n)
    return np.vstack([pts, pts[:1]])


def fit_entities(msg: IrisFit) -> list[Entity]:
    out: list[Entity] = [scalar("fit/confidence", msg.confidence)]
    if msg.iris is not None:
        out.append((IRIS, rr.LineStrips2D([ellipse_strip(msg.iris)], colors=[BOX_COLORS["iris"]], radii=1.0)))
        out.append(scalar("fit/residual_px", msg.residual_px))
        out.append(scalar("fit/inliers", msg.inliers))
    else:
        out.append((IRIS, rr.Clear(recursive=False)))
    if msg.sclera_center_px is not None:
        out.append((SCLERA, rr.Points2D([msg.sclera_center_px], colors=[BOX_COLORS["sclera"]], radii=3.0)))
    else:
        out.append((SCLERA, rr.Clear(recursive=False)))
    return out


def standoff_point(center: Sequence[float] | NDArray[np.float64], normal: Sequence[float] | NDArray[np.float64],
                   distance_mm: float) -> NDArray[np.float64]:
    """The point on the gaze axis ``distance_mm`` out of the eye: where the arm puts the camera."""
    return np.asarray(center, dtype=np.float64) + distance_mm * np.asarray(normal, dtype=np.float64)


def eye_entities(msg: EyePose, standoff_mm: float, arrow_mm: float) -> list[Entity]:
    out: list[Entity] = [scalar("pose/confidence", msg.confidence)]
    if not msg.tracked or msg.center_mm is None or msg.normal is None:
        out.append((EYE, rr.Clear(recursive=True)))
        return out
    c, n = np.asarray(msg.center_mm, dtype=np.float64), np.asarray(msg.normal, dtype=np.float64)
    out.append((f"{EYE}/iris_center", rr.Points3D([c], radii=0.8, colors=[BOX_COLORS["iris"]])))
    out.append((f"{EYE}/gaze", rr.Arrows3D(origins=[c], vectors=[arrow_mm * n], colors=[GAZE_COLOR])))
    out.append((f"{EYE}/standoff", rr.Points3D([standoff_point(c, n, standoff_mm)], radii=1.5,
                                               colors=[(255, 80, 200)], labels=[f"stand-off {standoff_mm:g} mm"])))
    if msg.eyeball_center_mm is not None:
        out.append((f"{EYE}/eyeball_center", rr.Points3D([msg.eyeball_center_mm], radii=0.8,
                                                          colors=[(200, 200, 200)])))
    return out


def truth_entities(msg: EyeTruth, arrow_mm: float) -> list[Entity]:
    c = np.asarray(msg.center_mm, dtype=np.float64)
    return [(TRUTH_IRIS, rr.LineStrips2D([ellipse_strip(msg.iris)], colors=[TRUTH_COLOR], radii=0.5)),
            (f"{TRUTH}/iris_center", rr.Points3D([c], radii=0.5, colors=[TRUTH_COLOR])),
            (f"{TRUTH}/gaze", rr.Arrows3D(origins=[c], vectors=[arrow_mm * np.asarray(msg.normal)],
                                          colors=[TRUTH_COLOR]))]


def transform(pose: Pose) -> rr.Transform3D:
    p, q = pose.position, pose.orientation
    return rr.Transform3D(translation=[p.x, p.y, p.z], quaternion=rr.Quaternion(xyzw=[q.x, q.y, q.z, q.w]))


def arm_entities(msg: ArmState) -> list[Entity]:
    out: list[Entity] = [(ARM_TCP, transform(msg.tcp)), (ARM_TCP, rr.TransformAxes3D(30.0))]
    if msg.target is not None:
        out += [(ARM_TARGET, transform(msg.target)), (ARM_TARGET, rr.TransformAxes3D(20.0))]
    if msg.camera is not None:
        out.append((CAMERA, transform(msg.camera)))
    if msg.distance_mm is not None:
        out.append(scalar("arm/distance_mm", msg.distance_mm))
    if msg.error_deg is not None:
        out.append(scalar("arm/error_deg", msg.error_deg))
    return out


def timing_entities(topic: str, header: Header) -> list[Entity]:
    """The publishing stage's own latency (its last trace stamp) and the capture-to-publish latency."""
    if not header.trace:
        return []
    last = header.trace[-1]
    return [scalar(f"latency_ms/{last.stage}", (last.out_ns - last.in_ns) / 1e6),
            scalar(f"e2e_ms/{topic}", (last.out_ns - header.stamp_ns) / 1e6)]

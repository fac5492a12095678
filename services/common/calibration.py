"""Camera calibration: parsing ROS camera_info YAML and OpenCV FileStorage YAML/JSON, writing ROS camera_info
YAML, and the pinhole K and P matrices (pure functions)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import yaml

from schemas import CameraCalibration, Header
from services.common.geometry import Intrinsics


class CalibrationError(ValueError):
    pass


#: the rectification matrix of a monocular camera (row-major 3x3)
IDENTITY_R = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


def camera_matrix(fx: float, fy: float, cx: float, cy: float) -> tuple[float, ...]:
    """The pinhole camera matrix K (row-major 3x3, no skew)."""
    return (fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0)


def projection_matrix(K: Sequence[float]) -> tuple[float, ...]:
    """A monocular camera's projection matrix P = [K | 0] (row-major 3x4) from its K (row-major 3x3)."""
    return (K[0], K[1], K[2], 0.0, K[3], K[4], K[5], 0.0, K[6], K[7], K[8], 0.0)


def _matrix(node: Any, name: str, n: int) -> list[float]:
    """A ROS ``{rows, cols, data}`` mapping, an OpenCV ``!!opencv-matrix`` or a flat list."""
    data = node.get("data") if isinstance(node, dict) else node
    if data is None:
        raise CalibrationError(f"field {name!r} has no data")
    flat = np.asarray(data, dtype=np.float64).ravel()
    if n and flat.size != n:
        raise CalibrationError(f"field {name!r} has {flat.size} values, expected {n}")
    if not np.all(np.isfinite(flat)):
        raise CalibrationError(f"field {name!r} has a non-finite value")
    return [float(v) for v in flat]


def _first(doc: dict[str, Any], names: tuple[str, ...]) -> tuple[str, Any]:
    for n in names:
        if n in doc:
            return n, doc[n]
    raise CalibrationError(f"missing field: one of {', '.join(names)}")


def parse_calibration(text: str) -> CameraCalibration:
    """Parse a ROS ``camera_info`` YAML or an OpenCV FileStorage YAML/JSON calibration.

    ROS: ``image_width``, ``image_height``, ``camera_matrix``, ``distortion_model``,
    ``distortion_coefficients``, ``rectification_matrix``, ``projection_matrix``.
    OpenCV: ``camera_matrix``/``K``/``cameraMatrix``, ``distortion_coefficients``/``D``/``dist_coeffs``
    and ``image_width``/``image_height`` (or ``width``/``height``).
    """
    if text.startswith("%YAML"):
        text = text.split("\n", 1)[1] if "\n" in text else ""
    text = text.replace("!!opencv-matrix", "")
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CalibrationError(f"not YAML/JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise CalibrationError("calibration must be a mapping of fields")
    _, w = _first(doc, ("image_width", "width"))
    _, h = _first(doc, ("image_height", "height"))
    kname, knode = _first(doc, ("camera_matrix", "K", "cameraMatrix"))
    K = _matrix(knode, kname, 9)
    D: list[float] = []
    for dname in ("distortion_coefficients", "D", "dist_coeffs", "distCoeffs"):
        if dname in doc:
            D = _matrix(doc[dname], dname, 0)
            break
    model = str(doc.get("distortion_model", "plumb_bob" if len(D) <= 5 else "rational_polynomial"))
    R = _matrix(doc["rectification_matrix"], "rectification_matrix", 9) if "rectification_matrix" in doc else None
    P = _matrix(doc["projection_matrix"], "projection_matrix", 12) if "projection_matrix" in doc else None
    try:
        width, height = int(w), int(h)
    except (TypeError, ValueError):
        raise CalibrationError(f"image size {w!r} x {h!r} is not a number") from None
    cal = CameraCalibration(
        header=Header(seq=0, stamp_ns=0), width=width, height=height, distortion_model=model,
        D=tuple(D), K=tuple(K), R=tuple(R) if R else IDENTITY_R,
        P=tuple(P) if P else projection_matrix(K),
    )
    try:
        cal.validate()
    except ValueError as exc:
        raise CalibrationError(str(exc)) from None
    return cal


def calibration_of(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> CameraCalibration:
    """The calibration of an undistorted pinhole camera (D all zero, P = [K | 0])."""
    K = camera_matrix(fx, fy, cx, cy)
    return CameraCalibration(header=Header(seq=0, stamp_ns=0), width=width, height=height, D=(0.0,) * 5, K=K,
                             P=projection_matrix(K))


def intrinsics_of(cal: CameraCalibration) -> Intrinsics:
    K = cal.K
    return Intrinsics(cal.width, cal.height, K[0], K[4], K[2], K[5], tuple(cal.D) or (0.0,) * 5)


def _yaml_matrix(rows: int, cols: int, data: Sequence[float]) -> str:
    values = ", ".join(repr(float(v)) for v in data)
    return f"  rows: {rows}\n  cols: {cols}\n  data: [{values}]\n"


def ros_camera_info_yaml(intr: Intrinsics, name: str = "irisnav") -> str:
    """Pinhole intrinsics (plumb_bob) as a ROS camera_info YAML, in the layout ROS ``camera_calibration`` writes
    (one flow list a matrix, floats as Python's ``repr``: the bytes of ``irisnav render``'s SCENE.camera.yaml)."""
    K = camera_matrix(intr.fx, intr.fy, intr.cx, intr.cy)
    dist = list(intr.dist) + [0.0] * max(0, 5 - len(intr.dist))
    return (
        f"image_width: {intr.width}\n"
        f"image_height: {intr.height}\n"
        f"camera_name: {name}\n"
        "camera_matrix:\n" + _yaml_matrix(3, 3, K)
        + "distortion_model: plumb_bob\n"
        "distortion_coefficients:\n" + _yaml_matrix(1, len(dist), dist)
        + "rectification_matrix:\n" + _yaml_matrix(3, 3, IDENTITY_R)
        + "projection_matrix:\n" + _yaml_matrix(3, 4, projection_matrix(K))
    )

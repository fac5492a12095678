"""Camera calibration files: ROS camera_info YAML and OpenCV FileStorage YAML/JSON (pure parsing)."""

from __future__ import annotations

from typing import Any

import numpy as np
import yaml

from schemas import CameraCalibration, Header
from services.common.geometry import Intrinsics


class CalibrationError(ValueError):
    pass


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
        D=tuple(D), K=tuple(K), R=tuple(R) if R else (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0),
        P=tuple(P) if P else (K[0], K[1], K[2], 0.0, K[3], K[4], K[5], 0.0, K[6], K[7], K[8], 0.0),
    )
    try:
        cal.validate()
    except ValueError as exc:
        raise CalibrationError(str(exc)) from None
    return cal


def intrinsics_of(cal: CameraCalibration) -> Intrinsics:
    K = cal.K
    return Intrinsics(cal.width, cal.height, K[0], K[4], K[2], K[5], tuple(cal.D) or (0.0,) * 5)


def ros_camera_info_yaml(intr: Intrinsics, name: str = "irisnav") -> str:
    """ROS ``camera_calibration``-style YAML for pinhole intrinsics (plumb_bob)."""
    K = [intr.fx, 0.0, intr.cx, 0.0, intr.fy, intr.cy, 0.0, 0.0, 1.0]
    D = list(intr.dist) + [0.0] * (5 - len(intr.dist))
    P = [intr.fx, 0.0, intr.cx, 0.0, 0.0, intr.fy, intr.cy, 0.0, 0.0, 0.0, 1.0, 0.0]

    def mat(rows: int, cols: int, data: list[float]) -> dict[str, Any]:
        return {"rows": rows, "cols": cols, "data": [float(v) for v in data]}

    doc = {
        "image_width": intr.width, "image_height": intr.height, "camera_name": name,
        "camera_matrix": mat(3, 3, K), "distortion_model": "plumb_bob",
        "distortion_coefficients": mat(1, len(D), D),
        "rectification_matrix": mat(3, 3, [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]),
        "projection_matrix": mat(3, 4, P),
    }
    return yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)



"""Geometry of the model eye and of the camera looking at it (mm, right-handed frames).

Frames:
- camera frame: OpenCV (x right, y down, z forward);
- world frame: anything; a camera pose is ``T_cam_world`` (4x4) with ``X_cam = R X_world + t``;
- head frame: axes are the columns of ``EyeState.head_rotation`` (in world): x lateral, y down, z into the
  head, so the face looks along ``-z``. Eyelids and the backdrop are fixed in it; the eyeball turns in it.

The eye: a sphere of radius ``R`` (eyeball) centred at ``E``, gaze normal ``n`` (unit, out of the eye through
the pupil). The limbus is the circle where the plane ``(X - E) . n = d`` cuts the sphere, with radius ``r``
(the iris radius) and ``d = sqrt(R^2 - r^2)`` (about 10.45 mm for 12 mm / 5.9 mm). The iris is a flat disc in
that plane, the pupil a concentric disc in it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from services.common.anatomy import EYEBALL_RADIUS_MM, IRIS_RADIUS_MM
from services.common.transforms import rotation_between
from services.sim.errors import SynthError

FloatArray = NDArray[np.float64]

DEFAULT_PUPIL_RADIUS_MM = 2.0


def _vec3(name: str, value: object) -> FloatArray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise SynthError(f"{name} must be 3 finite numbers, got {value!r}")
    return v


@dataclass(frozen=True, eq=False)
class EyeState:
    """The eye in the world frame: where the eyeball is, where it looks, and its sizes (mm)."""

    eyeball_center_mm: FloatArray
    gaze: FloatArray
    head_rotation: FloatArray = field(default_factory=lambda: np.eye(3))
    eyeball_radius_mm: float = EYEBALL_RADIUS_MM
    iris_radius_mm: float = IRIS_RADIUS_MM
    pupil_radius_mm: float = DEFAULT_PUPIL_RADIUS_MM

    def __post_init__(self) -> None:
        object.__setattr__(self, "eyeball_center_mm", _vec3("eyeball_center_mm", self.eyeball_center_mm))
        g = _vec3("gaze", self.gaze)
        if np.linalg.norm(g) < 1e-9:
            raise SynthError("gaze must be a non-zero vector")
        object.__setattr__(self, "gaze", g / np.linalg.norm(g))
        H = np.asarray(self.head_rotation, dtype=np.float64)
        if H.shape != (3, 3) or not np.allclose(H @ H.T, np.eye(3), atol=1e-6) or np.linalg.det(H) < 0:
            raise SynthError("head_rotation must be a 3x3 rotation matrix")
        object.__setattr__(self, "head_rotation", H)
        R, r, p = self.eyeball_radius_mm, self.iris_radius_mm, self.pupil_radius_mm
        if not (0.0 < p < r < R):
            raise SynthError(
                f"need 0 < pupil_radius_mm < iris_radius_mm < eyeball_radius_mm, got {p}, {r}, {R}"
            )

    @property
    def limbus_depth_mm(self) -> float:
        """Distance from the eyeball centre to the limbus plane, ``sqrt(R^2 - r^2)``."""
        return math.sqrt(self.eyeball_radius_mm**2 - self.iris_radius_mm**2)


@dataclass(frozen=True, eq=False)
class EyeInCamera:
    """An :class:`EyeState` expressed in the camera frame, with its derived quantities."""

    eyeball_center: FloatArray  # E
    normal: FloatArray  # n, unit, out of the eye
    iris_center: FloatArray  # C = E + d n
    eye_rotation: FloatArray  # columns: the eye's own axes (z = -n); carries iris and sclera textures
    head_rotation: FloatArray  # columns: head axes
    eyeball_radius: float
    iris_radius: float
    pupil_radius: float
    limbus_depth: float

    @property
    def iris_faces_camera(self) -> bool:
        """True when the camera is on the outer side of the limbus plane, so the whole iris disc is visible."""
        return float(np.dot(-self.eyeball_center, self.normal)) > self.limbus_depth + 1e-9


def eye_in_camera(eye: EyeState, T_cam_world: FloatArray) -> EyeInCamera:
    """Transform the eye into the camera frame; raises SynthError unless the eyeball is wholly in front."""
    T = np.asarray(T_cam_world, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SynthError("T_cam_world must be a finite 4x4 matrix")
    R, t = T[:3, :3], T[:3, 3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
        raise SynthError("T_cam_world's rotation part is not orthonormal")
    E = R @ eye.eyeball_center_mm + t
    dist = float(np.linalg.norm(E))
    # the cone of rays tangent to the sphere must stay in front of the camera (silhouette is an ellipse)
    if dist <= eye.eyeball_radius_mm or E[2] <= 0 or math.acos(E[2] / dist) + math.asin(
        eye.eyeball_radius_mm / dist
    ) >= math.radians(89.0):
        raise SynthError(f"eyeball (centre {E.round(2).tolist()} mm in the camera frame) is not wholly in front")
    n = R @ eye.gaze
    head = R @ eye.head_rotation
    eye_rot = rotation_between(-head[:, 2], n) @ head
    d = eye.limbus_depth_mm
    return EyeInCamera(
        eyeball_center=E,
        normal=n,
        iris_center=E + d * n,
        eye_rotation=eye_rot,
        head_rotation=head,
        eyeball_radius=eye.eyeball_radius_mm,
        iris_radius=eye.iris_radius_mm,
        pupil_radius=eye.pupil_radius_mm,
        limbus_depth=d,
    )

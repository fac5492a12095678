"""``synthetic-arm:SCENARIO``: the synthetic eye seen by the camera on the (simulated) arm.

The eye is held in the world (the robot base frame) and turned by the scenario; every frame is rendered from the
camera pose the arm last reported on ``arm/state`` (``ArmState.camera``), so moving the arm moves the view.

Placement: the first arm state fixes the eye rig (the scenario's world frame) in the base frame: the initial camera
gets the scenario's start position and optical axis in the rig, and the rig's x axis (the eye's turning axis, "the
world x axis") is the base x axis. The eye then starts ~224 mm in front of the camera, near the image centre and
seen 8 degrees obliquely, so the arm has to move and turn to face it.

Each frame carries the time of the camera pose it was rendered from as its stamp (the exposure time of a real
camera), so the arm looks up exactly that pose when it turns the eye pose into base coordinates.
"""

from __future__ import annotations

import collections
import logging

import numpy as np
from numpy.typing import NDArray

from schemas import ArmState, CameraCalibration
from services.capture.sources import IndexedSource
from services.common.calibration import calibration_of
from services.common.errors import BadInput
from services.common.images import Frame
from services.common.transforms import BadPose, checked_pose_from_msg, invert, transform

try:  # the renderer is part of the irisnav tools package
    from services.sim import SynthError, Truth, render
    from services.sim.scenes import ArmScenario, get_arm_scenario
except ImportError as exc:  # pragma: no cover - broken install
    raise ImportError(f"closed-loop synthetic source needs services.sim: {exc}") from exc

log = logging.getLogger("irisnav.capture")

F64 = NDArray[np.float64]
BASE_X = np.array([1.0, 0.0, 0.0])


def _frame(z: F64, hint: F64, fallback: F64) -> F64:
    """A rotation whose z axis is ``z`` and whose x axis is ``hint`` (or ``fallback``) made perpendicular to it."""
    x = hint - float(np.dot(hint, z)) * z
    if np.linalg.norm(x) < 1e-3:
        x = fallback - float(np.dot(fallback, z)) * z
    x = x / np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def rig_pose(T_base_cam0: F64, T_rig_cam_start: F64, axis: F64 = BASE_X) -> F64:
    """``T_base_rig``: where the eye rig goes, given the arm's first camera pose.

    The first camera gets the position and optical axis of ``T_rig_cam_start`` in the rig (its roll about the
    optical axis is its own); of the rotations that allow that, the one taking the rig's x axis (the eye's turning
    axis) closest to ``axis`` is used: exactly onto it when the start pose is turned about x only.
    """
    z_cam = T_base_cam0[:3, 2] / np.linalg.norm(T_base_cam0[:3, 2])
    z_rig = T_rig_cam_start[:3, 2] / np.linalg.norm(T_rig_cam_start[:3, 2])
    R = _frame(z_cam, axis, T_base_cam0[:3, 0]) @ _frame(z_rig, BASE_X, np.array([0.0, 1.0, 0.0])).T
    return transform(R, T_base_cam0[:3, 3] - R @ T_rig_cam_start[:3, 3])


class ArmFollowingSource(IndexedSource):
    """Renders the scenario's frames in order from the newest camera pose handed to :meth:`follow`.

    ``read`` needs one pose first (the capture shell waits for it). A pose that cannot see the eye (it is not
    wholly in front of the camera) gives a plain grey frame with no truth, counted as ``eye_out_of_view``.
    """

    def __init__(self, scenario_name: str) -> None:
        try:
            self.scenario: ArmScenario = get_arm_scenario(scenario_name)
        except SynthError as exc:
            raise BadInput(str(exc)) from None
        scene = self.scenario.scene
        cam = scene.camera
        self.name = f"closed-loop synthetic scenario {scenario_name}"
        self.fps: float | None = scene.fps
        self.calibration: CameraCalibration | None = calibration_of(cam.width, cam.height, cam.fx, cam.fy,
                                                                    cam.cx, cam.cy)
        self.last_truth: Truth | None = None
        #: the stamp of the camera pose the last frame was rendered from
        self.last_stamp_ns: int | None = None
        self.counters: collections.Counter[str] = collections.Counter()
        self.T_base_rig: F64 | None = None
        self._camera: tuple[int, F64] | None = None
        self._i = 0

    @property
    def following(self) -> bool:
        """True once an arm state with a usable camera pose has arrived."""
        return self._camera is not None

    def follow(self, state: ArmState) -> None:
        """Take the camera pose of an arm state (the first one also places the eye)."""
        if not state.connected or state.camera is None:
            self.counters["rejected.no_camera_pose"] += 1
            return
        try:
            T = checked_pose_from_msg(state.camera)
        except BadPose as exc:
            self.counters["rejected.bad_camera_pose"] += 1
            log.warning("ignoring arm state seq=%d: %s", state.header.seq, exc)
            return
        if self.T_base_rig is None:
            self.T_base_rig = rig_pose(T, self.scenario.T_world_camera_start())
            log.info("eye rig placed in the base frame at %s mm", np.round(self.T_base_rig[:3, 3], 1).tolist())
        self._camera = (state.header.stamp_ns, T)
        self.counters["arm_states"] += 1

    def read(self) -> Frame | None:
        scene = self.scenario.scene
        if self._i >= scene.frames:
            return None
        if self._camera is None or self.T_base_rig is None:
            raise RuntimeError("ArmFollowingSource.read() before any arm state: call follow() first")
        stamp_ns, T_base_cam = self._camera
        spec = scene.spec(self._i)
        T_cam_rig = invert(T_base_cam) @ self.T_base_rig
        try:
            img, truth = render(spec.camera, T_cam_rig, spec.eye, spec.appearance, scene.frame_rng(self._i),
                                frame=self._i)
        except SynthError as exc:
            self.counters["eye_out_of_view"] += 1
            if self.counters["eye_out_of_view"] == 1:
                log.warning("frame %d: the camera does not see the eye (%s); sending a blank frame", self._i, exc)
            img, truth = np.full((spec.camera.height, spec.camera.width, 3), 128, np.uint8), None
        self._i += 1
        self.last_truth, self.last_stamp_ns = truth, stamp_ns
        return img

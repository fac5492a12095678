"""The one interface every arm backend (sim, ur) implements, and the commands the node emits.

Poses here are 4x4 homogeneous TCP poses in the robot base frame, in mm; a backend converts to its
robot's units (ur_rtde: metres and axis-angle rotation vectors) at its own boundary only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from services.arm.core import FloatArray


class ArmBackendError(RuntimeError):
    """A backend failed (connection lost, call timed out, robot refused)."""


class ArmConnectError(ArmBackendError):
    """Connecting failed: refused, timed out, or the far end never answered."""


class MotionRefused(ArmBackendError):
    """A motion command was refused because the backend is not in a state to move."""


@dataclass(frozen=True)
class BackendState:
    """What a backend reports each tick."""

    tcp: FloatArray  # T_base_tcp, mm
    joints: tuple[float, ...] = ()
    connected: bool = True
    protective_stop: bool = False
    emergency_stop: bool = False
    ready: bool = True  # powered, running, in normal mode, state data fresh
    detail: str = ""

    @property
    def ok_to_move(self) -> bool:
        return self.connected and self.ready and not self.protective_stop and not self.emergency_stop

    @property
    def limit(self) -> str:
        """The backend condition that forbids motion, or ""."""
        if not self.connected:
            return "disconnected"
        if self.emergency_stop:
            return "estop"
        if self.protective_stop:
            return "protective_stop"
        if not self.ready:
            return "robot_not_ready"
        return ""


def disconnected_state(detail: str) -> BackendState:
    return BackendState(tcp=np.full((4, 4), np.nan), connected=False, ready=False, detail=detail)


@dataclass(frozen=True)
class ServoCommand:
    """Continuous servoing: the next commanded TCP pose for this control tick."""

    tcp: FloatArray


@dataclass(frozen=True)
class MoveCommand:
    """A step move (linear in tool space) to a TCP pose at the given speed and acceleration."""

    tcp: FloatArray
    speed_mm_s: float
    accel_mm_s2: float
    #: the rotation limits of the move (a backend that can set them separately does; the speed is already
    #: chosen so the rotation keeps within them)
    w_max_rad_s: float | None = None
    alpha_max_rad_s2: float | None = None


@dataclass(frozen=True)
class StopCommand:
    reason: str = ""


Command = ServoCommand | MoveCommand | StopCommand


class ArmBackend(Protocol):
    def connect(self, timeout_s: float) -> None: ...

    def state(self) -> BackendState: ...

    def servo(self, tcp: FloatArray) -> None: ...

    def move(self, tcp: FloatArray, speed_mm_s: float, accel_mm_s2: float, w_max_rad_s: float | None = None,
             alpha_max_rad_s2: float | None = None) -> None: ...

    def stop(self) -> None: ...

    def close(self) -> None: ...


@dataclass
class ApplyResult:
    sent: int = 0
    refused: list[str] = field(default_factory=list)


def apply_commands(backend: ArmBackend, commands: list[Command]) -> ApplyResult:
    """Apply the node's commands to a backend (for the shell); a refusal or failure is recorded,
    never raised, and a failed motion command is followed by a stop attempt."""
    result = ApplyResult()
    for cmd in commands:
        try:
            if isinstance(cmd, ServoCommand):
                backend.servo(cmd.tcp)
            elif isinstance(cmd, MoveCommand):
                backend.move(cmd.tcp, cmd.speed_mm_s, cmd.accel_mm_s2, cmd.w_max_rad_s, cmd.alpha_max_rad_s2)
            else:
                backend.stop()
            result.sent += 1
        except ArmBackendError as exc:
            result.refused.append(str(exc))
            if not isinstance(cmd, StopCommand):
                try:
                    backend.stop()
                except ArmBackendError as stop_exc:
                    result.refused.append(str(stop_exc))
    return result

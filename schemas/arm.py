"""Arm targets, state and the enable / e-stop command (poses after Foxglove's Pose)."""

from __future__ import annotations

from typing import Literal

import msgspec

from schemas.base import Message, check_finite, check_name, check_text, check_unit, register


class Vector3(msgspec.Struct, frozen=True):
    x: float
    y: float
    z: float


class Quaternion(msgspec.Struct, frozen=True):
    x: float
    y: float
    z: float
    w: float


class Pose(msgspec.Struct, frozen=True):
    """Position in mm and orientation as a unit quaternion, in the frame the message names."""

    position: Vector3
    orientation: Quaternion

    def validate(self) -> None:
        p, q = self.position, self.orientation
        check_finite("pose", p.x, p.y, p.z, q.x, q.y, q.z, q.w)
        check_unit("pose orientation", (q.x, q.y, q.z, q.w), "quaternion")


@register
class ArmTarget(Message, frozen=True, kw_only=True):
    """A requested TCP pose in the robot base frame (``header.frame_id``)."""

    SCHEMA = "ArmTarget"
    tcp: Pose
    source_seq: int = -1

    def validate(self) -> None:
        self.tcp.validate()


ArmMode = Literal["disconnected", "disabled", "idle", "tracking", "holding", "stopped", "estop", "fault"]


@register
class ArmState(Message, frozen=True, kw_only=True):
    """What the arm is doing; ``limit`` names the safety rule holding it, if any."""

    SCHEMA = "ArmState"
    mode: ArmMode
    tcp: Pose
    target: Pose | None = None
    camera: Pose | None = None
    enabled: bool = False
    connected: bool = False
    limit: str = ""
    distance_mm: float | None = None
    error_deg: float | None = None
    rejected: int = 0
    #: issue time of the latest e-stop the arm has seen (0: none since it started); an enable issued before it
    #: is refused, and ``irisnav status`` stops resending an enable the moment this is newer than it
    estop_ns: int = 0
    #: the id of the last operator command the arm applied, and why it refused the last one it refused
    command_id: str = ""
    command_refused: str = ""

    def validate(self) -> None:
        check_name("limit", self.limit, allow_empty=True)
        check_name("command_id", self.command_id, allow_empty=True)
        check_text("command_refused", self.command_refused, 256)
        self.tcp.validate()
        if self.target is not None:
            self.target.validate()
        if self.camera is not None:
            self.camera.validate()


@register
class ArmEnable(Message, frozen=True, kw_only=True):
    """Operator command: enable/disable motion; ``estop`` stops at once and latches until a new enable.

    ``command_id`` names one operator decision and ``issued_ns`` is when it was made (the operator console's
    clock); resends repeat both, so the arm applies a command once. An enable not issued after the latest
    e-stop is refused, so a late resend or a replay cannot undo an e-stop."""

    SCHEMA = "ArmEnable"
    enable: bool
    estop: bool = False
    operator: str = ""
    command_id: str = ""
    issued_ns: int = 0

    def validate(self) -> None:
        check_name("operator", self.operator, allow_empty=True)
        check_name("command_id", self.command_id, allow_empty=True)
        if self.issued_ns < 0:
            raise ValueError(f"issued_ns {self.issued_ns} is negative")


@register
class Health(Message, frozen=True, kw_only=True):
    """A service's periodic report: state, counters (received, published, dropped, rejected...)."""

    SCHEMA = "Health"
    service: str
    state: Literal["starting", "running", "degraded", "stopping"] = "running"
    counters: dict[str, int] = msgspec.field(default_factory=dict)
    rates_hz: dict[str, float] = msgspec.field(default_factory=dict)
    detail: str = ""

    def validate(self) -> None:
        check_name("service", self.service)
        check_text("detail", self.detail)

"""The recorder's drawing state machine: ``handle(topic, msg)`` -> Rerun entities. No I/O.

Besides the entities of each message it turns changes into text-log lines: an eye lost or found,
the fit's failure reason, an arm mode or safety limit, a service reporting more rejected or dropped
messages, or a state other than running.
"""

from __future__ import annotations

import collections

from schemas import (
    ArmEnable,
    ArmState,
    ArmTarget,
    CameraCalibration,
    CompressedImage,
    EyePose,
    EyeTruth,
    Health,
    IrisFit,
    Message,
    RawImage,
    Regions,
)
from services.recorder import core
from services.recorder.config import RecorderConfig
from services.recorder.core import Entity

ALERT_MODES = {"stopped", "estop", "fault", "disconnected"}
#: services whose health changes are followed (the name is the message's own: bounded, so names cannot fill memory)
MAX_SERVICES = 256
WATCHED_COUNTERS = ("rejected.", "dropped.")


class SceneNode:
    def __init__(self, config: RecorderConfig) -> None:
        self.config = config
        self.counters: collections.Counter[str] = collections.Counter()
        self._tracked: bool | None = None
        self._fit_reason: str | None = None
        self._arm: tuple[str, str] | None = None
        self._health: dict[str, tuple[str, dict[str, int]]] = {}

    def handle(self, topic: str, msg: Message) -> list[Entity]:
        out = core.timing_entities(topic, msg.header)
        out += self._entities(msg)
        self.counters[f"drawn.{topic}"] += 1
        return out

    def _entities(self, msg: Message) -> list[Entity]:
        if isinstance(msg, RawImage | CompressedImage):
            return core.frame_entities(msg, self.config.jpeg_quality)
        if isinstance(msg, CameraCalibration):
            return core.calibration_entities(msg)
        if isinstance(msg, Regions):
            return [*core.regions_entities(msg), core.scalar("skipped/detect", msg.skipped)]
        if isinstance(msg, IrisFit):
            return [*core.fit_entities(msg), core.scalar("skipped/fit", msg.skipped), *self._fit_change(msg)]
        if isinstance(msg, EyePose):
            return [*core.eye_entities(msg, self.config.standoff_mm, self.config.gaze_arrow_mm),
                    core.scalar("skipped/pose", msg.skipped), *self._eye_change(msg)]
        if isinstance(msg, EyeTruth):
            return core.truth_entities(msg, self.config.gaze_arrow_mm)
        if isinstance(msg, ArmState):
            return [*core.arm_entities(msg), *self._arm_change(msg)]
        if isinstance(msg, ArmTarget):
            return [(core.ARM_TARGET, core.transform(msg.tcp))]
        if isinstance(msg, ArmEnable):
            what = "E-STOP" if msg.estop else ("enable" if msg.enable else "disable")
            return [core.text(f"arm {what} by {msg.operator or 'unknown operator'}",
                              "WARN" if msg.estop else "INFO")]
        if isinstance(msg, Health):
            return self._health_change(msg)
        return []

    def _eye_change(self, msg: EyePose) -> list[Entity]:
        was, self._tracked = self._tracked, msg.tracked
        if was is None or was == msg.tracked:
            return []
        return [core.text(f"eye found (seq {msg.header.seq})", "INFO") if msg.tracked
                else core.text(f"eye lost (seq {msg.header.seq})")]

    def _fit_change(self, msg: IrisFit) -> list[Entity]:
        reason = "" if msg.found else (msg.reason or "no iris")
        was, self._fit_reason = self._fit_reason, reason
        if reason == (was or ""):
            return []
        return [core.text(f"fit: {reason} (seq {msg.header.seq})") if reason
                else core.text(f"fit: iris found again (seq {msg.header.seq})", "INFO")]

    def _arm_change(self, msg: ArmState) -> list[Entity]:
        now = (msg.mode, msg.limit)
        was, self._arm = self._arm, now
        if now == was:
            return []
        level = "WARN" if msg.mode in ALERT_MODES or msg.limit else "INFO"
        limit = f", held by {msg.limit}" if msg.limit else ""
        return [core.text(f"arm {msg.mode}{limit}", level)]

    def _health_change(self, msg: Health) -> list[Entity]:
        if msg.service not in self._health and len(self._health) >= MAX_SERVICES:
            self.counters["health.untracked"] += 1
            return []
        state, counters = self._health.get(msg.service, ("running", {}))
        self._health[msg.service] = (msg.state, dict(msg.counters))
        out: list[Entity] = []
        if msg.state != state and msg.state != "running":
            detail = f": {msg.detail}" if msg.detail else ""
            out.append(core.text(f"{msg.service} is {msg.state}{detail}"))
        for name, value in sorted(msg.counters.items()):
            grew = value - counters.get(name, 0)
            if name.startswith(WATCHED_COUNTERS) and grew > 0:
                out.append(core.text(f"{msg.service}: {name} +{grew} (total {value})"))
        return out

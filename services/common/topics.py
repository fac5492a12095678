"""Key names: the one module that builds Zenoh keys (docs/ARCHITECTURE.md §3).

``irisnav/<cell>/<camera>/{image,camera_info,regions,iris,eye,truth}`` (truth: synthetic source only),
``irisnav/<cell>/arm/{target,state,enable}``, ``irisnav/<cell>/alive/<service>`` and
``irisnav/<cell>/health/<service>``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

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

ROOT = "irisnav"
CAMERA_TOPICS = ("image", "camera_info", "regions", "iris", "eye", "truth")
ARM_TOPICS = ("arm/target", "arm/state", "arm/enable")

#: which message types may arrive on each topic; anything else is rejected as ``wrong_type``
TOPIC_TYPES: dict[str, tuple[type[Message], ...]] = {
    "image": (RawImage, CompressedImage),
    "camera_info": (CameraCalibration,),
    "regions": (Regions,),
    "iris": (IrisFit,),
    "eye": (EyePose,),
    "truth": (EyeTruth,),
    "arm/target": (ArmTarget,),
    "arm/state": (ArmState,),
    "arm/enable": (ArmEnable,),
    "health": (Health,),
}

_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


def check_name(kind: str, value: str) -> str:
    """A cell, camera or service name: letters, digits, '_' and '-' only (no key wildcards)."""
    if not _NAME.match(value):
        raise ValueError(f"{kind} name {value!r} may only contain letters, digits, '_' and '-'")
    return value


@dataclass(frozen=True)
class Keys:
    cell: str = "or1"
    camera: str = "cam0"

    def __post_init__(self) -> None:
        check_name("cell", self.cell)
        check_name("camera", self.camera)

    def topic(self, topic: str) -> str:
        """Full key of a topic suffix such as ``image`` or ``arm/state``."""
        if topic in CAMERA_TOPICS:
            return f"{ROOT}/{self.cell}/{self.camera}/{topic}"
        if topic in ARM_TOPICS:
            return f"{ROOT}/{self.cell}/{topic}"
        raise KeyError(f"unknown topic {topic!r}; known: {', '.join(CAMERA_TOPICS + ARM_TOPICS)}")

    def alive(self, service: str) -> str:
        return f"{ROOT}/{self.cell}/alive/{check_name('service', service)}"

    def alive_all(self) -> str:
        return f"{ROOT}/{self.cell}/alive/*"

    def health(self, service: str) -> str:
        return f"{ROOT}/{self.cell}/health/{check_name('service', service)}"

    def health_all(self) -> str:
        return f"{ROOT}/{self.cell}/health/*"

    def everything(self) -> str:
        return f"{ROOT}/{self.cell}/**"

    def topic_of(self, key: str) -> str | None:
        """Inverse of :meth:`topic` (and ``health``) for this cell/camera; None if not ours."""
        for t in CAMERA_TOPICS + ARM_TOPICS:
            if key == self.topic(t):
                return t
        if key.startswith(f"{ROOT}/{self.cell}/health/"):
            return "health"
        return None

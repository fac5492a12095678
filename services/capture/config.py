"""Capture settings (defaults < TOML ``[capture]`` < flags)."""

from __future__ import annotations

from typing import Literal

import msgspec


class CaptureConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    source: str = "synthetic:paper1080"
    calibration: str | None = None
    #: frames per second; None = the source's own rate; 0 = as fast as possible
    rate: float | None = None
    #: lockstep: publish the next frame only when this topic echoes the last seq ("" = off)
    ack: str = ""
    ack_timeout_s: float = 2.0
    frames: int = 0
    loop: bool = False
    transport: Literal["raw", "jpeg"] = "raw"
    #: pixels sent: "auto" = as the source gives them, except that a source whose first frame has three equal
    #: channels (a mono NIR or grayscale camera read through a colour API) is sent as mono8; or force one
    pixel_format: Literal["auto", "bgr8", "mono8"] = "auto"
    jpeg_quality: int = 90
    camera_info_every: int = 30
    wait_match_s: float = 10.0
    frame_id: str = "camera"
    #: header stamp: "wall" (capture clock) or "media" (frame index / source rate, reproducible replays)
    stamp: Literal["wall", "media"] = "wall"
    #: services whose liveliness must be visible before the first frame (a whole graph is listening)
    wait_alive: list[str] = msgspec.field(default_factory=list)
    wait_alive_s: float = 30.0
    #: a live camera (``camera:``) that repeats its last frame this many times in a row has frozen (a sensor's
    #: noise never repeats): its frames are not published until the picture changes, so the eye pose goes stale and the
    #: arm stops; a frozen view with fresh stamps would otherwise keep an eye pose fixed in the moving camera's
    #: frame, a target that walks away with the camera. Replays and still images repeat frames by design and are
    #: not checked. 0 = off
    frozen_after_frames: int = 15

    def validate(self) -> None:
        if ":" not in self.source:
            raise ValueError(f"source {self.source!r} must be video:PATH, images:DIR, camera:INDEX|URL "
                             "or synthetic:SCENE")
        if self.rate is not None and self.rate < 0:
            raise ValueError(f"rate {self.rate} must be >= 0")
        if self.frames < 0:
            raise ValueError(f"frames {self.frames} must be >= 0")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality {self.jpeg_quality} must be in 1..100")
        if self.frozen_after_frames < 0:
            raise ValueError(f"frozen_after_frames {self.frozen_after_frames} must be >= 0 (0 = off)")
        if self.camera_info_every < 1:
            raise ValueError(f"camera_info_every {self.camera_info_every} must be >= 1")
        if self.ack_timeout_s <= 0:
            raise ValueError(f"ack_timeout_s {self.ack_timeout_s} must be > 0")

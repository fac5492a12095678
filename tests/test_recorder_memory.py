"""The recorder's memory is bounded: after a warm-up, recording more frames does not grow it.

Frames and everything derived from them go through the recorder's own path (``Recorder._record``: decode,
MCAP log; ``Recorder._draw_safely``: the scene node and the Rerun recording stream with its real file sink),
in process, and the resident memory is read from ``/proc/self/status``. The service's Rerun batcher cuts a
chunk per entity every 200 ms; here every frame is flushed into chunks of its own, so that a cost per chunk
(Rerun's footer manifest held in memory: ~2 KB a chunk, 34 chunks and ~78 KB a frame here, ~30 MB a
minute in the 60 frames/s soak) shows within seconds: with the footer on, the first test fails (~46 MB).
"""

from __future__ import annotations

import gc
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
from rerun.chunk import RrdReader

from schemas import (
    ArmState,
    ArmTarget,
    Box,
    CompressedImage,
    EllipseMsg,
    EyePose,
    EyeTruth,
    Header,
    Health,
    IrisFit,
    Message,
    Pose,
    Quaternion,
    Regions,
    StageStamp,
    Vector3,
    encode,
)
from services.common.topics import Keys
from services.recorder import core
from services.recorder.config import RecorderConfig
from services.recorder.mcaplog import McapLog, log_info
from services.recorder.recorder import Recorder, Tapped
from services.recorder.viewer import close_recording, open_recording

KEYS = Keys("or1", "cam0")
WARM_UP_FRAMES = 200
MEASURED_FRAMES = 600
#: growth allowed over MEASURED_FRAMES after the warm-up (allocator noise is ~2 MB; the footer manifest was ~50 MB)
MAX_GROWTH_MB = 12.0
POSE = Pose(Vector3(100.0, -20.0, 300.0), Quaternion(0.0, 0.0, 0.0, 1.0))
ELLIPSE = EllipseMsg(320.0, 240.0, 40.0, 35.0, 10.0)
T0_NS = 1_765_000_000_000_000_000


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmRSS in /proc/self/status")


def jpegs(n: int = 4) -> list[bytes]:
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        img = (rng.random((480, 640, 3)) * 60 + np.linspace(0, 180, 640)[None, :, None]).astype(np.uint8)
        out.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes())
    return out


def frame_messages(seq: int, frames: list[bytes]) -> list[tuple[str, Message]]:
    """What the closed-loop graph publishes for one frame (and a health report now and then)."""
    stamp = T0_NS + seq * 16_666_667
    h = Header(seq=seq, stamp_ns=stamp, frame_id="camera", trace=(StageStamp("capture", stamp, stamp + 500_000),))
    out: list[tuple[str, Message]] = [
        ("image", CompressedImage(header=h, format="jpeg", data=frames[seq % len(frames)])),
        ("regions", Regions(header=h, image_width=640, image_height=480,
                            boxes=(Box("iris", 0, 0.9, 280.0, 200.0, 360.0, 280.0),))),
        ("iris", IrisFit(header=h, found=True, iris=ELLIPSE, sclera_center_px=(321.0, 241.0), inliers=100,
                         residual_px=0.1, confidence=0.9)),
        ("eye", EyePose(header=h, tracked=True, center_mm=(0.5, -0.25, 100.0), normal=(0.0, 0.0, -1.0),
                        eyeball_center_mm=(0.5, -0.25, 110.45), confidence=0.9, iris=ELLIPSE, ambiguity="sclera")),
        ("truth", EyeTruth(header=h, iris=ELLIPSE, iris_center_px=(320.0, 240.0), center_mm=(0.5, -0.25, 100.0),
                           normal=(0.0, 0.0, -1.0), eyeball_center_mm=(0.5, -0.25, 110.45), iris_radius_mm=5.9)),
        ("arm/target", ArmTarget(header=h, tcp=POSE, source_seq=seq)),
        ("arm/state", ArmState(header=h, mode="tracking", tcp=POSE, target=POSE, camera=POSE, enabled=True,
                               connected=True, distance_mm=210.0, error_deg=0.5)),
    ]
    if seq % 30 == 0:
        out.append(("health", Health(header=h, service="detect", counters={"published.regions": seq},
                                     rates_hz={"image": 60.0})))
    return out


def key_of(topic: str) -> str:
    return KEYS.health("detect") if topic == "health" else KEYS.topic(topic)


def record_frames(r: Recorder, mcap: McapLog, first: int, n: int, frames: list[bytes]) -> None:
    assert r.rec is not None
    for seq in range(first, first + n):
        for topic, msg in frame_messages(seq, frames):
            payload, encoding = encode(msg)
            r._record(Tapped(key_of(topic), payload, encoding, T0_NS + seq * 16_666_667))
            while (item := r.inbox.get(timeout=0)) is not None:
                r._draw_safely(r.rec, item)
        r.rec.flush(timeout_sec=0.0)  # this frame's rows become chunks now (the service: every 200 ms)
        if seq % 30 == 0:
            mcap.flush()


def test_recording_frames_after_the_warm_up_does_not_grow_memory(tmp_path: Path) -> None:
    cfg = RecorderConfig(rrd=str(tmp_path / "run.rrd"), mcap=str(tmp_path / "run.mcap"))
    mcap = McapLog(cfg.mcap)
    rec = open_recording(cfg, None)
    assert rec is not None
    r = Recorder(cfg, KEYS, mcap, rec)
    frames = jpegs()
    try:
        record_frames(r, mcap, 0, WARM_UP_FRAMES, frames)
        gc.collect()
        before = rss_mb()
        record_frames(r, mcap, WARM_UP_FRAMES, MEASURED_FRAMES, frames)
        gc.collect()
        growth = rss_mb() - before
    finally:
        close_recording(rec)
        mcap.close()
    total = WARM_UP_FRAMES + MEASURED_FRAMES
    assert growth < MAX_GROWTH_MB, (f"RSS grew {growth:.1f} MB over {MEASURED_FRAMES} frames after a warm-up of "
                                    f"{WARM_UP_FRAMES} ({1024 * growth / MEASURED_FRAMES:.0f} KB a frame)")
    # nothing was given up for it: every message is in the log, every frame in the recording
    assert r.counters["rerun.error"] == 0 and r.counters["mcap.written"] == total * 7 + len(range(0, total, 30))
    counts = log_info(cfg.mcap).counts()
    assert counts[KEYS.topic("image")] == total and counts[KEYS.topic("arm/state")] == total
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no footer/manifest": read by a whole-file scan, as the viewer does
        image_rows = sum(c.num_rows for c in RrdReader(cfg.rrd).stream().to_chunks()
                         if c.entity_path == f"/{core.IMAGE}")
    assert image_rows == total


def has_footer(path: Path) -> bool:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        RrdReader(path)
    return not any("no footer" in str(w.message) for w in caught)


@pytest.mark.parametrize("footer", [False, True])
def test_the_rrd_footer_is_written_only_when_asked_for(tmp_path: Path, footer: bool) -> None:
    cfg = RecorderConfig(rrd=str(tmp_path / "run.rrd"), rrd_footer=footer)
    rec = open_recording(cfg, None)
    assert rec is not None
    rec.log(core.LOG, core.text("hello")[1])
    close_recording(rec)
    assert has_footer(tmp_path / "run.rrd") is footer

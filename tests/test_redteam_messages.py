"""Red team, no single message may stop a service, fill its memory or lose data (issue 12, requirements 6-9):
deeply nested messages, unbounded or non-finite fields, a JPEG that lies about its size, a recorder that
overwrote the last run's log or died silently, and health reports filed under a forged name."""

from __future__ import annotations

import collections
import logging
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import msgspec
import numpy as np
import pytest

from schemas import (
    ArmEnable,
    Box,
    CameraCalibration,
    CompressedImage,
    DecodeError,
    EyePose,
    Header,
    Health,
    Malformed,
    RawImage,
    Regions,
    decode,
    decode_any,
    encode,
    encoding_of,
    registered,
)
from services.common.bus import Received
from tests.golden.make_golden import HEADER, samples

ROOT = Path(__file__).resolve().parents[1]
DEEP = b"\x91" * 1000 + b"\x00"  # [[[...[0]...]]], 1000 deep: 1 KB


def nested(name: str) -> bytes:
    """A valid golden message of type ``name`` with one more (unknown) field holding a 1000-deep array."""
    raw = encode(samples()[name])[0]
    fields = msgspec.msgpack.decode(raw)
    assert raw[0] == 0x80 + len(fields)  # a fixmap
    return bytes([raw[0] + 1]) + raw[1:] + msgspec.msgpack.encode("zz") + DEEP


# ---- 6. deep nesting is a counted DecodeError, never a RecursionError ---------------------------------------------
@pytest.mark.parametrize("name", sorted(registered()))
def test_a_deeply_nested_message_is_a_decode_error(name: str) -> None:
    cls = registered()[name]
    payload = nested(name)
    assert len(payload) < 1500
    with pytest.raises(DecodeError):
        decode(cls, payload, encoding_of(cls))
    with pytest.raises(DecodeError):
        decode_any(payload, encoding_of(cls))


class Svc:
    def __init__(self) -> None:
        self.counters: collections.Counter[str] = collections.Counter()
        self.log = logging.getLogger("test.redteam")
        self.published: list[tuple[str, Any]] = []
        self.publisher = SimpleNamespace(put=lambda t, m: self.published.append((t, m)))


def test_nested_messages_do_not_escape_dispatch_in_any_stage() -> None:
    """The shared dispatch (detect, fit, pose) and the arm's own: counted as rejected.malformed."""
    from services.arm.__main__ import dispatch as arm_dispatch
    from services.arm.config import ArmConfig
    from services.arm.node import ArmNode
    from services.common.run import dispatch

    class Node:
        counters: collections.Counter[str] = collections.Counter()

        def handle(self, topic: str, msg: Any, now_ns: int) -> list[Any]:
            raise AssertionError("a nested message reached the node")

    svc = Svc()
    for topic, name in (("image", "RawImage"), ("camera_info", "CameraCalibration"), ("regions", "Regions"),
                        ("iris", "IrisFit")):
        dispatch(svc, "stage", Node(), Received(topic, nested(name), encoding_of(registered()[name]), 0))  # type: ignore[arg-type]
    assert svc.counters["rejected.malformed"] == 4
    arm = Svc()
    node = ArmNode(ArmConfig())
    for topic, name in (("eye", "EyePose"), ("arm/enable", "ArmEnable")):
        arm_dispatch(arm, node, Received(topic, nested(name), encoding_of(registered()[name]), 0))  # type: ignore[arg-type]
    assert arm.counters["rejected.malformed"] == 2 and not node.enabled


def test_nested_messages_do_not_stop_the_recorder_writer(tmp_path: Path) -> None:
    from services.common.topics import Keys
    from services.recorder.config import RecorderConfig
    from services.recorder.mcaplog import LogReader, McapLog
    from services.recorder.recorder import Recorder, Tapped

    keys = Keys()
    rec = Recorder(RecorderConfig(mcap=str(tmp_path / "r.mcap")), keys, McapLog(tmp_path / "r.mcap"), None)
    for name, topic in (("EyePose", "eye"), ("Health", "health"), ("ArmState", "arm/state")):
        key = keys.health("pose") if topic == "health" else keys.topic(topic)
        rec.tap.put(Tapped(key, nested(name), encoding_of(registered()[name]), time.time_ns()))
    good = encode(samples()["EyePose"])
    rec.tap.put(Tapped(keys.topic("eye"), good[0], good[1], time.time_ns()))
    rec._tap_closed.set()
    rec.write_loop()  # returns (does not raise) once the queue is drained
    assert rec.counters["rejected.malformed"] == 3 and rec.counters["mcap.written"] == 4
    assert len(list(LogReader(tmp_path / "r.mcap"))) == 4  # every message kept, bad ones as raw bytes


def test_status_ignores_nested_reports() -> None:
    from irisnav.status import Status

    st = Status()
    st.on_message(sample("irisnav/or1/health/pose", nested("Health"), encoding_of(Health)))  # type: ignore[arg-type]
    assert st.services == {}


# ---- 7. decoders bound what they accept -----------------------------------------------------------------------------
CAL = samples()["CameraCalibration"]
assert isinstance(CAL, CameraCalibration)
EYE = samples()["EyePose"]
assert isinstance(EYE, EyePose)
NAN, INF = float("nan"), float("inf")


def bad_messages() -> list[tuple[str, Any]]:
    r = msgspec.structs.replace
    raw = samples()["RawImage"]
    return [
        ("distortion 1000 long", r(CAL, D=(0.0,) * 1000)),
        ("K of 8", r(CAL, K=CAL.K[:8])),
        ("R of 4", r(CAL, R=(1.0, 0.0, 0.0, 1.0))),
        ("P of 5", r(CAL, P=(1.0,) * 5)),
        ("fx = 0", r(CAL, K=(0.0, *CAL.K[1:]))),
        ("fy = inf", r(CAL, K=(*CAL.K[:4], INF, *CAL.K[5:]))),
        ("NaN in D", r(CAL, D=(NAN, 0.0, 0.0, 0.0, 0.0))),
        ("calibration 100000 px wide", r(CAL, width=100_000)),
        ("image 100000 px wide", RawImage(header=HEADER, width=100_000, height=1, encoding="mono8", step=100_000,
                                          data=memoryview(bytes(100_000)))),
        ("image step huge", r(raw, step=1 << 40)),
        ("10000 boxes", Regions(header=HEADER, image_width=640, image_height=480,
                                boxes=tuple(Box("iris", 0, 0.5, 1.0, 1.0, 2.0, 2.0) for _ in range(10_000)))),
        ("box label 1 MiB", Regions(header=HEADER, image_width=640, image_height=480,
                                    boxes=(Box("i" * (1 << 20), 0, 0.5, 1.0, 1.0, 2.0, 2.0),))),
        ("operator name of 1 MiB with newlines", ArmEnable(header=HEADER, enable=True,
                                                            operator=("x" * 1023 + "\n") * 1024)),
        ("operator name forging a log line", ArmEnable(header=HEADER, enable=False,
                                                       operator="A\n2025-01-01 INFO arm: motion enabled by B")),
        ("health detail with a newline", Health(header=HEADER, service="detect", detail="ok\nforged")),
        ("health service of 1 MiB", Health(header=HEADER, service="s" * (1 << 20))),
        ("NaN rate", Health(header=HEADER, service="detect", rates_hz={"image": NAN})),
        ("frame_id of 1 MiB", r(EYE, header=Header(1, 2, "f" * (1 << 20)))),
        ("NaN eyeball centre", r(EYE, eyeball_center_mm=(0.0, NAN, 100.0))),
        ("inf eyeball centre", r(EYE, eyeball_center_mm=(0.0, 0.0, INF))),
        ("NaN sclera centre", r(EYE, sclera_center_px=(NAN, 1.0))),
    ]


@pytest.mark.parametrize("what", [w for w, _ in bad_messages()])
def test_decoders_bound_and_check_every_field(what: str) -> None:
    msg = dict(bad_messages())[what]
    payload, enc = encode(msg)
    with pytest.raises(Malformed):
        decode_any(payload, enc)


def test_an_operator_name_never_reaches_the_arm_log_unbounded(caplog: pytest.LogCaptureFixture) -> None:
    from services.arm.__main__ import dispatch as arm_dispatch
    from services.arm.config import ArmConfig
    from services.arm.node import ArmNode

    svc = Svc()
    payload, enc = encode(ArmEnable(header=HEADER, enable=False, estop=True, operator="x\n" * 100_000))
    with caplog.at_level(logging.INFO):
        arm_dispatch(svc, ArmNode(ArmConfig()), Received("arm/enable", payload, enc, 0))  # type: ignore[arg-type]
    assert svc.counters["rejected.malformed"] == 1
    assert max(len(r.getMessage()) for r in caplog.records) < 2000 and "x\nx" not in caplog.text


# ---- 8. a JPEG that lies about its size is refused before it is decoded -----------------------------------------
def lying_jpeg(width: int, height: int) -> bytes:
    """A small real JPEG whose frame header (SOF0) is edited to claim ``width`` x ``height``."""
    ok, buf = cv2.imencode(".jpg", np.full((8, 8, 3), 128, np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 50])
    data = bytearray(buf.tobytes())
    i = data.index(b"\xff\xc0")
    data[i + 5:i + 7] = height.to_bytes(2, "big")
    data[i + 7:i + 9] = width.to_bytes(2, "big")
    return bytes(data)


def test_a_small_jpeg_claiming_6000x6000_is_refused_before_decoding(monkeypatch: pytest.MonkeyPatch) -> None:
    import services.detect.node as detect_node
    from services.common.images import compressed_size
    from services.detect.config import DetectConfig

    data = lying_jpeg(6000, 6000)
    assert len(data) < 700 and compressed_size(data, "jpeg") == (6000, 6000)
    decoded: list[int] = []
    real = cv2.imdecode

    def spy(buf: Any, flags: int) -> Any:
        decoded.append(len(buf))
        return real(buf, flags)

    monkeypatch.setattr(cv2, "imdecode", spy)  # frames are decoded in services.common.images
    det = SimpleNamespace(names={0: "iris", 1: "sclera"}, iris_id=0, sclera_id=1, detect=lambda img: [])
    node = detect_node.DetectNode(DetectConfig(), det)  # type: ignore[arg-type]
    node.handle("camera_info", msgspec.structs.replace(CAL, width=640, height=480), 0)
    assert node.handle("image", CompressedImage(header=HEADER, format="jpeg", data=data), 0) == []
    assert node.counters["rejected.size_mismatch"] == 1 and decoded == [], "decoded before the size check"
    # without camera_info, a frame that large is refused too
    fresh = detect_node.DetectNode(DetectConfig(), det)  # type: ignore[arg-type]
    assert fresh.handle("image", CompressedImage(header=HEADER, format="jpeg", data=data), 0) == []
    assert fresh.counters["rejected.bad_size"] == 1 and decoded == []
    # a true 640x480 frame still goes through
    ok, buf = cv2.imencode(".jpg", np.zeros((480, 640, 3), np.uint8))
    assert node.handle("image", CompressedImage(header=HEADER, format="jpeg", data=buf.tobytes()), 0)
    assert decoded


def test_zenoh_sessions_bound_the_message_size() -> None:
    import zenoh

    from services.common.bus import zenoh_config

    limit = int(zenoh_config("peer").get_json("transport/link/rx/max_message_size"))
    assert 8 << 20 <= limit <= 64 << 20, limit  # a raw 1080p frame (6.2 MB) fits; zenoh's 1 GiB default does not
    for f in ("router", "vision-pc", "camera-pc", "robot-pc"):
        conf = zenoh.Config.from_file(str(ROOT / f"deploy/zenoh/{f}.json5"))
        assert int(conf.get_json("transport/link/rx/max_message_size")) <= 64 << 20, f


# ---- 9. the recorder keeps every log and never dies silently; status files reports by key ----------------------
def test_a_restarted_recorder_never_overwrites_the_log(tmp_path: Path) -> None:
    from services.recorder.__main__ import open_outputs
    from services.recorder.config import RecorderConfig

    mcap, rrd = tmp_path / "or1.mcap", tmp_path / "or1.rrd"
    mcap.write_bytes(b"the last operation's record")
    rrd.write_bytes(b"its rerun recording")
    cfg = RecorderConfig(mcap=str(mcap), rrd=str(rrd))
    with open_outputs(cfg) as out:
        assert out.mcap is not None
    kept = sorted(p.name for p in tmp_path.iterdir())
    assert len(kept) == 4, kept
    olds = [p for p in tmp_path.iterdir() if p.name not in ("or1.mcap", "or1.rrd")]
    assert sorted(p.read_bytes() for p in olds) == [b"its rerun recording", b"the last operation's record"]
    assert mcap.read_bytes() != b"the last operation's record"


def test_a_dead_writer_thread_makes_the_recorder_unhealthy_and_stop(tmp_path: Path) -> None:
    from services.common.topics import Keys
    from services.recorder.config import RecorderConfig
    from services.recorder.mcaplog import McapLog
    from services.recorder.recorder import Recorder

    rec = Recorder(RecorderConfig(mcap=str(tmp_path / "r.mcap")), Keys(), McapLog(tmp_path / "r.mcap"), None)

    def broken(timeout: float) -> None:
        raise RuntimeError("boom")

    rec.tap.get = broken  # type: ignore[method-assign]
    reports: list[dict[str, Any]] = []
    svc = SimpleNamespace(
        stop=threading.Event(), health_period_s=0.1, counters=collections.Counter(), log=logging.getLogger("t"),
        session=SimpleNamespace(declare_subscriber=lambda k, cb: SimpleNamespace(undeclare=lambda: None)),
        ready=lambda: None, maybe_report_health=lambda *c, **kw: reports.append(kw))
    done = threading.Event()
    result: list[bool] = []
    threading.Thread(target=lambda: (result.append(rec.run(svc)), done.set()), daemon=True).start()  # type: ignore[arg-type, func-returns-value]
    assert done.wait(5.0), "the recorder went on as if nothing had happened"
    svc.stop.set()
    assert result == [False]
    assert any(r.get("state") == "degraded" and "writer" in r.get("detail", "") for r in reports)


def sample(key: str, payload: bytes, encoding: str) -> Any:
    return SimpleNamespace(key_expr=key, encoding=encoding,
                           payload=SimpleNamespace(to_bytes=lambda: payload))


def test_status_files_health_by_key_and_shows_a_degraded_service() -> None:
    from irisnav.status import Status, render

    st = Status()
    forged = Health(header=Header(-1, time.time_ns()), service="arm", counters={"published.arm/state": 1})
    st.on_message(sample("irisnav/or1/health/recorder", *encode(forged)))
    assert set(st.services) == {"recorder"}, "a report is filed by the key it came on"
    st.services["recorder"].alive = True
    bad = Health(header=Header(-1, time.time_ns()), service="recorder", state="degraded",
                 detail="the MCAP writer thread died: RuntimeError: boom")
    st.on_message(sample("irisnav/or1/health/recorder", *encode(bad)))
    snap = st.snapshot(["recorder"], 1.0)
    assert snap["services"]["recorder"]["state"] == "degraded" and snap["missing"] == ["recorder"]
    assert "DEGRADED" in render(snap, "or1") and "writer thread died" in render(snap, "or1")

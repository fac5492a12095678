"""Recorder without processes: what it draws for each message (core, node), its settings, the MCAP
log (exact bytes, schemas, a file cut at any byte), replay's key selection, and the Rerun CLI's
analytics switch."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader

from schemas import (
    ArmEnable,
    ArmState,
    EllipseMsg,
    EyePose,
    Header,
    Health,
    IrisFit,
    Pose,
    Quaternion,
    StageStamp,
    Vector3,
    encode,
)
from services.common.errors import BadInput
from services.common.settings import load_settings
from services.common.topics import TOPIC_TYPES
from services.recorder import core
from services.recorder.config import RecorderConfig
from services.recorder.mcaplog import LogFileError, LogInfo, LogReader, McapLog, log_info, repair_mcap
from services.recorder.node import SceneNode
from services.recorder.replay import key_selected, remap_cell
from services.recorder.rerun_tool import disable_analytics
from tests.golden.make_golden import samples

CFG = RecorderConfig(mcap="x.mcap")
H = Header(seq=7, stamp_ns=1_000_000_000)


def values(arch: Any, field: str) -> list[Any]:
    return list(getattr(arch, field).as_arrow_array().to_pylist())


def texts(entities: list[core.Entity]) -> list[tuple[str, str]]:
    return [(values(a, "text")[0], values(a, "level")[0]) for p, a in entities if p == core.LOG]


def test_ellipse_strip_lies_on_the_ellipse_and_closes() -> None:
    e = EllipseMsg(cx=400.0, cy=300.0, a=80.0, b=50.0, angle_deg=30.0)
    pts = core.ellipse_strip(e, n=40)
    assert pts.shape == (41, 2) and np.array_equal(pts[0], pts[-1])
    th = math.radians(e.angle_deg)
    d = pts - [e.cx, e.cy]
    u = d[:, 0] * math.cos(th) + d[:, 1] * math.sin(th)   # along the major axis
    v = -d[:, 0] * math.sin(th) + d[:, 1] * math.cos(th)
    assert np.allclose((u / e.a) ** 2 + (v / e.b) ** 2, 1.0, atol=1e-9)
    assert pts[0] == pytest.approx([e.cx + e.a * math.cos(th), e.cy + e.a * math.sin(th)], abs=1e-9)


def test_standoff_point_is_on_the_gaze_axis() -> None:
    p = core.standoff_point((1.0, 2.0, 100.0), (0.0, 0.6, -0.8), 209.0)
    assert p == pytest.approx([1.0, 2.0 + 0.6 * 209.0, 100.0 - 0.8 * 209.0], abs=1e-12)


def test_timing_is_the_publishing_stage_latency_and_capture_to_publish() -> None:
    h = Header(seq=3, stamp_ns=1_000_000_000, trace=(StageStamp("capture", 1_000_000_000, 1_000_200_000),
                                                       StageStamp("detect", 1_002_000_000, 1_009_500_000)))
    (p1, a1), (p2, a2) = core.timing_entities("regions", h)
    assert p1 == "metrics/latency_ms/detect" and values(a1, "scalars") == pytest.approx([7.5])
    assert p2 == "metrics/e2e_ms/regions" and values(a2, "scalars") == pytest.approx([9.5])
    assert core.timing_entities("regions", Header(seq=3, stamp_ns=1)) == []


def test_every_message_type_is_drawn_where_the_blueprint_expects_it() -> None:
    node = SceneNode(CFG)
    topics = {cls.SCHEMA: topic for topic, classes in TOPIC_TYPES.items() for cls in classes}
    paths = {name: {p for p, _ in node.handle(topics[name], msg)} for name, msg in samples().items()}
    assert set(paths) == set(topics), "one golden sample per message type"
    assert core.IMAGE in paths["RawImage"] and core.IMAGE in paths["CompressedImage"]
    assert core.IMAGE in paths["CameraCalibration"]
    assert {core.REGIONS, "metrics/skipped/detect"} <= paths["Regions"]
    assert {core.IRIS, core.SCLERA, "metrics/fit/confidence", "metrics/fit/residual_px"} <= paths["IrisFit"]
    assert {f"{core.EYE}/iris_center", f"{core.EYE}/gaze", f"{core.EYE}/standoff", "metrics/pose/confidence"} \
        <= paths["EyePose"]
    assert {core.ARM_TCP, core.ARM_TARGET, "metrics/arm/distance_mm", "metrics/arm/error_deg"} <= paths["ArmState"]
    assert paths["ArmTarget"] >= {core.ARM_TARGET} and paths["ArmEnable"] >= {core.LOG}
    assert {core.TRUTH_IRIS, f"{core.TRUTH}/gaze"} <= paths["EyeTruth"]
    assert all("metrics/latency_ms/capture" in paths[n] for n in topics if n != "Health")
    assert node.counters["drawn.image"] == 2


def test_raw_frames_become_jpeg_and_compressed_ones_pass_through() -> None:
    s = samples()
    raw = msgspec.structs.replace(s["RawImage"], width=64, height=48, step=192,
                                  data=memoryview(np.full((48, 64, 3), 128, np.uint8)).cast("B"))
    data, media = core.jpeg_bytes(raw, 75)
    assert media == "image/jpeg" and data[:2] == b"\xff\xd8" and len(data) < 64 * 48 * 3
    assert core.jpeg_bytes(s["CompressedImage"], 75) == (bytes(s["CompressedImage"].data), "image/jpeg")


def test_eye_pose_entities_put_the_gaze_arrow_and_standoff_on_the_normal() -> None:
    eye = EyePose(header=H, tracked=True, center_mm=(1.0, -2.0, 90.0), normal=(0.0, 0.0, -1.0), confidence=0.8)
    ents = dict(core.eye_entities(eye, standoff_mm=200.0, arrow_mm=25.0))
    assert values(ents[f"{core.EYE}/gaze"], "vectors") == [pytest.approx([0.0, 0.0, -25.0])]
    assert values(ents[f"{core.EYE}/standoff"], "positions") == [pytest.approx([1.0, -2.0, -110.0])]
    lost = dict(core.eye_entities(EyePose(header=H, tracked=False), 200.0, 25.0))
    assert type(lost[core.EYE]).__name__ == "Clear"


def test_text_log_reports_changes_not_every_message() -> None:
    node = SceneNode(CFG)
    eye = EyePose(header=H, tracked=True, center_mm=(0.0, 0.0, 90.0), normal=(0.0, 0.0, -1.0))
    lost = EyePose(header=H, tracked=False)
    assert texts(node.handle("eye", eye)) == []
    assert texts(node.handle("eye", eye)) == []
    assert texts(node.handle("eye", lost)) == [("eye lost (seq 7)", "WARN")]
    assert texts(node.handle("eye", lost)) == []
    assert texts(node.handle("eye", eye)) == [("eye found (seq 7)", "INFO")]

    bad = IrisFit(header=H, found=False, reason="no iris box")
    assert texts(node.handle("iris", bad)) == [("fit: no iris box (seq 7)", "WARN")]
    assert texts(node.handle("iris", bad)) == []

    pose = Pose(Vector3(0.0, 0.0, 0.0), Quaternion(0.0, 0.0, 0.0, 1.0))
    assert texts(node.handle("arm/state", ArmState(header=H, mode="tracking", tcp=pose))) == [("arm tracking", "INFO")]
    held = ArmState(header=H, mode="holding", tcp=pose, limit="stale_pose")
    assert texts(node.handle("arm/state", held)) == [("arm holding, held by stale_pose", "WARN")]
    assert texts(node.handle("arm/state", held)) == []
    assert texts(node.handle("arm/enable", ArmEnable(header=H, enable=False, estop=True, operator="nurse")))[0] \
        == ("arm E-STOP by nurse", "WARN")


def test_health_warns_when_rejected_or_dropped_counters_grow() -> None:
    node = SceneNode(CFG)
    h = Header(seq=-1, stamp_ns=1)
    first = Health(header=h, service="detect", counters={"received.image": 10, "rejected.malformed": 2})
    assert texts(node.handle("health", first)) == [("detect: rejected.malformed +2 (total 2)", "WARN")]
    same = Health(header=h, service="detect", counters={"received.image": 20, "rejected.malformed": 2})
    assert texts(node.handle("health", same)) == []
    worse = Health(header=h, service="detect", state="degraded", detail="model slow",
                   counters={"rejected.malformed": 2, "dropped.arm/enable": 1})
    assert texts(node.handle("health", worse)) == [("detect is degraded: model slow", "WARN"),
                                                   ("detect: dropped.arm/enable +1 (total 1)", "WARN")]


@pytest.mark.parametrize("bad, needle", [
    ({"mcap": ""}, "nothing to record to"),
    ({"image_every": 0}, "image_every 0 must be >= 1"),
    ({"viewer_url": "http://x:9876"}, "viewer_url 'http://x:9876' must start with rerun://"),
    ({"jpeg_quality": 101}, "jpeg_quality 101"),
    ({"flush_period_s": 0.0}, "flush_period_s 0.0 must be > 0"),
    ({"serve_port": 70000}, "serve_port 70000"),
    ({"rrd": "a.x", "mcap": "a.x"}, "same file"),
])
def test_config_names_the_bad_setting(bad: dict[str, Any], needle: str) -> None:
    with pytest.raises(BadInput, match=needle):
        load_settings(RecorderConfig, None, {"mcap": "x.mcap", **bad})


def test_config_file_unknown_key_names_the_file(tmp_path: Path) -> None:
    f = tmp_path / "r.toml"
    f.write_text('[recorder]\nmcap = "a.mcap"\nimage_evry = 2\n')
    with pytest.raises(BadInput, match=r"unknown field `image_evry`") as info:
        load_settings(RecorderConfig, f, section="recorder")
    assert str(f) in str(info.value)


def _write_log(path: Path, items: list[tuple[str, bytes, str, int]]) -> list[int]:
    """Write ``items``, flushing after each; returns the file size after each message."""
    log = McapLog(path)
    ends = []
    for i, (key, payload, enc, t) in enumerate(items):
        log.write(key, enc, payload, t, t - 5, i)
        log.flush()
        ends.append(path.stat().st_size)
    log.close()
    return ends


def _items() -> list[tuple[str, bytes, str, int]]:
    out = []
    for i, msg in enumerate(samples().values()):
        payload, enc = encode(msg)
        out.append((f"irisnav/or1/k{i}", payload, enc, 1_000 + 10 * i))
    out.append(("irisnav/or1/cam0/iris", b"\x00\x01not msgpack", "application/msgpack;irisnav.IrisFit/1", 2_000))
    out.append(("irisnav/or1/cam0/eye", b"{}", "application/json", 2_010))
    out.append(("irisnav/or1/cam0/eye", b"\x93", "application/msgpack;irisnav.EyePose/9", 2_020))
    return out


def test_log_keeps_exact_bytes_keys_encodings_and_stamps(tmp_path: Path) -> None:
    items = _items()
    _write_log(tmp_path / "a.mcap", items)
    reader = LogReader(tmp_path / "a.mcap")
    got = list(reader)
    assert reader.complete and not reader.truncated
    assert [(m.key, m.payload, m.encoding, m.log_time_ns) for m in got] == items
    assert [m.stamp_ns for m in got] == [t - 5 for *_, t in items] and [m.seq for m in got] == list(range(len(items)))


def test_log_has_one_schema_record_per_message_type(tmp_path: Path) -> None:
    _write_log(tmp_path / "a.mcap", _items() + _items())
    with open(tmp_path / "a.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    names = sorted(s.name for s in summary.schemas.values())
    assert names == sorted(f"irisnav.{t}/1" for t in samples())
    for s in summary.schemas.values():
        assert s.encoding == "jsonschema" and json.loads(s.data)["$ref"] == f"#/$defs/{s.name[8:-2]}"
    by_topic = {c.topic: c for c in summary.channels.values()}
    assert by_topic["irisnav/or1/cam0/iris"].schema_id != 0       # a known type, even if these bytes are bad
    unknown = [c for c in summary.channels.values() if c.metadata["zenoh.encoding"] in
               ("application/json", "application/msgpack;irisnav.EyePose/9")]
    assert len(unknown) == 2 and all(c.schema_id == 0 for c in unknown)


def test_log_cut_at_any_byte_reads_a_prefix_and_never_raises(tmp_path: Path) -> None:
    items = _items()
    ends = _write_log(tmp_path / "a.mcap", items)
    data = (tmp_path / "a.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    seen_lengths = set()
    # just before, at and after the end of every message, and a walk through everything else
    for n in sorted({*(e + d for e in ends for d in (-1, 0, 1)), *range(8, len(data), 97)}):
        cut.write_bytes(data[:n])
        reader = LogReader(cut)
        got = [(m.key, m.payload, m.encoding, m.log_time_ns) for m in reader]
        assert got == items[: len(got)], f"cut at {n}"
        assert reader.truncated != reader.complete
        info = log_info(cut)
        assert info.messages == len(got) and sum(c.count for c in info.channels) == len(got)
        assert len(got) == sum(e <= n for e in ends), f"cut at {n}: a complete message was lost"
        seen_lengths.add(len(got))
    assert seen_lengths == set(range(len(items) + 1))


def test_repair_makes_a_cut_log_complete_with_the_same_messages(tmp_path: Path) -> None:
    items = _items()
    ends = _write_log(tmp_path / "a.mcap", items)
    (tmp_path / "cut.mcap").write_bytes((tmp_path / "a.mcap").read_bytes()[: ends[-2] + 5])
    assert repair_mcap(tmp_path / "cut.mcap", tmp_path / "fixed.mcap") == len(items) - 1
    reader = LogReader(tmp_path / "fixed.mcap")
    got = [(m.key, m.payload, m.encoding, m.log_time_ns, m.stamp_ns, m.seq) for m in reader]
    assert reader.complete and log_info(tmp_path / "fixed.mcap").complete
    assert got == [(k, p, e, t, t - 5, i) for i, (k, p, e, t) in enumerate(items[:-1])]


def test_log_info_from_the_summary_equals_a_full_scan(tmp_path: Path) -> None:
    items = _items()
    _write_log(tmp_path / "a.mcap", items)
    fast = log_info(tmp_path / "a.mcap")
    data = (tmp_path / "a.mcap").read_bytes()
    (tmp_path / "b.mcap").write_bytes(data[:-8])   # no closing magic: read by scanning
    slow = log_info(tmp_path / "b.mcap")
    assert fast.complete and not slow.complete
    def rows(info: LogInfo) -> list[tuple[str, str, int]]:
        return [(c.key, c.encoding, c.count) for c in info.channels]

    assert rows(fast) == rows(slow)
    assert (fast.messages, fast.start_ns, fast.end_ns) == (slow.messages, slow.start_ns, slow.end_ns) \
        == (len(items), 1_000, 2_020)
    assert fast.counts()["irisnav/or1/cam0/eye"] == 2


def test_log_file_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(LogFileError, match=f"log file {tmp_path / 'no.mcap'} does not exist"):
        LogReader(tmp_path / "no.mcap")
    (tmp_path / "x.mcap").write_bytes(b"RRF2 not an mcap at all")
    with pytest.raises(LogFileError, match="is not an MCAP file"):
        log_info(tmp_path / "x.mcap")
    with pytest.raises(LogFileError, match="cannot write MCAP log"):
        McapLog(tmp_path / "missing" / "a.mcap")


@pytest.mark.parametrize("key, patterns, want", [
    ("irisnav/or1/cam0/image", [], True),
    ("irisnav/or1/cam0/image", ["image"], True),
    ("irisnav/or1/cam0/image", ["irisnav/*/*/image"], True),
    ("irisnav/or1/cam0/camera_info", ["image"], False),
    ("irisnav/or1/arm/state", ["arm/*"], True),
    ("irisnav/or1/cam0/eye", ["image", "eye"], True),
    ("irisnav/or1/health/detect", ["image", "eye"], False),
])
def test_key_selection(key: str, patterns: list[str], want: bool) -> None:
    assert key_selected(key, patterns) is want


def test_remap_cell() -> None:
    assert remap_cell("irisnav/or1/cam0/image", "lab") == "irisnav/lab/cam0/image"
    assert remap_cell("irisnav/or1/arm/state", "b-2") == "irisnav/b-2/arm/state"
    with pytest.raises(ValueError, match="cell name 'a/b'"):
        remap_cell("irisnav/or1/cam0/image", "a/b")
    with pytest.raises(BadInput, match="not an irisnav/<cell>/... key"):
        remap_cell("other/or1", "lab")


def test_analytics_config_is_written_off_once_and_kept(tmp_path: Path) -> None:
    path = disable_analytics(tmp_path)
    cfg = json.loads(path.read_text())
    assert path == tmp_path / "config" / "rerun" / "analytics.json"
    assert cfg["analytics_enabled"] is False and cfg["config_file_path"] == str(path)
    path.write_text(json.dumps(dict(cfg, analytics_enabled=True)))   # someone turned it on
    again = json.loads(disable_analytics(tmp_path).read_text())
    assert again["analytics_enabled"] is False and again["analytics_id"] == cfg["analytics_id"]

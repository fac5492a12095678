"""The recorder, replay and log info as real processes on loopback: every message published is in the
MCAP log with its exact bytes (1080p30 included), the .rrd holds the expected entities, a killed
recorder leaves both files readable, bad bytes are counted and recording goes on, replayed frames
through fresh detect/fit/pose give the same eye poses, and the live server binds loopback only."""

from __future__ import annotations

import ast
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from rerun.chunk import RrdReader

from irisnav.bench.recorder import write_eye_video
from irisnav.tools.procs import endpoint, free_port, spawn, stop
from schemas import ArmState, EyePose, Header, Pose, Quaternion, RawImage, Vector3, decode, decode_any, encode
from services.capture.sources import PatternSource
from services.common.topics import TOPIC_TYPES, Keys
from services.recorder import core
from services.recorder.mcaplog import LogReader, McapLog, log_info
from services.recorder.rerun_tool import cli_env, cli_path, disable_analytics
from tests.busutil import Collector, session, wait_alive
from tests.golden.make_golden import samples
from tests.test_detect_onnx import const_model, yolov8_output

PY = sys.executable
KEYS = Keys()
# the recorder writes .rrd files without Rerun's footer by design (RecorderConfig.rrd_footer): RrdReader says so
pytestmark = pytest.mark.filterwarnings("ignore:RRD file has no footer")
MSGPACK = "application/msgpack;irisnav."


@pytest.fixture
def env(tmp_path: Path) -> dict[str, str]:
    """An empty HOME and XDG folders: whatever a process writes there would be outside its outputs."""
    home = tmp_path / "home"
    home.mkdir()
    return {"HOME": str(home), "XDG_CONFIG_HOME": str(home / ".config"), "XDG_DATA_HOME": str(home / ".local"),
            "XDG_CACHE_HOME": str(home / ".cache")}


def written_outside(env: dict[str, str]) -> list[Path]:
    return list(Path(env["HOME"]).rglob("*"))


def recorder(tmp_path: Path, env: dict[str, str], *args: str) -> subprocess.Popen[bytes]:
    return spawn(["-m", "services.recorder", "--health-period", "0.2", *args], tmp_path / "recorder.log", env)


def entities(rrd: Path) -> dict[str, int]:
    rows: dict[str, int] = {}
    for c in RrdReader(rrd).stream().to_chunks():
        rows[c.entity_path] = rows.get(c.entity_path, 0) + c.num_rows
    return rows


def final_counters(log: Path) -> dict[str, int]:
    m = re.search(r"stopping; counters (\{.*\})", log.read_text())
    assert m, log.read_text()[-2000:]
    return dict(ast.literal_eval(m.group(1)))


def counters_at_least(want: dict[str, int]):  # type: ignore[no-untyped-def]
    def pred(msgs: list[Any]) -> bool:
        return bool(msgs) and all(msgs[-1].counters.get(k, 0) >= v for k, v in want.items())
    return pred


def topic_key(name: str) -> str:
    topic = next(t for t, classes in TOPIC_TYPES.items() if any(name == c.SCHEMA for c in classes))
    return KEYS.health("golden") if topic == "health" else KEYS.topic(topic)


def test_every_type_is_recorded_exactly_bad_bytes_are_counted_and_recording_goes_on(
        tmp_path: Path, procs: list, env: dict[str, str]) -> None:
    port = free_port()
    rrd, mcap = tmp_path / "t.rrd", tmp_path / "t.mcap"
    procs.append(recorder(tmp_path, env, "--rrd", str(rrd), "--mcap", str(mcap), "--listen", endpoint(port)))
    sent: list[tuple[str, bytes, str]] = []
    col = Collector()
    with session(connect=[endpoint(port)]) as s:
        s.declare_subscriber(KEYS.health("recorder"), col.callback("health"))
        wait_alive(s, KEYS.alive("recorder"))

        def send(key: str, payload: bytes, enc: str) -> None:
            s.put(key, payload, encoding=zenoh.Encoding(enc))
            sent.append((key, payload, enc))

        for name, msg in samples().items():
            send(topic_key(name), *encode(msg))
        send(KEYS.topic("iris"), b"\x00\x01not msgpack", MSGPACK + "IrisFit/1")
        send(KEYS.topic("iris"), b"\x00\x02still not", MSGPACK + "IrisFit/1")
        send(KEYS.topic("eye"), b"\x93\x01\x02", MSGPACK + "EyePose/7")
        send(KEYS.topic("regions"), b"{}", "application/json")
        send(KEYS.topic("eye"), *encode(samples()["IrisFit"]))
        send("irisnav/or1/cam1/image", *encode(samples()["RawImage"]))
        later = EyePose(header=Header(seq=43, stamp_ns=1_765_000_001_000_000_000), tracked=False)
        send(KEYS.topic("eye"), *encode(later))
        health = col.wait("health", counters_at_least({"rejected.malformed": 2, "rejected.unknown_version": 1,
                                                       "rejected.wrong_type": 2, "unknown_key": 1,
                                                       "drawn.eye": 2}))
        procs[0].send_signal(signal.SIGTERM)
        assert procs[0].wait(timeout=20) == 0
    counters = health[-1].counters
    assert counters["rejected.malformed"] == 2 and counters["rejected.wrong_type"] == 2
    assert counters.get("dropped.tap", 0) == 0

    got = [(m.key, m.payload, m.encoding) for m in LogReader(mcap) if "/health/recorder" not in m.key]
    assert got == sent, "every message, bad ones included, with its exact bytes, key and encoding, in order"
    info = log_info(mcap)
    assert info.complete and info.counts()[KEYS.topic("eye")] == 4

    log = (tmp_path / "recorder.log").read_text()
    assert log.count(f"cannot decode a message on {KEYS.topic('iris')}") == 1, "logged once per key"
    assert "Traceback" not in log

    rows = entities(rrd)
    want = {core.IMAGE, core.REGIONS, core.IRIS, core.SCLERA, core.TRUTH_IRIS, f"{core.EYE}/iris_center",
            f"{core.EYE}/gaze", f"{core.EYE}/standoff", core.ARM_TCP, core.ARM_TARGET, core.WORLD, core.LOG,
            "metrics/fit/confidence", "metrics/pose/confidence", "metrics/arm/distance_mm",
            "metrics/arm/error_deg", "metrics/latency_ms/capture", "metrics/e2e_ms/eye"}
    assert {f"/{p}" for p in want} <= set(rows), sorted(set(rows))
    reader = RrdReader(rrd)
    assert len(reader.blueprints()) == 1, "the default blueprint is in the file"
    image_chunks = [c for c in reader.stream().to_chunks() if c.entity_path == f"/{core.IMAGE}"]
    assert all(set(c.timeline_names) == {"seq", "stamp"} for c in image_chunks), "times are the messages' own"
    texts = [t for c in reader.stream().to_chunks() if c.entity_path == f"/{core.LOG}"
             for t in c.to_record_batch().column("TextLog:text").to_pylist()]
    flat = [x[0] if isinstance(x, list) else x for x in texts]
    assert any("cannot decode a message on irisnav/or1/cam0/iris" in t for t in flat), flat
    assert any("arm E-STOP" in t or "arm enable" in t for t in flat)
    assert written_outside(env) == []


def pattern_frames(size: str, n: int) -> list[bytes]:
    src = PatternSource(size)
    return [bytes(src.read()) for _ in range(n)]  # type: ignore[arg-type]


def test_1080p30_nothing_is_lost(tmp_path: Path, procs: list, env: dict[str, str]) -> None:
    port = free_port()
    rrd, mcap = tmp_path / "hd.rrd", tmp_path / "hd.mcap"
    procs.append(recorder(tmp_path, env, "--rrd", str(rrd), "--mcap", str(mcap), "--listen", endpoint(port)))
    cap = subprocess.run([PY, "-m", "services.capture", "--source", "pattern:1920x1080", "--rate", "30",
                          "--frames", "150", "--connect", endpoint(port)], capture_output=True, text=True,
                         timeout=60, env=dict(os.environ, **env))
    assert cap.returncode == 0, cap.stderr
    published = ast.literal_eval(re.findall(r"stopping; counters (\{.*\})", cap.stderr)[-1])
    assert published["published.image"] == 150
    procs[0].send_signal(signal.SIGTERM)
    assert procs[0].wait(timeout=30) == 0

    info = log_info(mcap)
    assert info.counts()[KEYS.topic("image")] == published["published.image"]
    assert info.counts().get(KEYS.topic("camera_info"), 0) == published.get("published.camera_info", 0)
    frames = pattern_frames("1920x1080", 4)
    seqs = []
    for m in LogReader(mcap):
        if m.key == KEYS.topic("image"):
            img = decode(RawImage, m.payload, m.encoding)
            seqs.append(img.header.seq)
            assert bytes(img.data) == frames[img.header.seq % 4], f"frame {img.header.seq} bytes differ"
    assert seqs == list(range(150))
    c = final_counters(tmp_path / "recorder.log")
    assert c.get("dropped.tap", 0) == 0 and not any(k.startswith("rejected.") for k in c)
    assert c["rerun.received.image"] == 150
    assert c["drawn.image"] + c.get("rerun.skipped.image", 0) == 150, "what Rerun skipped is counted"
    assert entities(rrd)[f"/{core.IMAGE}"] == c["drawn.image"] >= 10
    assert written_outside(env) == []
    mcap.unlink()  # 1 GB


def test_sigkill_leaves_both_files_readable_up_to_the_last_flush(tmp_path: Path, procs: list,
                                                                  env: dict[str, str]) -> None:
    port = free_port()
    rrd, mcap = tmp_path / "k.rrd", tmp_path / "k.mcap"
    procs.append(recorder(tmp_path, env, "--rrd", str(rrd), "--mcap", str(mcap), "--listen", endpoint(port)))
    procs.append(spawn(["-m", "services.capture", "--source", "pattern:640x480", "--rate", "30", "--frames", "600",
                        "--connect", endpoint(port)], tmp_path / "capture.log", env))
    col = Collector()
    with session(connect=[endpoint(port)]) as s:
        s.declare_subscriber(KEYS.health("recorder"), col.callback("health"))
        health = col.wait("health", counters_at_least({"mcap.written": 45}), timeout_s=30)
        written = health[-1].counters["mcap.written"]
        time.sleep(0.8)  # > flush_period_s: everything counted above has been flushed
        procs[0].kill()
        assert procs[0].wait(timeout=10) == -signal.SIGKILL
    stop(procs[1:])

    reader = LogReader(mcap)
    msgs = list(reader)
    assert reader.truncated or not reader.complete
    assert len(msgs) >= written, f"{len(msgs)} readable, {written} were written before the last flush"
    frames = pattern_frames("640x480", 4)
    seqs = [decode(RawImage, m.payload, m.encoding) for m in msgs if m.key == KEYS.topic("image")]
    assert [f.header.seq for f in seqs] == list(range(len(seqs))) and len(seqs) >= 40
    assert all(bytes(f.data) == frames[f.header.seq % 4] for f in seqs), "every readable frame is intact"
    assert not log_info(mcap).complete and log_info(mcap).messages == len(msgs)

    # the viewer's decoder reads the .rrd as it is, up to its last complete message
    home = tmp_path / "rerun-home"
    disable_analytics(home)
    shown = subprocess.run([str(cli_path()), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=60,
                           env=dict(cli_env(home), HOME=env["HOME"]))
    assert shown.returncode == 0, shown.stderr[-2000:]
    assert shown.stdout.count(f"/{core.IMAGE} ") >= 1 and shown.stdout.count("/metrics/latency_ms/capture ") >= 1

    # `irisnav log repair` makes both complete files (RrdReader wants an uncut last message)
    for f in (rrd, mcap):
        r = subprocess.run([PY, "-m", "irisnav", "log", "repair", str(f)], capture_output=True, text=True,
                           timeout=120, env=dict(os.environ, **env))
        assert r.returncode == 0 and f"repaired {f}" in r.stdout, r.stderr
    fixed = log_info(tmp_path / "k.repaired.mcap")
    assert fixed.complete and fixed.messages == len(msgs)
    rows = entities(tmp_path / "k.repaired.rrd")
    assert rows.get(f"/{core.IMAGE}", 0) >= 5 and rows.get("/metrics/latency_ms/capture", 0) >= 5, rows
    assert written_outside(env) == []


# -- replay through fresh stages -------------------------------------------------------------------

EYE_FRAMES = 30


def eye_media(tmp_path: Path) -> tuple[Path, Path, Path]:
    """A drawn eye turning -20..+20 degrees at 640x480, its calibration, and a detector model that
    always finds the eye where it is drawn."""
    meta = {"names": "{0: 'iris', 1: 'sclera'}", "imgsz": "[320, 320]", "layout": "yolov8", "task": "detect"}
    model = const_model(tmp_path / "eye.onnx", yolov8_output([(0, 0.9, 160, 160, 46, 46), (1, 0.8, 160, 160, 130, 80)]),
                        meta)
    cal = tmp_path / "cam.yaml"
    cal.write_text("image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 3, cols: 3, data: "
                   "[600, 0, 319.5, 0, 600, 239.5, 0, 0, 1]}\ndistortion_model: plumb_bob\n"
                   "distortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}\n")
    return write_eye_video(tmp_path / "eye.avi", 640, 480, EYE_FRAMES), cal, model


def start_stages(tmp_path: Path, router: str, model: Path, tag: str,
                 env: dict[str, str]) -> list[subprocess.Popen[bytes]]:
    return [spawn(["-m", f"services.{stage}", *extra, "--connect", router], tmp_path / f"{tag}-{stage}.log", env)
            for stage, extra in (("detect", ["--model", str(model)]), ("fit", []), ("pose", []))]


@pytest.fixture
def router(tmp_path: Path, procs: list, env: dict[str, str]) -> Iterator[str]:
    ep = endpoint(free_port())
    procs.append(spawn(["-m", "irisnav", "router", "--listen", ep], tmp_path / "router.log", env))
    yield ep


def eye_poses(msgs: list[Any]) -> dict[int, EyePose]:
    return {m.header.seq: m for m in msgs if isinstance(m, EyePose)}


def test_replayed_frames_through_fresh_stages_give_the_same_eye_poses(tmp_path: Path, procs: list, router: str,
                                                                      env: dict[str, str]) -> None:
    video, cal, model = eye_media(tmp_path)
    mcap = tmp_path / "run.mcap"
    with session(connect=[router]) as s:
        rec = recorder(tmp_path, env, "--mcap", str(mcap), "--connect", router)
        stages = start_stages(tmp_path, router, model, "first", env)
        procs += [rec, *stages]
        for name in ("recorder", "detect", "fit", "pose"):
            wait_alive(s, KEYS.alive(name), 30)
        cap = subprocess.run([PY, "-m", "services.capture", "--source", f"video:{video}", "--calibration", str(cal),
                              "--rate", "0", "--ack", "eye", "--connect", router], capture_output=True, text=True,
                             timeout=60, env=dict(os.environ, **env))
        assert cap.returncode == 0 and "ack_timeout" not in cap.stderr, cap.stderr
        stop([*stages, rec])
        original = eye_poses([decode_any(m.payload, m.encoding) for m in LogReader(mcap)])
        assert sorted(original) == list(range(EYE_FRAMES))
        assert sum(e.tracked for e in original.values()) >= EYE_FRAMES - 2, "the first run tracks the eye"

        col = Collector()
        s.declare_subscriber(KEYS.topic("eye"), col.callback("eye"))
        fresh = start_stages(tmp_path, router, model, "fresh", env)
        procs += fresh
        for name in ("detect", "fit", "pose"):
            wait_alive(s, KEYS.alive(name), 30)
        rp = subprocess.run([PY, "-m", "irisnav", "replay", str(mcap), "--keys", "image", "--keys", "camera_info",
                             "--ack", "eye", "--as-fast-as-possible", "--into-recorded-cell", "--connect", router],
                            capture_output=True, text=True, timeout=60, env=dict(os.environ, **env))
        assert rp.returncode == 0 and "ack_timeout" not in rp.stderr, rp.stderr
        replayed = eye_poses(col.wait("eye", lambda m: len(m) >= EYE_FRAMES))
    assert sorted(replayed) == sorted(original)
    for seq, a in original.items():
        b = replayed[seq]
        assert (a.tracked, a.header.stamp_ns) == (b.tracked, b.header.stamp_ns), seq
        if a.tracked:
            assert np.allclose(a.center_mm, b.center_mm, atol=1e-9, rtol=0) and \
                np.allclose(a.normal, b.normal, atol=1e-12, rtol=0), f"frame {seq}"


# -- replay CLI, log info, bad input ---------------------------------------------------------------

def hand_log(path: Path) -> list[tuple[str, bytes, str]]:
    """20 eye poses 50 ms apart (one of them bad bytes) and 5 arm states, as a recorder would log them."""
    log = McapLog(path)
    eyes = []
    t0 = 1_765_000_000_000_000_000
    pose = Pose(Vector3(0.0, 0.0, 300.0), Quaternion(0.0, 0.0, 0.0, 1.0))
    for i in range(20):
        payload, enc = (b"\xc1bad", MSGPACK + "EyePose/1") if i == 7 else \
            encode(EyePose(header=Header(seq=i, stamp_ns=t0 + i), tracked=False))
        log.write(KEYS.topic("eye"), enc, payload, t0 + i * 50_000_000, t0 + i, i)
        eyes.append((KEYS.topic("eye"), payload, enc))
        if i % 4 == 0:
            arm = ArmState(header=Header(seq=i, stamp_ns=t0 + i), mode="idle", tcp=pose)
            log.write(KEYS.topic("arm/state"), *encode(arm)[::-1], t0 + i * 50_000_000 + 1, t0 + i, i)
    log.close()
    return eyes


class Taps:
    """Raw samples (key, bytes, encoding, arrival) on irisnav/**."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes, str, float]] = []
        self.lock = threading.Lock()

    def __call__(self, s: zenoh.Sample) -> None:
        with self.lock:
            self.items.append((str(s.key_expr), s.payload.to_bytes(), str(s.encoding), time.monotonic()))

    def on(self, prefix: str) -> list[tuple[str, bytes, str, float]]:
        with self.lock:
            return [i for i in self.items if i[0].startswith(prefix) and "/health/" not in i[0]]


def test_replay_selects_keys_keeps_timing_and_remaps_the_cell(tmp_path: Path, env: dict[str, str]) -> None:
    log = tmp_path / "hand.mcap"
    eyes = hand_log(log)
    port = free_port()
    taps = Taps()
    full_env = dict(os.environ, **env)
    with session(listen=[endpoint(port)]) as s:
        s.declare_subscriber("irisnav/**", taps)
        rp = subprocess.run([PY, "-m", "irisnav", "replay", str(log), "--keys", "eye", "--speed", "2",
                             "--remap-cell", "lab", "--connect", endpoint(port)], capture_output=True, text=True,
                            timeout=60, env=full_env)
        assert rp.returncode == 0, rp.stderr
        rp2 = subprocess.run([PY, "-m", "irisnav", "replay", str(log), "--keys", "arm/*", "--as-fast-as-possible",
                              "--include-arm", "--into-recorded-cell", "--connect", endpoint(port)],
                             capture_output=True, text=True, timeout=60, env=full_env)
        assert rp2.returncode == 0, rp2.stderr
        time.sleep(0.3)
    lab = taps.on("irisnav/lab/")
    assert [(k, p, e) for k, p, e, _ in lab] == [("irisnav/lab/cam0/eye", p, e) for _, p, e in eyes]
    span = lab[-1][3] - lab[0][3]
    assert 0.35 < span < 0.9, f"19 gaps of 50 ms at speed 2 took {span:.3f} s"
    arm = taps.on("irisnav/or1/")
    assert [k for k, *_ in arm] == [KEYS.topic("arm/state")] * 5 and arm[-1][3] - arm[0][3] < 0.25
    assert all(isinstance(decode_any(p, e), ArmState) for _, p, e, _ in arm)
    assert "replayed 20 messages on 1 keys" in rp.stderr


def test_log_info_lists_keys_counts_and_span(tmp_path: Path) -> None:
    log = tmp_path / "hand.mcap"
    hand_log(log)
    r = subprocess.run([PY, "-m", "irisnav", "log", "info", str(log), "--json", str(tmp_path / "i.json")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert re.search(r"irisnav/or1/cam0/eye\s+irisnav\.EyePose/1\s+20", r.stdout), r.stdout
    assert re.search(r"irisnav/or1/arm/state\s+irisnav\.ArmState/1\s+5", r.stdout), r.stdout
    assert "25 messages over 0.950 s" in r.stdout
    figures = json.loads((tmp_path / "i.json").read_text())
    assert figures["complete"] and {k["key"]: k["count"] for k in figures["keys"]} == \
        {KEYS.topic("eye"): 20, KEYS.topic("arm/state"): 5}


@pytest.mark.parametrize("argv, needle", [
    (["-m", "services.recorder"], "nothing to record to"),
    (["-m", "services.recorder", "--rrd", "/nonexistent/dir/x.rrd"], "folder /nonexistent/dir does not exist"),
    (["-m", "services.recorder", "--mcap", "x.mcap", "--image-every", "0"], "image_every 0 must be >= 1"),
    (["-m", "irisnav", "log", "info", "/nonexistent/x.mcap"], "log file /nonexistent/x.mcap does not exist"),
    (["-m", "irisnav", "replay", "/nonexistent/x.mcap"], "log file /nonexistent/x.mcap does not exist"),
    (["-m", "irisnav", "log", "repair", "/nonexistent/x.rrd"], "/nonexistent/x.rrd does not exist"),
    (["-m", "services.recorder", "--viewer", "rerun+http://127.0.0.1:1/proxy"],
     "no Rerun viewer is listening at rerun+http://127.0.0.1:1/proxy"),
])
def test_bad_input_is_one_clear_line_and_exit_2(argv: list[str], needle: str) -> None:
    r = subprocess.run([PY, *argv], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_replay_of_keys_or_a_cell_the_log_does_not_have_says_what_it_has(tmp_path: Path) -> None:
    log = tmp_path / "hand.mcap"
    hand_log(log)
    r = subprocess.run([PY, "-m", "irisnav", "replay", str(log), "--keys", "image"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "no key in" in r.stderr and KEYS.topic("eye") in r.stderr, r.stderr
    r = subprocess.run([PY, "-m", "irisnav", "replay", str(log), "--cell", "lab"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "the log's cell is or1; to publish into lab use --remap-cell lab" in r.stderr


# -- live server -----------------------------------------------------------------------------------

def listening(port: int) -> list[str]:
    """Local addresses listening on ``port`` (IPv4 and IPv6) from /proc/net."""
    out = []
    for name in ("tcp", "tcp6"):
        for line in Path(f"/proc/net/{name}").read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if int(p, 16) == port and state == "0A":
                out.append(addr)
    return out


def test_live_server_binds_loopback_only_with_analytics_off(tmp_path: Path, procs: list, env: dict[str, str]) -> None:
    port, grpc_port = free_port(), free_port()
    home = tmp_path / "rerun-home"
    procs.append(recorder(tmp_path, env, "--serve", str(grpc_port), "--set", f'rerun_home="{home}"',
                          "--listen", endpoint(port)))
    with session(connect=[endpoint(port)]) as s:
        wait_alive(s, KEYS.alive("recorder"), 30)
        assert listening(grpc_port) == ["0100007F"], "127.0.0.1 only"
        payload, enc = encode(samples()["EyePose"])
        s.put(KEYS.topic("eye"), payload, encoding=zenoh.Encoding(enc))
        # a headless viewer (the CLI's test receiver, itself on loopback) gets what was recorded
        seen = tmp_path / "viewer.log"
        with open(seen, "wb") as out:
            viewer = subprocess.Popen([str(cli_path()), "--test-receive", "--bind", "127.0.0.1", "--port",
                                       str(free_port()), "--connect", f"rerun+http://127.0.0.1:{grpc_port}/proxy"],
                                      env=dict(cli_env(home), HOME=env["HOME"]), stdout=out, stderr=subprocess.STDOUT,
                                      start_new_session=True)
        procs.append(viewer)
        deadline = time.monotonic() + 20
        while "Received first message" not in seen.read_text() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "Received first message" in seen.read_text(), seen.read_text()[-2000:]
        stop([viewer])
        procs[0].send_signal(signal.SIGTERM)
        assert procs[0].wait(timeout=20) == 0
    assert listening(grpc_port) == [], "the server stops with the recorder"
    cfg = json.loads((home / "config" / "rerun" / "analytics.json").read_text())
    assert cfg["analytics_enabled"] is False
    assert not (home / "data" / "rerun" / "analytics").exists() or \
        not any((home / "data" / "rerun" / "analytics").iterdir()), "no analytics event was queued"
    assert written_outside(env) == []
    assert "watch with: rerun --connect rerun+http://127.0.0.1:" in (tmp_path / "recorder.log").read_text()

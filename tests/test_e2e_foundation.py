"""Real processes on loopback: capture replays a video to a subscriber process; a stage survives
bad bytes; bad input gives one clear line and exit status 2; the launcher supervises a graph."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from irisnav.tools.procs import child_processes, endpoint, free_port, read_jsonl, spawn, wait_for_lines
from schemas import CameraCalibration, EyePose, Header, Health, IrisFit
from services.common.topics import Keys
from tests.busutil import Collector, put, session, wait_alive

PY = sys.executable


def test_capture_replays_every_frame_once_in_order(tmp_path: Path, numbered_video: Path, procs: list) -> None:
    port = free_port()
    out = tmp_path / "frames.jsonl"
    sink = spawn(["-m", "irisnav.tools.sink", "--topic", "image", "--topic", "camera_info", "--out", str(out),
                  "--listen", endpoint(port)], tmp_path / "sink.log")
    procs.append(sink)
    cal = tmp_path / "cam.yaml"
    cal.write_text("image_width: 320\nimage_height: 240\ncamera_matrix: {rows: 3, cols: 3, data: "
                   "[300, 0, 159.5, 0, 300, 119.5, 0, 0, 1]}\ndistortion_model: plumb_bob\n"
                   "distortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}\n")
    cap = subprocess.run([PY, "-m", "services.capture", "--source", f"video:{numbered_video}", "--calibration",
                          str(cal), "--rate", "0", "--connect", endpoint(port)], capture_output=True, timeout=60)
    assert cap.returncode == 0, cap.stderr.decode()
    assert wait_for_lines(out, 40 + 2, 20) >= 42
    recs = read_jsonl(out)
    frames = [r for r in recs if r["topic"] == "image"]
    infos = [r for r in recs if r["topic"] == "camera_info"]
    assert [r["seq"] for r in frames] == list(range(40)), "every frame once, in order"
    stamps = [r["stamp_ns"] for r in frames]
    assert stamps == sorted(stamps) and len(set(stamps)) == 40
    assert all(r["type"] == "RawImage" and r["trace"][0][0] == "capture" for r in frames)
    assert [r["seq"] for r in infos] == [0, 30]
    assert all(r["arrival_ns"] >= r["stamp_ns"] for r in frames)


def test_video_at_its_own_rate_is_paced(tmp_path: Path, numbered_video: Path, procs: list) -> None:
    port = free_port()
    out = tmp_path / "frames.jsonl"
    procs.append(spawn(["-m", "irisnav.tools.sink", "--topic", "image", "--out", str(out), "--listen",
                        endpoint(port)], tmp_path / "sink.log"))
    cap = subprocess.run([PY, "-m", "services.capture", "--source", f"video:{numbered_video}", "--frames", "15",
                          "--connect", endpoint(port)], capture_output=True, timeout=60)
    assert cap.returncode == 0, cap.stderr.decode()
    wait_for_lines(out, 15, 10)
    recs = read_jsonl(out)
    assert [r["seq"] for r in recs] == list(range(15))
    span_s = (recs[-1]["stamp_ns"] - recs[0]["stamp_ns"]) / 1e9
    assert 14 / 30 * 0.8 < span_s < 14 / 30 * 2.0, f"30 fps video replayed over {span_s:.2f} s"


def test_a_stage_rejects_bad_bytes_counts_them_and_keeps_running(tmp_path: Path, procs: list) -> None:
    port = free_port()
    keys = Keys()
    procs.append(spawn(["-m", "services.pose", "--listen", endpoint(port), "--health-period", "0.2"],
                       tmp_path / "pose.log"))
    col = Collector()
    with session(connect=[endpoint(port)]) as s:
        wait_alive(s, keys.alive("pose"))
        s.declare_subscriber(keys.topic("eye"), col.callback("eye"))
        s.declare_subscriber(keys.health("pose"), col.callback("health"))
        time.sleep(0.3)
        def rejected(n: int):  # type: ignore[no-untyped-def]
            def pred(msgs: list) -> bool:
                c = msgs[-1].counters if msgs else {}
                return sum(v for k, v in c.items() if k.startswith("rejected.")) >= n
            return pred

        bad = [(b"\x00\x01not msgpack", "application/msgpack;irisnav.IrisFit/1"),
               (b"\x93\x01\x02", "application/msgpack;irisnav.IrisFit/7"),
               (b"{}", "application/json")]
        for n, (payload, enc) in enumerate(bad, start=1):
            # "iris" keeps only the newest sample, so send one bad message at a time
            s.put(keys.topic("iris"), payload, encoding=enc)
            col.wait("health", rejected(n))
        cal = CameraCalibration(header=Header(seq=0, stamp_ns=1), width=640, height=360,
                                K=(460.0, 0.0, 319.5, 0.0, 460.0, 179.5, 0.0, 0.0, 1.0), D=(0.0,) * 5)
        put(s, keys.topic("camera_info"), cal)
        time.sleep(0.2)
        put(s, keys.topic("iris"), IrisFit(header=Header(seq=5, stamp_ns=2), found=False, reason="no iris box"))
        eyes = col.wait("eye", lambda m: len(m) >= 1)
        health = col.get("health")
    counters = health[-1].counters
    assert isinstance(health[-1], Health)
    assert counters.get("rejected.malformed", 0) >= 1
    assert counters.get("rejected.unknown_version", 0) >= 1
    assert counters.get("rejected.wrong_type", 0) >= 1
    assert isinstance(eyes[0], EyePose) and eyes[0].header.seq == 5 and not eyes[0].tracked
    assert procs[0].poll() is None, "the stage must keep running"
    log = (tmp_path / "pose.log").read_text()
    assert "rejected message on iris" in log and "Traceback" not in log


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--source", "video:/nonexistent/clip.mp4"], "video file /nonexistent/clip.mp4 does not exist"),
        (["--source", "images:/nonexistent/dir"], "image folder /nonexistent/dir does not exist"),
        (["--source", "pattern:64x64", "--calibration", "/nonexistent/cam.yaml"],
         "calibration file /nonexistent/cam.yaml does not exist"),
        (["--source", "camera:99"], "camera 99"),
        (["--source", "bogus"], "source 'bogus' must be"),
    ],
)
def test_bad_input_is_one_clear_line_and_exit_2(args: list[str], needle: str) -> None:
    r = subprocess.run([PY, "-m", "services.capture", *args], capture_output=True, timeout=60, text=True)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and "Traceback" not in r.stderr


def test_unreadable_video_and_bad_config_key(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video at all" * 100)
    r = subprocess.run([PY, "-m", "services.capture", "--source", f"video:{junk}"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and str(junk) in r.stderr and "Traceback" not in r.stderr
    cfg = tmp_path / "c.toml"
    cfg.write_text("[capture]\nrat = 3\n")
    r = subprocess.run([PY, "-m", "services.capture", "--config", str(cfg)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "unknown field `rat`" in r.stderr and str(cfg) in r.stderr


def test_every_service_has_help() -> None:
    for mod in ("services.capture", "services.pose", "irisnav"):
        r = subprocess.run([PY, "-m", mod, "--help"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "usage" in r.stdout.lower(), mod


def test_launcher_starts_restarts_and_stops_a_graph(tmp_path: Path, procs: list) -> None:
    router = endpoint(free_port())
    graph = tmp_path / "g.toml"
    graph.write_text(f'cell = "lt"\nrouter = "{router}"\n'
                     '[[process]]\nname = "capture"\n'
                     'args = ["-m", "services.capture", "--source", "pattern:64x48", "--rate", "20", "--loop"]\n'
                     '[[process]]\nname = "pose"\nargs = ["-m", "services.pose"]\n')
    up = spawn(["-m", "irisnav", "up", str(graph), "--log-dir", str(tmp_path / "logs")], tmp_path / "up.log")
    procs.append(up)
    keys = Keys("lt")
    with session(connect=[router]) as s:
        wait_alive(s, keys.alive("capture"), 30)
        wait_alive(s, keys.alive("pose"), 30)
        assert wait_for_text(tmp_path / "up.log", "graph up", 30)
        pids = child_processes(up.pid)
        pose_pid = next(p for p, argv in pids.items() if "services.pose" in argv)
        os.kill(pose_pid, signal.SIGKILL)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            new = [p for p, argv in child_processes(up.pid).items() if "services.pose" in argv and p != pose_pid]
            if new:
                break
            time.sleep(0.1)
        assert new, "the launcher must restart a crashed stage"
        wait_alive(s, keys.alive("pose"), 30)
    up.send_signal(signal.SIGTERM)
    assert up.wait(timeout=30) == 0
    assert not child_processes(up.pid), "every child is stopped"
    log = (tmp_path / "up.log").read_text()
    assert "pose crashed" in log and "graph up" in log


def wait_for_text(path: Path, text: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text():
            return True
        time.sleep(0.05)
    return False

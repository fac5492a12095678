"""``irisnav bench recorder``: what recording costs per raw 1080p frame, and how big the files get.

Two process runs, capture -> recorder (``--rrd`` and ``--mcap``), ``--seconds`` at ``--rate``
frames/s: a drawn eye (smooth content: JPEG frames near what a real camera gives) and noise (the
worst case for JPEG). Per run: frames published and recorded (lost = the difference), frames Rerun
drew and skipped, the recorder process's CPU time per frame, and MB per minute of each file.
Then the two halves of the cost in-process, per frame: writing the raw frame to the MCAP log,
and JPEG-encoding and logging it to Rerun.
"""

from __future__ import annotations

import argparse
import ast
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import rerun as rr

from irisnav.bench.stats import pct, table, write_json
from irisnav.tools.procs import endpoint, free_port, spawn
from schemas import Header, encode
from services.capture.sources import PatternSource
from services.common.images import Frame, frame_to_raw
from services.recorder.core import frame_entities
from services.recorder.mcaplog import McapLog, log_info

SKIN, SCLERA, IRIS, PUPIL = (150, 170, 205), (235, 240, 245), (60, 70, 40), (20, 20, 20)


def drawn_eye(width: int, height: int, i: int, n: int) -> Frame:
    """Frame ``i`` of ``n``: sclera, iris and pupil on skin, the eye turning about the camera's y axis
    from -20 to +20 degrees (sizes scale with the height; 640x480 has a 45 px iris radius)."""
    s = height / 480
    img = np.full((height, width, 3), SKIN, np.uint8)
    cx, cy = width / 2, height / 2
    cv2.ellipse(img, (round(cx), round(cy)), (round(130 * s), round(80 * s)), 0, 0, 360, SCLERA, -1, cv2.LINE_AA)
    th = math.radians(-20 + 40 * i / max(1, n - 1))
    ix = cx + 60 * s * math.sin(th)
    cv2.ellipse(img, ((ix, cy), (90 * s * math.cos(th), 90 * s), 0.0), IRIS, -1, cv2.LINE_AA)
    cv2.circle(img, (round(ix), round(cy)), round(15 * s), PUPIL, -1, cv2.LINE_AA)
    return img


def write_eye_video(path: Path, width: int, height: int, n: int, fps: float = 30.0) -> Path:
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), fps, (width, height))
    if not vw.isOpened():
        raise OSError(f"cannot write video {path}")
    for i in range(n):
        vw.write(drawn_eye(width, height, i, n))
    vw.release()
    return path


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _final_counters(log: Path) -> dict[str, int]:
    m = re.search(r"stopping; counters (\{.*\})", log.read_text())
    return dict(ast.literal_eval(m.group(1))) if m else {}


def run_process(name: str, source: str, rate: float, frames: int, work: Path) -> dict[str, Any]:
    """Capture ``frames`` from ``source`` at ``rate`` into a recorder process writing both files."""
    port = free_port()
    rrd, mcap, log = work / f"{name}.rrd", work / f"{name}.mcap", work / f"{name}-recorder.log"
    rec = spawn(["-m", "services.recorder", "--rrd", str(rrd), "--mcap", str(mcap), "--listen", endpoint(port)], log)
    try:
        deadline = time.monotonic() + 30
        while "ready" not in log.read_text() and time.monotonic() < deadline and rec.poll() is None:
            time.sleep(0.05)
        cpu0 = _cpu_s(rec.pid)
        cap = subprocess.run([sys.executable, "-m", "services.capture", "--source", source, "--rate", str(rate),
                              "--frames", str(frames), "--loop", "--connect", endpoint(port)],
                             capture_output=True, text=True, timeout=60 + 3 * frames / rate)
        published = ast.literal_eval(re.findall(r"stopping; counters (\{.*\})", cap.stderr)[-1])
    finally:
        rec.send_signal(signal.SIGTERM)
        _, status, usage = os.wait4(rec.pid, 0)
        rec.returncode = os.waitstatus_to_exitcode(status)
    cpu_s = usage.ru_utime + usage.ru_stime - cpu0
    info = log_info(mcap)
    recorded = info.counts().get("irisnav/or1/cam0/image", 0)
    c = _final_counters(log)
    minutes = info.duration_s / 60 or float("nan")
    out = {"published": published.get("published.image", 0), "recorded": recorded,
           "lost": published.get("published.image", 0) - recorded,
           "rerun_drawn": c.get("drawn.image", 0), "rerun_skipped": c.get("rerun.skipped.image", 0),
           "cpu_ms_per_frame": round(1e3 * cpu_s / max(1, recorded), 2),
           "mcap_mb_per_min": round(mcap.stat().st_size / 1e6 / minutes, 1),
           "rrd_mb_per_min": round(rrd.stat().st_size / 1e6 / minutes, 1),
           "queue_peak_mb": round(c.get("tap.peak_bytes", 0) / 1e6, 1), "recorder_exit": rec.returncode}
    for f in (rrd, mcap):
        f.unlink()
    return out


def per_frame_costs(frame: Frame, work: Path, n: int = 20) -> dict[str, dict[str, float]]:
    """In-process: MCAP write of the raw frame; JPEG + Rerun log of it (to a file sink)."""
    raw = frame_to_raw(frame, Header(seq=0, stamp_ns=0))
    payload, enc = encode(raw)
    log = McapLog(work / "cost.mcap")
    rec = rr.RecordingStream("irisnav-bench", recording_id=uuid.uuid4())
    rec.set_sinks(rr.FileSink(str(work / "cost.rrd")))
    mcap_ms, rerun_ms = [], []
    for i in range(n):
        t = time.perf_counter()
        log.write("irisnav/or1/cam0/image", enc, payload, i, i, i)
        mcap_ms.append((time.perf_counter() - t) * 1e3)
        t = time.perf_counter()
        rec.set_time("seq", sequence=i)
        for path, archetype in frame_entities(raw, 75):
            rec.log(path, archetype)
        rerun_ms.append((time.perf_counter() - t) * 1e3)
    log.close()
    rec.flush()
    rec.disconnect()
    return {"mcap_write_ms": pct(mcap_ms, 50, 95), "rerun_frame_ms": pct(rerun_ms, 50, 95)}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="irisnav bench recorder", description=__doc__)
    p.add_argument("--seconds", type=float, default=10.0, help="length of each process run")
    p.add_argument("--rate", type=float, default=30.0, help="frames/s")
    p.add_argument("--resolution", default="1920x1080")
    p.add_argument("--json", default=None, metavar="OUT")
    args = p.parse_args(argv)
    w, h = (int(v) for v in args.resolution.split("x"))
    frames = int(args.seconds * args.rate)
    with tempfile.TemporaryDirectory(prefix="irisnav-bench-recorder-") as tmp:
        work = Path(tmp)
        video = write_eye_video(work / "eye.avi", w, h, 30)
        runs = {"drawn eye": run_process("eye", f"video:{video}", args.rate, frames, work),
                "noise": run_process("noise", f"pattern:{args.resolution}", args.rate, frames, work)}
        costs = {"drawn eye": per_frame_costs(drawn_eye(w, h, 0, 1), work),
                 "noise": per_frame_costs(PatternSource(args.resolution).read(), work)}  # type: ignore[arg-type]
    print(table(f"recorder: {args.resolution} raw frames at {args.rate:g}/s for {args.seconds:g} s, "
                "capture -> recorder process (--rrd and --mcap)",
                ["content", "published", "recorded", "lost", "rerun drew", "rerun skipped", "cpu ms/frame",
                 "mcap MB/min", "rrd MB/min"],
                [[k, r["published"], r["recorded"], r["lost"], r["rerun_drawn"], r["rerun_skipped"],
                  r["cpu_ms_per_frame"], r["mcap_mb_per_min"], r["rrd_mb_per_min"]] for k, r in runs.items()]))
    print(table("per frame, in-process (ms)", ["content", "mcap write p50", "p95", "jpeg + rerun log p50", "p95"],
                [[k, c["mcap_write_ms"]["p50"], c["mcap_write_ms"]["p95"], c["rerun_frame_ms"]["p50"],
                  c["rerun_frame_ms"]["p95"]] for k, c in costs.items()]))
    eye = runs["drawn eye"]
    write_json(args.json, {"resolution": args.resolution, "rate": args.rate, "seconds": args.seconds,
                           "lost": eye["lost"], "cpu_ms_per_frame": eye["cpu_ms_per_frame"],
                           "mcap_mb_per_min": eye["mcap_mb_per_min"], "rrd_mb_per_min": eye["rrd_mb_per_min"],
                           "runs": runs, "per_frame_ms": costs})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

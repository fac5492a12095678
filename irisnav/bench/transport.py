"""``irisnav bench transport``: 1920x1080 frames from a capture process to a subscriber process.

Two runs: at full speed (the frame rate the link sustains) and paced at ``--rate`` frames/s (the
latency a stream at that rate sees). Latency = subscriber arrival - capture stamp (same clock).
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from irisnav.bench.stats import pct, table, write_json
from irisnav.tools.procs import endpoint, free_port, read_jsonl, spawn, stop, wait_for_lines


def run_once(resolution: str, rate: float, frames: int, workdir: Path, transport: str) -> dict[str, Any]:
    port = free_port()
    out = workdir / f"sink_{rate:g}.jsonl"
    sink = spawn(["-m", "irisnav.tools.sink", "--topic", "image", "--out", str(out), "--count", str(frames),
                  "--listen", endpoint(port)], workdir / "sink.log")
    cap = spawn(["-m", "services.capture", "--source", f"pattern:{resolution}", "--rate", str(rate),
                 "--frames", str(frames), "--transport", transport, "--connect", endpoint(port)],
                workdir / "capture.log")
    try:
        wait_for_lines(out, frames, timeout_s=30 + frames / 20, proc=sink)
    finally:
        stop([cap, sink])
    recs = [r for r in read_jsonl(out) if "seq" in r] if out.exists() else []
    lat = [(r["arrival_ns"] - r["stamp_ns"]) / 1e6 for r in recs]
    span = (recs[-1]["arrival_ns"] - recs[0]["arrival_ns"]) / 1e9 if len(recs) > 1 else float("nan")
    return {"frames": len(recs), "sent": frames, "fps": round((len(recs) - 1) / span, 2) if len(recs) > 1 else 0.0,
            "latency_ms": pct(lat, 50, 99), "in_order": [r["seq"] for r in recs] == list(range(len(recs)))}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="irisnav bench transport", description=__doc__)
    p.add_argument("--resolution", default="1920x1080")
    p.add_argument("--rate", type=float, default=120.0, help="paced run's frame rate")
    p.add_argument("--frames", type=int, default=600)
    p.add_argument("--transport", choices=["raw", "jpeg"], default="raw")
    p.add_argument("--json", default=None, metavar="OUT")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="irisnav-bench-") as tmp:
        full = run_once(args.resolution, 0, args.frames, Path(tmp), args.transport)
        paced = run_once(args.resolution, args.rate, args.frames, Path(tmp), args.transport)
    rows = [[name, r["sent"], r["frames"], r["fps"], r["latency_ms"]["p50"], r["latency_ms"]["p99"], r["in_order"]]
            for name, r in (("full speed", full), (f"paced {args.rate:g}/s", paced))]
    print(table(f"transport: {args.resolution} {args.transport} frames, capture -> subscriber process",
                ["run", "sent", "received", "fps", "p50 ms", "p99 ms", "in order"], rows))
    figures = {"fps": full["fps"], "latency_ms": paced["latency_ms"], "resolution": args.resolution,
               "transport": args.transport, "full_speed": full, "paced": dict(paced, rate=args.rate)}
    write_json(args.json, figures)
    return 0

"""``irisnav bench soak [--minutes 10] [--fps 60] [--json OUT]``: endurance of the full graph.

The closed-loop graph of deploy/local.toml (a router, capture rendering what the simulated UR5e's camera sees,
detect, fit, pose, the arm, enabled, and the recorder writing both an .rrd and an .mcap file) runs for
``--minutes`` with the camera at ``--fps`` (the demo's camera runs at 20 frames/s: the soak drives it harder; the
report says how many eye poses a second the graph actually delivered: on a 2-core machine the closed-loop renderer,
sharing the CPU with detect, fit and the recorder, delivers ~15 frames/s, whatever ``--fps`` asks).
It prints, per process, the resident memory (RSS) when the graph is up, after the warm-up and at the end; the
capture -> eye pose latency p99 in the first and in the last minute; and the recorder's counts per key against
what the services say they published (their final counters), so a message the recorder lost shows.

Targets (issue 12): RSS growth < 50 MB per process over 10 minutes, last-minute p99 within 20 % of the first,
no message lost by the recorder.

Warm-up. Every process grows for a while before it levels, as the allocator's arenas and its libraries' buffers
fill (Zenoh, onnxruntime, OpenCV, in the recorder Rerun's batcher and encoder threads): in a 10-minute soak on 2
cores, detect +122 MB, fit +104 MB, the recorder +113 MB in the first minute, then each under 5 MB in the next
nine. That is not a leak, so the growth is measured from the end of the first minute (``WARM_UP_S``; half the
run if it is shorter than two minutes), and not hidden: the report shows RSS when the graph is up, after the
warm-up and at the end, the warm-up's own growth and the last minute's. A run shorter than 10 minutes
extrapolates its growth after the warm-up to 10 minutes, linearly. What once grew without bound in the recorder
(Rerun's footer manifest, ~30 MB a minute) is off (services/recorder/viewer.py); tests/test_recorder_memory.py
checks the recorder's own path in process.
"""

from __future__ import annotations

import argparse
import ast
import re
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from irisnav.bench.arm import OBSERVER, enable_arm
from irisnav.bench.stats import pct, table, write_json
from irisnav.tools.procs import endpoint, free_port, spawn, stop
from schemas import ArmState, DecodeError, EyePose, decode_any
from services.common.bus import zenoh_config
from services.common.run import setup_logging
from services.common.topics import Keys
from services.recorder.mcaplog import log_info

STAGES = ("detect", "fit", "pose", "arm")
#: the data topics whose every message the recorder must have (health reports are not counted: a service's
#: last one may leave after the recorder's subscription is gone)
COUNTED = ("image", "camera_info", "truth", "regions", "iris", "eye", "arm/target", "arm/state")
TARGET_GROWTH_MB = 50.0
#: growth is measured after this (see the module's doc)
WARM_UP_S = 60.0
TARGET_P99_RATIO = 1.2


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


@dataclass
class Observed:
    """Eye-pose latencies (arrival - capture stamp, same machine) and the arm's last state."""

    latencies: list[tuple[float, float]] = field(default_factory=list)  # (monotonic s, ms)
    arm: ArmState | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_sample(self, sample: zenoh.Sample) -> None:
        now_ns, mono = time.time_ns(), time.monotonic()
        try:
            msg = decode_any(sample.payload.to_bytes(), str(sample.encoding))
        except DecodeError:
            return
        with self.lock:
            if isinstance(msg, EyePose):
                self.latencies.append((mono, (now_ns - msg.header.stamp_ns) / 1e6))
            elif isinstance(msg, ArmState):
                self.arm = msg

    def arm_enabled(self) -> bool:
        with self.lock:
            return self.arm is not None and self.arm.enabled


def rss_at(series: list[tuple[float, float]], t: float) -> float:
    """The first sample at or after ``t`` s (the last one if none is)."""
    return next((mb for ts, mb in series if ts >= t), series[-1][1])


def rss_figures(series: list[tuple[float, float]], warm_up_s: float, t_end: float) -> dict[str, float]:
    """RSS when the graph is up, after the warm-up and at the end (MB); the warm-up's growth, the growth after it
    (and per 10 minutes) and the last minute's."""
    up, warm, end = series[0][1], rss_at(series, warm_up_s), series[-1][1]
    last_min = rss_at(series, max(warm_up_s, t_end - 60.0))
    return {"rss_up_mb": round(up, 1), "rss_start_mb": round(warm, 1), "rss_end_mb": round(end, 1),
            "warm_up_growth_mb": round(warm - up, 1), "growth_mb": round(end - warm, 1),
            "growth_mb_per_10min": round((end - warm) * 600.0 / max(1.0, t_end - warm_up_s), 1),
            "last_minute_growth_mb": round(end - last_min, 1)}


def final_counters(log: Path) -> dict[str, int]:
    m = re.search(r"stopping; counters (\{.*\})", log.read_text(errors="replace"))
    return dict(ast.literal_eval(m.group(1))) if m else {}


def soak(minutes: float, fps: float, work: Path, sample_s: float = 2.0) -> dict[str, Any]:
    keys = Keys("soak", "cam0")
    ep = endpoint(free_port())
    bus = ["--connect", ep, "--cell", keys.cell, "--camera", keys.camera, "--health-period", "1"]
    logs = work / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    mcap, rrd = work / "soak.mcap", work / "soak.rrd"
    specs: dict[str, list[str]] = {
        "detect": ["-m", "services.detect"],
        "fit": ["-m", "services.fit"],
        "pose": ["-m", "services.pose", "--set", "filter_enabled=false"],
        "arm": ["-m", "services.arm", "--backend", "sim", "--set", "state_rate_hz=50", "--set",
                "smoothing_tau_s=0.25"],
        "recorder": ["-m", "services.recorder", "--rrd", str(rrd), "--mcap", str(mcap)],
        "capture": ["-m", "services.capture", "--source", "synthetic-arm:arm640sweep", "--loop", "--transport",
                    "jpeg", "--rate", str(fps),
                    *[a for s in (*STAGES, "recorder", OBSERVER) for a in ("--wait-alive", s)]],
    }
    procs = {"router": spawn(["-m", "irisnav", "router", "--listen", ep], logs / "router.log")}
    obs = Observed()
    rss: dict[str, list[tuple[float, float]]] = {}
    try:
        with zenoh.open(zenoh_config("peer", [ep], [])) as session:
            subs = [session.declare_subscriber(keys.topic(t), obs.on_sample) for t in ("eye", "arm/state")]
            token = session.liveliness().declare_token(keys.alive(OBSERVER))
            # the recorder first, and subscribed, before anything publishes: what it misses then is a loss
            procs["recorder"] = spawn([*specs["recorder"], *bus, "--name", "recorder"], logs / "recorder.log")
            deadline = time.monotonic() + 60.0
            while not any(r.ok is not None for r in session.liveliness().get(keys.alive("recorder"), timeout=0.5)):
                if time.monotonic() > deadline or procs["recorder"].poll() is not None:
                    raise RuntimeError(f"the recorder did not start; logs in {logs}")
                time.sleep(0.1)
            for name, args in specs.items():
                if name != "recorder":
                    procs[name] = spawn([*args, *bus, "--name", name], logs / f"{name}.log")
            stop_ev = threading.Event()
            if not enable_arm(session, keys, obs.arm_enabled, 120.0, stop_ev, operator="soak"):
                raise RuntimeError(f"the arm never reported motion enabled; logs in {logs}")
            with obs.lock:
                obs.latencies.clear()
            t0 = time.monotonic()
            end = t0 + minutes * 60.0
            while time.monotonic() < end:
                t = time.monotonic() - t0
                for name, p in procs.items():
                    if p.poll() is not None:
                        raise RuntimeError(f"{name} exited with status {p.returncode} after {t:.0f} s; logs in {logs}")
                    mb = rss_mb(p.pid)
                    if mb is not None:
                        rss.setdefault(name, []).append((t, mb))
                time.sleep(min(sample_s, max(0.0, end - time.monotonic())))
            t_end = time.monotonic() - t0
            # stop upstream first, so every message published is on the wire before the recorder stops
            stop([procs["capture"]])
            time.sleep(1.0)
            stop([procs[s] for s in STAGES])
            time.sleep(1.5)
            stop([procs["recorder"]], grace_s=30.0)
            token.undeclare()
            for s in subs:
                s.undeclare()
    finally:
        stop(list(procs.values()))
    published: dict[str, int] = {}
    for name in ("capture", *STAGES):
        for k, v in final_counters(logs / f"{name}.log").items():
            if k.startswith("published.") and k.split(".", 1)[1] in COUNTED:
                published[k.split(".", 1)[1]] = published.get(k.split(".", 1)[1], 0) + v
    recorded: dict[str, int] = {}
    for key, n in log_info(mcap).counts().items():
        topic = keys.topic_of(key)
        if topic in COUNTED:
            recorded[topic] = recorded.get(topic, 0) + n
    lat = [(t - t0, ms) for t, ms in obs.latencies]
    first = [ms for t, ms in lat if t <= 60.0]
    last = [ms for t, ms in lat if t >= t_end - 60.0]
    warm_up_s = min(WARM_UP_S, t_end / 2)
    procs_out = {name: rss_figures(series, warm_up_s, t_end) for name, series in rss.items()}
    p99_first, p99_last = pct(first, 99)["p99"], pct(last, 99)["p99"]
    lost = {t: published.get(t, 0) - recorded.get(t, 0) for t in COUNTED if published.get(t, 0)}
    return {
        "minutes": round(t_end / 60.0, 2), "fps": fps, "eye_poses": len(lat), "warm_up_s": round(warm_up_s, 1),
        "eye_poses_per_s": round(len(lat) / max(t_end, 1e-9), 1),
        "processes": procs_out,
        "latency_ms": {"first_minute_p50": pct(first, 50)["p50"], "first_minute_p99": p99_first,
                       "last_minute_p50": pct(last, 50)["p50"], "last_minute_p99": p99_last},
        "recorder": {"published": published, "recorded": recorded, "lost": lost,
                     "counters": final_counters(logs / "recorder.log")},
        "targets": {"rss_growth_ok": all(p["growth_mb_per_10min"] < TARGET_GROWTH_MB for p in procs_out.values()),
                    "p99_ok": bool(first and last and p99_last <= TARGET_P99_RATIO * p99_first),
                    "no_loss": all(v <= 0 for v in lost.values())},
    }


def report(fig: dict[str, Any]) -> str:
    cols = ("rss_up_mb", "warm_up_growth_mb", "rss_start_mb", "rss_end_mb", "growth_mb", "growth_mb_per_10min",
            "last_minute_growth_mb")
    rows = [[n, *(f"{p[c]:.1f}" for c in cols)] for n, p in sorted(fig["processes"].items())]
    warm = f"{fig['warm_up_s']:g} s"
    out = table(f"irisnav bench soak: {fig['minutes']} min, camera asked for {fig['fps']:g} frames/s, "
                f"{fig['eye_poses']} eye poses ({fig.get('eye_poses_per_s', 0):g} a second: what the graph kept up "
                f"with); RSS in MB, growth measured after a warm-up of {warm}",
                ["process", "RSS up", "warm-up", f"RSS at {warm}", "RSS at end", "growth", "per 10 min",
                 "last min"], rows)
    lat = fig["latency_ms"]
    out += (f"\ncapture -> eye pose latency: first minute p50 {lat['first_minute_p50']} ms, p99 "
            f"{lat['first_minute_p99']} ms; last minute p50 {lat['last_minute_p50']} ms, p99 "
            f"{lat['last_minute_p99']} ms")
    rec = fig["recorder"]
    rows = [[t, rec["published"].get(t, 0), rec["recorded"].get(t, 0), rec["lost"].get(t, 0)] for t in COUNTED
            if t in rec["published"] or t in rec["recorded"]]
    out += "\n" + table("recorder against what was published", ["topic", "published", "recorded", "lost"], rows)
    c = rec["counters"]
    dropped = sum(v for k, v in c.items() if k.startswith("rerun.dropped."))
    out += (f"\nrecorder: dropped.tap {c.get('dropped.tap', 0)}, tap.peak_bytes {c.get('tap.peak_bytes', 0)}, "
            f"rerun.skipped.image {c.get('rerun.skipped.image', 0)}, rerun.dropped.* {dropped}")
    t = fig["targets"]
    out += (f"\ntargets: RSS growth < {TARGET_GROWTH_MB:g} MB / 10 min {'met' if t['rss_growth_ok'] else 'MISSED'}; "
            f"last-minute p99 within 20 % of the first {'met' if t['p99_ok'] else 'MISSED'}; "
            f"no message lost by the recorder {'met' if t['no_loss'] else 'MISSED'}")
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="irisnav bench soak", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=10.0, help="how long to run (default 10)")
    p.add_argument("--fps", type=float, default=60.0, help="camera frames per second (default 60)")
    p.add_argument("--workdir", default=None, help="keep the logs and recordings here (default: a temporary folder)")
    p.add_argument("--json", default=None, metavar="OUT", help="write the figures as JSON")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging("bench-soak", args.verbose)
    if not (args.minutes > 0 and args.fps > 0):
        print("irisnav bench soak: --minutes and --fps must be > 0")
        return 2
    if args.workdir:
        work = Path(args.workdir)
        work.mkdir(parents=True, exist_ok=True)
        fig = soak(args.minutes, args.fps, work)
    else:
        with tempfile.TemporaryDirectory(prefix="irisnav-soak-") as tmp:
            fig = soak(args.minutes, args.fps, Path(tmp))
    print(report(fig))
    if args.json:
        write_json(args.json, fig)
    return 0 if all(fig["targets"].values()) else 1

"""``irisnav demo GRAPH``: run a graph for a bounded time with the recorder writing ``--rrd`` /
``--mcap``, and print a summary: frames, tracking rate, accuracy against the synthetic truth,
latency, skipped frames and what was written."""

from __future__ import annotations

import argparse
import logging
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import zenoh

from irisnav.bench.arm import LoopRecording, enable_arm
from irisnav.bench.stats import pct
from irisnav.graph import load_graph
from irisnav.launcher import Supervisor
from services.common.bus import zenoh_config
from services.common.geometry import angle_between_deg
from services.common.run import service_main
from services.common.topics import Keys

log = logging.getLogger("irisnav.demo")


class Summary(LoopRecording):
    """What the demo saw (eye poses, truth, arm states, health, as the arm bench records them)."""

    def report(self) -> str:
        with self.lock:
            eyes, truth, arm, health = dict(self.eyes), dict(self.truth), list(self.arm), dict(self.health)
        cap = health.get("capture")
        frames = cap.counters.get("published.image", 0) if cap is not None else len(truth)
        tracked = [e for e in eyes.values() if e.tracked]
        lines = ["", "irisnav demo summary", "--------------------",
                 f"frames captured      {frames}",
                 f"eye poses            {len(eyes)} ({len(tracked)} tracked, "
                 f"{100.0 * len(tracked) / max(1, len(eyes)):.1f} %)"]
        both = [(e, truth[s]) for s, e in eyes.items() if s in truth and e.tracked and e.iris is not None]
        if both:
            c_err = [float(np.hypot(e.iris.cx - t.iris.cx, e.iris.cy - t.iris.cy)) for e, t in both  # type: ignore[union-attr]
                     if e.iris is not None]
            g_err = [angle_between_deg(np.array(e.normal), np.array(t.normal)) for e, t in both if e.normal]
            p_err = [float(np.linalg.norm(np.subtract(e.center_mm, t.center_mm))) for e, t in both if e.center_mm]
            lines += [f"iris centre error    mean {np.mean(c_err):.3f} px, p95 {np.percentile(c_err, 95):.3f} px",
                      f"gaze error           mean {np.mean(g_err):.3f} deg, max {np.max(g_err):.3f} deg",
                      f"3D centre error      mean {np.mean(p_err):.3f} mm"]
        lat = [(e.header.trace[-1].out_ns - e.header.trace[0].in_ns) / 1e6 for e in eyes.values()
               if len(e.header.trace) >= 2]
        if lat:
            p = pct(lat, 50, 95, 99)
            lines.append(f"latency capture->eye p50 {p['p50']:.1f} ms, p95 {p['p95']:.1f} ms, p99 {p['p99']:.1f} ms")
        frame_topics = ("skipped.image", "skipped.regions", "skipped.iris", "skipped.eye")
        skipped = {name: sum(v for k, v in h.counters.items() if k in frame_topics) for name, h in health.items()}
        lines.append("skipped frames       " + (", ".join(f"{k} {v}" for k, v in sorted(skipped.items())) or "-"))
        if arm:
            last = arm[-1]
            lines.append(f"arm                  mode {last.mode}, limit {last.limit or '-'}, distance "
                         f"{last.distance_mm if last.distance_mm is not None else float('nan'):.1f} mm, error "
                         f"{last.error_deg if last.error_deg is not None else float('nan'):.2f} deg")
        return "\n".join(lines)


def with_option(argv: list[str], flag: str, value: str) -> list[str]:
    """``argv`` with ``flag value`` set (replacing the graph's own value, if any)."""
    out = list(argv)
    if flag in out:
        out[out.index(flag) + 1] = value
    else:
        out += [flag, value]
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="irisnav demo", description=__doc__)
    p.add_argument("graph", nargs="?", default="deploy/local.toml")
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--rrd", default="demo.rrd")
    p.add_argument("--mcap", default="demo.mcap")
    p.add_argument("--log-dir", default=".cache/demo-logs")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def body(args: argparse.Namespace) -> int:
    graph = load_graph(args.graph, "one machine")
    for proc in graph.process:
        if proc.name == "recorder":
            proc.args = with_option(with_option(proc.args, "--rrd", args.rrd), "--mcap", args.mcap)
    for path in (args.rrd, args.mcap):
        # the demo's own output is replaced (the recorder itself never overwrites a log: it moves it aside)
        if Path(path).is_file():
            log.info("replacing the previous demo's %s", path)
            Path(path).unlink()
    sup = Supervisor(graph, Path(args.log_dir))
    sup.stop_on_signals()
    summary = Summary()
    keys = Keys(graph.cell, graph.camera)
    log.info("running %s for %.0f s (process logs in %s)", args.graph, args.duration, args.log_dir)
    with zenoh.open(zenoh_config("peer", [graph.router], [])) as session:
        subs = [session.declare_subscriber(k, summary.on_sample) for k in (
            keys.topic("eye"), keys.topic("truth"), keys.topic("arm/state"), keys.health_all())]
        enabler = None
        if any(p.name == "arm" for p in graph.process):  # the operator's enable, once the arm reports
            enabler = threading.Thread(target=enable_arm, daemon=True, args=(
                session, keys, summary.arm_enabled, 120.0, sup.stop),
                kwargs={"operator": "demo"})
            enabler.start()
        rc = sup.run(args.duration)
        for sub in subs:
            sub.undeclare()
    print(summary.report())
    for path in (args.rrd, args.mcap):
        p = Path(path)
        print(f"wrote {path:<16} {p.stat().st_size / 1e6:.1f} MB" if p.exists() else f"missing {path}")
    if Path(args.rrd).exists():
        print(f"open it with: rerun {args.rrd}")
    return rc


def main(argv: Sequence[str] | None = None) -> int:
    return service_main("demo", body, build_parser(), argv, interrupt_is_stop=False)

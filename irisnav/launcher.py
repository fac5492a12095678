"""``irisnav up GRAPH``: start the processes a graph file lists, wait for their liveliness,
restart a crashed one with back-off, and stop them all on Ctrl-C / SIGTERM (or after --duration).

The graph's layout (one machine): :mod:`irisnav.graph`; ``deploy/local.toml`` is one.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from irisnav.graph import Graph, ServiceSpec, load_graph
from services.common.bus import zenoh_config
from services.common.run import service_main
from services.common.topics import Keys

log = logging.getLogger("irisnav.up")


#: irisnav.bench's name for a graph's service
ProcessSpec = ServiceSpec


@dataclass
class Child:
    spec: ServiceSpec
    argv: list[str]
    proc: subprocess.Popen[bytes] | None = None
    started: float = 0.0
    restarts: int = 0
    backoff_s: float = 1.0
    next_start: float = 0.0
    done: bool = False
    launched: bool = False
    exit_codes: list[int] = field(default_factory=list)


class Supervisor:
    def __init__(self, graph: Graph, log_dir: Path | None = None) -> None:
        self.graph = graph
        self.keys = Keys(graph.cell, graph.camera)
        self.log_dir = log_dir
        self.stop = threading.Event()
        self.alive: set[str] = set()
        self._alive_lock = threading.Lock()
        self.children: list[Child] = []
        for spec in graph.specs():  # the router first
            self.children.append(Child(spec, graph.argv(spec.name)))

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._alive_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            else:
                self.alive.discard(name)
                if not self.stop.is_set():
                    log.warning("%s lost liveliness", name)

    def _spawn(self, child: Child) -> None:
        env = dict(os.environ, **child.spec.env)
        out = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            out = open(self.log_dir / f"{child.spec.name}.log", "ab")  # noqa: SIM115 - owned by the child
        nice = child.spec.nice
        child.proc = subprocess.Popen(child.argv, env=env, stdout=out, stderr=subprocess.STDOUT if out else None,
                                      start_new_session=True, preexec_fn=(lambda: os.nice(nice)) if nice else None)
        child.started = time.monotonic()
        child.launched = True
        log.info("started %s (pid %d)", child.spec.name, child.proc.pid)

    def _wait_alive(self, names: set[str], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self.stop.is_set():
            with self._alive_lock:
                if names <= self.alive:
                    return True
            self._check()  # a child that crashes while starting is restarted with back-off too
            self.stop.wait(0.02)
        return False

    def _check(self) -> None:
        now = time.monotonic()
        for c in self.children:
            if c.done or not c.launched:
                continue
            if c.proc is None:
                if now >= c.next_start:
                    self._spawn(c)
                continue
            rc = c.proc.poll()
            if rc is None:
                if now - c.started > 30.0:
                    c.backoff_s = 1.0
                continue
            c.exit_codes.append(rc)
            c.proc = None
            if rc == 0 or c.spec.restart == "never":
                log.info("%s exited with status %d", c.spec.name, rc)
                c.done = True
                continue
            c.restarts += 1
            c.next_start = now + c.backoff_s
            log.warning("%s crashed (status %d); restart %d in %.1f s", c.spec.name, rc, c.restarts, c.backoff_s)
            c.backoff_s = min(c.backoff_s * 2.0, 30.0)

    def run(self, duration_s: float | None = None, until_exit: Sequence[str] = ()) -> int:
        conf = zenoh_config("peer", [self.graph.router], ["tcp/127.0.0.1:0"])
        t_end = time.monotonic() + duration_s if duration_s else None
        try:
            with zenoh.open(conf) as session:
                sub = session.liveliness().declare_subscriber(self.keys.alive_all(), self._on_liveliness,
                                                              history=True)
                try:
                    return self._run(t_end, until_exit)
                finally:
                    self.shutdown()
                    sub.undeclare()
        finally:
            self.shutdown()

    def _run(self, t_end: float | None, until_exit: Sequence[str]) -> int:
        router, *rest = self.children
        self._spawn(router)
        if not self._wait_alive({"router"}, self.graph.startup_timeout_s):
            log.error("router did not come up on %s", self.graph.router)
            return 1
        for c in rest:
            self._spawn(c)
        expected = {c.spec.name for c in rest if c.spec.alive}
        if not self._wait_alive(expected, self.graph.startup_timeout_s):
            with self._alive_lock:
                missing = sorted(expected - self.alive)
            log.error("not alive after %.0f s: %s", self.graph.startup_timeout_s, ", ".join(missing))
            return 1
        log.info("graph up: %s", ", ".join(sorted(expected)))
        while not self.stop.is_set():
            self._check()
            if t_end is not None and time.monotonic() >= t_end:
                log.info("duration reached")
                break
            if until_exit and all(c.done for c in self.children if c.spec.name in until_exit):
                log.info("%s finished", ", ".join(until_exit))
                break
            self.stop.wait(0.1)
        return 0

    def stop_on_signals(self) -> None:
        """SIGINT and SIGTERM end :meth:`run` in order, as its ``stop`` does (call from the main thread)."""

        def on_signal(_s: int, _f: object) -> None:
            self.stop.set()

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)

    def shutdown(self, grace_s: float = 5.0) -> None:
        """SIGTERM every child we started (by PID), then SIGKILL what is left after ``grace_s``."""
        self.stop.set()  # what follows is an orderly stop: lost liveliness is expected now
        procs = [c.proc for c in reversed(self.children) if c.proc is not None and c.proc.poll() is None]
        for p in procs:
            p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for p in procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("pid %d ignored SIGTERM; killing", p.pid)
                p.kill()
                p.wait()
        for c in self.children:
            c.proc = None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="irisnav up", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("graph", help="graph file, e.g. deploy/local.toml")
    p.add_argument("--duration", type=float, default=None, help="stop everything after this many seconds")
    p.add_argument("--router", default=None, help="override the graph's router endpoint")
    p.add_argument("--log-dir", default=None, help="write each process' output to DIR/<name>.log")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def body(args: argparse.Namespace) -> int:
    graph = load_graph(args.graph, "one machine", router=args.router)
    sup = Supervisor(graph, Path(args.log_dir) if args.log_dir else None)
    sup.stop_on_signals()
    return sup.run(args.duration)


def main(argv: Sequence[str] | None = None) -> int:
    return service_main("up", body, build_parser(), argv, interrupt_is_stop=False)

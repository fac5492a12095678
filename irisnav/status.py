"""``irisnav status``: which services of a cell are alive (their liveliness tokens), what each one
publishes per second (from two of its health reports), whether the eye is tracked and what the arm
is doing;
and, from any machine with the operator certificate, stop the arm.

    irisnav status [--graph deploy/or.toml | --expect NAME ...]       # a table; exit 1 if one is missing
    irisnav status --watch [--events OUT.jsonl]                       # follow: losses as they happen
    irisnav status --estop | --disable | --enable --operator NAME     # and wait for the arm to confirm

A frozen service (stopped, deadlocked in the network stack) loses its token when its liveliness
lease expires (``--lease-ms``; deploy/or.toml sets 1 s); one whose token stays but whose health
reports stop (a stuck main loop) is shown as ``stalled``. Connect as any other client, e.g.
``--zenoh-config deploy/zenoh/vision-pc.json5 --tls-ca ... --tls-cert operator.crt --tls-key ...``.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import msgspec
import zenoh

from irisnav.bench.stats import table
from schemas import ArmEnable, ArmState, DecodeError, EyePose, Header, Health, decode_any
from services.common.bus import add_bus_args
from services.common.errors import BadInput
from services.common.run import Service, add_service_args, open_service, service_main

#: a service whose last health report is older than this many report periods is "stalled"
STALLED_PERIODS = 3.5


@dataclass
class ServiceView:
    alive: bool = False
    since_ns: int = 0
    reports: list[Health] = field(default_factory=list)

    def rates(self) -> dict[str, float]:
        """Messages published per second (``published.<topic>`` counters) between the last two reports."""
        if len(self.reports) < 2:
            return {}
        a, b = self.reports[-2], self.reports[-1]
        dt = (b.header.stamp_ns - a.header.stamp_ns) / 1e9
        if dt <= 0:
            return {}
        return {k: round((v - a.counters.get(k, 0)) / dt, 2) for k, v in b.counters.items()
                if k.startswith("published.")}


class Status:
    """Liveliness, health and arm state of one cell, updated from zenoh callbacks."""

    def __init__(self, events: IO[str] | None = None, announce: bool = False) -> None:
        self.lock = threading.Lock()
        self.services: dict[str, ServiceView] = {}
        self.arm: ArmState | None = None
        self.eye: EyePose | None = None
        self._events = events
        self._announce = announce

    def _event(self, **rec: Any) -> None:
        if self._events is not None:
            self._events.write(json.dumps({"t_ns": time.time_ns(), **rec}) + "\n")
            self._events.flush()

    def on_liveliness(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        alive = sample.kind == zenoh.SampleKind.PUT
        with self.lock:
            view = self.services.setdefault(name, ServiceView())
            if self._announce and view.since_ns and alive != view.alive:
                print(f"{time.strftime('%H:%M:%S')} {name} {'is back' if alive else 'LOST its liveliness'}",
                      flush=True)
            view.alive, view.since_ns = alive, time.time_ns()
            self._event(event="alive" if alive else "lost", service=name)

    def on_message(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode_any(sample.payload.to_bytes(), str(sample.encoding))
        except DecodeError:
            return
        with self.lock:
            if isinstance(msg, Health):
                reports = self.services.setdefault(msg.service, ServiceView()).reports
                reports[:] = [*reports[-1:], msg]
                self._event(event="health", service=msg.service, stamp_ns=msg.header.stamp_ns,
                            counters=msg.counters)
            elif isinstance(msg, EyePose):
                self.eye = msg
                self._event(event="eye", stamp_ns=msg.header.stamp_ns, seq=msg.header.seq, tracked=msg.tracked,
                            confidence=msg.confidence)
            elif isinstance(msg, ArmState):
                self.arm = msg
                p = msg.tcp.position
                self._event(event="arm", stamp_ns=msg.header.stamp_ns, mode=msg.mode, limit=msg.limit,
                            enabled=msg.enabled, tcp_mm=[p.x, p.y, p.z], rejected=msg.rejected)

    def snapshot(self, expected: Sequence[str], health_period_s: float) -> dict[str, Any]:
        now = time.time_ns()
        with self.lock:
            names = sorted(set(self.services) | set(expected))
            out: dict[str, Any] = {}
            for name in names:
                view = self.services.get(name, ServiceView())
                age = (now - view.reports[-1].header.stamp_ns) / 1e9 if view.reports else None
                state = "alive" if view.alive else ("lost" if view.since_ns else "missing")
                if view.alive and age is not None and age > STALLED_PERIODS * health_period_s:
                    state = "stalled"
                out[name] = {"state": state, "expected": name in expected, "report_age_s": age,
                             "rates_hz": view.rates(),
                             "counters": dict(view.reports[-1].counters) if view.reports else {}}
            arm = msgspec.to_builtins(self.arm) if self.arm is not None else None
            eye = ({"tracked": self.eye.tracked, "confidence": self.eye.confidence,
                    "age_s": (now - self.eye.header.stamp_ns) / 1e9} if self.eye is not None else None)
        return {"services": out, "arm": arm, "eye": eye,
                "missing": [n for n in expected if out[n]["state"] != "alive"]}


def render(snap: dict[str, Any], cell: str) -> str:
    def rates(r: dict[str, float]) -> str:
        return ", ".join(f"{k.split('.', 1)[1]} {v:g}" for k, v in sorted(r.items())) or "-"

    rows = []
    for name, s in snap["services"].items():
        c = s["counters"]
        age = s["report_age_s"]
        rows.append([name, s["state"].upper() if s["state"] != "alive" else "alive",
                     f"{age:.1f} s ago" if age is not None else "-", rates(s["rates_hz"]),
                     sum(v for k, v in c.items() if k.startswith(("skipped.", "dropped."))),
                     sum(v for k, v in c.items() if k.startswith("rejected."))])
    alive = sum(s["state"] == "alive" for s in snap["services"].values())
    title = f"irisnav status: cell {cell}: {alive} alive" + (
        f", MISSING {', '.join(snap['missing'])}" if snap["missing"] else "")
    out = table(title, ["service", "state", "last report", "publishes /s", "skipped", "rejected"],
                rows)
    eye = snap["eye"]
    if eye is not None:
        out += (f"\neye: {'tracked' if eye['tracked'] else 'NOT tracked'}, confidence {eye['confidence']:.2f}, "
                f"last pose {eye['age_s']:.1f} s ago")
    arm = snap["arm"]
    if arm is not None:
        out += (f"\narm: {arm['mode']}, {'enabled' if arm['enabled'] else 'disabled'}, "
                f"limit {arm['limit'] or '-'}, {'robot connected' if arm['connected'] else 'robot NOT connected'}")
    return out


def expected_services(args: argparse.Namespace) -> list[str]:
    names = list(args.expect)
    if args.graph:
        p = Path(args.graph)
        try:
            raw = tomllib.loads(p.read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise BadInput(f"graph file {p} cannot be read: {exc}") from None
        if "machine" in raw:  # a multi-machine graph (deploy/or.toml)
            from irisnav.deploy import load_deployment

            names += load_deployment(p).services()
        else:  # a one-machine launcher graph (deploy/local.toml): its router too
            from irisnav.launcher import load_graph

            names += ["router", *(s.name for s in load_graph(p).process if s.alive)]
    return list(dict.fromkeys(names))


def command_arm(svc: Service, status: Status, args: argparse.Namespace) -> bool:
    """Send the enable / disable / e-stop (again every 0.5 s) until the arm's state confirms it."""
    want_enabled = bool(args.enable)
    msg = ArmEnable(header=Header(seq=0, stamp_ns=time.time_ns(), frame_id="operator"), enable=want_enabled,
                    estop=bool(args.estop), operator=args.operator)
    svc.publisher.wait_matching("arm/enable", min(2.0, args.confirm_timeout), svc.stop)
    deadline = time.monotonic() + args.confirm_timeout
    sent_ns = 0
    while time.monotonic() < deadline and not svc.stop.is_set():
        if time.time_ns() - sent_ns > 500_000_000:
            sent_ns = time.time_ns()
            svc.publisher.put("arm/enable", msgspec.structs.replace(msg, header=Header(0, sent_ns, "operator")))
        with status.lock:
            arm = status.arm
        if arm is not None and arm.header.stamp_ns > sent_ns - 500_000_000 and arm.enabled == want_enabled and \
                (arm.mode == "estop") == bool(args.estop):
            return True
        svc.stop.wait(0.02)
    return False


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="irisnav status", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--graph", default=None, help="the services it should find: a graph file (deploy/or.toml)")
    p.add_argument("--expect", action="append", default=[], metavar="NAME", help="a service it should find")
    p.add_argument("--window", type=float, default=2.5, help="seconds of health reports to read (rates)")
    p.add_argument("--json", default=None, metavar="OUT", help="also write the table as JSON")
    p.add_argument("--watch", action="store_true", help="keep following (Ctrl-C to stop)")
    p.add_argument("--duration", type=float, default=None, help="with --watch: stop after this many seconds")
    p.add_argument("--events", default=None, metavar="OUT.jsonl",
                   help="write every liveliness change, health report, eye pose and arm state as JSON lines")
    cmd = p.add_mutually_exclusive_group()
    cmd.add_argument("--estop", action="store_true", help="emergency-stop the arm (latched until an enable)")
    cmd.add_argument("--disable", action="store_true", help="disable arm motion")
    cmd.add_argument("--enable", action="store_true", help="enable arm motion (an operator's decision)")
    p.add_argument("--operator", default="", help="who sends the command (logged by the arm)")
    p.add_argument("--confirm-timeout", type=float, default=3.0, help="seconds to wait for the arm to confirm")
    add_service_args(p)
    add_bus_args(p)
    p.set_defaults(mode="client")
    return p


def body(args: argparse.Namespace) -> int:
    expected = expected_services(args)
    if not args.connect and not args.zenoh_config:
        args.connect = ["tcp/127.0.0.1:7447"]  # the one-machine graph's router
    events = open(args.events, "a") if args.events else None  # noqa: SIM115 - closed below
    status = Status(events, announce=args.watch)
    try:
        with open_service("status", args) as svc:
            subs = [svc.session.liveliness().declare_subscriber(svc.keys.alive_all(), status.on_liveliness,
                                                                 history=True)]
            subs += [svc.session.declare_subscriber(k, status.on_message)
                     for k in (svc.keys.health_all(), svc.keys.topic("arm/state"), svc.keys.topic("eye"))]
            try:
                return run(svc, status, args, expected)
            finally:
                for s in subs:
                    s.undeclare()
    finally:
        if events is not None:
            events.close()


def run(svc: Service, status: Status, args: argparse.Namespace, expected: list[str]) -> int:
    rc = 0
    if args.estop or args.disable or args.enable:
        what = "e-stop" if args.estop else "enable" if args.enable else "disable"
        if command_arm(svc, status, args):
            print(f"arm confirmed {what}")
        else:
            print(f"arm did NOT confirm {what} within {args.confirm_timeout:g} s: is it running and reachable?")
            rc = 1
    end = time.monotonic() + args.duration if args.duration else None
    while True:
        svc.stop.wait(args.window)
        snap = status.snapshot(expected, args.health_period)
        print(render(snap, svc.keys.cell), flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(snap, indent=2) + "\n")
        if not args.watch or svc.stop.is_set() or (end is not None and time.monotonic() >= end):
            return rc or (1 if snap["missing"] else 0)


def main(argv: Sequence[str] | None = None) -> int:
    return service_main("status", body, build_parser(), argv)

"""``irisnav status``: which services of a cell are alive (their liveliness tokens), what each one
publishes per second (from two of its health reports), whether the eye is tracked and what the arm
is doing;
and, from any machine with the operator certificate, stop the arm.

    irisnav status [--graph deploy/or.toml | --expect NAME ...]       # a table; exit 1 if one is missing
    irisnav status --watch [--events OUT.jsonl]                       # follow: losses as they happen
    irisnav status --estop | --disable | --enable --operator NAME     # and wait for the arm to confirm

An operator command has a unique id and its issue time; it is resent (same id) until the arm confirms it.
``--enable`` gives up after ``--confirm-timeout`` and stops resending at once if the arm reports an e-stop
issued after it (the arm would refuse it anyway). ``--estop`` never gives up: it keeps sending, through a
network or router outage, until the arm confirms it or the operator stops it (Ctrl-C).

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
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import msgspec
import zenoh

from irisnav.bench.stats import table
from irisnav.graph import load_graph
from schemas import ArmEnable, ArmState, DecodeError, EyePose, Header, Health, decode_any
from services.common.bus import add_bus_args, config_from_args
from services.common.errors import BadInput
from services.common.run import (
    TLS_DAYS_LEFT,
    Service,
    add_service_args,
    cert_days_left,
    open_service,
    service_main,
)

#: a service whose last health report is older than this many report periods is "stalled"
STALLED_PERIODS = 3.5
#: warn this many days before a certificate expires (zenoh closes the link when it does)
CERT_WARN_DAYS = 30
#: seconds between resends of an operator command
RESEND_S = 0.5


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
        key = str(sample.key_expr)
        with self.lock:
            if isinstance(msg, Health):
                if "/health/" not in key:
                    return
                # filed by the key it came on (which access control ties to the publisher's identity), not by
                # the name inside it, which any publisher can write
                name = key.rsplit("/", 1)[-1]
                reports = self.services.setdefault(name, ServiceView()).reports
                reports[:] = [*reports[-1:], msg]
                self._event(event="health", service=name, stamp_ns=msg.header.stamp_ns, state=msg.state,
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
                last = view.reports[-1] if view.reports else None
                if view.alive and last is not None and last.state == "degraded":
                    state = "degraded"  # alive but not healthy: its report says what failed
                counters = dict(last.counters) if last is not None else {}
                out[name] = {"state": state, "expected": name in expected, "report_age_s": age,
                             "rates_hz": view.rates(), "counters": counters,
                             "detail": last.detail if last is not None else "",
                             "cert_days_left": counters.get(TLS_DAYS_LEFT)}
            arm = msgspec.to_builtins(self.arm) if self.arm is not None else None
            eye = ({"tracked": self.eye.tracked, "confidence": self.eye.confidence,
                    "age_s": (now - self.eye.header.stamp_ns) / 1e9} if self.eye is not None else None)
        warnings = [f"{n}: its certificate expires in {s['cert_days_left']} days" for n, s in out.items()
                    if s["cert_days_left"] is not None and s["cert_days_left"] < CERT_WARN_DAYS]
        warnings += [f"{n} is DEGRADED: {s['detail'] or 'see its log'}" for n, s in out.items()
                     if s["state"] == "degraded"]
        return {"services": out, "arm": arm, "eye": eye, "warnings": warnings,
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
    for w in snap.get("warnings", []):
        out += f"\nWARNING: {w}"
    return out


def own_cert_warnings(args: argparse.Namespace) -> list[str]:
    out = []
    for what, path in (("operator certificate", args.tls_cert), ("CA certificate", args.tls_ca)):
        if path:
            days = cert_days_left(path)
            if days is None:
                raise BadInput(f"certificate {path} cannot be read")
            if days < CERT_WARN_DAYS:
                out.append(f"the {what} {path} expires in {days} days: renew it (deploy/README.md)")
    return out


def expected_services(args: argparse.Namespace) -> list[str]:
    """``--expect`` names, then those of ``--graph`` (either layout; on one machine, the launcher's router too)."""
    names = list(args.expect)
    if args.graph:
        names += load_graph(args.graph).expected()
    return list(dict.fromkeys(names))


def new_command(args: argparse.Namespace, issued_ns: int | None = None) -> ArmEnable:
    """One operator decision: a unique id and its issue time, repeated by every resend."""
    issued = time.time_ns() if issued_ns is None else issued_ns
    return ArmEnable(header=Header(seq=0, stamp_ns=issued, frame_id="operator"), enable=bool(args.enable),
                     estop=bool(args.estop), operator=args.operator, command_id=uuid.uuid4().hex, issued_ns=issued)


def confirmed(msg: ArmEnable, arm: ArmState) -> bool:
    if msg.estop:  # this e-stop, or a later one, holds the arm
        return arm.mode == "estop" and arm.estop_ns >= msg.issued_ns
    if arm.command_id != msg.command_id:
        return False
    return arm.enabled == msg.enable


def command_arm(svc: Service, status: Status, args: argparse.Namespace,
                say: Callable[[str], None] | None = None) -> bool:
    """Send the enable / disable / e-stop (the same command, again every 0.5 s) until the arm's state confirms
    it. An e-stop keeps going until confirmed or stopped by the operator; an enable gives up after
    ``--confirm-timeout``, and at once if the arm reports an e-stop issued after it, or refuses it."""
    say = say or (lambda text: print(text, flush=True))
    msg = new_command(args)
    svc.publisher.wait_matching("arm/enable", 2.0 if args.estop else min(2.0, args.confirm_timeout), svc.stop)
    start = time.monotonic()
    deadline = None if args.estop else start + args.confirm_timeout
    sent, said, seq = -1e9, start, 0
    while not svc.stop.is_set() and (deadline is None or time.monotonic() < deadline):
        now = time.monotonic()
        if now - sent >= RESEND_S:
            sent, seq = now, seq + 1
            svc.publisher.put("arm/enable", msgspec.structs.replace(msg, header=Header(seq, msg.issued_ns,
                                                                                        "operator")))
        with status.lock:
            arm = status.arm
        if arm is not None:
            if confirmed(msg, arm):
                return True
            if not msg.estop and msg.enable and arm.estop_ns > msg.issued_ns:
                say("the arm reports an e-stop given after this enable: not resending it (enable again to "
                    "clear the e-stop)")
                return False
            if arm.command_refused.startswith(f"{msg.command_id}:"):
                say(f"the arm refused the command: {arm.command_refused.split(':', 1)[1].strip()}")
                return False
        if msg.estop and now - said >= 2.0:
            said = now
            say(f"e-stop NOT confirmed yet after {now - start:.0f} s: still sending (Ctrl-C to give up)")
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
    p.add_argument("--confirm-timeout", type=float, default=3.0,
                   help="seconds to wait for the arm to confirm an enable or disable (an e-stop waits until "
                        "confirmed or Ctrl-C)")
    add_service_args(p)
    add_bus_args(p)
    p.set_defaults(mode="client")
    return p


def body(args: argparse.Namespace) -> int:
    expected = expected_services(args)
    if not args.connect and not args.zenoh_config:
        args.connect = ["tcp/127.0.0.1:7447"]  # the one-machine graph's router
    for w in own_cert_warnings(args):
        print(f"WARNING: {w}", flush=True)
    events = open(args.events, "a") if args.events else None  # noqa: SIM115 - closed below
    status = Status(events, announce=args.watch)
    conf = None
    if args.estop:  # an e-stop must get out even if the router cannot be reached yet: keep retrying it
        conf = config_from_args(args)
        conf.insert_json5("connect/exit_on_failure", "false")
        conf.insert_json5("connect/timeout_ms", "0")
    try:
        with open_service("status", args, conf) as svc:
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
        elif args.estop:
            print("e-stop NOT confirmed: stopped by the operator before the arm confirmed it; stop the arm by "
                  "other means (teach pendant, systemctl stop irisnav@arm)")
            return 1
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

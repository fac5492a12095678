"""Service lifecycle: logging, signals, the zenoh session, a liveliness token, health reports,
and the generic receive -> node.handle -> publish loop every stage uses."""

from __future__ import annotations

import argparse
import collections
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Literal, Protocol

import msgspec
import zenoh

from schemas import DecodeError, Header, Health, Message, encode
from services.common.bus import (
    Inbox,
    Publisher,
    Received,
    config_from_args,
    decode_for_topic,
    keys_from_args,
    subscribe,
)
from services.common.errors import BadInput
from services.common.topics import Keys

Outputs = list[tuple[str, Message]]

#: the health counter in which a service reports how many days its TLS certificate has left
TLS_DAYS_LEFT = "tls.cert_days_left"


class Node(Protocol):
    counters: collections.Counter[str]

    def handle(self, topic: str, msg: Message, now_ns: int) -> Outputs: ...


def setup_logging(service: str, verbose: bool = False) -> logging.Logger:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format=f"%(asctime)s %(levelname)s {service} %(name)s: %(message)s",
        stream=sys.stderr,
    )
    return logging.getLogger(f"irisnav.{service}")


def add_service_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--name", default=None, help="service name for liveliness and health (default: the stage)")
    parser.add_argument("--config", default=None, metavar="FILE.toml", help="settings file (TOML)")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("--health-period", type=float, default=1.0, help="seconds between health reports")


@dataclass
class Service:
    """An open service: session, keys, publisher, inbox, stop flag and counters."""

    name: str
    session: zenoh.Session
    keys: Keys
    publisher: Publisher
    inbox: Inbox
    stop: threading.Event
    log: logging.Logger
    counters: collections.Counter[str] = field(default_factory=collections.Counter)
    health_period_s: float = 1.0
    _last_health: float = 0.0
    _subs: list[zenoh.Subscriber] = field(default_factory=list)
    _token: zenoh.LivelinessToken | None = None

    def ready(self) -> None:
        """Declare ``irisnav/<cell>/alive/<name>``: call after subscribing, so a peer that sees the
        token can rely on this service receiving what it publishes next."""
        if self._token is None:
            self._token = self.session.liveliness().declare_token(self.keys.alive(self.name))
            self.log.info("ready (cell=%s camera=%s)", self.keys.cell, self.keys.camera)

    def wait_alive(self, services: Sequence[str], timeout_s: float) -> list[str]:
        """Wait until every named service's liveliness token is visible; return those still missing."""
        deadline = time.monotonic() + timeout_s
        missing = list(services)
        while missing and not self.stop.is_set() and time.monotonic() < deadline:
            missing = [s for s in missing
                       if not any(r.ok is not None for r in self.session.liveliness().get(self.keys.alive(s),
                                                                                            timeout=0.5))]
            if missing:
                self.stop.wait(0.05)
        return missing

    def subscribe(self, topic: str, policy: Literal["latest", "queue"] = "latest", maxlen: int = 64) -> None:
        self._subs.append(subscribe(self.session, self.keys, self.inbox, topic, policy, maxlen))

    def wait_ack(self, topic: str, seq: int, timeout_s: float) -> bool:
        """Lockstep: wait until ``topic`` (subscribed as a queue) carries frame ``seq`` or a later one."""
        deadline = time.monotonic() + timeout_s
        while not self.stop.is_set():
            item = self.inbox.get(timeout=max(0.0, deadline - time.monotonic()))
            if item is None:
                return False
            if item.topic != topic:
                continue
            try:
                msg = decode_for_topic(item)
            except DecodeError:
                self.counters["rejected.ack"] += 1
                continue
            if msg.header.seq >= seq:
                return True
        return False

    def all_counters(self, *extra: collections.Counter[str]) -> dict[str, int]:
        """The shell's, inbox's and publisher's counters, plus the node's own (a node counting the
        same ``received.*`` / ``published.*`` keys does not double them)."""
        total: collections.Counter[str] = collections.Counter()
        for c in (self.counters, self.inbox.counters, self.publisher.counters):
            total.update(c)
        for c in extra:
            for k, v in c.items():
                total.setdefault(k, v)
        return dict(total)

    def maybe_report_health(self, *extra: collections.Counter[str], force: bool = False,
                            state: Literal["starting", "running", "degraded", "stopping"] = "running",
                            detail: str = "") -> None:
        now = time.monotonic()
        if not force and now - self._last_health < self.health_period_s:
            return
        self._last_health = now
        h = Health(header=Header(seq=-1, stamp_ns=time.time_ns(), frame_id=self.name), service=self.name,
                   counters=self.all_counters(*extra), state=state, detail=detail[:1000])
        payload, encoding = encode(h)
        self.session.put(self.keys.health(self.name), payload, encoding=zenoh.Encoding(encoding))


def _install_signals(stop: threading.Event, inbox: Inbox) -> None:
    def on_signal(signum: int, _frame: object) -> None:
        stop.set()
        inbox.wake()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)


def cert_days_left(path: str) -> int | None:
    """Whole days until a PEM certificate expires, or None if it cannot be read."""
    import ssl

    try:
        info = ssl._ssl._test_decode_cert(path)  # type: ignore[attr-defined]  # the stdlib's own PEM reader
        return int((ssl.cert_time_to_seconds(info["notAfter"]) - time.time()) // 86400)
    except (OSError, ssl.SSLError, KeyError, ValueError):
        return None


@contextmanager
def open_service(name: str, args: argparse.Namespace, conf: zenoh.Config | None = None) -> Iterator[Service]:
    """Open the zenoh session (closed on exit, so no callback outlives the interpreter) and
    declare ``irisnav/<cell>/alive/<name>``. ``conf``: a zenoh config to use instead of the one
    the flags make."""
    name = getattr(args, "name", None) or name
    log = logging.getLogger(f"irisnav.{name}")
    keys = keys_from_args(args)
    conf = config_from_args(args) if conf is None else conf
    stop = threading.Event()
    inbox = Inbox()
    _install_signals(stop, inbox)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise BadInput(f"cannot open zenoh session: {exc}") from None
    with session:
        svc = Service(name, session, keys, Publisher(session, keys), inbox, stop, log,
                      health_period_s=getattr(args, "health_period", 1.0))
        cert = getattr(args, "tls_cert", None)
        days = cert_days_left(cert) if cert else None
        if days is not None:  # reported in every health report: irisnav status warns ahead of expiry
            svc.counters[TLS_DAYS_LEFT] = days
            if days < 30:
                log.warning("the TLS certificate %s expires in %d days", cert, days)
        try:
            yield svc
        finally:
            log.info("stopping; counters %s", svc.all_counters())
            for sub in svc._subs:
                sub.undeclare()
            if svc._token is not None:
                svc._token.undeclare()


def decode_or_reject(svc: Service, item: Received) -> Message | None:
    """The message of one received sample, or None for a bad one (counted as ``rejected.<reason>`` and logged)."""
    try:
        return decode_for_topic(item)
    except DecodeError as exc:
        svc.counters[f"rejected.{exc.reason}"] += 1
        svc.log.warning("rejected message on %s: %s", item.topic, exc)
        return None


def dispatch(svc: Service, stage: str, node: Node, item: Received,
             handle: Callable[[Message], Outputs] | None = None) -> None:
    """Decode one received sample (a bad one is rejected with a counted, logged reason), hand it
    to the node (``node.handle(topic, msg, now)``, or ``handle(msg)`` when given), and publish what it
    returns with this stage's trace stamp."""
    msg = decode_or_reject(svc, item)
    if msg is None:
        return
    try:
        outs = handle(msg) if handle is not None else node.handle(item.topic, msg, time.time_ns())
    except Exception:  # a node bug must not take the service down; count and log it
        svc.counters["rejected.node_error"] += 1
        svc.log.exception("node failed on %s seq=%s", item.topic, msg.header.seq)
        return
    publish_traced(svc, stage, outs, item.arrival_ns)


def run_loop(svc: Service, stage: str, node: Node, tick: Callable[[int], Outputs] | None = None,
             tick_period_s: float = 0.2) -> None:
    """Receive, dispatch, and (optionally) tick until stopped."""
    svc.ready()
    next_tick = time.monotonic()
    while not svc.stop.is_set():
        item = svc.inbox.get(timeout=tick_period_s if tick is None else max(0.0, next_tick - time.monotonic()))
        if item is not None:
            dispatch(svc, stage, node, item)
        if tick is not None and time.monotonic() >= next_tick:
            next_tick = time.monotonic() + tick_period_s
            publish_traced(svc, stage, tick(time.time_ns()), None)
        svc.maybe_report_health(node.counters)


def publish_traced(svc: Service, stage: str, outs: Sequence[tuple[str, Message]], in_ns: int | None) -> None:
    for topic, out in outs:
        if in_ns is not None:
            out = msgspec.structs.replace(out, header=out.header.traced(stage, in_ns))
        svc.publisher.put(topic, out)


def service_main(name: str, body: Callable[[argparse.Namespace], int | None],
                 parser: argparse.ArgumentParser, argv: Sequence[str] | None = None, *,
                 interrupt_is_stop: bool = True) -> int:
    """Parse args, set up logging, run ``body``; a BadInput is one clear line and exit status 2.
    A KeyboardInterrupt (Ctrl-C) is a clean stop, status 0, unless ``interrupt_is_stop`` is False:
    then it goes on up as Python's own (a one-shot tool, or one that handles SIGINT itself)."""
    args = parser.parse_args(argv)
    log = setup_logging(name, getattr(args, "verbose", False))
    try:
        return int(body(args) or 0)
    except BadInput as exc:
        log.error("%s", exc)
        return BadInput.exit_code
    except KeyboardInterrupt:
        if not interrupt_is_stop:
            raise
        return 0

"""Zenoh plumbing shared by every service: config from the zenoh-python flags, typed publish,
and newest-only / queued inboxes with counters.

Loopback has no multicast here, so multicast scouting is off unless a config file says
otherwise; peers find each other through explicit ``--listen`` / ``--connect`` endpoints.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import zenoh

from schemas import DecodeError, Message, decode_any, encode
from services.common.errors import BadInput
from services.common.topics import TOPIC_TYPES, Keys

log = logging.getLogger("irisnav.bus")


def add_bus_args(parser: argparse.ArgumentParser) -> None:
    """The zenoh-python example flags plus irisnav's cell and camera names."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("-m", "--mode", choices=["peer", "client", "router"], default=None,
                   help="zenoh session mode (default: peer, or what --config says)")
    g.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:0 (repeatable)")
    g.add_argument("--zenoh-config", dest="zenoh_config", default=None, metavar="FILE.json5",
                   help="a zenoh JSON5 config file; flags given here override it")
    g.add_argument("--lease-ms", type=int, default=None,
                   help="liveliness lease: a frozen peer is noticed after this long (zenoh default 10000)")
    g.add_argument("--tls-ca", dest="tls_ca", default=None, metavar="CA.crt",
                   help="mutual TLS: the certificate authority every peer's certificate must chain to")
    g.add_argument("--tls-cert", dest="tls_cert", default=None, metavar="NAME.crt",
                   help="mutual TLS: this service's certificate (its CN is the identity access control sees)")
    g.add_argument("--tls-key", dest="tls_key", default=None, metavar="NAME.key", help="mutual TLS: its private key")
    g.add_argument("--cell", default="or1", help="operating room / rig name (key prefix)")
    g.add_argument("--camera", default="cam0", help="camera name (key prefix)")


@dataclass(frozen=True)
class TlsFiles:
    """Mutual TLS material: the CA, this service's certificate and key (PEM files)."""

    ca: str
    cert: str
    key: str

    def fields(self) -> dict[str, str | bool]:
        """``transport/link/tls`` settings: the same identity when connecting and when listening."""
        for what, path in (("--tls-ca", self.ca), ("--tls-cert", self.cert), ("--tls-key", self.key)):
            if not Path(path).is_file():
                raise BadInput(f"{what} file {path} does not exist")
        return {"root_ca_certificate": self.ca, "enable_mtls": True,
                "connect_certificate": self.cert, "connect_private_key": self.key,
                "listen_certificate": self.cert, "listen_private_key": self.key}


def tls_from_args(args: argparse.Namespace) -> TlsFiles | None:
    """The ``--tls-*`` files, all three or none (None: the zenoh config file decides)."""
    ca, cert, key = (getattr(args, f"tls_{k}", None) for k in ("ca", "cert", "key"))
    if not (ca or cert or key):
        return None
    if not (ca and cert and key):
        missing = [flag for flag, v in (("--tls-ca", ca), ("--tls-cert", cert), ("--tls-key", key)) if not v]
        raise BadInput(f"mutual TLS needs --tls-ca, --tls-cert and --tls-key; missing {', '.join(missing)}")
    return TlsFiles(ca, cert, key)


CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 1.5}
#: the largest message a session accepts (zenoh's default is 1 GiB): a raw 4096x2048 bgr8 frame and its header
#: fit; a peer cannot make a service buffer more than this for one message
MAX_MESSAGE_BYTES = 32 << 20


def zenoh_config(mode: str | None = None, connect: list[str] | None = None, listen: list[str] | None = None,
                 config_file: str | None = None, lease_ms: int | None = None,
                 tls: TlsFiles | None = None) -> zenoh.Config:
    if config_file:
        if not Path(config_file).is_file():
            raise BadInput(f"zenoh config file {config_file} does not exist")
        try:
            conf = zenoh.Config.from_file(config_file)
        except Exception as exc:  # zenoh raises its own ZError types
            raise BadInput(f"zenoh config file {config_file} is invalid: {exc}") from None
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        # a lost router is retried every 0.25-1 s (zenoh's default backs off to 4 s), so a
        # restarted router has the pipeline back within a few seconds
        conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
        conf.insert_json5("transport/link/rx/max_message_size", str(MAX_MESSAGE_BYTES))
    if mode:
        conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if lease_ms:
        conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
        conf.insert_json5("transport/link/tx/keep_alive", "4")
    if tls is not None:
        for key, value in tls.fields().items():  # one field at a time: the file's other tls settings stay
            conf.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    return conf


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    return zenoh_config(args.mode, args.connect, args.listen, args.zenoh_config, args.lease_ms,
                        tls_from_args(args))


def keys_from_args(args: argparse.Namespace) -> Keys:
    try:
        return Keys(cell=args.cell, camera=args.camera)
    except ValueError as exc:
        raise BadInput(str(exc)) from None


SHM_MIN_BYTES = 64 * 1024
SHM_POOL_BYTES = 64 * 1024 * 1024


class Publisher:
    """Typed publishing on one session: ``put(topic, msg)`` encodes with schema and version.

    Payloads of 64 KiB and more (raw frames) are written once into a zenoh shared-memory
    buffer, so a local subscriber maps them instead of receiving a copy over TCP; zenoh sends
    the same buffer as plain bytes to subscribers on other machines.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, shm: bool = True) -> None:
        self._session = session
        self._keys = keys
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._shm: zenoh.shm.ShmProvider | None = None
        self._use_shm = shm
        self.counters: collections.Counter[str] = collections.Counter()

    def prepare_shm(self) -> bool:
        """Make the shared-memory pool now, for a stage that publishes large payloads (capture's frames, detect's
        crops): making it takes 50-80 ms, and done on the first payload large enough to use it, it stalled the stage
        in the middle of a stream (detect, as the eye grew past 64 KiB of crop: the next frame overwritten in its
        newest-only inbox). True if shared memory is usable; False (counted, logged) if not: bytes are sent then."""
        if not self._use_shm:
            return False
        if self._shm is not None:
            return True
        try:
            self._alloc(SHM_MIN_BYTES)  # the pool's first allocation is slow too (its pages are mapped)
        except zenoh.ZError as exc:
            self.counters["shm_unavailable"] += 1
            log.warning("shared memory unavailable (%s); large payloads go as bytes", exc)
            return False
        return True

    def _alloc(self, size: int) -> zenoh.shm.ZShmMut:
        """A buffer of ``size`` bytes from the pool, made on first use; raises zenoh.ZError when there is none."""
        if self._shm is None:
            self._shm = zenoh.shm.ShmProvider.default_backend(SHM_POOL_BYTES)
        return self._shm.alloc(size, policy=zenoh.shm.GarbageCollect(zenoh.shm.Defragment()))

    def _payload(self, data: bytes) -> bytes | zenoh.ZBytes:
        if not self._use_shm or len(data) < SHM_MIN_BYTES:
            return data
        try:
            buf = self._alloc(len(data))
        except zenoh.ZError as exc:  # pool exhausted or SHM unavailable: plain bytes still work
            self.counters["shm_unavailable"] += 1
            log.debug("shared memory unavailable (%s); sending bytes", exc)
            return data
        buf[:] = data
        return zenoh.ZBytes(buf)

    def _publisher(self, topic: str) -> zenoh.Publisher:
        pub = self._pubs.get(topic)
        if pub is None:
            pub = self._session.declare_publisher(self._keys.topic(topic),
                                                  congestion_control=zenoh.CongestionControl.BLOCK)
            self._pubs[topic] = pub
        return pub

    def wait_matching(self, topic: str, timeout_s: float, stop: threading.Event) -> bool:
        """Wait until some subscriber matches ``topic`` (so a replayed first frame is not lost)."""
        pub = self._publisher(topic)
        deadline = time.monotonic() + timeout_s
        while not getattr(pub.matching_status, "matching", False):
            if stop.is_set() or time.monotonic() >= deadline:
                return False
            stop.wait(0.01)
        return True

    def put(self, topic: str, msg: Message) -> None:
        pub = self._publisher(topic)
        payload, encoding = encode(msg)
        pub.put(self._payload(payload), encoding=zenoh.Encoding(encoding))
        self.counters[f"published.{topic}"] += 1


@dataclass
class Received:
    topic: str
    payload: bytes
    encoding: str
    arrival_ns: int  # wall clock (time.time_ns): for trace stamps, compared with other machines' stamps
    arrival_mono_ns: int = 0  # monotonic clock (time.monotonic_ns): for every timeout


@dataclass
class _Slot:
    policy: Literal["latest", "queue"]
    maxlen: int
    items: collections.deque[Received] = field(default_factory=collections.deque)


class Inbox:
    """Collects samples from zenoh callbacks for one processing thread.

    ``latest`` topics (frames and everything derived from them) keep only the newest sample:
    a slow stage never stalls the one before it, and what it overwrote is counted as
    ``skipped.<topic>``. ``queue`` topics (commands such as ``arm/enable``) keep a bounded FIFO
    so nothing is lost; overflow is counted as ``dropped.<topic>``. Zenoh's RingChannel gives the
    same newest-only semantics per subscriber, but one thread must wait on several keys at once
    and count what it skips, hence one condition variable over small slots.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._woken = False
        self._slots: dict[str, _Slot] = {}
        self._order: collections.deque[str] = collections.deque()
        self.counters: collections.Counter[str] = collections.Counter()

    def add(self, topic: str, policy: Literal["latest", "queue"] = "latest", maxlen: int = 64) -> None:
        self._slots[topic] = _Slot(policy, 1 if policy == "latest" else maxlen)

    def callback(self, topic: str):  # type: ignore[no-untyped-def]
        def on_sample(sample: zenoh.Sample) -> None:
            item = Received(topic, sample.payload.to_bytes(), str(sample.encoding), time.time_ns(),
                            time.monotonic_ns())
            self.push(item)

        return on_sample

    def push(self, item: Received) -> None:
        with self._cond:
            slot = self._slots[item.topic]
            self.counters[f"received.{item.topic}"] += 1
            if len(slot.items) >= slot.maxlen:
                slot.items.popleft()
                kind = "skipped" if slot.policy == "latest" else "dropped"
                self.counters[f"{kind}.{item.topic}"] += 1
            else:
                self._order.append(item.topic)
            slot.items.append(item)
            self._cond.notify()

    def get(self, timeout: float | None) -> Received | None:
        """The next sample in arrival order (newest for ``latest`` topics), or None on timeout."""
        with self._cond:
            if not self._order:
                self._cond.wait_for(lambda: bool(self._order) or self._woken, timeout)
            self._woken = False
            if not self._order:
                return None
            topic = self._order.popleft()
            return self._slots[topic].items.popleft()

    def wake(self) -> None:
        """End a blocked :meth:`get` now (it returns None), e.g. on a stop signal."""
        with self._cond:
            self._woken = True
            self._cond.notify_all()


def subscribe(session: zenoh.Session, keys: Keys, inbox: Inbox, topic: str,
              policy: Literal["latest", "queue"] = "latest", maxlen: int = 64) -> zenoh.Subscriber:
    inbox.add(topic, policy, maxlen)
    return session.declare_subscriber(keys.topic(topic), inbox.callback(topic))


def decode_for_topic(item: Received) -> Message:
    """Decode and check that the type belongs on the topic; raises DecodeError with a reason."""
    msg = decode_any(item.payload, item.encoding)
    allowed = TOPIC_TYPES.get(item.topic, ())
    if allowed and not isinstance(msg, allowed):
        from schemas import WrongType

        names = ", ".join(c.SCHEMA for c in allowed)
        raise WrongType(f"{type(msg).SCHEMA} does not belong on topic {item.topic} (expects {names})")
    return msg


__all__ = ["DecodeError", "Inbox", "Publisher", "Received", "TlsFiles", "add_bus_args", "config_from_args",
           "decode_for_topic", "keys_from_args", "subscribe", "tls_from_args", "zenoh_config"]

"""Test-side zenoh sessions on loopback: collect typed messages from real service processes."""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import zenoh

from irisnav.tools.procs import endpoint, free_port, spawn
from schemas import DecodeError, Message, decode_any, encode
from services.common.bus import zenoh_config
from services.common.topics import Keys


class Collector:
    """Decoded messages per key expression, appended by zenoh callbacks."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.messages: dict[str, list[Message]] = {}
        self.errors: list[str] = []

    def callback(self, name: str) -> Callable[[zenoh.Sample], None]:
        self.messages.setdefault(name, [])

        def on_sample(s: zenoh.Sample) -> None:
            try:
                msg = decode_any(s.payload.to_bytes(), str(s.encoding))
            except DecodeError as exc:
                with self.lock:
                    self.errors.append(str(exc))
                return
            with self.lock:
                self.messages[name].append(msg)

        return on_sample

    def get(self, name: str) -> list[Message]:
        with self.lock:
            return list(self.messages.get(name, []))

    def wait(self, name: str, pred: Callable[[list[Message]], bool], timeout_s: float = 20.0) -> list[Message]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            got = self.get(name)
            if pred(got):
                return got
            time.sleep(0.02)
        raise AssertionError(f"timed out waiting on {name}: have {len(self.get(name))} messages")


@contextmanager
def session(connect: list[str] | None = None, listen: list[str] | None = None) -> Iterator[zenoh.Session]:
    with zenoh.open(zenoh_config("peer", connect or [], listen or [])) as s:
        yield s


def put(s: zenoh.Session, key: str, msg: Message) -> None:
    payload, enc = encode(msg)
    s.put(key, payload, encoding=zenoh.Encoding(enc))


def wait_alive(s: zenoh.Session, key: str, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if list(s.liveliness().get(key, timeout=1.0)):
            replies = [r for r in s.liveliness().get(key, timeout=1.0) if r.ok is not None]
            if replies:
                return
        time.sleep(0.05)
    raise AssertionError(f"{key} not alive after {timeout_s} s")


@contextmanager
def arm_service(procs: list[subprocess.Popen[bytes]], log: Path,
                keys: Keys) -> Iterator[tuple[zenoh.Session, Collector]]:
    """Start the arm service (sim backend, health every 0.2 s) on a free loopback port, added to ``procs`` (the
    fixture that stops it), and yield a session connected to it with a Collector of its ``state`` and ``health``,
    once it is alive and three states have arrived."""
    port = free_port()
    procs.append(spawn(["-m", "services.arm", "--backend", "sim", "--listen", endpoint(port),
                        "--health-period", "0.2"], log))
    col = Collector()
    with session(connect=[endpoint(port)]) as s:
        wait_alive(s, keys.alive("arm"))
        s.declare_subscriber(keys.topic("arm/state"), col.callback("state"))
        s.declare_subscriber(keys.health("arm"), col.callback("health"))
        col.wait("state", lambda m: len(m) >= 3)
        yield s, col

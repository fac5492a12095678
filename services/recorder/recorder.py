"""The recorder's threads: tap every key of the cell, write each message's exact bytes to the MCAP
log, and draw decoded messages in Rerun.

- The Zenoh callback copies each sample into a queue bounded in bytes (``queue_mib``): it never
  blocks a publisher; an overflow is dropped and counted (``dropped.tap``), never silently.
- The writer thread decodes each message (for its stamp and seq, and to count what cannot be
  decoded), appends it to the MCAP log and flushes the log every ``flush_period_s``. A message that
  does not decode is counted as ``rejected.<reason>``, logged once per key (and to Rerun's text
  log), and still written to the MCAP log as it came: replay must reproduce the bytes on the wire,
  bad ones included. Keys the recorder has no topic for (another camera, a future topic) are
  written too (``unknown_key``).
- The Rerun thread draws what the writer hands it. Frames are the expensive part (~9 ms of JPEG
  each): they go through a newest-only slot (overwritten ones are counted as ``rerun.skipped.image``),
  after an optional every-Nth-frame thinning (``rerun.thinned.image``); everything else is queued.
  Rerun can fall behind; the MCAP log cannot.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import rerun as rr
import zenoh

from schemas import DecodeError, Message
from services.common.bus import Inbox, Received, decode_for_topic
from services.common.run import Service
from services.common.topics import TOPIC_TYPES, Keys
from services.recorder import core
from services.recorder.config import RecorderConfig
from services.recorder.mcaplog import LogFileError, McapLog
from services.recorder.node import SceneNode

log = logging.getLogger("irisnav.recorder")

#: keys whose first undecodable message is said (beyond, only counted: the set must not grow without bound)
MAX_WARNED_KEYS = 1024


@dataclass
class Tapped:
    key: str
    payload: bytes
    encoding: str
    arrival_ns: int


class TapQueue:
    """Samples waiting for the writer, bounded in bytes; what does not fit is dropped and counted."""

    def __init__(self, max_bytes: int) -> None:
        self._cond = threading.Condition()
        self._items: collections.deque[Tapped] = collections.deque()
        self._bytes = 0
        self.max_bytes = max_bytes
        self.counters: collections.Counter[str] = collections.Counter()

    def put(self, item: Tapped) -> None:
        with self._cond:
            self.counters["tap.received"] += 1
            if self._bytes + len(item.payload) > self.max_bytes:
                self.counters["dropped.tap"] += 1
                return
            self._items.append(item)
            self._bytes += len(item.payload)
            self.counters["tap.peak_bytes"] = max(self.counters["tap.peak_bytes"], self._bytes)
            self._cond.notify()

    def get(self, timeout: float) -> Tapped | None:
        with self._cond:
            if not self._items and not self._cond.wait_for(lambda: bool(self._items), timeout):
                return None
            item = self._items.popleft()
            self._bytes -= len(item.payload)
            return item


class Recorder:
    def __init__(self, config: RecorderConfig, keys: Keys, mcap: McapLog | None,
                 rec: rr.RecordingStream | None) -> None:
        self.config = config
        self.keys = keys
        self.mcap = mcap
        self.rec = rec
        self.tap = TapQueue(config.queue_mib << 20)
        self.inbox = Inbox()
        for topic in TOPIC_TYPES:
            self.inbox.add(topic, "latest" if topic == "image" else "queue", config.rerun_queue)
        self.node = SceneNode(config)
        self.counters: collections.Counter[str] = collections.Counter()
        self._warned: set[str] = set()
        self._tap_closed = threading.Event()
        self._writer_done = threading.Event()
        self._last_flush = time.monotonic()
        self.failure = ""  # why the recording failed (the writer thread died, the MCAP log gave up)

    # -- zenoh callback ------------------------------------------------------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        self.tap.put(Tapped(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), time.time_ns()))

    # -- writer thread -------------------------------------------------------------------------
    def write_loop(self) -> None:
        try:
            while True:
                item = self.tap.get(timeout=0.1)
                if item is not None:
                    try:
                        self._record(item)
                    except Exception as exc:  # one message must not end the recording: count it, say it once
                        self.counters["rejected.writer_error"] += 1
                        if self.counters["rejected.writer_error"] == 1:
                            log.exception("cannot record a message on %s (%s): %s", item.key, item.encoding, exc)
                elif self._tap_closed.is_set():
                    break
                self._maybe_flush()
        except Exception as exc:  # the thread ends here; run() sees the failure and stops the recorder
            self.failure = f"the MCAP writer thread died: {type(exc).__name__}: {exc}"
            log.critical("%s", self.failure, exc_info=True)
        finally:
            self._writer_done.set()
            self._mcap_call(lambda m: m.close())

    def _mcap_call(self, call: Callable[[McapLog], None]) -> None:
        """Run ``call`` on the log; a write error (disk full...) is said once, and the log is given up
        (what it already holds stays readable); Rerun goes on."""
        if self.mcap is None:
            return
        try:
            call(self.mcap)
        except LogFileError as exc:
            self.counters["mcap.failed"] += 1
            self.failure = f"{exc}; the MCAP log stopped"
            log.error("%s; the MCAP log stops here", exc)
            self.mcap = None

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.config.flush_period_s:
            self._mcap_call(lambda m: m.flush())
            self._last_flush = now

    def _record(self, item: Tapped) -> None:
        topic = self.keys.topic_of(item.key)
        received = Received(topic or item.key, item.payload, item.encoding, item.arrival_ns)
        msg: Message | None = None
        try:
            msg = decode_for_topic(received)
        except DecodeError as exc:
            self._rejected(item, exc)
        if self.mcap is not None:
            stamp, seq = (msg.header.stamp_ns, msg.header.seq) if msg is not None else (item.arrival_ns, -1)
            self._mcap_call(lambda m: m.write(item.key, item.encoding, item.payload, item.arrival_ns, stamp, seq))
            self.counters["mcap.written" if self.mcap is not None else "mcap.lost"] += 1
        if topic is None:
            self.counters["unknown_key"] += 1
        elif msg is not None and self.rec is not None:
            self._hand_to_rerun(received, msg)

    def _rejected(self, item: Tapped, exc: DecodeError) -> None:
        self.counters[f"rejected.{exc.reason}"] += 1
        if item.key in self._warned or len(self._warned) >= MAX_WARNED_KEYS:
            return
        self._warned.add(item.key)
        line = f"cannot decode a message on {item.key} ({item.encoding}): {exc}; recorded as raw bytes"
        log.warning("%s (further ones on this key are only counted)", line)
        if self.rec is not None:
            self.rec.set_time("stamp", timestamp=np.datetime64(item.arrival_ns, "ns"))
            path, archetype = core.text(line)
            self.rec.log(path, archetype)

    def _hand_to_rerun(self, received: Received, msg: Message) -> None:
        if received.topic == "image" and msg.header.seq % self.config.image_every:
            self.counters["rerun.thinned.image"] += 1
            return
        self.inbox.push(received)

    # -- Rerun thread --------------------------------------------------------------------------
    def rerun_loop(self, rec: rr.RecordingStream) -> None:
        last_flush = time.monotonic()
        while True:
            item = self.inbox.get(timeout=0.1)
            if item is None and self._writer_done.is_set():
                break
            if item is not None:
                self._draw_safely(rec, item)
            if self.config.rrd and time.monotonic() - last_flush >= self.config.flush_period_s:
                rec.flush(timeout_sec=0.0)  # start pushing batched rows into the file; do not wait
                last_flush = time.monotonic()

    def _draw_safely(self, rec: rr.RecordingStream, item: Received) -> None:
        msg = decode_for_topic(item)  # the writer decoded these very bytes: this cannot fail
        try:
            self._draw(rec, item.topic, msg)
        except Exception:  # a drawing bug must not stop the recording; count it, say it once
            self.counters["rerun.error"] += 1
            if self.counters["rerun.error"] == 1:
                log.exception("cannot draw %s seq=%d in Rerun", item.topic, msg.header.seq)

    def _draw(self, rec: rr.RecordingStream, topic: str, msg: Message) -> None:
        h = msg.header
        if h.seq >= 0:
            rec.set_time("seq", sequence=h.seq)
        else:
            rec.disable_timeline("seq")
        rec.set_time("stamp", timestamp=np.datetime64(h.stamp_ns, "ns"))
        entities = self.node.handle(topic, msg)
        if topic == "image":
            skipped = self.inbox.counters["skipped.image"] + self.counters["rerun.thinned.image"]
            entities.append(core.scalar("skipped/recorder_rerun", skipped))
        for path, archetype in entities:
            rec.log(path, archetype)

    # -- lifecycle -----------------------------------------------------------------------------
    def all_counters(self) -> tuple[collections.Counter[str], ...]:
        rerun_side = collections.Counter({f"rerun.{k}": v for k, v in self.inbox.counters.items()})
        return (self.counters, self.tap.counters, self.node.counters, rerun_side)

    def run(self, svc: Service) -> bool:
        """Record until ``svc.stop``, then drain: every message received is written before exit. If the writer
        thread dies or the log fails, report the recorder degraded and stop (False): the supervisor (systemd,
        ``irisnav up``) restarts it, and the new one keeps the old log (a log is never overwritten)."""
        sub = svc.session.declare_subscriber(self.keys.everything(), self.on_sample)
        svc.ready()
        threads = [threading.Thread(target=self.write_loop, name="mcap-writer", daemon=True)]
        if self.rec is not None:
            threads.append(threading.Thread(target=self.rerun_loop, args=(self.rec,), name="rerun", daemon=True))
        for t in threads:
            t.start()
        svc.log.info("recording %s (mcap=%s rrd=%s serve=%s viewer=%s)", self.keys.everything(),
                     self.config.mcap or "-", self.config.rrd or "-", self.config.serve_port or "-",
                     self.config.viewer_url or "-")
        svc.maybe_report_health(*self.all_counters(), force=True)
        while not svc.stop.wait(min(0.2, svc.health_period_s)):
            if self.failure or not threads[0].is_alive():
                self.failure = self.failure or "the MCAP writer thread stopped"
                svc.log.error("recording failed: %s; stopping so that the recorder is restarted", self.failure)
                svc.maybe_report_health(*self.all_counters(), force=True, state="degraded", detail=self.failure)
                break
            svc.maybe_report_health(*self.all_counters())
        sub.undeclare()
        self._tap_closed.set()
        for t in threads:
            t.join()
        if self.failure:
            svc.maybe_report_health(*self.all_counters(), force=True, state="degraded", detail=self.failure)
        else:
            svc.maybe_report_health(*self.all_counters(), force=True)
        for c in self.all_counters():
            svc.counters.update(c)
        if self.config.mcap:
            svc.log.info("recorded %d messages to %s", self.counters["mcap.written"], self.config.mcap)
        return not self.failure

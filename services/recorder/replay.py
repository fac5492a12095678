"""``irisnav replay LOG.mcap [--keys GLOB]... [--speed X | --as-fast-as-possible]
[--remap-cell CELL | --into-recorded-cell] [--include-arm] [--ack TOPIC]``: publish a recorded log on Zenoh
again, each message's exact bytes with its original encoding.

A replay never drives a live system by default: it publishes into its own cell (``replay``) unless
``--remap-cell CELL`` or ``--into-recorded-cell`` says otherwise, and it publishes no ``arm/*`` key
unless ``--include-arm`` (arm state and targets; a recorded ``arm/enable`` is never replayed).

Timing follows the recorder's receive times (the original publish timing), scaled by ``--speed``.
``--keys`` selects keys by glob, matched against the whole key or its end: ``image`` and
``'irisnav/*/*/image'`` both select every camera's frames; give it more than once for more keys.
Messages go to the cell ``replay``, to ``--remap-cell``, or with ``--into-recorded-cell`` to their recorded
cell; liveliness and acks are in that cell.
Before the first message, replay waits until every selected key has a subscriber (``--wait-match``).
``--ack eye`` runs in lockstep: after each frame of ``--camera`` it waits until the pipeline's eye
pose for that frame (or a later one) comes back, so fresh stages skip nothing.

Replay the camera of a session through new detect/fit/pose processes::

    irisnav replay run.mcap --keys image --keys camera_info --ack eye --into-recorded-cell
"""

from __future__ import annotations

import argparse
import fnmatch
import logging
import time
from collections.abc import Sequence

import zenoh

from schemas import DecodeError, decode_any
from services.common.bus import add_bus_args
from services.common.errors import BadInput
from services.common.run import Service, open_service, service_main
from services.common.topics import CAMERA_TOPICS, ROOT, check_name
from services.recorder.mcaplog import LogFileError, LoggedMessage, LogReader, log_info

#: the cell a replay publishes into unless told otherwise
REPLAY_CELL = "replay"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="irisnav replay", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", metavar="LOG.mcap")
    p.add_argument("--keys", action="append", default=[], metavar="GLOB",
                   help="replay only keys matching GLOB (whole key or its end, e.g. image, arm/*); repeatable")
    timing = p.add_mutually_exclusive_group()
    timing.add_argument("--speed", type=float, default=1.0, help="playback speed factor (default 1: real time)")
    timing.add_argument("--as-fast-as-possible", dest="afap", action="store_true", help="no pacing at all")
    cell = p.add_mutually_exclusive_group()
    cell.add_argument("--remap-cell", metavar="CELL",
                      help=f"publish into this cell (default: {REPLAY_CELL!r}, never the recorded one)")
    cell.add_argument("--into-recorded-cell", dest="into_recorded", action="store_true",
                      help="publish into the recorded cell (where a live system may be listening)")
    p.add_argument("--include-arm", dest="include_arm", action="store_true",
                   help="also replay arm/state and arm/target (arm/enable never is)")
    p.add_argument("--ack", choices=[t for t in CAMERA_TOPICS if t not in ("image", "camera_info")],
                   help="lockstep: after each frame wait for this topic to carry its seq")
    p.add_argument("--ack-timeout", dest="ack_timeout_s", type=float, default=5.0, help="seconds to wait for an ack")
    p.add_argument("--wait-match", dest="wait_match_s", type=float, default=10.0,
                   help="seconds to wait for subscribers on the selected keys before the first message")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    add_bus_args(p)
    p.set_defaults(cell=None)  # the recorded cell, unless --remap-cell
    return p


def key_selected(key: str, patterns: Sequence[str]) -> bool:
    return not patterns or any(fnmatch.fnmatchcase(key, p) or fnmatch.fnmatchcase(key, f"*/{p}") for p in patterns)


def arm_key(key: str) -> str | None:
    """``arm/enable`` etc. for an ``irisnav/<cell>/arm/...`` key, else None."""
    parts = key.split("/")
    return "/".join(parts[2:]) if len(parts) >= 4 and parts[0] == ROOT and parts[2] == "arm" else None


def replayable(key: str, include_arm: bool) -> bool:
    """A recorded operator command is never replayed; arm state and targets only when asked for."""
    arm = arm_key(key)
    return arm is None or (include_arm and arm != "arm/enable")


def split_cell(key: str) -> tuple[str, str]:
    """``irisnav/<cell>/<rest>`` -> (cell, rest)."""
    root, _, rest = key.partition("/")
    cell, sep, tail = rest.partition("/")
    if root != ROOT or not sep:
        raise BadInput(f"key {key!r} is not an irisnav/<cell>/... key")
    return cell, tail


def remap_cell(key: str, cell: str) -> str:
    """``irisnav/<old>/<rest>`` -> ``irisnav/<cell>/<rest>``."""
    return f"{ROOT}/{check_name('cell', cell)}/{split_cell(key)[1]}"


def _wait_matching(svc: Service, pubs: dict[str, zenoh.Publisher], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    waiting = dict(pubs)
    while waiting and not svc.stop.is_set() and time.monotonic() < deadline:
        # the stub says bool; the value is a MatchingStatus
        waiting = {k: p for k, p in waiting.items() if not p.matching_status.matching}  # type: ignore[attr-defined]
        svc.stop.wait(0.01)
    if waiting:
        svc.log.warning("no subscriber after %.1f s for %s; replaying anyway", timeout_s, ", ".join(sorted(waiting)))


class Replayer:
    def __init__(self, svc: Service, args: argparse.Namespace) -> None:
        self.svc = svc
        self.args = args
        self.pubs: dict[str, zenoh.Publisher] = {}
        self._t0: tuple[int, int] | None = None

    def target(self, key: str) -> str:
        return remap_cell(key, self.args.remap_cell) if self.args.remap_cell else key

    def declare(self, keys: Sequence[str]) -> None:
        for key in keys:
            self.pubs[key] = self.svc.session.declare_publisher(self.target(key),
                                                                congestion_control=zenoh.CongestionControl.BLOCK)

    def _pace(self, log_time_ns: int) -> None:
        if self.args.afap:
            return
        if self._t0 is None:
            self._t0 = (log_time_ns, time.monotonic_ns())
        due_ns = self._t0[1] + (log_time_ns - self._t0[0]) / self.args.speed
        self.svc.stop.wait(max(0.0, (due_ns - time.monotonic_ns()) / 1e9))

    def _ack(self, m: LoggedMessage) -> None:
        if self.svc.keys.topic_of(self.target(m.key)) != "image":
            return
        try:
            seq = decode_any(m.payload, m.encoding).header.seq
        except DecodeError:
            return
        if not self.svc.wait_ack(self.args.ack, seq, self.args.ack_timeout_s):
            self.svc.counters["ack_timeout"] += 1
            self.svc.log.warning("no %s for frame %d within %.1f s", self.args.ack, seq, self.args.ack_timeout_s)

    def play(self, reader: LogReader) -> int:
        n = 0
        for m in reader:
            if self.svc.stop.is_set():
                break
            pub = self.pubs.get(m.key)
            if pub is None:
                continue
            self._pace(m.log_time_ns)
            pub.put(m.payload, encoding=zenoh.Encoding(m.encoding))
            self.svc.counters[f"published.{m.key}"] += 1
            n += 1
            if self.args.ack:
                self._ack(m)
            self.svc.maybe_report_health()
        return n


def body(args: argparse.Namespace) -> int:
    if not args.afap and not args.speed > 0:
        raise BadInput(f"--speed {args.speed} must be > 0")
    try:
        info = log_info(args.log)
        reader = LogReader(info.path)
    except LogFileError as exc:
        raise BadInput(str(exc)) from None
    selected = {c.key for c in info.channels if key_selected(c.key, args.keys)}
    keys = sorted(k for k in selected if replayable(k, args.include_arm))
    if selected - set(keys):
        logging.getLogger("irisnav.replay").warning(
            "not replaying %s (%s)", ", ".join(sorted(selected - set(keys))),
            "arm/enable is never replayed" if args.include_arm else "arm keys need --include-arm")
    if not keys:
        raise BadInput(f"no key in {args.log} matches --keys {' '.join(args.keys)}"
                       + (" (arm keys need --include-arm)" if selected else "") + "; it has "
                       + ", ".join(sorted(info.counts())))
    cells = {split_cell(k)[0] for k in keys}
    if args.remap_cell is None and not args.into_recorded:
        args.remap_cell = REPLAY_CELL
    if args.remap_cell is None and len(cells) > 1:
        raise BadInput(f"{args.log} holds several cells ({', '.join(sorted(cells))}); select one with --keys")
    recorded = cells.pop() if len(cells) == 1 else ""
    if args.cell is not None and args.cell != (args.remap_cell or recorded):
        raise BadInput(f"--cell {args.cell}: the log's cell is {recorded or ', '.join(sorted(cells))}; "
                       f"to publish into {args.cell} use --remap-cell {args.cell}")
    try:
        args.cell = check_name("cell", args.remap_cell or recorded)
    except ValueError as exc:
        raise BadInput(f"--remap-cell: {exc}") from None
    with open_service("replay", args) as svc:
        replayer = Replayer(svc, args)
        replayer.declare(keys)
        if args.ack:
            svc.subscribe(args.ack, "queue", maxlen=4096)
        svc.ready()
        _wait_matching(svc, replayer.pubs, args.wait_match_s)
        t = time.monotonic()
        n = replayer.play(reader)
        svc.log.info("replayed %d messages on %d keys in %.2f s%s", n, len(keys), time.monotonic() - t,
                     " (the log ends early: its recorder was stopped abruptly)" if reader.truncated else "")
        svc.maybe_report_health(force=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return service_main("replay", body, build_parser(), argv)

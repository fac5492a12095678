"""A subscriber process for tests and benchmarks: records every message on the given topics
(seq, stamp, arrival, type, trace) as JSON lines, until SIGTERM or --count messages.

``python -m irisnav.tools.sink --topic image --out frames.jsonl [--count N]``
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from contextlib import nullcontext

from schemas import DecodeError
from services.common.bus import add_bus_args, decode_for_topic
from services.common.run import add_service_args, open_service, service_main


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m irisnav.tools.sink", description=__doc__)
    p.add_argument("--topic", action="append", required=True, help="topic suffix, e.g. image (repeatable)")
    p.add_argument("--out", required=True, help="JSON lines output ('-' for stdout)")
    p.add_argument("--count", type=int, default=0, help="exit after this many messages (0: until stopped)")
    p.add_argument("--policy", choices=["queue", "latest"], default="queue")
    add_service_args(p)
    add_bus_args(p)
    return p


def body(args: argparse.Namespace) -> int:
    n = 0
    with (nullcontext(sys.stdout) if args.out == "-" else open(args.out, "w") as out,
          open_service("sink", args) as svc):
        for t in args.topic:
            svc.subscribe(t, args.policy, maxlen=100_000)
        svc.ready()
        while not svc.stop.is_set() and not (args.count and n >= args.count):
            item = svc.inbox.get(timeout=0.2)
            if item is None:
                continue
            rec: dict[str, object] = {"topic": item.topic, "arrival_ns": item.arrival_ns, "bytes": len(item.payload)}
            try:
                msg = decode_for_topic(item)
            except DecodeError as exc:
                rec.update(rejected=exc.reason)
            else:
                h = msg.header
                rec.update(type=type(msg).SCHEMA, seq=h.seq, stamp_ns=h.stamp_ns,
                           trace=[[s.stage, s.in_ns, s.out_ns] for s in h.trace])
            out.write(json.dumps(rec) + "\n")
            out.flush()
            n += 1
        svc.log.info("recorded %d messages; counters %s", n, svc.all_counters())
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return service_main("sink", body, build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())

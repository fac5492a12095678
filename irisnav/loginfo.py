"""``irisnav log info LOG.mcap [--json OUT]``: the keys of a recorded log, their message types and
counts, and the time span (recorder receive times).

``irisnav log repair FILE [-o OUT]``: rewrite a log or recording that a killed recorder left without
its summary/footer (``FILE.mcap`` or ``FILE.rrd``) as a complete file, ``FILE.repaired.<ext>`` by
default. Both are readable as they are (``irisnav log info``, ``irisnav replay`` and the Rerun viewer
read up to the last complete message); the repaired copy is for tools that want an index, such as
``rerun.chunk.RrdReader``. The recorder writes every .rrd without Rerun's footer (its manifest would
grow in memory for the whole run: ``rrd_footer`` in the recorder's settings), so this is also how a
recording gets its index after the operation.
"""

from __future__ import annotations

import argparse
import datetime as dt
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from irisnav.bench.stats import table, write_json
from services.common.errors import BadInput
from services.common.run import service_main
from services.recorder.config import check_writable
from services.recorder.mcaplog import LogFileError, LogInfo, log_info, repair_mcap
from services.recorder.rerun_tool import repair_rrd

RRD_MAGIC = b"RRF2"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="irisnav log", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="keys, counts and time span of a log")
    info.add_argument("log", metavar="LOG.mcap")
    info.add_argument("--json", default=None, metavar="OUT", help="also write the figures as JSON")
    repair = sub.add_parser("repair", help="make a killed recorder's .mcap or .rrd a complete file")
    repair.add_argument("file", metavar="FILE")
    repair.add_argument("-o", "--output", default=None, metavar="OUT", help="default: FILE.repaired.<ext>")
    return p


def _utc(ns: int) -> str:
    return dt.datetime.fromtimestamp(ns / 1e9, dt.UTC).isoformat(timespec="milliseconds")


def as_dict(info: LogInfo) -> dict[str, Any]:
    return {"path": str(info.path), "messages": info.messages, "start_ns": info.start_ns, "end_ns": info.end_ns,
            "duration_s": round(info.duration_s, 3), "complete": info.complete,
            "keys": [{"key": c.key, "encoding": c.encoding, "count": c.count} for c in info.channels]}


def render(info: LogInfo) -> str:
    rows = [[c.key, c.encoding.rpartition(";")[2] or c.encoding, c.count] for c in info.channels]
    title = (f"{info.path}: {info.messages} messages over {info.duration_s:.3f} s"
             + (f" ({_utc(info.start_ns)} to {_utc(info.end_ns)})" if info.messages else ""))
    if not info.complete:
        title += "\n(no summary: the recorder was stopped abruptly; read up to the last complete message)"
    return table(title, ["key", "type", "count"], rows)


def info_cmd(args: argparse.Namespace) -> int:
    info = log_info(Path(args.log))
    print(render(info))
    write_json(args.json, as_dict(info))
    return 0


def repair_cmd(args: argparse.Namespace) -> int:
    src = Path(args.file)
    try:
        with open(src, "rb") as f:
            head = f.read(len(RRD_MAGIC))
    except FileNotFoundError:
        raise BadInput(f"{src} does not exist") from None
    except OSError as exc:
        raise BadInput(f"{src} cannot be read: {exc.strerror}") from None
    if not head:
        raise BadInput(f"{src} is empty")
    dst = check_writable(args.output or str(src.with_suffix(f".repaired{src.suffix}")), "output")
    if dst.resolve() == src.resolve():
        raise BadInput(f"the output {dst} is the input; choose another -o")
    if head.startswith(RRD_MAGIC):
        repair_rrd(src, dst)
        print(f"repaired {src} -> {dst}")
    else:
        print(f"repaired {src}: {repair_mcap(src, dst)} messages -> {dst}")
    return 0


def body(args: argparse.Namespace) -> int:
    try:
        return info_cmd(args) if args.command == "info" else repair_cmd(args)
    except LogFileError as exc:
        raise BadInput(str(exc)) from None


def main(argv: Sequence[str] | None = None) -> int:
    return service_main("log", body, build_parser(), argv)

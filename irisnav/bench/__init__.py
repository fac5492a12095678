"""``irisnav bench {transport,pipeline,arm,closedloop,recorder,faults,soak}``: commands that print figures
(and --json OUT)."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from importlib import import_module

BENCHES = {
    "transport": "irisnav.bench.transport",
    "pipeline": "irisnav.bench.pipeline",
    "arm": "irisnav.bench.arm",
    "closedloop": "irisnav.bench.closedloop",
    "recorder": "irisnav.bench.recorder",
    "faults": "irisnav.bench.faults",
    "soak": "irisnav.bench.soak",
}


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in BENCHES:
        print(f"usage: irisnav bench {{{','.join(BENCHES)}}} [--json OUT] ...", file=sys.stderr)
        return 0 if args and args[0] in ("-h", "--help") else 2
    return int(import_module(BENCHES[args[0]]).main(args[1:]) or 0)

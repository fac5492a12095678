"""``irisnav render SCENE --out DIR [--frames N] [--codec C]``: render a synthetic scene to video + truth."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from services.sim.errors import SynthError
from services.sim.scenes import SCENES
from services.sim.video import CODECS, DEFAULT_CODEC, write_scene

PROGRESS_EVERY = 30


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="irisnav render", description=__doc__)
    p.add_argument("scene", nargs="?", help=f"scene name: {', '.join(SCENES)}")
    p.add_argument("--out", type=Path, help="output folder (created if missing)")
    p.add_argument("--frames", type=int, default=None, help="number of frames (default: the scene's own, 300)")
    p.add_argument("--codec", choices=sorted(CODECS), default=DEFAULT_CODEC,
                   help="ffv1: lossless (default); mp4v: ~50x smaller and faster to decode, lossy")
    p.add_argument("--list", action="store_true", help="list the scenes and exit")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.list:
        for name, make in SCENES.items():
            print(f"{name:<16} {make().description}")
        return 0
    if args.scene is None or args.out is None:
        parser.error("SCENE and --out are required")
    t0 = time.perf_counter()

    def progress(done: int, total: int) -> None:
        if done % PROGRESS_EVERY == 0 or done == total:
            print(f"{args.scene}: {done}/{total} frames", file=sys.stderr, flush=True)

    try:
        paths = write_scene(args.scene, args.out, args.frames, progress, args.codec)
    except SynthError as exc:
        print(f"irisnav render: {exc}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    print(f"done in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0

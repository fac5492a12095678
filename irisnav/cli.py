"""``irisnav``: one command for the tools; every stage also runs as ``python -m services.<stage>``."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from importlib import import_module

#: subcommand -> (module, function, one-line help); modules load only when their command runs
COMMANDS: dict[str, tuple[str, str, str]] = {
    "router": ("irisnav.router", "main", "run a Zenoh router (no zenohd binary needed)"),
    "up": ("irisnav.launcher", "main", "start a process graph (deploy/*.toml), supervise it, stop it cleanly"),
    "demo": ("irisnav.demo", "main", "run the demo graph for a bounded time and print a summary"),
    "render": ("irisnav.render", "main", "render a synthetic eye scene: SCENE.mp4, camera.yaml, truth.jsonl"),
    "track": ("irisnav.track", "main", "track the iris in a video: one JSON line per frame"),
    "annotate": ("irisnav.annotate", "main", "annotate real eye images (limbus, iris and eye boxes) with overlays"),
    "eval": ("irisnav.evaluate", "main", "the paper's accuracy tables on rendered protocols"),
    "bench": ("irisnav.bench", "main", "benchmarks: transport, pipeline, arm, closedloop"),
    "train-detector": ("irisnav.training.cli", "main", "train, evaluate and export the YOLO detector"),
    "status": ("irisnav.status", "main", "which services are alive, their rates; stop the arm from anywhere"),
    "deploy": ("irisnav.deploy", "main", "show a multi-machine graph's services and their command lines"),
    "replay": ("services.recorder.replay", "main", "publish a recorded MCAP log again"),
    "log": ("irisnav.loginfo", "main", "inspect a recorded MCAP log (log info LOG.mcap)"),
}


def usage() -> str:
    lines = ["usage: irisnav COMMAND [ARGS...]", "", "commands:"]
    lines += [f"  {name:<15} {help_}" for name, (_, _, help_) in COMMANDS.items()]
    lines += ["", "Run 'irisnav COMMAND --help' for a command's options."]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    cmd, rest = args[0], args[1:]
    if cmd not in COMMANDS:
        print(f"irisnav: unknown command {cmd!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module, func, _ = COMMANDS[cmd]
    fn: Callable[[Sequence[str]], int] = getattr(import_module(module), func)
    return int(fn(rest) or 0)


if __name__ == "__main__":
    raise SystemExit(main())

"""What every vision/arm stage's ``__main__`` shares: its parser, its settings, its loop."""

from __future__ import annotations

import argparse
import tomllib
from collections.abc import Callable, Sequence
from typing import Any, Literal, TypeVar

import msgspec

from services.common.bus import add_bus_args
from services.common.errors import BadInput
from services.common.run import Node, Outputs, add_service_args, open_service, run_loop
from services.common.settings import load_settings

S = TypeVar("S", bound=msgspec.Struct)
Inputs = Sequence[tuple[str, Literal["latest", "queue"]]]


def stage_parser(prog: str, doc: str | None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one setting (VALUE in TOML syntax, e.g. k=0.9 or method=\"paper\")")
    add_service_args(p)
    add_bus_args(p)
    return p


def parse_overrides(pairs: Sequence[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise BadInput(f"--set {pair!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value  # a bare word is a string
    return out


def stage_settings(cls: type[S], args: argparse.Namespace, section: str, flags: dict[str, Any] | None = None) -> S:
    """defaults < ``--config`` file's ``[section]`` < named flags < ``--set`` pairs."""
    merged = dict(flags or {})
    merged.update(parse_overrides(args.overrides))
    return load_settings(cls, args.config, merged, section=section)


def run_stage(name: str, args: argparse.Namespace, node: Node, inputs: Inputs,
              tick: Callable[[int], Outputs] | None = None, tick_period_s: float = 0.2,
              large_payloads: bool = False) -> int:
    """Subscribe to ``inputs`` and run ``node`` until stopped; a stage that publishes ``large_payloads`` (64 KiB and
    more: images, crops) makes its shared-memory pool before it declares itself ready."""
    with open_service(name, args) as svc:
        if large_payloads:
            svc.publisher.prepare_shm()
        for topic, policy in inputs:
            svc.subscribe(topic, policy)
        run_loop(svc, name, node, tick, tick_period_s)
    return 0

"""``irisnav router``: a Zenoh router in a Python process (mode "router")."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from services.common.bus import add_bus_args
from services.common.run import add_service_args, open_service, service_main


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="irisnav router", description=__doc__)
    add_service_args(p)
    add_bus_args(p)
    p.set_defaults(mode="router")
    return p


def body(args: argparse.Namespace) -> int:
    if not args.listen and not args.zenoh_config:
        args.listen = ["tcp/127.0.0.1:7447"]
    with open_service("router", args) as svc:
        svc.ready()
        svc.log.info("router listening on %s", ", ".join(args.listen) or "(config file)")
        while not svc.stop.wait(1.0):
            svc.maybe_report_health()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return service_main("router", body, build_parser(), argv)

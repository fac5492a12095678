"""The operating-room graph across machines (``deploy/or.toml``): which service runs on which
machine, and the exact command line each one runs with (Zenoh config, router endpoint, mutual-TLS
identity, cell, camera, lease).

On each machine systemd runs one unit per service, ``irisnav@<service>.service``, whose command is
``python -m irisnav.deploy exec /etc/irisnav/or.toml <service>``: it looks the service up in the
graph and execs it (so systemd supervises the service itself). The tests and ``irisnav bench
faults`` build the same command lines from the same graph.

    python -m irisnav.deploy show deploy/or.toml [--machine vision-pc]   # print the command lines
    python -m irisnav.deploy services deploy/or.toml --machine robot-pc  # names, for systemctl
    python -m irisnav.deploy exec deploy/or.toml capture                 # run one (systemd does this)

The graph's layout (several machines): :mod:`irisnav.graph`; ``deploy/or.toml`` is one.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from collections.abc import Sequence

from irisnav.graph import load_graph
from services.common.errors import BadInput


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m irisnav.deploy", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    for cmd, help_ in (("show", "print every service's command line"), ("services", "list service names"),
                       ("exec", "run one service of the graph (replaces this process)")):
        c = sub.add_parser(cmd, help=help_)
        c.add_argument("graph", help="graph file, e.g. deploy/or.toml or /etc/irisnav/or.toml")
        if cmd == "exec":
            c.add_argument("service", help="service name, e.g. capture")
        else:
            c.add_argument("--machine", default=None, help="only this machine's services")
        c.add_argument("--router", default=None, help="override the endpoint clients dial")
        c.add_argument("--tls-dir", dest="tls_dir", default=None, help="override the certificate directory")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        dep = load_graph(args.graph, "machines", router=args.router, tls_dir=args.tls_dir)
        if args.command == "exec":
            cmd = dep.argv(args.service)
            os.execv(cmd[0], cmd)
        machines = [m for m in dep.machine if args.machine in (None, m.name)]
        if args.machine and not machines:
            raise BadInput(f"machine {args.machine!r} is not in {args.graph}; known: "
                           f"{', '.join(m.name for m in dep.machine)}")
    except BadInput as exc:
        print(f"irisnav.deploy: {exc}", file=sys.stderr)
        return BadInput.exit_code
    for m in machines:
        if args.command == "services":
            print(" ".join(s.name for s in m.service))
            continue
        print(f"# {m.name}")
        for s in m.service:
            print(shlex.join(dep.argv(s.name)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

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

A graph::

    cell = "or1"
    camera = "cam0"
    router = "tls/vision-pc:7447"       # the endpoint every client dials (machines may override)
    tls_dir = "/etc/irisnav/tls"        # ca.crt, <identity>.crt, <identity>.key
    settings = "or-settings.toml"       # [capture], [arm]... sections, relative to the graph file
    lease_ms = 1000

    [[machine]]
    name = "robot-pc"
    zenoh_config = "zenoh/robot-pc.json5"   # relative to the graph file

    [[machine.service]]
    name = "arm"                        # liveliness name and certificate identity (CN)
    args = ["-m", "services.arm"]
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import tomllib
from collections.abc import Sequence
from pathlib import Path

import msgspec

from services.common.errors import BadInput
from services.common.topics import Keys, check_name


class ServiceSpec(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    name: str
    args: list[str]
    #: the certificate identity (CN) it presents; default: its name
    identity: str = ""
    #: a Zenoh config of its own instead of the machine's (the router's)
    zenoh_config: str = ""
    #: it is the router: it listens (on ``Deployment.router_listen``, if set) instead of connecting
    router: bool = False


class MachineSpec(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    name: str
    zenoh_config: str
    #: the endpoint this machine's services dial, if not the graph's ``router`` (e.g. localhost)
    connect: str = ""
    service: list[ServiceSpec] = msgspec.field(default_factory=list)


class Deployment(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    cell: str = "or1"
    camera: str = "cam0"
    router: str
    #: where the router listens; "" keeps its Zenoh config's listen endpoints
    router_listen: str = ""
    tls_dir: str = "/etc/irisnav/tls"
    #: the site's settings (TOML, a section per stage: [capture], [arm], ...) every stage reads
    settings: str = ""
    #: liveliness lease for every service (0: what the Zenoh configs say)
    lease_ms: int = 0
    machine: list[MachineSpec] = msgspec.field(default_factory=list)
    #: the directory relative config paths are read from (the graph file's)
    base_dir: str = "."

    def services(self, machine: str | None = None) -> list[str]:
        return [s.name for m in self.machine if machine in (None, m.name) for s in m.service]

    def find(self, name: str) -> tuple[MachineSpec, ServiceSpec]:
        for m in self.machine:
            for s in m.service:
                if s.name == name:
                    return m, s
        raise BadInput(f"service {name!r} is not in the graph; known: {', '.join(self.services())}")

    def machine_of(self, name: str) -> str:
        return self.find(name)[0].name

    def _path(self, p: str) -> str:
        return str(Path(self.base_dir, p)) if not Path(p).is_absolute() else p

    def argv(self, name: str, extra: Sequence[str] = ()) -> list[str]:
        """The full command line of service ``name`` (``extra`` args go after the graph's, so
        they override its single-valued flags)."""
        m, s = self.find(name)
        identity = s.identity or s.name
        tls = Path(self.tls_dir)
        args = [sys.executable, *s.args, *extra, "--zenoh-config", self._path(s.zenoh_config or m.zenoh_config)]
        if s.router:
            args += ["--listen", self.router_listen] if self.router_listen else []
        else:
            args += ["--connect", m.connect or self.router]
            args += ["--config", self._path(self.settings)] if self.settings else []
        args += ["--tls-ca", str(tls / "ca.crt"), "--tls-cert", str(tls / f"{identity}.crt"),
                 "--tls-key", str(tls / f"{identity}.key"), "--cell", self.cell, "--camera", self.camera,
                 "--name", s.name]
        if self.lease_ms:
            args += ["--lease-ms", str(self.lease_ms)]
        return args


def load_deployment(path: str | Path, **overrides: str | int | None) -> Deployment:
    """Read a graph file; ``overrides`` (router, router_listen, tls_dir, lease_ms...) replace its
    top-level settings when not None. Errors name the file and the field."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise BadInput(f"graph file {p} does not exist") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise BadInput(f"graph file {p} cannot be read: {exc}") from None
    raw.update({k: v for k, v in overrides.items() if v is not None})
    raw.setdefault("base_dir", str(p.resolve().parent))
    try:
        dep = msgspec.convert(raw, Deployment)
        Keys(dep.cell, dep.camera)
        for n in [m.name for m in dep.machine] + dep.services():
            check_name("machine or service", n)
    except (msgspec.ValidationError, ValueError) as exc:
        raise BadInput(f"graph file {p}: {exc}") from None
    names = dep.services()
    if len(set(names)) != len(names):
        raise BadInput(f"graph file {p}: service names must be unique, got {names}")
    if sum(s.router for m in dep.machine for s in m.service) != 1:
        raise BadInput(f"graph file {p}: exactly one service must be the router (router = true)")
    return dep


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
        dep = load_deployment(args.graph, router=args.router, tls_dir=args.tls_dir)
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

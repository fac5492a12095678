"""A graph: which services run, on which machine, with which command line (docs/ARCHITECTURE.md §8).

One schema, :class:`Graph`, read by :func:`load_graph` for every tool (``irisnav up``, ``irisnav demo``,
``python -m irisnav.deploy``, ``irisnav status --graph``). A graph file has one of two layouts:

One machine (``deploy/local.toml``, ``deploy/openloop.toml``; run by ``irisnav up`` / ``irisnav demo``): the
launcher starts a Zenoh router on ``router``, then each ``[[process]]`` as a peer connected to it (listening on
127.0.0.1 only), with ``--cell``/``--camera``/``--name`` added, and restarts a crashed one::

    cell = "or1"
    camera = "cam0"
    router = "tcp/127.0.0.1:7447"      # the launcher runs `irisnav router` here; everyone connects to it

    [[process]]
    name = "capture"                    # liveliness: irisnav/<cell>/alive/<name>
    args = ["-m", "services.capture", "--source", "synthetic:paper1080", "--rate", "30"]
    restart = "on-failure"              # or "never"
    nice = 10                           # optional: run it at a lower CPU priority (a renderer, a recorder)

Several machines (``deploy/or.toml``; systemd runs each service through ``python -m irisnav.deploy exec``): each
service is a Zenoh client of the router over mutual TLS, with its machine's Zenoh config, its own certificate and
the site's settings::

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

A key of the other layout is an error naming it, as an unknown key is.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import msgspec

from services.common.errors import BadInput
from services.common.settings import convert, load_toml
from services.common.topics import Keys, check_name

Layout = Literal["one machine", "machines"]

#: keys only a one-machine graph has (top level; of a [[process]]), and only a graph of several machines
ONE_MACHINE_KEYS = frozenset({"startup_timeout_s", "process"})
PROCESS_KEYS = frozenset({"restart", "alive", "env", "nice"})
MACHINES_KEYS = frozenset({"router_listen", "tls_dir", "settings", "base_dir", "machine"})
SERVICE_KEYS = frozenset({"identity", "zenoh_config", "router"})


class ServiceSpec(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """One service of a graph: a ``[[process]]`` of a one-machine graph or a ``[[machine.service]]``."""

    #: liveliness name (irisnav/<cell>/alive/<name>) and, on several machines, certificate identity
    name: str
    #: its command line after ``python``
    args: list[str]
    # a [[process]] (the launcher supervises it):
    restart: Literal["on-failure", "never"] = "on-failure"
    #: does it declare a liveliness token (services do; plain tools may not)
    alive: bool = True
    #: environment variables to add
    env: dict[str, str] = msgspec.field(default_factory=dict)
    #: scheduling niceness added to the launcher's (0-19): a test rig that shares the machine (the synthetic
    #: camera's renderer, a recorder) yields the CPU to the pipeline's stages
    nice: int = 0
    # a [[machine.service]]:
    #: the certificate identity (CN) it presents; default: its name
    identity: str = ""
    #: a Zenoh config of its own instead of the machine's (the router's)
    zenoh_config: str = ""
    #: it is the router: it listens (on ``Graph.router_listen``, if set) instead of connecting
    router: bool = False


class MachineSpec(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    name: str
    zenoh_config: str
    #: the endpoint this machine's services dial, if not the graph's ``router`` (e.g. localhost)
    connect: str = ""
    service: list[ServiceSpec] = msgspec.field(default_factory=list)


class Graph(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    cell: str = "or1"
    camera: str = "cam0"
    #: one machine: where the launcher's router listens; several: the endpoint every client dials (required)
    router: str = "tcp/127.0.0.1:7447"
    #: liveliness lease for every service (0: the Zenoh default, or what the Zenoh configs say)
    lease_ms: int = 0
    # one machine:
    startup_timeout_s: float = 30.0
    process: list[ServiceSpec] = msgspec.field(default_factory=list)
    # several machines:
    #: where the router listens; "" keeps its Zenoh config's listen endpoints
    router_listen: str = ""
    tls_dir: str = "/etc/irisnav/tls"
    #: the site's settings (TOML, a section per stage: [capture], [arm], ...) every stage reads
    settings: str = ""
    machine: list[MachineSpec] = msgspec.field(default_factory=list)
    #: the directory relative config paths are read from (the graph file's)
    base_dir: str = "."

    def local_router(self) -> ServiceSpec:
        """The router the launcher starts for a one-machine graph."""
        return ServiceSpec(name="router", router=True, args=["-m", "irisnav", "router", "--listen", self.router,
                                                             "--cell", self.cell, "--name", "router"])

    def specs(self, machine: str | None = None) -> list[ServiceSpec]:
        """Every service in file order (only ``machine``'s, if given); on one machine, the launcher's router first."""
        if not self.machine:
            return [self.local_router(), *self.process]
        return [s for m in self.machine if machine in (None, m.name) for s in m.service]

    def services(self, machine: str | None = None) -> list[str]:
        return [s.name for s in self.specs(machine)]

    def expected(self) -> list[str]:
        """The services that declare a liveliness token (what ``irisnav status`` should find)."""
        return [s.name for s in self.specs() if s.alive]

    def find(self, name: str) -> tuple[MachineSpec | None, ServiceSpec]:
        """Service ``name`` and its machine (None on one machine)."""
        pairs = ([(m, s) for m in self.machine for s in m.service] if self.machine
                 else [(None, s) for s in self.specs()])
        for m, s in pairs:
            if s.name == name:
                return m, s
        raise BadInput(f"service {name!r} is not in the graph; known: {', '.join(self.services())}")

    def machine_of(self, name: str) -> str:
        """The machine service ``name`` runs on ("" on one machine)."""
        m = self.find(name)[0]
        return m.name if m is not None else ""

    def argv(self, name: str, extra: Sequence[str] = ()) -> list[str]:
        """The full command line of service ``name`` (``extra`` args go after the graph's, so they override its
        single-valued flags)."""
        m, s = self.find(name)
        head = [sys.executable, *s.args, *extra]
        if m is None:
            return head if s.router else [*head, *self._peer_flags(s.name)]
        return [*head, *self._client_flags(m, s)]

    def _peer_flags(self, name: str) -> list[str]:
        """One machine: a peer of the launcher's router, listening on 127.0.0.1 only."""
        args = ["--mode", "peer", "--connect", self.router, "--listen", "tcp/127.0.0.1:0",
                "--cell", self.cell, "--camera", self.camera, "--name", name]
        return args + (["--lease-ms", str(self.lease_ms)] if self.lease_ms else [])

    def _client_flags(self, m: MachineSpec, s: ServiceSpec) -> list[str]:
        """Several machines: its Zenoh config, the router it dials (or where it listens), mutual TLS, settings."""
        identity = s.identity or s.name
        tls = Path(self.tls_dir)
        args = ["--zenoh-config", self._path(s.zenoh_config or m.zenoh_config)]
        if s.router:
            args += ["--listen", self.router_listen] if self.router_listen else []
        else:
            args += ["--connect", m.connect or self.router]
            args += ["--config", self._path(self.settings)] if self.settings else []
        args += ["--tls-ca", str(tls / "ca.crt"), "--tls-cert", str(tls / f"{identity}.crt"),
                 "--tls-key", str(tls / f"{identity}.key"), "--cell", self.cell, "--camera", self.camera,
                 "--name", s.name]
        return args + (["--lease-ms", str(self.lease_ms)] if self.lease_ms else [])

    def _path(self, p: str) -> str:
        return str(Path(self.base_dir, p)) if not Path(p).is_absolute() else p


LAYOUT_HINT: dict[Layout, str] = {
    "one machine": "it spreads its services over machines ([[machine]]): each machine runs its own with "
                   "`python -m irisnav.deploy exec GRAPH SERVICE` (deploy/README.md); this tool runs a one-machine "
                   "graph ([[process]])",
    "machines": "it lists no [[machine]]: a one-machine graph ([[process]]) runs with `irisnav up GRAPH`",
}


def layout_of(raw: dict[str, Any]) -> Layout:
    return "machines" if "machine" in raw else "one machine"


def misplaced_key(raw: dict[str, Any]) -> str | None:
    """The first key of graph file data ``raw`` that only the other layout has, as an error line; None if none."""
    machines = layout_of(raw) == "machines"
    top, entry = (ONE_MACHINE_KEYS, PROCESS_KEYS) if machines else (MACHINES_KEYS, SERVICE_KEYS)
    if machines:
        entries = [(f"$.machine[{i}].service[{j}]", s) for i, m in enumerate(_dicts(raw.get("machine")))
                   for j, s in enumerate(_dicts(m.get("service")))]
    else:
        entries = [(f"$.process[{i}]", s) for i, s in enumerate(_dicts(raw.get("process")))]
    this, other = ("graphs of several machines", "one-machine graphs") if machines else (
        "one-machine graphs", "graphs of several machines")
    for where, keys, bad in [("$", raw, top), *((w, s, entry) for w, s in entries)]:
        for key in keys:
            if key in bad:
                return f"Object contains unknown field `{key}` - at `{where}` (a key of {other}, not of {this})"
    return None


def _dicts(value: object) -> list[dict[str, Any]]:
    return [v for v in value if isinstance(v, dict)] if isinstance(value, list) else []


def check_graph(graph: Graph, layout: Layout) -> None:
    """Names and routers: ValueError naming what is wrong."""
    Keys(graph.cell, graph.camera)
    if layout == "one machine":
        names = [s.name for s in graph.process]
        if len(set(names)) != len(names):
            raise ValueError(f"process names must be unique, got {names}")
        for s in graph.process:
            if not 0 <= s.nice <= 19:
                raise ValueError(f"process {s.name!r}: nice = {s.nice} is outside 0..19")
        return
    services = [s for m in graph.machine for s in m.service]
    names = [s.name for s in services]
    for n in [m.name for m in graph.machine] + names:
        check_name("machine or service", n)
    if len(set(names)) != len(names):
        raise ValueError(f"service names must be unique, got {names}")
    if sum(s.router for s in services) != 1:
        raise ValueError("exactly one service must be the router (router = true)")


def load_graph(path: str | Path, layout: Layout | None = None, **overrides: str | int | None) -> Graph:
    """Read a graph file, of ``layout`` if given; ``overrides`` (router, router_listen, tls_dir, settings,
    lease_ms...) replace its top-level settings when not None. Errors name the file and the key."""
    p = Path(path)
    where = f"graph file {p}"
    raw = load_toml(p, "graph file")
    found = layout_of(raw)
    if layout is not None and found != layout:
        raise BadInput(f"{where}: {LAYOUT_HINT[layout]}")
    problem = misplaced_key(raw)
    if problem is not None:
        raise BadInput(f"{where}: {problem}")
    raw.update({k: v for k, v in overrides.items() if v is not None})
    if found == "machines":
        if "router" not in raw:
            raise BadInput(f"{where}: Object missing required field `router`")
        raw.setdefault("base_dir", str(p.resolve().parent))
    graph = convert(raw, Graph, where)
    try:
        check_graph(graph, found)
    except ValueError as exc:
        raise BadInput(f"{where}: {exc}") from None
    return graph

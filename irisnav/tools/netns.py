"""Machines as Linux network namespaces, for the distributed tests and ``irisnav bench faults``.

A :class:`NetLab` is a small private network: one namespace holds a bridge (the switch), and each
machine is a namespace with one veth link to it (``eth0``, address ``10.200.0.<n>/24``, or the
lab's own ``subnet`` and a chosen host number: a lab can be given a site's addressing, such as the
OR network of deploy/README.md). Nothing is created in, routed to or bridged with the host's own
network namespace, so all traffic stays inside the lab. Cutting a machine's cable is
``link(name, up=False)``; ``route`` makes another subnet on the same switch reachable (a machine
outside the OR network); ``run`` runs a command inside a machine and waits for it.

Namespace names carry the creating process' PID (``irn<pid>x<random>-<machine>``): a lab deletes
its own namespaces when closed, and a new lab first deletes those left by processes that no longer
exist (a test run killed before its clean-up). Processes are started inside a machine with
``ip netns exec``, which execs the program, so the PID we hold is the program's own; they are
stopped by that PID only. Needs root and iproute2 (``ip``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

from irisnav.tools.procs import stop

log = logging.getLogger("irisnav.netns")

SUBNET = "10.200.0"
_OURS = re.compile(r"^irn(\d+)x[0-9a-f]+-")


class NetnsError(RuntimeError):
    """The lab cannot be built: not root, iproute2 missing, or an ``ip`` command failed."""


def check_can_build() -> None:
    """Raise NetnsError saying what is missing (root, ``ip``) to create namespaces."""
    if os.geteuid() != 0:
        raise NetnsError("network namespaces need root (run as root, as CI does)")
    if shutil.which("ip") is None:
        raise NetnsError("the `ip` command (iproute2) is missing: apt-get install iproute2")


def ip(*args: str) -> str:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {r.stderr.strip()}")
    return r.stdout


def _namespaces() -> list[str]:
    return [line.split()[0] for line in ip("netns", "list").splitlines() if line.strip()]


def remove_stale_namespaces() -> list[str]:
    """Delete lab namespaces whose creating process is gone; return their names."""
    removed = []
    for ns in _namespaces():
        m = _OURS.match(ns)
        if m and not Path(f"/proc/{m.group(1)}").exists():
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)
            removed.append(ns)
    return removed


def _check_subnet(subnet: str) -> str:
    """``a.b.c``: the first three octets of a /24."""
    parts = subnet.split(".")
    if len(parts) != 3 or not all(p.isdigit() and 0 <= int(p) <= 255 for p in parts):
        raise NetnsError(f"subnet {subnet!r} is not the first three octets of a /24 (such as 10.200.0)")
    return subnet


@dataclass(frozen=True)
class Machine:
    name: str
    ns: str
    ip: str
    ifname: str = "eth0"


class NetLab:
    """A switch namespace and machine namespaces joined to it; closed, it removes them all."""

    def __init__(self, subnet: str = SUBNET) -> None:
        check_can_build()
        remove_stale_namespaces()
        self.subnet = _check_subnet(subnet)
        self.prefix = f"irn{os.getpid()}x{secrets.token_hex(3)}"
        self.machines: dict[str, Machine] = {}
        self.procs: list[subprocess.Popen[bytes]] = []
        self._created: list[str] = []
        try:
            self.switch = self._add_ns("switch")
            ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
            ip("-n", self.switch, "link", "set", "br0", "up")
        except NetnsError:
            self.close()
            raise

    def _add_ns(self, name: str) -> str:
        ns = f"{self.prefix}-{name}"
        ip("netns", "add", ns)
        self._created.append(ns)
        ip("-n", ns, "link", "set", "lo", "up")
        return ns

    def add(self, name: str, host: int | None = None, subnet: str | None = None) -> Machine:
        """A new machine on the switch, address ``<subnet>.<host>/24``: by default the lab's subnet
        (10.200.0) and the next host number."""
        if name in self.machines:
            raise NetnsError(f"machine {name!r} exists already")
        n = len(self.machines) + 1
        h = n if host is None else host
        if not 1 <= h <= 254:
            raise NetnsError(f"host number {h} of machine {name!r} is not in 1..254")
        addr = f"{_check_subnet(subnet or self.subnet)}.{h}"
        if any(other.ip == addr for other in self.machines.values()):
            raise NetnsError(f"address {addr} of machine {name!r} is taken")
        ns = self._add_ns(name)
        m = Machine(name, ns, addr)
        port = f"port{n}"
        ip("link", "add", m.ifname, "netns", ns, "type", "veth", "peer", "name", port, "netns", self.switch)
        ip("-n", self.switch, "link", "set", port, "master", "br0", "up")
        ip("-n", ns, "addr", "add", f"{m.ip}/24", "dev", m.ifname)
        ip("-n", ns, "link", "set", m.ifname, "up")
        self.machines[name] = m
        return m

    def route(self, name: str, cidr: str) -> None:
        """Reach ``cidr`` (another subnet on the same switch) directly from machine ``name``."""
        m = self.machines[name]
        ip("-n", m.ns, "route", "add", cidr, "dev", m.ifname)

    def run(self, name: str, argv: Sequence[str], timeout_s: float = 60.0,
            input_text: str | None = None) -> subprocess.CompletedProcess[str]:
        """Run ``argv`` inside machine ``name`` and wait for it (killed after ``timeout_s``:
        ``subprocess.TimeoutExpired``); its output is captured as text."""
        m = self.machines[name]
        return subprocess.run(["ip", "netns", "exec", m.ns, *argv], capture_output=True, text=True,
                              timeout=timeout_s, input=input_text)

    def link(self, name: str, up: bool) -> None:
        """Plug in (``up``) or pull out the machine's network cable."""
        m = self.machines[name]
        ip("-n", m.ns, "link", "set", m.ifname, "up" if up else "down")

    def spawn(self, name: str, args: Sequence[str], log_path: Path | None = None,
              env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
        """``python args...`` inside machine ``name``, in its own process group; kept for :meth:`close`."""
        m = self.machines[name]
        out = open(log_path, "ab") if log_path else None  # noqa: SIM115 - handed to the child
        full_env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"), **(env or {}))
        p = subprocess.Popen(["ip", "netns", "exec", m.ns, sys.executable, *args], stdout=out,
                             stderr=subprocess.STDOUT if out else None, env=full_env, start_new_session=True)
        if out is not None:
            out.close()
        self.procs.append(p)
        return p

    def close(self) -> None:
        """Stop every process started here (by PID, SIGCONT first for a frozen one), delete the namespaces."""
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGCONT)  # a stopped process cannot act on SIGTERM
        stop(self.procs, grace_s=5.0)
        self.procs.clear()
        for ns in reversed(self._created):
            r = subprocess.run(["ip", "netns", "del", ns], capture_output=True, text=True, timeout=30)
            if r.returncode != 0:
                log.warning("could not delete namespace %s: %s", ns, r.stderr.strip())
        self._created.clear()
        self.machines.clear()

    def __enter__(self) -> NetLab:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

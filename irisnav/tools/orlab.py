"""The operating-room graph (deploy/or.toml) on lab machines (network namespaces, see
:mod:`irisnav.tools.netns`): test certificates, the services started in their machines with mutual
TLS, the operator's ``irisnav status --watch`` as an event recorder, and operator commands.
Shared by the distributed tests and ``irisnav bench faults``; needs root, iproute2 and openssl,
and a deploy/ folder like the repository's (or.toml, zenoh/, tls/make-certs.sh): the one given, else the
current folder's ``deploy/`` (run from a checkout).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from irisnav.graph import Graph, load_graph
from irisnav.tools.netns import NetLab

ROUTER_IP = "10.200.0.1"  # the first machine added: the vision PC
MACHINES = ("vision-pc", "camera-pc", "robot-pc", "intruder")
IDENTITIES = ("router", "capture", "detect", "fit", "pose", "recorder", "arm", "operator", "intruder")


def deploy_dir(path: str | Path | None = None) -> Path:
    """The deploy/ folder the lab reads: ``path``, else ``./deploy`` (the checkout's, when run from one)."""
    return Path(path) if path is not None else Path.cwd() / "deploy"


def make_certs(out: Path, identities: tuple[str, ...] = IDENTITIES, deploy: str | Path | None = None) -> Path:
    """A test CA and one certificate per identity (``deploy``'s tls/make-certs.sh); the router's names
    are the lab's vision PC address and localhost."""
    script = deploy_dir(deploy) / "tls" / "make-certs.sh"
    subprocess.run([str(script), str(out), "--router-san", f"IP:{ROUTER_IP},DNS:localhost,IP:127.0.0.1",
                    *identities], check=True, capture_output=True, timeout=60)
    return out


@dataclass
class OrLab:
    """The lab's machines running the services of deploy/or.toml (with the settings it was given)."""

    lab: NetLab
    dep: Graph
    logs: Path
    certs: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    def start(self, name: str) -> subprocess.Popen[bytes]:
        p = self.lab.spawn(self.dep.machine_of(name), self.dep.argv(name)[1:], self.logs / f"{name}.log")
        self.procs[name] = p
        return p

    def client_args(self, identity: str | None, machine: str) -> list[str]:
        """Bus flags of a client on ``machine`` with ``identity``'s certificate (None: no certificate)."""
        spec = next((m for m in self.dep.machine if m.name == machine), None)  # None: the intruder's machine
        config = Path(self.dep.base_dir, spec.zenoh_config if spec else "zenoh/camera-pc.json5")
        connect = spec.connect if spec and spec.connect else self.dep.router
        args = ["--zenoh-config", str(config), "--connect", connect, "--cell", self.dep.cell,
                "--camera", self.dep.camera]
        if identity is not None:
            args += ["--tls-ca", str(self.certs / "ca.crt"), "--tls-cert", str(self.certs / f"{identity}.crt"),
                     "--tls-key", str(self.certs / f"{identity}.key")]
        return args

    def watch(self, machine: str = "vision-pc", tag: str = "status") -> Watcher:
        """`irisnav status --watch` as the operator, writing its events to a JSON lines file."""
        events = self.logs / f"{tag}.jsonl"
        p = self.lab.spawn(machine, ["-m", "irisnav", "status", "--watch", "--window", "1", "--events", str(events),
                                     *self.client_args("operator", machine)], self.logs / f"{tag}.log")
        return Watcher(p, events)

    def operator(self, command: str, machine: str = "vision-pc") -> subprocess.CompletedProcess[str]:
        """`irisnav status --enable|--disable|--estop` as the operator, waiting for the arm to confirm."""
        m = self.lab.machines[machine]
        return subprocess.run(["ip", "netns", "exec", m.ns, sys.executable, "-m", "irisnav", "status", f"--{command}",
                               "--operator", "test", "--window", "0.1", *self.client_args("operator", machine)],
                              capture_output=True, text=True, timeout=60)


class LabError(RuntimeError):
    """Something the lab waited for did not happen in time (the message says what)."""


@dataclass
class Watcher:
    """Reads the JSON lines ``irisnav status --events`` writes: liveliness changes, health reports,
    eye poses and arm states, each with the time it was seen (``t_ns``)."""

    proc: subprocess.Popen[bytes]
    path: Path
    _records: list[dict[str, Any]] = field(default_factory=list)
    _offset: int = 0

    def _read(self) -> list[dict[str, Any]]:
        if self.path.exists():
            with self.path.open("rb") as f:
                f.seek(self._offset)
                chunk = f.read()
            complete = chunk[:chunk.rfind(b"\n") + 1]  # a line being written waits for the next read
            self._offset += len(complete)
            self._records += [json.loads(line) for line in complete.splitlines() if line.strip()]
        return self._records

    def events(self, kind: str | None = None, since_ns: int = 0) -> list[dict[str, Any]]:
        return [r for r in self._read() if (kind is None or r["event"] == kind) and r["t_ns"] >= since_ns]

    def arm(self, since_ns: int = 0) -> list[dict[str, Any]]:
        """Arm states stamped after ``since_ns`` (by the arm's own clock: the same kernel here)."""
        return [e for e in self.events("arm") if e["stamp_ns"] >= since_ns]

    def alive(self) -> set[str]:
        state: dict[str, bool] = {}
        for e in self.events():
            if e["event"] in ("alive", "lost"):
                state[e["service"]] = e["event"] == "alive"
        return {k for k, v in state.items() if v}

    def health(self, service: str) -> list[dict[str, Any]]:
        return [e for e in self.events("health") if e["service"] == service]

    def wait(self, pred: Callable[[], Any], timeout_s: float, what: str) -> Any:
        """Poll ``pred`` until it returns something true; LabError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            got = pred()
            if got:
                return got
            if self.proc.poll() is not None:
                raise LabError(f"status watcher exited ({self.proc.returncode}) while waiting for {what}")
            time.sleep(0.05)
        raise LabError(f"timed out after {timeout_s:g} s waiting for {what}")

    def first(self, event: str, service: str, after_ns: int, timeout_s: float) -> dict[str, Any]:
        """The first ``alive`` / ``lost`` / ``health`` event of ``service`` seen after ``after_ns``."""
        got = self.wait(lambda: [e for e in self.events(event, after_ns) if e["service"] == service], timeout_s,
                        f"{service} {event}")
        first: dict[str, Any] = got[0]
        return first

    def pose(self, after_ns: int, timeout_s: float, what: str = "a fresh eye pose") -> dict[str, Any]:
        """The first eye pose (tracked or not) of a frame captured after ``after_ns``."""
        got = self.wait(lambda: [e for e in self.events("eye") if e["stamp_ns"] >= after_ns], timeout_s, what)
        first: dict[str, Any] = got[0]
        return first

    def tracking(self, after_ns: int, timeout_s: float, what: str = "the arm tracking") -> dict[str, Any]:
        """The first arm state stamped after ``after_ns`` in which it tracks fresh poses."""
        got = self.wait(lambda: [s for s in self.arm(after_ns) if s["mode"] == "tracking"], timeout_s, what)
        first: dict[str, Any] = got[0]
        return first


def write_settings(path: Path, mcap: Path, source: str = "synthetic-arm:arm640sweep") -> Path:
    """Lab settings: a synthetic camera (by default the closed loop, rendered from the simulated
    arm's camera pose) sending JPEG, the recorder's log, the simulated UR5e.

    The lab's eye keeps turning through every fault, so after one the eye may be more than the
    arm's default 25 mm / 10 deg jump limit from where it was; the arm would then hold until the
    operator re-enables it (its own tests cover that rule). Here the limit is wide, so that what
    is measured is when fresh poses are back, not how far the eye went meanwhile."""
    path.write_text(f'[capture]\nsource = "{source}"\nloop = true\ntransport = "jpeg"\n'
                    f'[recorder]\nmcap = "{mcap}"\n'
                    '[arm]\nbackend = "sim"\nmax_jump_mm = 150.0\nmax_jump_deg = 45.0\n')
    return path


@contextmanager
def open_orlab(tmp: Path, certs: Path, settings: Path, deploy: str | Path | None = None) -> Iterator[OrLab]:
    """vision-pc (10.200.0.1), camera-pc, robot-pc and an intruder machine, running ``deploy``'s or.toml;
    nothing started yet."""
    dep = load_graph(deploy_dir(deploy) / "or.toml", "machines", router=f"tls/{ROUTER_IP}:7447", tls_dir=str(certs),
                     settings=str(settings), lease_ms=1000)
    logs = tmp / "logs"
    logs.mkdir(exist_ok=True)
    with NetLab() as lab:
        for name in MACHINES:
            lab.add(name)
        yield OrLab(lab, dep, logs, certs)



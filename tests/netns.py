"""Fixtures of the distributed tests (the lab itself is :mod:`irisnav.tools.orlab`): the tools
they need, test certificates, the three-machine lab with test settings, and a publisher agent.

The agent runs inside a namespace as a zenoh client with whatever identity it is given:
``python -m tests.netns publish --kind eyes|enable|estop|target --rate HZ --duration S [bus flags]``.
It writes one JSON line (``{"opened": true, "matching": bool, "sent": n}``) to ``--report``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import pytest

from irisnav.tools.orlab import OrLab, make_certs, open_orlab, write_settings
from schemas import ArmEnable, ArmTarget, EyePose, Header, Message
from schemas.arm import Pose, Quaternion, Vector3
from services.common.bus import add_bus_args
from services.common.run import add_service_args, open_service, service_main

__all__ = ["DEPLOY", "GRAPH", "MAKE_CERTS", "ROOT", "Rig", "certs", "ensure_tools", "make_rig", "rig"]

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
GRAPH = DEPLOY / "or.toml"
MAKE_CERTS = DEPLOY / "tls" / "make-certs.sh"


# ---- the publisher agent (a process inside a namespace) -------------------------------------------------

def eye_pose(seq: int, t_s: float) -> EyePose:
    """An eye slightly off the optical axis, swapping sides every 2 s: an enabled arm keeps moving."""
    side = 1.0 if math.sin(math.pi * t_s / 2.0) >= 0 else -1.0
    n = (0.03 * side, 0.0, -1.0)
    k = 1.0 / math.sqrt(sum(v * v for v in n))
    return EyePose(header=Header(seq=seq, stamp_ns=time.time_ns()), tracked=True,
                   center_mm=(2.0 * side, 0.0, 212.0), normal=(n[0] * k, n[1] * k, n[2] * k), confidence=0.95)


def agent_message(kind: str, seq: int, t_s: float, frame_id: str = "agent") -> tuple[str, Message]:
    h = Header(seq=seq, stamp_ns=time.time_ns(), frame_id=frame_id)
    if kind == "eyes":
        return "eye", msgspec.structs.replace(eye_pose(seq, t_s), header=h)
    if kind == "target":
        pose = Pose(Vector3(300.0, 0.0, 300.0), Quaternion(1.0, 0.0, 0.0, 0.0))
        return "arm/target", ArmTarget(header=h, tcp=pose, source_seq=seq)
    return "arm/enable", ArmEnable(header=h, enable=kind == "enable", estop=kind == "estop", operator="agent")


def agent_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tests.netns publish")
    p.add_argument("command", choices=["publish"])
    p.add_argument("--kind", choices=["eyes", "enable", "estop", "target"], required=True)
    p.add_argument("--rate", type=float, default=30.0)
    p.add_argument("--duration", type=float, default=1.0)
    p.add_argument("--report", required=True)
    p.add_argument("--frame-id", default="agent", help="header frame_id of what it sends (to find it in logs)")
    add_service_args(p)
    add_bus_args(p)
    p.set_defaults(mode="client")
    return p


def agent_body(args: argparse.Namespace) -> int:
    report = Path(args.report)
    with open_service("agent", args) as svc:
        report.write_text(json.dumps({"opened": True}) + "\n")
        topic = agent_message(args.kind, 0, 0.0)[0]
        matching = svc.publisher.wait_matching(topic, 3.0, svc.stop)
        t0 = time.monotonic()
        sent = 0
        while not svc.stop.is_set() and (t := time.monotonic() - t0) < args.duration:
            svc.publisher.put(*agent_message(args.kind, sent, t, args.frame_id))
            sent += 1
            svc.stop.wait(1.0 / args.rate)
        report.write_text(json.dumps({"opened": True, "matching": matching, "sent": sent}) + "\n")
    return 0


# ---- fixtures -------------------------------------------------------------------------------------------

TOOLS = {"ip": "iproute2", "openssl": "openssl"}


def ensure_tools(extra: dict[str, str] | None = None) -> None:
    """CI is a fresh root machine: install iproute2 / openssl (and ``extra``: command -> Debian package, such
    as ``{"nft": "nftables"}``) with apt if (and only if) missing."""
    missing = [pkg for tool, pkg in {**TOOLS, **(extra or {})}.items() if shutil.which(tool) is None]
    if not missing:
        return
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        raise RuntimeError(f"the distributed tests need {', '.join(missing)} (and root): install them")
    for cmd in (["apt-get", "update", "-qq"], ["apt-get", "install", "-y", "-qq", *missing]):
        subprocess.run(cmd, check=True, capture_output=True, timeout=600)


@pytest.fixture(scope="session")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A test CA and one certificate per identity, made by deploy/tls/make-certs.sh."""
    ensure_tools()
    return make_certs(tmp_path_factory.mktemp("tls"), deploy=DEPLOY)


@dataclass
class Agent:
    proc: subprocess.Popen[bytes]
    report_path: Path
    tag: str

    def report(self) -> dict[str, Any]:
        return json.loads(self.report_path.read_text()) if self.report_path.exists() else {}

    def finish(self, timeout_s: float) -> dict[str, Any]:
        """Wait for it to end (or stop it, if it is still trying to connect) and return its report."""
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        return self.report()


class Rig(OrLab):
    """The lab running deploy/or.toml, plus the publisher agent."""

    def publish(self, machine: str, identity: str | None, kind: str, duration_s: float, rate: float = 30.0,
                bus: Sequence[str] | None = None, tag: str = "") -> Agent:
        """The publisher agent on ``machine`` as ``identity`` (or with the given ``bus`` flags);
        what it sends has frame_id ``tag`` (default ``<identity>-<kind>``)."""
        tag = tag or f"{identity}-{kind}"
        report = self.logs / f"agent-{tag}.json"
        bus = self.client_args(identity, machine) if bus is None else bus
        p = self.lab.spawn(machine, ["-m", "tests.netns", "publish", "--kind", kind, "--rate", str(rate),
                                     "--duration", str(duration_s), "--report", str(report), "--frame-id", tag,
                                     *bus], self.logs / f"agent-{tag}.log")
        return Agent(p, report, tag)



@contextmanager
def make_rig(tmp: Path, certs: Path, source: str = "synthetic-arm:arm640sweep") -> Iterator[Rig]:
    with open_orlab(tmp, certs, write_settings(tmp / "settings.toml", tmp / "or1.mcap", source), DEPLOY) as lab:
        yield Rig(lab.lab, lab.dep, lab.logs, lab.certs)


@pytest.fixture
def rig(tmp_path: Path, certs: Path) -> Iterator[Rig]:
    with make_rig(tmp_path, certs) as r:
        yield r


def main(argv: Sequence[str] | None = None) -> int:
    return service_main("agent", agent_body, agent_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())

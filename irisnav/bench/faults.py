"""``irisnav bench faults``: how the pipeline survives faults, timed. Needs root (network namespaces).

1. The operating-room graph (deploy/or.toml) on three lab machines over mutual TLS, closed on the
   simulated arm (the camera renders what the arm's camera sees): a cable pulled for less and for
   more than the 1 s link lease, each vision stage and the arm frozen (SIGSTOP) past the lease,
   the router killed and started again.
2. The one-machine graph under the launcher (``irisnav up``) in a namespace: every service killed
   with SIGKILL in turn; the launcher restarts it (a restarted arm also needs an operator's enable).

For each fault, after it: when the arm stopped tracking (``held``; "-" when the arm's own states
were cut off with it), when the fault was seen (``lost``: the service's liveliness), when it was
repaired (``repair``: cable back, SIGCONT, restart); after the repair: when the service was seen
back (``alive``), when the first eye pose of a frame captured after the repair arrived (``poses``:
the pipeline is back) and when the arm tracked fresh poses again (``tracking``; the closed loop's
synthetic eye is not found in every frame, so this one also waits for a found one).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from irisnav.bench.stats import table, write_json
from irisnav.tools.netns import NetLab, NetnsError, check_can_build
from irisnav.tools.orlab import LabError, OrLab, Watcher, make_certs, open_orlab, write_settings
from irisnav.tools.procs import child_processes

VISION = ("router", "detect", "fit", "pose", "recorder")
ONE_MACHINE = ("recorder", "capture", "detect", "fit", "pose", "arm", "router")
LOCAL_ROUTER = "tcp/127.0.0.1:7447"  # inside the one-machine lab's namespace
LOCAL_BUS = ["--mode", "peer", "--connect", LOCAL_ROUTER]  # a peer waits for a router not up yet
WAIT_S = 30.0


@dataclass
class Outage:
    """One fault as the lab saw it: times in ns on the lab's one clock (None: not seen)."""

    fault: str
    t_fault: int
    t_repair: int
    held: int | None = None  # first arm state after the fault that is not tracking
    lost: int | None = None  # the service's liveliness gone
    alive: int | None = None  # ... and back, after the repair
    poses: int | None = None  # first eye pose of a frame captured after the repair: the pipeline is back
    tracking: int | None = None  # first arm state tracking fresh poses after the repair

    def ms(self, event: str) -> float | None:
        """``held`` / ``lost`` / ``repair`` in ms after the fault; the others after the repair."""
        t = self.t_repair if event == "repair" else getattr(self, event)
        if t is None:
            return None
        return (t - (self.t_fault if event in ("held", "lost", "repair") else self.t_repair)) / 1e6

    def must(self, event: str) -> float:
        """:meth:`ms`, for an event that must have been seen."""
        v = self.ms(event)
        if v is None:
            raise LabError(f"{self.fault}: no {event} was seen")
        return v

    def row(self) -> list[Any]:
        return [self.fault, *("-" if (v := self.ms(e)) is None else round(v) for e in EVENTS)]


EVENTS = ("held", "lost", "repair", "alive", "poses", "tracking")


def _held(w: Watcher, after_ns: int, before_ns: int) -> int | None:
    """The first arm state in [after, before) that is not tracking: None if none arrived (the
    states a cut-off or frozen arm publishes are lost with its session)."""
    return next((s["stamp_ns"] for s in w.arm(after_ns) if s["mode"] != "tracking" and s["stamp_ns"] < before_ns),
                None)


def _finish(w: Watcher, o: Outage, service: str | None, timeout_s: float) -> Outage:
    """Wait for fresh poses and tracking after the repair; if ``service`` lost its liveliness, also
    for its return."""
    o.poses = w.pose(o.t_repair, timeout_s, f"a fresh eye pose after: {o.fault}")["t_ns"]
    o.tracking = w.tracking(o.t_repair, timeout_s, f"tracking after: {o.fault}")["stamp_ns"]
    o.held = _held(w, o.t_fault, o.t_repair)
    if service is not None:
        o.lost = next((e["t_ns"] for e in w.events("lost", o.t_fault) if e["service"] == service), None)
        if o.lost is not None:
            o.alive = w.first("alive", service, o.lost, timeout_s)["t_ns"]
    return o


def pull_cable(lab: NetLab, w: Watcher, machine: str, seconds: float, service: str | None = None,
               timeout_s: float = WAIT_S) -> Outage:
    """Link ``machine`` down for ``seconds``, then up; ``service`` (on it) is watched for liveliness."""
    w.tracking(time.time_ns(), timeout_s, "tracking before the cut")
    t_fault = time.time_ns()
    lab.link(machine, up=False)
    time.sleep(seconds)
    t_repair = time.time_ns()
    lab.link(machine, up=True)
    return _finish(w, Outage(f"cable of {machine} out {seconds:g} s", t_fault, t_repair), service, timeout_s)


def freeze(w: Watcher, service: str, pid: int, seconds: float, during: Callable[[], object] | None = None,
           timeout_s: float = WAIT_S) -> Outage:
    """SIGSTOP ``pid`` for ``seconds`` (longer than the lease, so that it is noticed), then call
    ``during`` (it is still frozen), then SIGCONT."""
    w.tracking(time.time_ns(), timeout_s, f"tracking before freezing {service}")
    t_fault = time.time_ns()
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
        if during is not None:
            during()
    finally:
        t_repair = time.time_ns()
        os.kill(pid, signal.SIGCONT)
    return _finish(w, Outage(f"SIGSTOP {service} {seconds:g} s", t_fault, t_repair), service, timeout_s)


def restart(w: Watcher, service: str, proc: subprocess.Popen[bytes], start: Callable[[], object],
            timeout_s: float = WAIT_S) -> Outage:
    """SIGKILL a process we started and start it again at once (what systemd does, less its 1 s)."""
    w.tracking(time.time_ns(), timeout_s, f"tracking before restarting {service}")
    t_fault = time.time_ns()
    proc.kill()
    proc.wait(10)
    t_repair = time.time_ns()
    start()
    return _finish(w, Outage(f"kill -9 {service}, started again", t_fault, t_repair), service, timeout_s)


def kill_supervised(w: Watcher, service: str, launcher_pid: int, after_restart: Callable[[], object] | None = None,
                    timeout_s: float = WAIT_S) -> Outage:
    """SIGKILL a service the launcher runs; the repair is the launcher's restart (its liveliness back)."""
    w.tracking(time.time_ns(), timeout_s, f"tracking before killing {service}")
    pid = launcher_children(launcher_pid)[service]
    t_fault = time.time_ns()
    os.kill(pid, signal.SIGKILL)
    t_repair = w.first("alive", service, t_fault, timeout_s)["t_ns"]  # restarted: its liveliness is back
    if after_restart is not None:
        after_restart()
    return _finish(w, Outage(f"kill -9 {service} (launcher restarts)", t_fault, t_repair), service, timeout_s)


def launcher_children(ppid: int) -> dict[str, int]:
    """The live children of the launcher ``ppid`` by service name (their ``--name``)."""
    return {args[args.index("--name") + 1]: pid for pid, args in child_processes(ppid).items() if "--name" in args}


def one_machine_graph(tmp: Path) -> Path:
    """The launcher graph of every service on one machine (the closed loop, the simulated arm)."""
    settings = write_settings(tmp / "settings.toml", tmp / "local.mcap")
    procs: list[tuple[str, str, list[str]]] = [(n, f"services.{n}", []) for n in ("arm", "detect", "fit", "pose",
                                                                                  "recorder")]
    procs.append(("capture", "services.capture", [a for s in ("detect", "fit", "pose", "arm")
                                                  for a in ("--wait-alive", s)]))
    text = f'cell = "or1"\ncamera = "cam0"\nrouter = "{LOCAL_ROUTER}"\nlease_ms = 1000\nstartup_timeout_s = 90\n'
    for name, module, extra in procs:
        args = ", ".join(f'"{a}"' for a in ["-m", module, "--config", str(settings), *extra])
        text += f'\n[[process]]\nname = "{name}"\nargs = [{args}]\n'
    path = tmp / "one-machine.toml"
    path.write_text(text)
    return path


def local_operator(lab: NetLab, machine: str, command: str) -> subprocess.CompletedProcess[str]:
    """``irisnav status --enable|--disable|--estop`` on the one-machine lab (no TLS there)."""
    return subprocess.run(["ip", "netns", "exec", lab.machines[machine].ns, sys.executable, "-m", "irisnav", "status",
                           f"--{command}", "--operator", "bench", "--window", "0.1", *LOCAL_BUS],
                          capture_output=True, text=True, timeout=60)


@contextmanager
def launched_graph(tmp: Path) -> Iterator[tuple[NetLab, subprocess.Popen[bytes], Watcher]]:
    """The one-machine graph under ``irisnav up`` in a namespace, the arm enabled and tracking."""
    with NetLab() as lab:
        lab.add("or-pc")
        up = lab.spawn("or-pc", ["-m", "irisnav", "up", str(one_machine_graph(tmp)), "--log-dir", str(tmp / "logs")],
                       tmp / "up.log")
        events = tmp / "status.jsonl"
        w = Watcher(lab.spawn("or-pc", ["-m", "irisnav", "status", "--watch", "--window", "1", "--events",
                                        str(events), *LOCAL_BUS], tmp / "status.log"), events)
        w.wait(lambda: set(ONE_MACHINE) <= w.alive(), 90, "the one-machine graph up")
        enable(lambda: local_operator(lab, "or-pc", "enable"))
        try:
            yield lab, up, w
        finally:
            if up.poll() is None:
                up.send_signal(signal.SIGTERM)
                up.wait(30)


def enable(command: Callable[[], subprocess.CompletedProcess[str]]) -> None:
    r = command()
    if r.returncode != 0 or "arm confirmed enable" not in r.stdout:
        raise LabError(f"the arm did not confirm the operator's enable: {r.stdout} {r.stderr}")


@contextmanager
def three_machines(tmp: Path) -> Iterator[tuple[OrLab, Watcher]]:
    """deploy/or.toml on the lab's machines over mutual TLS, enabled and tracking the closed loop."""
    certs = make_certs(tmp / "tls")
    with open_orlab(tmp, certs, write_settings(tmp / "settings.toml", tmp / "or1.mcap")) as lab:
        for name in (*VISION, "arm"):
            lab.start(name)
        w = lab.watch()
        w.wait(lambda: {*VISION, "arm"} <= w.alive(), 60, "the vision and robot PCs' services alive")
        enable(lambda: lab.operator("enable"))
        lab.start("capture")
        w.tracking(time.time_ns(), 60, "the arm tracking the eye")
        yield lab, w


def run_three_machines(tmp: Path) -> list[Outage]:
    with three_machines(tmp) as (lab, w):
        out = [pull_cable(lab.lab, w, "robot-pc", 0.6, "arm"),
               pull_cable(lab.lab, w, "robot-pc", 3.0, "arm"),
               pull_cable(lab.lab, w, "camera-pc", 2.0, "capture")]
        for name in ("capture", "detect", "fit", "pose", "arm"):
            out.append(freeze(w, name, lab.procs[name].pid, 2.0))
        out.append(restart(w, "router", lab.procs["router"], lambda: lab.start("router")))
    return out


def run_one_machine(tmp: Path) -> list[Outage]:
    with launched_graph(tmp) as (lab, up, w):
        return [kill_supervised(w, name, up.pid, (lambda: enable(lambda: local_operator(lab, "or-pc", "enable")))
                                if name == "arm" else None) for name in ONE_MACHINE]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="irisnav bench faults", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", default=None, metavar="OUT")
    p.add_argument("--keep", default=None, metavar="DIR", help="keep the processes' logs in DIR")
    args = p.parse_args(argv)
    try:
        check_can_build()
    except NetnsError as exc:
        print(f"irisnav bench faults: {exc}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="irisnav-faults-") as scratch:
        base = Path(args.keep or scratch)
        (base / "or").mkdir(parents=True, exist_ok=True)
        (base / "local").mkdir(parents=True, exist_ok=True)
        try:
            three = run_three_machines(base / "or")
            one = run_one_machine(base / "local")
        except LabError as exc:
            print(f"irisnav bench faults: {exc} (logs in {base if args.keep else 'a deleted folder: use --keep'})",
                  file=sys.stderr)
            return 1
    header = ["fault", "held ms", "lost ms", "repair ms", "alive ms", "poses ms", "tracking ms"]
    note = "(held, lost, repair: ms after the fault; alive, poses, tracking: ms after the repair)"
    print(table(f"faults: three machines over mutual TLS {note}", header, [o.row() for o in three]))
    print()
    print(table(f"faults: one machine under the launcher; the repair is its restart {note}", header,
                [o.row() for o in one]))
    figures = {kind: [dict(asdict(o), **{f"{e}_ms": o.ms(e) for e in EVENTS})
                      for o in outages] for kind, outages in (("three_machines", three), ("one_machine", one))}
    write_json(args.json, figures)
    return 0

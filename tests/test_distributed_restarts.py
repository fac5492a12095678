"""kill -9 of every service of the one-machine graph, under `irisnav up` (the launcher) in a namespace
of its own: each is restarted; the arm holds still while a stage of its input chain is missing and
tracks again on fresh poses; a restarted arm comes back disabled and moves only after an enable."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Iterator

import numpy as np
import pytest

from irisnav.bench.faults import ONE_MACHINE, enable, launched_graph, launcher_children, local_operator
from irisnav.tools.netns import NetLab
from irisnav.tools.orlab import Watcher
from tests.netns import ensure_tools

Launched = tuple[NetLab, subprocess.Popen[bytes], Watcher]


@pytest.fixture(scope="module")
def launched(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Launched]:
    ensure_tools()
    with launched_graph(tmp_path_factory.mktemp("restarts")) as (lab, up, w):
        yield lab, up, w
        up.send_signal(signal.SIGTERM)
        assert up.wait(30) == 0, "the launcher stops cleanly"
        assert not launcher_children(up.pid), "and every service with it"


def _ms(a_ns: int, b_ns: int) -> float:
    return (b_ns - a_ns) / 1e6


@pytest.mark.parametrize("stage", ONE_MACHINE)
def test_kill_9_of_a_service_is_restarted_and_the_arm_holds_meanwhile(stage: str, launched: Launched) -> None:
    lab, up, w = launched
    w.tracking(time.time_ns(), 30, f"tracking before killing {stage}")
    pid = launcher_children(up.pid)[stage]
    t_kill = time.time_ns()
    os.kill(pid, signal.SIGKILL)
    lost = w.first("lost", stage, t_kill, 10)
    alive = w.first("alive", stage, t_kill, 30)
    assert launcher_children(up.pid).get(stage) not in (None, pid), "the launcher started a new process"
    outage = [s for s in w.arm(t_kill) if s["stamp_ns"] < alive["t_ns"]]
    if stage in ("capture", "detect", "fit", "pose"):
        # no fresh poses while the chain is broken: after the stale-pose timeout the arm holds still
        held = [s for s in outage if s["stamp_ns"] > t_kill + 400_000_000]
        assert held and all(s["mode"] == "holding" for s in held), [s["mode"] for s in held]
        assert np.ptp(np.array([s["tcp_mm"] for s in held]), axis=0).max() < 0.5
    if stage == "arm":
        w.wait(lambda: w.arm(alive["t_ns"]), 10, "the new arm's state")
        time.sleep(1.0)
        idle = w.arm(alive["t_ns"])
        assert all(not s["enabled"] and s["mode"] == "disabled" for s in idle), "a restarted arm starts disabled"
        assert np.ptp(np.array([s["tcp_mm"] for s in idle]), axis=0).max() < 1e-6
        enable(lambda: local_operator(lab, "or-pc", "enable"))
    back = w.tracking(alive["t_ns"], 30, f"tracking after {stage} restarted")
    print(f"\nkill -9 {stage}: lost after {_ms(t_kill, lost['t_ns']):.0f} ms, restarted (alive) after "
          f"{_ms(t_kill, alive['t_ns']):.0f} ms, tracking {_ms(t_kill, back['stamp_ns']):.0f} ms after the kill")
    assert _ms(t_kill, lost["t_ns"]) < 1500.0, "a killed process' liveliness goes at once (its link closes)"
    assert _ms(t_kill, alive["t_ns"]) < 20000.0

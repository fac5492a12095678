"""Faults across machines, with the arm on the robot PC fed by pose's eye poses over mutual TLS:
a pulled cable (shorter and longer than the link lease), a restarted router, a frozen service.
Times are measured on the arm's own state stamps (one kernel clock in the lab) and printed."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from irisnav.bench.faults import freeze, pull_cable, restart
from irisnav.tools.orlab import Watcher
from tests.netns import Rig, certs, make_rig  # noqa: F401

STALE_MS = 150.0  # services/arm/config.py stale_ms
CONTROL_HZ = 125.0


@pytest.fixture(scope="module")
def arm_rig(tmp_path_factory: pytest.TempPathFactory, certs: Any) -> Iterator[tuple[Rig, Watcher]]:  # noqa: F811
    with make_rig(tmp_path_factory.mktemp("faults"), certs, source="pattern:64x48") as rig:
        rig.start("router")
        rig.start("arm")
        w = rig.watch()
        w.wait(lambda: {"router", "arm"} <= w.alive(), 30, "router and arm alive")
        r = rig.operator("enable")
        assert r.returncode == 0, r.stdout + r.stderr
        rig.publish("vision-pc", "pose", "eyes", 600.0)  # for the whole module; stopped with the lab
        yield rig, w


def _servo(h: dict[str, Any]) -> int:
    return int(h["counters"].get("commands.servo", 0))


def test_a_short_cut_stops_the_arm_within_its_timeout_and_tracking_resumes(arm_rig: tuple[Rig, Watcher]) -> None:
    rig, w = arm_rig
    # shorter than the 1 s lease: the sessions survive and the arm's states arrive, late
    o = pull_cable(rig.lab, w, "robot-pc", 0.6, "arm")
    assert o.held is not None, "no state showed the arm stopping while its poses were cut off"
    print(f"\nshort cut: arm held {o.must('held'):.0f} ms after the cable was pulled; tracking "
          f"{o.must('tracking'):.0f} ms after it was back")
    assert o.must("held") <= STALE_MS + 250.0, "the arm stops within its stale-pose timeout (+ a pose period, ticks)"
    held = [s for s in w.arm(o.held) if s["stamp_ns"] < (o.tracking or 0)]
    assert all(s["mode"] == "holding" for s in held)
    still = [s for s in held if s["stamp_ns"] > o.held + 100_000_000]
    assert len(still) >= 5 and np.ptp(np.array([s["tcp_mm"] for s in still]), axis=0).max() < 0.5
    assert o.lost is None and o.must("tracking") < 3000.0


def test_a_long_cut_drops_the_sessions_and_the_arm_holds_until_it_is_back(arm_rig: tuple[Rig, Watcher]) -> None:
    rig, w = arm_rig
    o = pull_cable(rig.lab, w, "robot-pc", 3.0, "arm")
    print(f"\nlong cut: arm reported lost {o.must('lost'):.0f} ms after the cut; back {o.must('alive'):.0f} ms "
          f"and tracking {o.must('tracking'):.0f} ms after the cable was back")
    lost_ms, alive_ms = o.ms("lost"), o.ms("alive")
    assert lost_ms is not None and lost_ms < 3000.0, "the 1 s lease notices a dead link"
    assert alive_ms is not None and alive_ms < 5000.0 and o.must("tracking") < 5000.0
    # The arm's states during the cut are lost with its session; its servo-command counter is not.
    # Between the last health report before the cut and the first after tracking resumed, it may
    # only have servoed while tracking: up to the cut (+ the stale-pose timeout) and after the resume.
    assert o.tracking is not None
    h0 = [h for h in w.health("arm") if h["stamp_ns"] < o.t_fault][-1]
    h1 = w.wait(lambda: [h for h in w.health("arm") if h["stamp_ns"] > o.tracking], 5, "health")[0]
    moving_s = (o.t_fault - h0["stamp_ns"] + (h1["stamp_ns"] - o.tracking)) / 1e9 + (STALE_MS + 100.0) / 1e3
    servoed = _servo(h1) - _servo(h0)
    print(f"long cut: {servoed} servo commands while tracking could account for {moving_s * CONTROL_HZ:.0f}")
    assert servoed <= moving_s * CONTROL_HZ * 1.1 + 10, "the arm kept servoing while its poses were cut off"


def test_a_restarted_router_brings_tracking_back_within_3_s(arm_rig: tuple[Rig, Watcher]) -> None:
    rig, w = arm_rig
    o = restart(w, "router", rig.procs["router"], lambda: rig.start("router"))
    back_ms = ((o.tracking or 0) - o.t_fault) / 1e6
    print(f"\nrouter kill -9 and restart: tracking again {back_ms:.0f} ms after the kill")
    assert back_ms < 3000.0


def test_a_frozen_service_is_reported_by_status_and_comes_back(arm_rig: tuple[Rig, Watcher]) -> None:
    rig, w = arm_rig
    m = rig.lab.machines["camera-pc"]
    status = ["ip", "netns", "exec", m.ns, sys.executable, "-m", "irisnav", "status", "--expect", "arm", "--expect",
              "router", "--window", "1.2", *rig.client_args("operator", "camera-pc")]
    snaps: list[subprocess.CompletedProcess[str]] = []
    o = freeze(w, "arm", rig.procs["arm"].pid, 1.5,
               during=lambda: snaps.append(subprocess.run(status, capture_output=True, text=True, timeout=60)))
    lost_ms = o.ms("lost")
    print(f"\nSIGSTOP arm: liveliness lost after {o.must('lost'):.0f} ms (lease 1000 ms); tracking "
          f"{o.must('tracking'):.0f} ms after SIGCONT")
    assert lost_ms is not None and 500.0 < lost_ms < 1800.0, "a frozen service is noticed at its lease, not at 10 s"
    snap = snaps[0]
    assert snap.returncode == 1, snap.stdout + snap.stderr
    rows = {ln.split()[0]: ln.split() for ln in snap.stdout.splitlines() if ln.split()[:1] in (["arm"], ["router"])}
    assert rows["arm"][1] == "MISSING" and rows["router"][1] == "alive" and "MISSING arm" in snap.stdout
    assert o.alive is not None and o.must("tracking") < 5000.0
    assert {"arm", "router"} <= w.alive()

"""The arm service as a real process (sim backend): nothing moves without an enable or with bad
messages; enabled, it moves within its speed limit; stale poses and an e-stop stop it."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from schemas import ArmEnable, ArmState, EyePose, Header
from services.common.topics import Keys
from tests.busutil import arm_service, put

KEYS = Keys()


def _pos(s: ArmState) -> np.ndarray:
    return np.array([s.tcp.position.x, s.tcp.position.y, s.tcp.position.z])


def _eye(seq: int) -> EyePose:
    n = np.array([0.05, 0.0, -1.0])
    n /= np.linalg.norm(n)
    return EyePose(header=Header(seq=seq, stamp_ns=time.time_ns()), tracked=True, center_mm=(8.0, 0.0, 215.0),
                   normal=(float(n[0]), float(n[1]), float(n[2])), confidence=0.95)


def _stream_eyes(s, seconds: float, seq0: int = 0) -> int:  # type: ignore[no-untyped-def]
    seq = seq0
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        put(s, KEYS.topic("eye"), _eye(seq))
        seq += 1
        time.sleep(1 / 30)
    return seq


def test_arm_process_is_bounded_by_enable_speed_staleness_and_estop(tmp_path: Path, procs: list) -> None:
    with arm_service(procs, tmp_path / "arm.log", KEYS) as (s, col):
        # 1. poses but no enable, plus garbage on every input: the arm must not move
        s.put(KEYS.topic("arm/enable"), b"\xff\x00junk", encoding="application/msgpack;irisnav.ArmEnable/1")
        s.put(KEYS.topic("eye"), b"\x00", encoding="application/msgpack;irisnav.EyePose/1")
        time.sleep(0.2)  # "eye" keeps only the newest sample: let the bad one be read first
        n0 = len(col.get("state"))
        seq = _stream_eyes(s, 1.0)
        held = [m for m in col.get("state")[n0:] if isinstance(m, ArmState)]
        assert held and all(m.limit == "not_enabled" and not m.enabled for m in held)
        assert np.ptp(np.stack([_pos(m) for m in held]), axis=0).max() < 1e-6, "moved without an enable"
        health = col.wait("health", lambda m: bool(m) and m[-1].counters.get("rejected.malformed", 0) >= 2)
        assert health[-1].counters["rejected.malformed"] >= 2

        # 2. enabled with fresh confident poses: it moves, within 50 mm/s
        put(s, KEYS.topic("arm/enable"), ArmEnable(header=Header(seq=0, stamp_ns=time.time_ns()), enable=True,
                                                  operator="test"))
        n1 = len(col.get("state"))
        seq = _stream_eyes(s, 1.5, seq)
        moving = [m for m in col.get("state")[n1:] if isinstance(m, ArmState)]
        pos = np.stack([_pos(m) for m in moving])
        t = np.array([m.header.stamp_ns for m in moving]) / 1e9
        assert np.linalg.norm(pos[-1] - pos[0]) > 5.0, "enabled arm did not follow the eye"
        # speed over 5-state windows (~200 ms): state stamps jitter by a few ms on a loaded machine
        w = 5
        speeds = np.linalg.norm(pos[w:] - pos[:-w], axis=1) / np.maximum(t[w:] - t[:-w], 1e-3)
        assert speeds.max() <= 50.0 * 1.1, f"TCP speed {speeds.max():.1f} mm/s exceeds the 50 mm/s limit"
        assert any(m.mode == "tracking" for m in moving)

        # 3. poses stop arriving: within the 150 ms timeout (+ margin) it holds still
        t_last = time.monotonic()
        time.sleep(0.6)
        after = [m for m in col.get("state") if isinstance(m, ArmState)
                 and m.header.stamp_ns / 1e9 > time.time() - (time.monotonic() - t_last) + 0.35]
        assert after and all(m.limit == "stale_pose" for m in after)
        assert np.ptp(np.stack([_pos(m) for m in after]), axis=0).max() < 0.5, "arm kept moving on stale data"

        # 4. e-stop latches: new poses do not move it
        put(s, KEYS.topic("arm/enable"), ArmEnable(header=Header(seq=1, stamp_ns=time.time_ns()), enable=False,
                                                  estop=True, operator="test"))
        time.sleep(0.2)
        n2 = len(col.get("state"))
        _stream_eyes(s, 0.7, seq)
        stopped = [m for m in col.get("state")[n2:] if isinstance(m, ArmState)]
        assert stopped and all(m.mode == "estop" for m in stopped)
        assert np.ptp(np.stack([_pos(m) for m in stopped]), axis=0).max() < 1e-3
    assert procs[0].poll() is None, "the arm service must survive bad messages"

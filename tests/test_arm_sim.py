"""The simulated UR5e: kinematics against published values, IK, limits, servo lag, refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.arm.backend import MotionRefused
from services.arm.sim import HOME_Q, JOINT_SPEED_MAX, SimUR5e, forward_kinematics, inverse_kinematics
from services.common.transforms import pose_delta, rpy_to_matrix, transform

DT = 1.0 / 125.0


def _sim() -> SimUR5e:
    sim = SimUR5e()
    sim.connect(1.0)
    return sim


def test_forward_kinematics_zero_pose_matches_ur5e_dh() -> None:
    # All joints at zero: the arm stretched along -x; flange at (a2+a3, -(d4+d6), d1-d5).
    T = forward_kinematics(np.zeros(6))
    assert np.allclose(T[:3, 3], [-817.2, -232.9, 62.8], atol=1e-9)
    # Shoulder at -90 deg: the arm points straight up; height d1 - a2 - a3 + d5.
    T_up = forward_kinematics(np.array([0.0, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0]))
    assert T_up[2, 3] == pytest.approx(162.5 + 425.0 + 392.2 + 99.7, abs=1e-9)


def test_inverse_kinematics_round_trip() -> None:
    rng = np.random.default_rng(7)
    home = np.array(HOME_Q)
    for _ in range(20):
        q = home + rng.uniform(-0.4, 0.4, size=6)
        T = forward_kinematics(q)
        sol = inverse_kinematics(T, home)
        assert sol is not None
        d, a = pose_delta(forward_kinematics(sol), T)
        assert d < 1e-3 and a < 1e-6


def test_unreachable_and_non_finite_poses_are_refused() -> None:
    sim = _sim()
    far = transform(np.eye(3), np.array([2000.0, 0.0, 0.0]))
    with pytest.raises(MotionRefused, match="unreachable"):
        sim.servo(far)
    with pytest.raises(MotionRefused, match="non-finite"):
        sim.servo(np.full((4, 4), np.nan))
    assert sim.servo_calls == 0


def test_servo_lag_then_settles() -> None:
    sim = _sim()
    start = sim.state().tcp
    goal = start.copy()
    goal[:3, 3] += [5.0, 0.0, 0.0]
    sim.servo(goal)
    sim.step(DT)
    first = pose_delta(start, sim.state().tcp)[0]
    assert 0.0 < first < 2.5  # lags: well under half-way after one tick
    for _ in range(int(0.5 / DT)):
        sim.step(DT)
    assert pose_delta(sim.state().tcp, goal)[0] < 0.01


def test_joint_speed_limit_holds_on_a_large_step() -> None:
    sim = _sim()
    goal = sim.state().tcp @ transform(rpy_to_matrix(0.0, 0.0, math.radians(90.0)), np.zeros(3))
    sim.servo(goal)  # wrist 3 must turn 90 deg
    q_prev = np.array(sim.state().joints)
    peak = np.zeros(6)
    for _ in range(int(1.5 / DT)):
        sim.step(DT)
        q = np.array(sim.state().joints)
        peak = np.maximum(peak, np.abs(q - q_prev) / DT)
        q_prev = q
    assert np.all(peak <= JOINT_SPEED_MAX + 1e-9)
    assert peak[5] == pytest.approx(JOINT_SPEED_MAX[5], rel=1e-6)  # it saturated
    assert pose_delta(sim.state().tcp, goal)[1] < 1e-5


def test_move_is_linear_at_the_requested_speed() -> None:
    sim = _sim()
    start = sim.state().tcp
    goal = start.copy()
    goal[:3, 3] += [0.0, 40.0, -20.0]
    sim.move(goal, speed_mm_s=40.0, accel_mm_s2=200.0)
    line = (goal[:3, 3] - start[:3, 3]) / np.linalg.norm(goal[:3, 3] - start[:3, 3])
    prev, peak, worst_off_line = start, 0.0, 0.0
    for _ in range(int(2.5 / DT)):
        sim.step(DT)
        T = sim.state().tcp
        peak = max(peak, pose_delta(prev, T)[0] / DT)
        rel = T[:3, 3] - start[:3, 3]
        worst_off_line = max(worst_off_line, float(np.linalg.norm(rel - np.dot(rel, line) * line)))
        prev = T
    assert peak <= 40.0 * 1.05
    assert worst_off_line < 0.05
    assert pose_delta(sim.state().tcp, goal)[0] < 0.01


@pytest.mark.parametrize("fault", ["protective", "emergency", "disconnect"])
def test_faults_halt_and_refuse_motion(fault: str) -> None:
    sim = _sim()
    goal = sim.state().tcp.copy()
    goal[:3, 3] += [30.0, 0.0, 0.0]
    sim.servo(goal)
    for _ in range(10):
        sim.step(DT)
    {"protective": sim.trigger_protective_stop, "emergency": sim.trigger_emergency_stop,
     "disconnect": sim.drop_connection}[fault]()
    with pytest.raises(MotionRefused):
        sim.servo(goal)
    with pytest.raises(MotionRefused):
        sim.move(goal, 10.0, 100.0)
    if fault != "disconnect":  # a stop halts the joints (decelerating), a lost link does not
        for _ in range(int(0.5 / DT)):
            sim.step(DT)
        before = sim.state().tcp
        for _ in range(int(0.5 / DT)):
            sim.step(DT)
        assert pose_delta(before, sim.state().tcp)[0] < 1e-9


def test_wall_clock_mode_follows_the_clock() -> None:
    now = [100.0]
    sim = SimUR5e(clock=lambda: now[0])
    sim.connect(1.0)
    goal = sim.state().tcp.copy()
    goal[:3, 3] += [2.0, 0.0, 0.0]
    sim.servo(goal)
    assert pose_delta(sim.state().tcp, goal)[0] == pytest.approx(2.0, abs=1e-9)  # no time passed
    now[0] += 0.5
    assert pose_delta(sim.state().tcp, goal)[0] < 0.01

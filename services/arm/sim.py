"""A simulated UR5e behind the backend interface: deterministic, stepped by the caller.

Kinematics are the published UR5e DH parameters (standard DH, base to flange; the TCP is the
flange). Inverse kinematics is damped least squares seeded from the current joints, with the
joint limits (+-2 pi, elbow +-pi). The joints follow the IK set point through a first-order servo
lag, then joint speed and acceleration limits. ``step(dt)`` advances time; with ``clock=`` given
(e.g. ``time.monotonic``) every call first catches up with that clock in fixed steps, for the demo.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from services.arm.backend import BackendState, MotionRefused
from services.arm.core import FloatArray, Limits, Motion, at_rest, limit_step
from services.common.transforms import matrix_to_rotvec, pose_delta

# UR5e standard DH (Universal Robots' published values), in mm and rad.
DH_A = np.array([0.0, -425.0, -392.2, 0.0, 0.0, 0.0])
DH_D = np.array([162.5, 0.0, 0.0, 133.3, 99.7, 99.6])
DH_ALPHA = np.array([math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0])
JOINT_LIMITS = np.array([2 * math.pi, 2 * math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi])
JOINT_SPEED_MAX = np.radians([180.0, 180.0, 180.0, 180.0, 180.0, 180.0])
# A camera pointing straight down, ~0.5 m in front of the base.
HOME_Q = (0.0, -math.radians(100.0), math.radians(110.0), -math.radians(100.0), -math.pi / 2, 0.0)


def _dh(a: float, d: float, alpha: float, theta: float) -> FloatArray:
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
                     [0.0, sa, ca, d], [0.0, 0.0, 0.0, 1.0]])


def forward_kinematics(q: FloatArray) -> FloatArray:
    """T_base_flange (mm) of joint angles ``q`` (rad)."""
    return _frames(q)[-1]


def _frames(q: FloatArray) -> list[FloatArray]:
    """The base, then each joint's frame in the base (the last is the flange: :func:`forward_kinematics`)."""
    frames = [np.eye(4)]
    for i in range(6):
        frames.append(frames[-1] @ _dh(DH_A[i], DH_D[i], DH_ALPHA[i], float(q[i])))
    return frames


def _jacobian_of(frames: list[FloatArray]) -> FloatArray:
    Z = np.array([f[:3, 2] for f in frames[:6]])  # joint axes (rows)
    D = frames[-1][:3, 3] - np.array([f[:3, 3] for f in frames[:6]])  # joint origin -> flange
    J = np.empty((6, 6))
    # z x d, written out (np.cross costs more than the rest of an IK step on 3-vectors)
    J[0] = Z[:, 1] * D[:, 2] - Z[:, 2] * D[:, 1]
    J[1] = Z[:, 2] * D[:, 0] - Z[:, 0] * D[:, 2]
    J[2] = Z[:, 0] * D[:, 1] - Z[:, 1] * D[:, 0]
    J[3:] = Z.T
    return J


def jacobian(q: FloatArray) -> FloatArray:
    """Geometric Jacobian (6x6): rows 0-2 linear (mm/rad), rows 3-5 angular, base frame."""
    return _jacobian_of(_frames(q))


def inverse_kinematics(target: FloatArray, seed: FloatArray, iterations: int = 60,
                       tol_mm: float = 1e-4, tol_rad: float = 1e-7) -> FloatArray | None:
    """Joint angles reaching ``target`` nearest the seed's branch, within the joint limits, or None."""
    q = np.array(seed, dtype=np.float64)
    w = 100.0  # mm per radian: balances position and orientation error
    for _ in range(iterations):
        frames = _frames(q)
        T = frames[-1]
        e_p = target[:3, 3] - T[:3, 3]
        e_r = matrix_to_rotvec(target[:3, :3] @ T[:3, :3].T)
        if np.linalg.norm(e_p) < tol_mm and np.linalg.norm(e_r) < tol_rad:
            return q if bool(np.all(np.abs(q) <= JOINT_LIMITS)) else None
        J = _jacobian_of(frames)
        J[3:] *= w
        e = np.concatenate([e_p, w * e_r])
        lam2 = 1e-4 * (1.0 + float(e @ e))
        q = q + J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), e)
    return None


def _joint_follow(q: FloatArray, qd: FloatArray, goal: FloatArray, v_max: FloatArray, a_max: float,
                  dt: float) -> tuple[FloatArray, FloatArray]:
    """Per joint: move towards ``goal`` with speed and acceleration limits, without overshoot."""
    err = goal - q
    dist = np.abs(err)
    speed = np.minimum(np.minimum(v_max, np.sqrt(2.0 * a_max * dist)), dist / dt)
    qd_des = np.sign(err) * speed
    qd_new = np.clip(qd + np.clip(qd_des - qd, -a_max * dt, a_max * dt), -v_max, v_max)
    return q + qd_new * dt, qd_new


class SimUR5e:
    """A simulated UR5e. Not thread-safe: one caller steps and commands it."""

    def __init__(
        self,
        q0: tuple[float, ...] = HOME_Q,
        servo_tau_s: float = 0.03,
        joint_accel_max: float = 15.0,
        move_rot_limits: tuple[float, float] = (math.radians(20.0), math.radians(40.0)),
        dt_s: float = 1.0 / 125.0,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self.q = np.array(q0, dtype=np.float64)
        if not np.all(np.abs(self.q) <= JOINT_LIMITS):
            raise ValueError(f"q0={q0} is outside the joint limits")
        self.qd = np.zeros(6)
        self.q_ref = self.q.copy()  # IK set point
        self.q_lag = self.q.copy()  # set point after the servo lag
        self.servo_tau_s = servo_tau_s
        self.joint_accel_max = joint_accel_max
        self.move_rot_limits = move_rot_limits
        self.dt_s = dt_s
        self._clock = clock
        self._t_s = clock() if clock is not None else 0.0
        self._move: tuple[Motion, FloatArray, Limits] | None = None
        self.connected = False
        self.protective_stop = False
        self.emergency_stop = False
        self.servo_calls = 0
        self.move_calls = 0
        self.stop_calls = 0

    # ---- fault injection (tests, demo) ------------------------------------------------------
    def trigger_protective_stop(self) -> None:
        self.protective_stop = True
        self._halt()

    def trigger_emergency_stop(self) -> None:
        self.emergency_stop = True
        self._halt()

    def clear_stops(self) -> None:
        self.protective_stop = self.emergency_stop = False

    def drop_connection(self) -> None:
        self.connected = False

    # ---- the backend interface ----------------------------------------------------------------
    def connect(self, timeout_s: float) -> None:
        self.connected = True

    def state(self) -> BackendState:
        self._sync()
        return BackendState(tcp=forward_kinematics(self.q), joints=tuple(float(x) for x in self.q),
                            connected=self.connected, protective_stop=self.protective_stop,
                            emergency_stop=self.emergency_stop)

    def servo(self, tcp: FloatArray) -> None:
        self._sync()
        self._check_can_move()
        q = self._solve(tcp)
        self._move = None
        self.q_ref = q
        self.servo_calls += 1

    def move(self, tcp: FloatArray, speed_mm_s: float, accel_mm_s2: float, w_max_rad_s: float | None = None,
             alpha_max_rad_s2: float | None = None) -> None:
        self._sync()
        self._check_can_move()
        self._solve(tcp)  # refuse an unreachable goal up front
        w, alpha = self.move_rot_limits
        w = w if w_max_rad_s is None else min(w, w_max_rad_s)
        alpha = alpha if alpha_max_rad_s2 is None else min(alpha, alpha_max_rad_s2)
        self._move = (at_rest(forward_kinematics(self.q_ref)), tcp.copy(), Limits(speed_mm_s, w, accel_mm_s2, alpha))
        self.move_calls += 1

    def stop(self) -> None:
        self._sync()
        self._halt()
        self.stop_calls += 1

    def close(self) -> None:
        self.connected = False

    # ---- time ---------------------------------------------------------------------------------
    def step(self, dt_s: float) -> None:
        """Advance the simulation by ``dt_s`` seconds."""
        if self._move is not None:
            motion, goal, lim = self._move
            motion = limit_step(motion, goal, lim, dt_s)
            q = inverse_kinematics(motion.pose, self.q_ref)
            if q is None:
                self._halt()
            else:
                self.q_ref = q
                dist, ang = pose_delta(motion.pose, goal)
                self._move = None if dist < 1e-3 and ang < 1e-6 else (motion, goal, lim)
        alpha = 1.0 - math.exp(-dt_s / self.servo_tau_s)
        self.q_lag = self.q_lag + alpha * (self.q_ref - self.q_lag)
        self.q, self.qd = _joint_follow(self.q, self.qd, self.q_lag, JOINT_SPEED_MAX, self.joint_accel_max, dt_s)
        self._t_s += dt_s

    def _sync(self) -> None:
        if self._clock is None:
            return
        now = self._clock()
        steps = min(int((now - self._t_s) / self.dt_s), int(1.0 / self.dt_s))
        for _ in range(steps):
            self.step(self.dt_s)
        if now - self._t_s > self.dt_s:  # fell more than a second behind: drop the backlog
            self._t_s = now

    def _halt(self) -> None:
        self._move = None
        self.q_ref = self.q.copy()
        self.q_lag = self.q.copy()

    def _check_can_move(self) -> None:
        why = BackendState(tcp=np.eye(4), connected=self.connected, protective_stop=self.protective_stop,
                           emergency_stop=self.emergency_stop).limit
        if why:
            raise MotionRefused(f"sim: motion refused ({why})")

    def _solve(self, tcp: FloatArray) -> FloatArray:
        if not np.all(np.isfinite(tcp)):
            raise MotionRefused("sim: motion refused (non-finite pose)")
        q = inverse_kinematics(tcp, self.q_ref)
        if q is None:
            raise MotionRefused("sim: motion refused (pose unreachable within the joint limits)")
        return q

"""The emulated UR10's mechanics: nominal DH kinematics, Pinocchio joint moments, and the joint motion
(servoj tracking, movej trapezoid, stopj, protective braking, freedrive) stepped at the controller rate."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

UR10_VEL = np.array([2.16, 2.16, 3.15, 3.2, 3.2, 3.2])  # rad/s
UR10_LOWER = np.full(6, -2 * np.pi)
UR10_LOWER[2] = -np.pi
UR10_UPPER = -UR10_LOWER
# nominal UR10 (CB3) DH parameters, controller base frame
DH_D = np.array([0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922])
DH_A = np.array([0.0, -0.612, -0.5723, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
PROTECTIVE_DECEL = 15.0  # rad/s^2 on the leading axis
HOME_Q = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
TORQUE_CONSTANT = np.array([13.2, 13.2, 9.3, 4.6, 4.6, 4.6])  # N m per A at the output (rough, for actual_current)


def ur10_fk(q: np.ndarray) -> np.ndarray:
    """Flange pose in the controller's base frame (4x4) from the nominal DH parameters."""
    T = np.eye(4)
    for i in range(6):
        ct, st = np.cos(q[i]), np.sin(q[i])
        ca, sa = np.cos(DH_ALPHA[i]), np.sin(DH_ALPHA[i])
        T = T @ np.array([[ct, -st * ca, st * sa, DH_A[i] * ct], [st, ct * ca, -ct * sa, DH_A[i] * st],
                          [0.0, sa, ca, DH_D[i]], [0.0, 0.0, 0.0, 1.0]])
    return T


def pose_vector(T: np.ndarray) -> list[float]:
    """A UR pose [x, y, z, rx, ry, rz] (axis-angle) from a 4x4 transform."""
    return [*T[:3, 3].tolist(), *Rotation.from_matrix(T[:3, :3]).as_rotvec().tolist()]


class _Dynamics:
    """Joint moments by Pinocchio RNEA on example-robot-data's UR10 (loaded once per process)."""

    _lock = threading.Lock()
    _model: Any = None

    def __init__(self) -> None:
        import pinocchio as pin  # imported here: the emulator is a test/dev tool

        with _Dynamics._lock:
            if _Dynamics._model is None:
                import example_robot_data as erd

                _Dynamics._model = erd.load("ur10").model
        self.pin = pin
        self.model = _Dynamics._model
        self.data = self.model.createData()

    def moments(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        return np.array(self.pin.rnea(self.model, self.data, q, qd, qdd))


# ------------------------------------------------------------------------------------ kinematic UR10


class Ur10Model:
    """The joints of the emulated arm; ``step(dt)`` advances the active motion by one controller period."""

    def __init__(self, q0: np.ndarray) -> None:
        self.q = np.array(q0, dtype=float)
        self.qd = np.zeros(6)
        self.qdd = np.zeros(6)
        self.mode = "idle"  # idle | servo | movej | stopping | freedrive
        self.speed_fraction = 1.0
        self._servo_q = self.q.copy()
        self._servo_t = 0.002
        self._mj: tuple[np.ndarray, np.ndarray, float, float, float] | None = None  # q0, dq, D, a, v
        self._mj_target: np.ndarray | None = None
        self._mj_s = 0.0
        self._mj_v = 0.0
        self._stop_a = 4.0
        self._pushed: np.ndarray | None = None

    # commands (idempotent: a control loop re-issues them every cycle)
    def servo(self, q: np.ndarray, t: float) -> None:
        self._servo_q = np.clip(np.asarray(q, dtype=float), UR10_LOWER, UR10_UPPER)
        self._servo_t = max(float(t), 1e-4)
        self.mode = "servo"

    def movej(self, q: np.ndarray, a: float, v: float) -> None:
        q = np.clip(np.asarray(q, dtype=float), UR10_LOWER, UR10_UPPER)
        if self.mode == "movej" and self._mj_target is not None and np.allclose(q, self._mj_target, atol=1e-9):
            return
        dq = q - self.q
        D = float(np.abs(dq).max())
        if D < 1e-9:
            return
        # the leading axis moves at v; no joint may exceed its own limit
        v = min(float(v), float(np.min(UR10_VEL * D / np.maximum(np.abs(dq), 1e-12))))
        self._mj = (self.q.copy(), dq, D, max(float(a), 1e-3), max(v, 1e-3))
        self._mj_target, self._mj_s, self._mj_v = q, 0.0, 0.0
        self.mode = "movej"

    def movej_done(self, q: np.ndarray) -> bool:
        return self.mode != "movej" and bool(np.allclose(self.q, q, atol=1e-6))

    def stop(self, a: float) -> None:
        if self.mode in ("servo", "movej"):
            self._stop_a = max(float(a), 1e-3)
            self.mode = "stopping"
        elif self.mode == "stopping":
            self._stop_a = max(self._stop_a, float(a))

    def brake(self, a: float) -> None:
        """Stop whatever motion is under way with deceleration ``a`` (a protective stop)."""
        if self.mode in ("servo", "movej", "stopping"):
            self._stop_a = max(float(a), 1e-3)
            self.mode = "stopping"

    def freedrive(self, on: bool) -> None:
        if on and self.mode != "freedrive":
            self.qd[:] = 0.0
            self.mode = "freedrive"
        elif not on and self.mode == "freedrive":
            self.mode = "idle"
            self.qd[:] = 0.0

    def push(self, q: np.ndarray) -> None:
        self._pushed = np.asarray(q, dtype=float).copy()

    # integration
    def step(self, dt: float) -> None:
        qd_prev = self.qd.copy()
        vmax = UR10_VEL * self.speed_fraction
        if self.mode == "servo":
            v = np.clip((self._servo_q - self.q) / max(self._servo_t, dt), -vmax, vmax)
            self.q = self.q + v * dt
            self.qd = v
        elif self.mode == "movej":
            assert self._mj is not None
            q0, dq, D, a, v = self._mj
            a, v = a * self.speed_fraction ** 2, v * self.speed_fraction
            remaining = D - self._mj_s
            # brake when the remaining distance is what decelerating from the current speed needs
            if self._mj_v * self._mj_v / (2 * a) >= remaining - 1e-12:
                self._mj_v = max(self._mj_v - a * dt, 0.0)
            else:
                self._mj_v = min(self._mj_v + a * dt, v)
            self._mj_s = min(self._mj_s + self._mj_v * dt, D)
            if self._mj_v <= 0.0 and D - self._mj_s < 1e-4 or self._mj_s >= D:
                self._mj_s = D
                self.mode = "idle"
            q_new = q0 + dq * (self._mj_s / D)
            self.qd = (q_new - self.q) / dt if self.mode == "movej" else np.zeros(6)
            self.q = q_new
        elif self.mode == "stopping":
            lead = float(np.abs(self.qd).max())
            if lead <= self._stop_a * dt:
                self.qd = np.zeros(6)
                self.mode = "idle"
            else:
                self.qd = self.qd * (1.0 - self._stop_a * dt / lead)  # all joints stop together
                self.q = self.q + self.qd * dt
        elif self.mode == "freedrive":
            if self._pushed is not None:
                q_new = np.clip(self._pushed, UR10_LOWER, UR10_UPPER)
                self._pushed = None
                self.qd = (q_new - self.q) / dt
                self.q = q_new
            else:
                self.qd = np.zeros(6)
        else:
            self.qd = np.zeros(6)
        self.qdd = (self.qd - qd_prev) / dt



def matrix_from_pose(p: Any) -> np.ndarray:
    """A 4x4 transform from a UR pose [x, y, z, rx, ry, rz] (axis-angle)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(p[3:6], dtype=float)).as_matrix()
    T[:3, 3] = np.asarray(p[:3], dtype=float)
    return T

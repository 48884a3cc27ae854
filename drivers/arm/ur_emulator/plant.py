"""The emulated UR10's mechanics: nominal DH kinematics, Pinocchio joint moments, and the joint motion
(servoj tracking, movej trapezoid, stopj, protective braking, freedrive) stepped at the controller rate."""

from __future__ import annotations

import math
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


_CA, _SA = np.cos(DH_ALPHA), np.sin(DH_ALPHA)


def ur10_fk(q: np.ndarray) -> np.ndarray:
    """Flange pose in the controller's base frame (4x4) from the nominal DH parameters."""
    T = np.eye(4)
    for i in range(6):
        ct, st = math.cos(q[i]), math.sin(q[i])
        ca, sa = _CA[i], _SA[i]
        T = T @ np.array([[ct, -st * ca, st * sa, DH_A[i] * ct], [st, ct * ca, -ct * sa, DH_A[i] * st],
                          [0.0, sa, ca, DH_D[i]], [0.0, 0.0, 0.0, 1.0]])
    return T


def pose_vector(T: np.ndarray) -> list[float]:
    """A UR pose [x, y, z, rx, ry, rz] (axis-angle) from a 4x4 transform.

    Computed directly (the control loop does this every 2 ms; scipy's Rotation costs ~10x more); near an
    angle of pi, where the skew part vanishes, scipy's robust conversion is used."""
    R = T[:3, :3]
    c = max(-1.0, min(1.0, (R[0, 0] + R[1, 1] + R[2, 2] - 1.0) * 0.5))
    angle = math.acos(c)
    if angle < 1e-9:
        rv = [0.0, 0.0, 0.0]
    elif angle > math.pi - 1e-4:
        rv = Rotation.from_matrix(R).as_rotvec().tolist()
    else:
        k = angle / (2.0 * math.sin(angle))
        rv = [k * (R[2, 1] - R[1, 2]), k * (R[0, 2] - R[2, 0]), k * (R[1, 0] - R[0, 1])]
    return [float(T[0, 3]), float(T[1, 3]), float(T[2, 3]), *rv]


class PoseCache:
    """The TCP pose of the last joint vector (an arm standing still costs no kinematics)."""

    def __init__(self) -> None:
        self._key: bytes | None = None
        self._tcp: bytes | None = None
        self._pose: tuple[float, ...] = ()

    def tcp_pose(self, q: np.ndarray, tcp_T: np.ndarray) -> tuple[float, ...]:
        key, tk = np.asarray(q, dtype=float).tobytes(), tcp_T.tobytes()
        if key != self._key or tk != self._tcp:
            self._key, self._tcp = key, tk
            self._pose = tuple(pose_vector(ur10_fk(q) @ tcp_T))
        return self._pose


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

    actual_tau: np.ndarray | None = None  # joint moments measured by a physical plant (SimPlant)

    @property
    def actual_q(self) -> np.ndarray:
        """The joints as measured (the kinematic model tracks its targets exactly)."""
        return self.q

    @property
    def actual_qd(self) -> np.ndarray:
        return self.qd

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


class SimPlant(Ur10Model):
    """The emulated controller driving the MuJoCo cell's UR10 (``--sim``): the motion generator above plans
    the joint targets (servoj tracking, movej profile, stopj) and the simulated arm's servo follows them
    through the physics; the actual joints, speeds and moments are the simulation's. In freedrive the sim
    arm is compliant and the generator follows what the physics (the simulated operator's hand) does.

    ``step`` advances the world by one controller period, so the world runs at the controller's clock."""

    def __init__(self, world: Any) -> None:
        self.world = world
        with world.lock:
            q0 = world.arm.q()
        super().__init__(q0)
        self._actual_q, self._actual_qd = q0.copy(), np.zeros(6)

    @property
    def actual_q(self) -> np.ndarray:
        return self._actual_q

    @property
    def actual_qd(self) -> np.ndarray:
        return self._actual_qd

    def freedrive(self, on: bool) -> None:
        super().freedrive(on)
        with self.world.lock:
            if self.world.arm.freedrive != on:
                self.world.arm.set_freedrive(on)

    def push(self, q: np.ndarray) -> None:
        raise RuntimeError("push(): the sim-backed arm is moved by forces in the world (the simulated operator)")

    def step(self, dt: float) -> None:
        w = self.world
        if self.mode == "freedrive":
            with w.lock:
                w.advance(dt)
                self.q, self.qd = w.arm.q(), w.arm.dq()
            self.qdd = np.zeros(6)
        else:
            super().step(dt)
            with w.lock:
                w.arm.set_target(self.q, self.qd, self.qdd)
                w.advance(dt)
        with w.lock:
            self._actual_q, self._actual_qd = w.arm.q(), w.arm.dq()
            self.actual_tau = w.arm.tau()


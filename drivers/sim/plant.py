"""The simulated UR10 joint controller: what the robot's own controller box does at 500 Hz.

Each physics step (between ``mj_step1`` and ``mj_step2``) it writes

* the position targets of the MuJoCo position actuators (stiff PD, implicit in the integrator), and
* a feed-forward joint torque into ``qfrc_applied``: the model's bias forces (gravity, Coriolis) of the arm,
  the gravity of the payload welded to the flange (tool + held part, like UR's ``set_payload``) and the
  inertial feed-forward ``M(q) ddq_target``; the velocity feed-forward ``kv * dq_target`` goes through the
  actuator target (``ctrl = q_t + kv/kp dq_t``) so that the motor torque limits clamp it.

With these the TCP follows a smooth servo stream within well under a millimetre. In freedrive the
position gains drop to zero, gravity and payload stay compensated and a little damping remains, so the
arm can be pushed around by external forces (the simulated operator's hand).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import mujoco
import numpy as np

from drivers.sim.scene import JOINT_NAMES, KP, KV

if TYPE_CHECKING:
    from drivers.sim.world import World

FREEDRIVE_DAMPING = np.array([8.0, 8.0, 4.0, 0.8, 0.8, 0.8])  # N m s / rad


class ArmServo:
    """Joint-level servo of the simulated arm."""

    def __init__(self, world: World) -> None:
        m = world.model
        self.world = world
        self.joint_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in JOINT_NAMES]
        self.qadr = np.array([m.jnt_qposadr[j] for j in self.joint_ids])
        self.dofadr = np.array([m.jnt_dofadr[j] for j in self.joint_ids])
        self.act_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"act_{j}") for j in JOINT_NAMES]
        self.flange_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "tool0")
        self.kp = np.array(KP)
        self.kv = np.array(KV)
        self.q_target = np.zeros(6)
        self.dq_target = np.zeros(6)
        self.ddq_target = np.zeros(6)
        self.freedrive = False
        self._jacp = np.zeros((3, m.nv))
        self._acc = np.zeros(m.nv)
        self._Macc = np.zeros(m.nv)

    # --------------------------------------------------------------------------------------------- state
    def q(self) -> np.ndarray:
        return self.world.data.qpos[self.qadr].copy()

    def dq(self) -> np.ndarray:
        return self.world.data.qvel[self.dofadr].copy()

    def tau(self) -> np.ndarray:
        """Joint torques the motors apply (actuator + feed-forward), N m."""
        d = self.world.data
        return d.actuator_force[self.act_ids] + d.qfrc_applied[self.dofadr]

    # ------------------------------------------------------------------------------------------ commands
    def set_target(self, q: np.ndarray, dq: np.ndarray | None = None, ddq: np.ndarray | None = None) -> None:
        self.q_target = np.asarray(q, dtype=float).copy()
        self.dq_target = np.zeros(6) if dq is None else np.asarray(dq, dtype=float).copy()
        self.ddq_target = np.zeros(6) if ddq is None else np.asarray(ddq, dtype=float).copy()

    def hold(self) -> None:
        """Servo to the current position with zero velocity."""
        self.set_target(self.q())

    def set_freedrive(self, on: bool) -> None:
        self.freedrive = bool(on)
        m = self.world.model
        for i, a in enumerate(self.act_ids):
            kp = 0.0 if on else self.kp[i]
            kv = FREEDRIVE_DAMPING[i] if on else self.kv[i]
            m.actuator_gainprm[a, 0] = kp
            m.actuator_biasprm[a, 1] = -kp
            m.actuator_biasprm[a, 2] = -kv
        if not on:
            self.hold()

    def teleport(self, q: np.ndarray) -> None:
        """Place the arm at ``q`` at rest (for tests and episode resets), targets included."""
        d = self.world.data
        d.qpos[self.qadr] = q
        d.qvel[self.dofadr] = 0.0
        self.set_target(q)

    # ---------------------------------------------------------------------------------------- controller
    def payload_bodies(self) -> list[int]:
        return self.world.tools.payload_bodies()

    def pre_step(self) -> None:
        """Write actuator targets and feed-forward torques (called after mj_step1)."""
        w = self.world
        m, d = w.model, w.data
        ff = d.qfrc_bias[self.dofadr].copy()
        g = m.opt.gravity
        for b in self.payload_bodies():
            mujoco.mj_jac(m, d, self._jacp, None, d.xipos[b], self.flange_body)
            ff += self._jacp[:, self.dofadr].T @ (-m.body_mass[b] * g)
        if self.freedrive:
            d.ctrl[self.act_ids] = 0.0
        else:
            # velocity feed-forward through the actuator (so it is clamped with the rest of the motor
            # torque): kp (q_t + kv/kp dq_t - q) - kv dq = kp (q_t - q) + kv (dq_t - dq)
            d.ctrl[self.act_ids] = self.q_target + (self.kv / self.kp) * self.dq_target
            if np.any(self.ddq_target):
                self._acc[:] = 0.0
                self._acc[self.dofadr] = self.ddq_target
                mujoco.mj_mulM(m, d, self._Macc, self._acc)
                ff += self._Macc[self.dofadr]
        d.qfrc_applied[self.dofadr] = ff

"""The UR10 in the shared MuJoCo world (``sim://ur10``).

Each physics step (a pre-step hook of the World, world lock held) turns the current command into joint
targets for :class:`drivers.sim.plant.ArmServo`: a trajectory spline sampled at the step's time, a servo
target extrapolated by its velocity for at most one controller period, or a braking ramp. The ``_send_*``
methods only set attributes (they never take the world lock), so commands from bus threads cannot
deadlock with the physics thread. The watchdog runs on simulated time.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline

from drivers.arm.base import Arm, ArmStateData
from drivers.arm.trajectory import BRAKE
from drivers.sim.hub import shared_world
from drivers.sim.world import World

STOP_DECEL = np.array([4.0, 4.0, 6.0, 8.0, 8.0, 8.0])  # rad/s^2, a category-2 stop
PROTECTIVE_DECEL = np.array([12.0, 12.0, 15.0, 20.0, 20.0, 20.0])  # rad/s^2
# The servo stream's acceleration (for the inertial feed-forward) is at most this, and only for as long as
# the stream is live: a pair of targets a physics step apart whose speeds differ (a tension controller
# slowing the nozzle) gave a backward difference of ~100 rad/s^2, and held through an 80 ms gap of the
# sender it threw the nozzle 20-45 mm off its path.
SERVO_MAX_ACC = PROTECTIVE_DECEL


class SimArm(Arm):
    address_form = "sim://ur10[?rate_hz=500|125&watchdog_s=0.1]"

    def __init__(self, address: Any, world: World | None = None, **kwargs: Any) -> None:
        super().__init__(address, **kwargs)
        self._world_arg = world
        self.world: World | None = None
        self._mode = "idle"
        self._spline: CubicSpline | None = None
        self._t0 = 0.0
        self._dur = 0.0
        self._servo_q = np.zeros(6)
        self._servo_dq = np.zeros(6)
        self._servo_t = 0.0
        self._servo_ddq = np.zeros(6)
        self._brake_q = np.zeros(6)
        self._brake_v = np.zeros(6)
        self._brake_a = STOP_DECEL
        self._pending_freedrive: bool | None = None
        self._stop_requested = False  # set by request_stop, applied by the next physics step
        self.watchdog_fired = 0

    # ------------------------------------------------------------------------------------- lifecycle
    def _connect(self) -> None:
        self.world = self._world_arg or shared_world()
        with self.world.lock:
            self.world.arm.hold()
            self._mode = "idle"
            self.world.add_pre_step(self._tick)

    def _close(self) -> None:
        assert self.world is not None
        with self.world.lock:
            self.world.remove_hook(self._tick)
            if self._mode != "freedrive":
                self.world.arm.hold()

    def _now(self) -> float:
        return self.world.time if self.world is not None else 0.0

    # ------------------------------------------------------------------------------------------ state
    def _read_state(self) -> ArmStateData:
        w = self.world
        assert w is not None
        with w.lock:
            T = w.cell.base_T_world @ w.tools.flange_pose()
            mode = {"trajectory": "moving", "braking": "moving", "servo": "moving", "goal": "moving"}.get(self._mode,
                                                                                                self._mode)
            if self._pending_freedrive is not None:  # commanded, applied at the next physics step
                mode = "freedrive" if self._pending_freedrive else "idle"
            return ArmStateData(q=w.arm.q(), dq=w.arm.dq(), tau=w.arm.tau(), tcp_pose=T, robot_mode=mode,
                                safety_mode="normal", speed_scaling=1.0, tool=w.tools.mounted, time_s=w.time)

    # --------------------------------------------------------------------------------------- commands
    def _send_trajectory(self, spline: CubicSpline, duration: float) -> None:
        self._spline, self._t0, self._dur = spline, self._now(), duration
        self._mode = "trajectory"

    def _send_servo(self, q: np.ndarray, dq: np.ndarray | None) -> None:
        now = self._now()
        period = now - self._servo_t
        streaming = self._mode == "servo" and 0.0 < period < 4.0 / self.features.rate_hz
        if dq is None:
            dq = (q - self._servo_q) / period if streaming else np.zeros(6)
        dq = np.asarray(dq, dtype=float)
        # acceleration of the stream (backward difference), for the inertial feed-forward
        ddq = (dq - self._servo_dq) / period if streaming else np.zeros(6)
        self._servo_ddq = np.clip(ddq, -SERVO_MAX_ACC, SERVO_MAX_ACC)
        self._servo_q, self._servo_dq, self._servo_t = q.copy(), dq.copy(), now
        self._mode = "servo"

    def _start_brake(self, decel: np.ndarray) -> None:
        w = self.world
        assert w is not None
        self._brake_q = w.arm.q_target.copy() if self._mode != "idle" else w.arm.q()
        self._brake_v = w.arm.dq_target.copy() if self._mode != "idle" else np.zeros(6)
        # a second stop while braking (stop(), then the latch's protective stop) never brakes more gently
        self._brake_a = np.maximum(decel, self._brake_a) if self._mode == "braking" else decel
        self._mode = "braking"

    def request_stop(self) -> None:
        """Brake at the protective stop's rate from the next physics step on. One attribute store, no lock:
        the physics thread may hold the world's lock step after step while it catches up with the wall
        clock, and a watchdog must not wait for it."""
        self._stop_requested = True

    def _start_goal(self) -> None:
        self._mode = "goal"

    def _send_stop(self) -> None:
        if self._mode in ("trajectory", "servo", "braking", "goal"):
            self._start_brake(STOP_DECEL)

    def _send_protective_stop(self) -> None:
        if self._mode in ("trajectory", "servo", "braking", "goal"):
            self._start_brake(PROTECTIVE_DECEL)

    def _send_reset_protective_stop(self) -> None:
        pass

    def _send_freedrive(self, on: bool) -> None:
        self._pending_freedrive = on

    # ------------------------------------------------------------------------------------ physics tick
    def _tick(self) -> None:
        w = self.world
        assert w is not None
        if self._pending_freedrive is not None:
            on, self._pending_freedrive = self._pending_freedrive, None
            w.arm.set_freedrive(on)
            self._mode = "freedrive" if on else "idle"
        if self._stop_requested:
            self._stop_requested = False
            self._send_protective_stop()
        if self._mode == "servo":
            self.watchdog_tick()
            if self._mode == "servo":
                # extrapolate the stream by at most one controller period (servoj-like lookahead)
                age = w.time - self._servo_t
                ahead = max(min(age, 1.0 / self.features.rate_hz), 0.0)
                a = self._servo_ddq if age < 4.0 / self.features.rate_hz else np.zeros(6)
                w.arm.set_target(self._servo_q + self._servo_dq * ahead + 0.5 * a * ahead * ahead,
                                 self._servo_dq + a * ahead, a)
            else:
                self.watchdog_fired += 1
        if self._mode == "goal":
            # the trajectory controller runs here, in the physics step, on simulated time: nothing of the
            # loop depends on how the OS schedules this process or on the bus
            cmd = self._control_cycle(w.time, w.dt, w.arm.q())
            if cmd is None:
                w.arm.set_target(w.arm.q_target)
                self._mode = "idle"
            elif isinstance(cmd, str) and cmd == BRAKE:
                self._start_brake(STOP_DECEL)
            else:
                w.arm.set_target(*cmd)
        if self._mode == "trajectory":
            assert self._spline is not None
            tau = w.time - self._t0
            if tau >= self._dur:
                w.arm.set_target(self._spline(self._dur))
                self._mode = "idle"
            else:
                w.arm.set_target(self._spline(tau), self._spline(tau, 1), self._spline(tau, 2))
        if self._mode == "braking":
            dt = w.dt
            v = self._brake_v
            dv = np.minimum(np.abs(v), self._brake_a * dt) * np.sign(v)
            acc = -dv / dt
            self._brake_v = v - dv
            self._brake_q = self._brake_q + self._brake_v * dt
            w.arm.set_target(self._brake_q, self._brake_v, acc)
            if not np.any(self._brake_v):
                self._mode = "idle"

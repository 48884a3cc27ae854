"""A mock arm below the boundary under test (as ros2_control's mock components): the real trajectory
controller, stepped at 500 Hz on the wall clock, driving a kinematic arm that is where it was commanded.

``FakeArm.rpc`` has the shape services use to call the arm driver (method, request, reply type, timeout);
``FakeArm.serve(bus, cell)`` serves the same methods and the ArmState stream over a real bus.
``refuse_after`` (seconds into each goal) makes the arm stop following, like a driver that stopped.
"""

from __future__ import annotations

import threading
import time
from typing import Any, ClassVar

import numpy as np

from drivers.api import (
    FollowTrajectoryReply,
    FollowTrajectoryRequest,
    GetStateRequest,
    GoalRequest,
    TrajectoryResultReply,
    TrajectoryResultRequest,
)
from drivers.arm.base import UR10_JOINTS, UR10_LOWER, UR10_UPPER, UR10_VEL
from drivers.arm.trajectory import BRAKE, Goal, TrajectoryController
from drivers.node import result_msg
from shared.messages import Ack, ArmState, Message, TrajectoryFeedback, keys

DT = 0.002


class FakeArm:
    def __init__(self, q0: Any, tool: str | None = None, on_state: Any = None) -> None:
        self.q = np.asarray(q0, dtype=float).copy()
        self.tool = tool
        self.on_state = on_state
        self.ctl = TrajectoryController(UR10_JOINTS, UR10_LOWER, UR10_UPPER, UR10_VEL)
        self.refuse_after: float | None = None
        self.goals: list[FollowTrajectoryRequest] = []
        self._t_goal = 0.0
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._loop, daemon=True, name="fake-arm")
        self._th.start()

    def close(self) -> None:
        self._stop.set()
        self._th.join(timeout=2.0)

    def state(self) -> ArmState:
        return ArmState(joint_names=list(UR10_JOINTS), q=self.q.tolist(), dq=[0.0] * 6, tau=[0.0] * 6,
                        tcp_pose=[0.0] * 7, tool=self.tool,
                        robot_mode="moving" if self.ctl.controlling else "idle")

    def _loop(self) -> None:
        nxt = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            cmd = self.ctl.step(now, DT, self.q)
            if isinstance(cmd, tuple):
                if self.refuse_after is None or now - self._t_goal < self.refuse_after:
                    self.q = np.asarray(cmd[0], dtype=float).copy()
            elif isinstance(cmd, str) and cmd == BRAKE:
                pass
            if self.on_state is not None:
                self.on_state(self.state())
            nxt += DT
            self._stop.wait(max(0.0, nxt - time.monotonic()))

    # ------------------------------------------------------------------------------------ RPC shapes
    def follow(self, r: FollowTrajectoryRequest) -> FollowTrajectoryReply:
        self.goals.append(r)
        self._t_goal = time.monotonic()
        gid = self.ctl.submit(Goal(t=r.t, q=r.q, qd=r.qd, speed_scale=r.speed_scale, start_tau=r.start_tau,
                                   path_tolerance_rad=r.path_tolerance_rad, goal_tolerance_rad=r.goal_tolerance_rad,
                                   goal_time_tolerance_s=r.goal_time_tolerance_s,
                                   **({"goal_id": r.goal_id} if r.goal_id else {})), self.q, time.monotonic())
        return FollowTrajectoryReply(goal_id=gid, duration_s=float(r.t[-1]) / r.speed_scale)

    def result(self, r: TrajectoryResultRequest) -> TrajectoryResultReply:
        res = self.ctl.wait(r.goal_id, r.timeout_s)
        if res is not None:
            return TrajectoryResultReply(done=True, result=result_msg(res))
        fb = self.ctl.feedback()
        return TrajectoryResultReply(done=False, feedback=None if fb is None else TrajectoryFeedback(**vars(fb)))

    def cancel(self, r: GoalRequest) -> Ack:
        return Ack(ok=self.ctl.cancel(r.goal_id or None, time.monotonic(), self.q))

    def pause(self, r: GoalRequest) -> Ack:
        return Ack(ok=self.ctl.pause("paused by request", r.goal_id or None))

    def resume(self, r: GoalRequest) -> FollowTrajectoryReply:
        gid = self.ctl.resume(r.goal_id or None, self.q, time.monotonic())
        return FollowTrajectoryReply(goal_id=gid, duration_s=0.0)

    METHODS: ClassVar[dict[str, tuple[str, type[Message]]]] = {"follow_trajectory": ("follow", FollowTrajectoryRequest),
               "trajectory_result": ("result", TrajectoryResultRequest),
               "cancel_trajectory": ("cancel", GoalRequest), "pause_trajectory": ("pause", GoalRequest),
               "resume_trajectory": ("resume", GoalRequest)}

    def rpc(self, method: str, req: Message, reply: type[Message], timeout: float) -> Any:
        return getattr(self, self.METHODS[method][0])(req)

    def serve(self, bus: Any, cell: str) -> None:
        for method, (fn, req) in self.METHODS.items():
            bus.serve(keys.rpc(cell, "arm", method), req, getattr(self, fn))
        bus.serve(keys.rpc(cell, "arm", "state"), GetStateRequest, lambda _r: self.state())

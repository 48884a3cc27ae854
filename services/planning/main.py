"""The planning process: RPCs ik, plan, plan_winding, select_poles, coil_layout, execute, and the jobs' tool
motions fk, lift, plan_coil, insertion_segment (:mod:`services.planning.tool_motion`), on
``keys.rpc(cell, "planning", method)``; execution sends the plan to the arm driver as one trajectory goal (``arm/rpc/follow_trajectory``) and
publishes :class:`services.planning.api.ExecuteProgress` on ``api.progress_key(cell)``; the arm's state
(``keys.arm_state(cell)``) tells it where the arm is and which tool it holds; a SafetyState with
``stop`` on ``keys.safety(cell)`` halts a running execution and refuses new ones until it clears.

``move_camera`` (``services.vision.api.MoveCameraRequest`` -> ``Ack``) moves a flange-mounted camera by a
displacement in its own frame for vision's PBVS loop (:mod:`services.planning.camera_motion`).

The cell description is the process's (the deployment's ``[cell] file``). Options (the process's table in
the deployment file): ``margin_m`` - obstacle inflation for joint plans (default 0.01),
``camera_speed_scale`` (default 1.0) and ``camera_settle_tol_rad`` (default 5e-5) for move_camera.
"""

from __future__ import annotations

from services.planning.api import (
    CAMERA_RPC_METHODS,
    RPC_METHODS,
    TOOL_RPC_METHODS,
    DoorMotionReply,
    DoorMotionRequest,
    progress_key,
)
from services.planning.camera_motion import CameraMover
from services.planning.service import PlanningService
from services.planning.tool_motion import ToolMotion
from shared.messages import ArmState, SafetyState, keys
from shared.processes import ProcessContext


def door_motion(svc: PlanningService, req: DoorMotionRequest) -> DoorMotionReply:
    """RPC ``door_motion``: :class:`services.planning.door.DoorMotionPlanner` on the service's kinematics and
    collision models (the learned segment itself makes contact by design and is not collision-checked)."""
    import time

    import numpy as np

    from services.planning.api import TrajectoryMsg
    from services.planning.door import DoorMotionPlanner
    from shared.errors import ValidationFailed

    q_learned = np.asarray(req.q_learned, dtype=float)
    if q_learned.ndim != 2 or q_learned.shape[0] < 2 or q_learned.shape[1] != 6 or not np.all(np.isfinite(q_learned)):
        raise ValidationFailed(f"q_learned: expected (N >= 2, 6) finite joint angles, got shape {q_learned.shape}")

    class Samples:
        """The learned segment as a time-driven model over normalised time (what DoorMotionPlanner asks)."""

        def predict(self, x: np.ndarray, return_cov: bool = True) -> tuple[np.ndarray, None]:
            s = np.linspace(0.0, 1.0, len(q_learned))
            t = np.asarray(x, dtype=float).reshape(-1)
            return np.stack([np.interp(t, s, q_learned[:, j]) for j in range(6)], axis=1), None

    tool = svc._tool(req.tool)
    t0 = time.perf_counter()
    poses = {k: svc._pose(getattr(req, k), k) for k in ("world_T_nominal", "world_T_observed", "obj_T_approach")}
    with svc._geometry_lock:
        planner = DoorMotionPlanner(svc.ik_solver, svc.checker(tool, transfer=True, held=req.held), None, req.timeout_s)
        motion = planner.plan(np.asarray(req.q_start, dtype=float), Samples(), svc._tcp(tool), poses["world_T_nominal"],
                              poses["world_T_observed"], poses["obj_T_approach"], n_samples=len(q_learned))
    traj = motion.trajectory
    pid = svc._store(traj)
    waypoints = np.vstack([motion.to_approach, motion.to_learned[1:], motion.learned[1:]])
    return DoorMotionReply(trajectory=TrajectoryMsg(plan_id=pid, t=traj.t, q=traj.q, qd=traj.qd, waypoints=waypoints,
                                                    duration_s=traj.duration, planning_time_s=time.perf_counter() - t0),
                           n_learned=len(motion.learned))


def run(ctx: ProcessContext) -> None:
    bus = ctx.bus
    if bus is None:
        raise RuntimeError("the planning process needs a bus")
    cell = ctx.cell_description
    svc = PlanningService(
        cell,
        margin=ctx.options.margin_m,
        arm_rpc=lambda method, req, reply, timeout: bus.call(keys.rpc(ctx.cell, "arm", method), req, reply,
                                                           timeout=timeout),
        publish_progress=lambda m: bus.publish(progress_key(ctx.cell), m),
    )
    subs = [bus.subscribe(keys.arm_state(ctx.cell), ArmState, svc.on_arm_state),
            bus.subscribe(keys.safety(ctx.cell), SafetyState, svc.on_safety)]
    bus.serve_methods("planning", RPC_METHODS, svc)
    mover = CameraMover(svc, speed_scale=ctx.options.camera_speed_scale,
                        settle_tol_rad=ctx.options.camera_settle_tol_rad)
    bus.serve_methods("planning", CAMERA_RPC_METHODS, mover)
    bus.serve_methods("planning", TOOL_RPC_METHODS, ToolMotion(svc))
    bus.serve(keys.rpc(ctx.cell, "planning", "door_motion"), DoorMotionRequest, lambda req: door_motion(svc, req))
    ctx.log.info("planning: serving %s", sorted(RPC_METHODS) + sorted(CAMERA_RPC_METHODS) + sorted(TOOL_RPC_METHODS))
    try:
        ctx.stop.wait()
    finally:
        svc.stop_event.set()
        for sub in subs:
            sub.close()

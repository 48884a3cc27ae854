"""The planning process: RPCs ik, plan, plan_winding, select_poles, coil_layout, execute on
``keys.rpc(cell, "planning", method)``; execution streams ServoTarget to ``keys.arm_servo(cell)`` and
publishes :class:`services.planning.api.ExecuteProgress` on ``api.progress_key(cell)``; the arm's state
(``keys.arm_state(cell)``) tells it where the arm is and which tool it holds; a SafetyState with
``stop`` on ``keys.safety(cell)`` halts a running execution and refuses new ones until it clears.

``move_camera`` (``services.vision.api.MoveCameraRequest`` -> ``Ack``) moves a flange-mounted camera by a
displacement in its own frame for vision's PBVS loop (:mod:`services.planning.camera_motion`).

Options (the process's table in the deployment file): ``cell`` - path of the cell description
(default deploy/cell.toml), ``margin_m`` - obstacle inflation for joint plans (default 0.01),
``camera_speed_scale`` (default 1.0) and ``camera_settle_tol_rad`` (default 5e-5) for move_camera.
"""

from __future__ import annotations

from services.planning.api import CAMERA_RPC_METHODS, RPC_METHODS, progress_key
from services.planning.camera_motion import CameraMover
from services.planning.service import PlanningService
from shared.cell import load_cell
from shared.messages import ArmState, SafetyState, keys
from shared.processes import ProcessContext


def run(ctx: ProcessContext) -> None:
    bus = ctx.bus
    if bus is None:
        raise RuntimeError("the planning process needs a bus")
    cell = load_cell(ctx.options.get("cell"))
    svc = PlanningService(
        cell,
        margin=float(ctx.options.get("margin_m", 0.01)),
        send_servo=lambda m: bus.publish(keys.arm_servo(ctx.cell), m, reliable=False),
        publish_progress=lambda m: bus.publish(progress_key(ctx.cell), m),
    )
    subs = [bus.subscribe(keys.arm_state(ctx.cell), ArmState, svc.on_arm_state),
            bus.subscribe(keys.safety(ctx.cell), SafetyState, svc.on_safety)]
    for method, (req_type, _reply) in RPC_METHODS.items():
        bus.serve(keys.rpc(ctx.cell, "planning", method), req_type, getattr(svc, method))
    mover = CameraMover(svc, speed_scale=float(ctx.options.get("camera_speed_scale", 1.0)),
                        settle_tol_rad=float(ctx.options.get("camera_settle_tol_rad", 5e-5)))
    for method, (req_type, _reply) in CAMERA_RPC_METHODS.items():
        bus.serve(keys.rpc(ctx.cell, "planning", method), req_type, getattr(mover, method))
    ctx.log.info("planning: serving %s", sorted(RPC_METHODS) + sorted(CAMERA_RPC_METHODS))
    try:
        ctx.stop.wait()
    finally:
        svc.stop_event.set()
        for sub in subs:
            sub.close()

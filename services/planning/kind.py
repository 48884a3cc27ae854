"""Process kind ``planning`` (entry point in pyproject.toml): its options, its role, its commands."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared.acl import Grants, RoleContext, own_liveliness
from shared.cli.registry import SubCommand
from shared.messages import keys
from shared.processes import ProcessKind, moved_cell_option

# the arm driver's trajectory goals, which planning's execute forwards (its controller runs in the driver)
_GOAL_CALLS = ("follow_trajectory", "trajectory_result", "pause_trajectory", "resume_trajectory", "cancel_trajectory")


class PlanningOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    margin_m: float = Field(default=0.01, ge=0, description="clearance kept from every obstacle")
    camera_speed_scale: float = Field(default=1.0, gt=0, description="speed of move_camera's motions, "
                                      "as a fraction of the planner's limits")
    camera_settle_tol_rad: float = Field(default=5e-5, gt=0, description="joint error below which a camera "
                                         "move counts as settled")

    @model_validator(mode="before")
    @classmethod
    def _cell_is_the_deployments(cls, v: Any) -> Any:
        return moved_cell_option(v, "cell")


def _grants(ctx: RoleContext) -> Grants:
    return Grants(serve=[keys.rpc_pattern(ctx.cell, "planning", "*")],
                  publish=[keys.topic(ctx.cell, "planning", "progress")],
                  call=[keys.rpc(ctx.cell, "arm", m) for m in _GOAL_CALLS],
                  subscribe=[keys.arm_state(ctx.cell), keys.safety(ctx.cell)], liveliness=own_liveliness(ctx))


KIND = ProcessKind(run="services.planning.main:run", options=PlanningOptions, grants=_grants,
                   role_help="serves planning/rpc/*, sends the arm's trajectory goals (arm/rpc/*_trajectory), "
                             "hears arm/state and vision/safety",
                   summary="kinematics, motion planning and trajectory execution")
POLES_CLI = SubCommand("services.planning.cli:app", "Pole selection (Fig. 14) on tracked tool trajectories.")
PLAN_CLI = SubCommand("services.planning.cli:plan_app", "Kinematics and motion planning utilities.")

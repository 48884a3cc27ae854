"""``changeover``: switch production from one motor type to another (paper: about 15 minutes, against
hours to a day for winding machines); the job's result is how long it took.

Steps:
1. ``unload_stator``    the finished stator off the stand, the new motor's stator on (the simulated
                        operator or a fixture does it: operator.swap_stator).
2. ``set_stage``        the winding stage's height set for the new coil frame.
3. ``check_frames``     the hub has frames of the new coil size (planning.pick_coil_frame dry run).
4. ``plan_first_coil``  the new coil's winding planned and checked for reach and collision: the "program"
                        of the new product, which a winding machine would need new tooling for.
"""

from __future__ import annotations

import time
from typing import Any

from pydantic import Field, field_validator, model_validator

from services.scheduler.context import JobContext
from services.scheduler.jobs.base import Job, JobParams, Step
from services.scheduler.jobs.common import call, check_motor, coil_for_motor, reply_dict


class ChangeoverParams(JobParams):
    from_motor: str = Field(description="motor type produced until now")
    to_motor: str = Field(description="motor type to produce next")

    @field_validator("from_motor", "to_motor")
    @classmethod
    def _motor(cls, v: str) -> str:
        return check_motor(v)

    @model_validator(mode="after")
    def _differ(self) -> "ChangeoverParams":
        if self.from_motor == self.to_motor:
            raise ValueError(f"from_motor and to_motor are both {self.to_motor}: nothing to change over")
        return self


class ChangeoverJob(Job):
    kind = "changeover"
    Params = ChangeoverParams
    description = "switch production to another motor type; reports the changeover time"

    @property
    def p(self) -> ChangeoverParams:
        return self.params  # type: ignore[return-value]

    def steps(self) -> list[Step]:
        return [Step("unload_stator", self.unload_stator), Step("set_stage", self.set_stage),
                Step("check_frames", self.check_frames), Step("plan_first_coil", self.plan_first_coil)]

    def _coil(self) -> dict[str, Any]:
        return {"motor": self.p.to_motor, "coil": coil_for_motor(self.p.to_motor).model_dump()}

    def unload_stator(self, ctx: JobContext) -> dict[str, Any]:
        ctx.save_checkpoint({"t0_wall": ctx.checkpoint_data.get("t0_wall", time.time())})
        return reply_dict(call(ctx, "operator", "swap_stator", timeout=300, motor=self.p.to_motor))

    def set_stage(self, ctx: JobContext) -> dict[str, Any]:
        return reply_dict(call(ctx, "planning", "set_stage", timeout=120, **self._coil()))

    def check_frames(self, ctx: JobContext) -> dict[str, Any]:
        return reply_dict(call(ctx, "planning", "pick_coil_frame", timeout=120, dry_run=True, **self._coil()))

    def plan_first_coil(self, ctx: JobContext) -> dict[str, Any]:
        return reply_dict(call(ctx, "planning", "plan_winding", timeout=120, **self._coil()))

    def summarize(self, results: dict[str, dict[str, Any]]) -> dict[str, Any]:
        sim = sum(float(r.get("sim_s", 0.0)) for r in results.values())
        wall = sum(float(r.get("step_s", 0.0)) for r in results.values())
        return {"from": self.p.from_motor, "to": self.p.to_motor, "changeover_s": sim or wall,
                "changeover_wall_s": wall, "sim_s": sim}

"""``changeover``: switch production from one motor type to another (paper: about 15 minutes, against
hours to a day for winding machines); the job's result is how long it took.

Steps:
1. ``park_arm``      the arm to its home configuration.
2. ``swap_stator``   (collaborative) the operator walks into the cell to the stator stand, takes the wound
                     stator off and puts the new motor's on (``operator_handling_s`` of their time there,
                     an assumption of the simulated operator, default 120 s), and walks out; the vision
                     safety monitor stops the arm while they are in the zone, and the latched stop is reset
                     once the zone is clear.
3. ``new_program``   the new coil's layout from the motor table (planning.coil_layout): the "program" of the
                     new product, for which a winding machine would need new tooling.
4. ``check_reach``   the winding stage and the new stator's slots are reachable with the nozzle (planning.ik).

The changeover time is the cell's (simulated) clock from the first step to the last.
"""

from __future__ import annotations

from typing import Any

from pydantic import Field, field_validator, model_validator

from services.scheduler import motions
from services.scheduler.context import JobContext
from services.scheduler.jobs.base import Job, JobParams, Step
from services.scheduler.jobs.common import call, check_motor, coil_for_motor, coils_per_stator


class ChangeoverParams(JobParams):
    from_motor: str = Field(description="motor type produced until now")
    to_motor: str = Field(description="motor type to produce next")
    operator_handling_s: float = Field(
        default=120.0, ge=0, le=3600, description="sim: the operator's time at the stator stand (unbolt the "
        "wound stator, bolt the new one); they walk in and out as well. 0: an instant swap, nobody walks")

    @field_validator("from_motor", "to_motor")
    @classmethod
    def _motor(cls, v: str) -> str:
        return check_motor(v)

    @model_validator(mode="after")
    def _differ(self) -> ChangeoverParams:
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
        return [Step("park_arm", self.park_arm),
                Step("swap_stator", self.swap_stator, collaborative=True),
                Step("new_program", self.new_program), Step("check_reach", self.check_reach)]

    def park_arm(self, ctx: JobContext) -> dict[str, Any]:
        t0 = motions.sim_time(ctx)
        ctx.save_checkpoint({"t0": ctx.checkpoint_data.get("t0", t0)})
        motions.home(ctx)
        return {"sim_t0": ctx.checkpoint_data.get("t0", t0)}

    def swap_stator(self, ctx: JobContext) -> dict[str, Any]:
        """The operator walks into the cell to the stator stand, changes the stator and leaves (a person in
        the danger zone is expected here: the arm is parked and its driver holds it stopped); once the zone
        is clear the latched safety stop is reset."""
        rep = call(ctx, "operator", "swap_stator", timeout=self.p.operator_handling_s * 3 + 120, motor=self.p.to_motor,
                   handling_s=self.p.operator_handling_s)
        safety = ctx.reset_safety(timeout=60.0) if self.p.operator_handling_s > 0 else "nobody entered"
        return {"stator": self.p.to_motor, "previous": rep.previous, "slots": rep.n_slots,
                "operator_s": rep.sim_s, "safety": safety}

    def new_program(self, ctx: JobContext) -> dict[str, Any]:
        """The new product's winding 'program': its coil layout from the motor table (no new tooling)."""
        c = coil_for_motor(self.p.to_motor)  # wound with the cell's wire: the same layout the coil jobs wind
        lay = call(ctx, "planning", "coil_layout", timeout=60, height=c.height_mm / 1e3, width=c.width_mm / 1e3,
                   depth=c.depth_mm / 1e3, tooth_width=(c.tooth_width_mm or c.width_mm) / 1e3, turns=c.turns,
                   wire_diameter=c.wire_diameter_mm / 1e3, layout=c.layout)
        return {"turns": lay.turns, "layers": lay.layers, "turns_per_layer": lay.turns_per_layer, "cff": lay.cff,
                "layout": lay.layout,
                "wire_diameter_mm": c.wire_diameter_mm, "coils_per_stator": coils_per_stator(self.p.to_motor)}

    def check_reach(self, ctx: JobContext) -> dict[str, Any]:
        """The new coil frame's winding start and the new stator's slots are reachable (planning.ik)."""
        from shared.cell import load_cell, stator_slot_poses

        cell = load_cell()
        targets = {"stage": cell.winding.stage_pose[:3, 3] + [0.0, 0.0, 0.02]}
        slots = stator_slot_poses(cell.winding.motors[self.p.to_motor], cell.winding.stator_pose)
        if slots:
            targets["stator slot 1"] = slots[0][:3, 3] + [0.0, 0.0, 0.05]
        out = {}
        for name, xyz in targets.items():
            rep = call(ctx, "planning", "ik", timeout=30, pose=motions.down_at(xyz), tool="winding_nozzle",
                       check_collision=False)
            out[name] = rep.n_solutions
        t1 = motions.sim_time(ctx)
        t0 = ctx.results["park_arm"].get("sim_t0")
        return {"ik_solutions": out, "sim_t1": t1,
                "changeover_sim_s": (t1 - t0) if (t0 is not None and t1 is not None) else None}

    def summarize(self, results: dict[str, dict[str, Any]]) -> dict[str, Any]:
        wall = sum(float(r.get("step_s", 0.0)) for r in results.values())
        sim = results.get("check_reach", {}).get("changeover_sim_s")
        return {"from": self.p.from_motor, "to": self.p.to_motor,
                "changeover_s": sim if sim is not None else wall, "changeover_wall_s": wall,
                "operator_s": results.get("swap_stator", {}).get("operator_s"),
                "operator_handling_s": self.p.operator_handling_s}

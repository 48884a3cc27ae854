"""``door_assembly`` (Sec. 3.1): put the plastic module into the car door and screw it down.

Steps:
1. ``locate``            vision.servo_to_object for the module and the door (stereo model, Eq. 15-17) until
                         the residual is within 1 mm / 0.2 deg, then vision.locate_object for their cell
                         poses. With ``teach_new`` the pair is first trained on the spot
                         (vision.train_object with the given image regions).
2. ``mount_gripper``     tool changer: fetch the vacuum gripper from the rack.
3. ``pick_module``       approach the module's pose (planning), suction on, lift.
4. ``insert_module``     the learned final motion (GMR over time, Eq. 13-14) transposed to the door's pose,
                         executed by planning; then suction off and back to the reference pose without
                         pulling the module out.
5. ``mount_screwdriver`` tool changer: gripper back to the rack, screwdriver on.
6. ``find_screws``       vision.find_templates: the three screws at the feeder and the three holes.
7. ``drive_screws``      for each screw: pick it, move to its hole, drive it to torque; torque and turns kept.
8. ``inspect``           quality.inspect_assembly: module seated on all pins, three screws to torque.
"""

from __future__ import annotations

from typing import Any

from pydantic import Field, model_validator

from services.scheduler.context import JobContext
from services.scheduler.jobs.base import Job, JobParams, Step
from services.scheduler.jobs.common import call, reply_dict
from shared.errors import NotConverged


class DoorAssemblyParams(JobParams):
    door: str = Field(default="door", pattern=r"^[A-Za-z0-9_\-]+$", description="trained door object name")
    module: str = Field(default="module", pattern=r"^[A-Za-z0-9_\-]+$", description="trained module object name")
    teach_new: bool = Field(default=False, description="train the door/module pair on the spot first")
    motion_model: str = Field(default="pick_insert", description="learned insertion model (teach job's task)")
    screws: int = Field(default=3, ge=0, le=12)
    torque_nm: float = Field(default=2.0, gt=0, le=20)
    tolerance_mm: float = Field(default=1.0, gt=0, le=10, description="servoing residual, translation")
    tolerance_deg: float = Field(default=0.2, gt=0, le=10, description="servoing residual, rotation")
    item_id: str | None = None
    rois: dict[str, list[int]] = Field(default_factory=dict,
                                       description="teach_new: object -> image region [x, y, w, h] to train on")

    @model_validator(mode="after")
    def _rois(self) -> "DoorAssemblyParams":
        if self.teach_new:
            missing = [o for o in (self.module, self.door) if o not in self.rois]
            if missing:
                raise ValueError(f"teach_new needs an image region rois[{missing[0]!r}] = [x, y, w, h] for {missing}")
        for name, roi in self.rois.items():
            if len(roi) != 4 or roi[2] <= 0 or roi[3] <= 0 or min(roi[:2]) < 0:
                raise ValueError(f"rois[{name!r}]: expected [x, y, w, h] with w, h > 0, got {roi}")
        return self


class DoorAssemblyJob(Job):
    kind = "door_assembly"
    Params = DoorAssemblyParams
    description = "identify module and door, pick and insert the module, drive three screws, inspect"

    @property
    def p(self) -> DoorAssemblyParams:
        return self.params  # type: ignore[return-value]

    def steps(self) -> list[Step]:
        return [Step("locate", self.locate), Step("mount_gripper", self.mount_gripper),
                Step("pick_module", self.pick_module), Step("insert_module", self.insert_module),
                Step("mount_screwdriver", self.mount_screwdriver), Step("find_screws", self.find_screws),
                Step("drive_screws", self.drive_screws), Step("inspect", self.inspect)]

    def locate(self, ctx: JobContext) -> dict[str, Any]:
        out: dict[str, Any] = dict(ctx.checkpoint_data.get("located", {}))
        for obj in (self.p.module, self.p.door):
            if obj in out:
                continue
            if self.p.teach_new:
                call(ctx, "vision", "train_object", timeout=120, name=obj, roi=self.p.rois[obj])
            servo = call(ctx, "vision", "servo_to_object", timeout=300, name=obj,
                         tol_mm=self.p.tolerance_mm, tol_deg=self.p.tolerance_deg)
            if not servo.converged:
                raise NotConverged(f"servoing to {obj} stopped after {servo.iterations} iterations at "
                                   f"{servo.residual_mm:.2f} mm / {servo.residual_deg:.2f} deg, expected "
                                   f"{self.p.tolerance_mm} mm / {self.p.tolerance_deg} deg")
            loc = call(ctx, "vision", "locate_object", timeout=60, name=obj)
            out[obj] = {"object_pose": list(loc.world_T_object), "iterations": servo.iterations,
                        "residual_mm": servo.residual_mm, "residual_deg": servo.residual_deg,
                        "n_inliers": loc.n_inliers}
            ctx.save_checkpoint({"located": out})
        return out

    def mount_gripper(self, ctx: JobContext) -> dict[str, Any]:
        return reply_dict(call(ctx, "planning", "change_tool", timeout=120, tool="vacuum_gripper"))

    def pick_module(self, ctx: JobContext) -> dict[str, Any]:
        pose = ctx.results["locate"][self.p.module].get("object_pose")
        return reply_dict(call(ctx, "planning", "pick", timeout=120, object=self.p.module, pose=pose))

    def insert_module(self, ctx: JobContext) -> dict[str, Any]:
        pose = ctx.results["locate"][self.p.door].get("object_pose")
        return reply_dict(call(ctx, "planning", "insert", timeout=120, model_id=self.p.motion_model,
                               target=self.p.door, pose=pose))

    def mount_screwdriver(self, ctx: JobContext) -> dict[str, Any]:
        return reply_dict(call(ctx, "planning", "change_tool", timeout=120, tool="screwdriver"))

    def find_screws(self, ctx: JobContext) -> dict[str, Any]:
        screws = reply_dict(call(ctx, "vision", "find_templates", timeout=60, template="screw"))
        holes = reply_dict(call(ctx, "vision", "find_templates", timeout=60, template="screw_hole"))
        return {"screws": screws, "holes": holes}

    def drive_screws(self, ctx: JobContext) -> dict[str, Any]:
        done: list[dict[str, Any]] = list(ctx.checkpoint_data.get("screws", []))
        found = ctx.results["find_screws"]
        for i in range(len(done), self.p.screws):
            ctx.checkpoint()
            rep = reply_dict(call(ctx, "planning", "drive_screw", timeout=120, index=i,
                                  screw=_nth(found["screws"], i), hole=_nth(found["holes"], i),
                                  torque_nm=self.p.torque_nm))
            done.append(rep)
            ctx.save_checkpoint({"screws": done})
            ctx.progress((i + 1) / self.p.screws, f"screw {i + 1}/{self.p.screws} driven")
        return {"screws": done}

    def inspect(self, ctx: JobContext) -> dict[str, Any]:
        pins = reply_dict(call(ctx, "sim", "module_pin_offsets", timeout=10))
        screws = [{"torque_nm": s.get("torque_nm", 0.0), "turns": s.get("turns", 0.0),
                   "stopped_on_torque": bool(s.get("stopped_on_torque", False))}
                  for s in ctx.results["drive_screws"]["screws"]]
        rep = call(ctx, "quality", "inspect_assembly", item_id=self.p.item_id or f"door-job{ctx.job_id}",
                   spec={"n_screws": self.p.screws, "torque_nm": self.p.torque_nm, "n_pins": len(pins["offsets_mm"])},
                   pin_offsets_mm=pins["offsets_mm"], screws=screws)
        return reply_dict(rep)

    def summarize(self, results: dict[str, dict[str, Any]]) -> dict[str, Any]:
        ins = results.get("inspect", {})
        return {"passed": ins.get("passed"), "reasons": ins.get("reasons", [])}


def _nth(found: dict[str, Any], i: int) -> Any:
    items = found.get("matches") or found.get("items") or []
    if i >= len(items):
        from shared.errors import TooFewMatches

        raise TooFewMatches(f"vision found {len(items)} matches, the job needs at least {i + 1}")
    return items[i]

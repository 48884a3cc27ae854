"""``winding_industrial`` (Sec. 4.1.3): wind one coil of a motor type (Table 1) or of explicit parameters.

Steps:
1. ``pick_frame``      the coil frame of the right size from the hub (vacuum gripper).
2. ``place_on_stage``  onto the adjustable winding stage (height set for the frame).
3. ``clamp_wire``      the nozzle's wire end clamped to the stage.
4. ``wind``            planning.plan_winding for the coil's turns and layers, executed with closed-loop
                       tension control (the tension reading adjusts the motion to stay in range); the
                       arm's TCP stream and the tension stream are recorded during it and saved under the
                       data directory (``coils/job<id>.npz``) for the inspection.
5. ``cut``             the wire cut at the stage.
6. ``inspect``         quality.inspect_coil on the recorded path and tension: turns, tension in range and
                       peaks, round distribution, CFF (verdict stored and published by quality).
7. ``place_in_stator`` the wound coil into the stator slot (the next empty one, or ``slot``).

``stator`` is the batch kind: one ``winding_industrial`` job per coil (slot) of a stator.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import Field, field_validator, model_validator

from services.scheduler.context import JobContext
from services.scheduler.jobs.base import Job, JobParams, Step
from services.scheduler.jobs.common import CoilParams, call, check_motor, coils_per_stator, reply_dict
from shared.errors import DeviceError as _NoTrace
from shared.messages import ArmState, TensionReading, keys


class WindingIndustrialParams(JobParams):
    motor: str | None = Field(default=None, description="motor type of Table 1 (M1..M5)")
    coil: CoilParams | None = Field(default=None, description="explicit coil parameters instead of a motor type")
    slot: int | None = Field(default=None, ge=0, le=99, description="stator slot (0-based); default: next empty")
    stator_id: str = Field(default="stator-1", pattern=r"^[A-Za-z0-9_\-]+$")
    batch: str | None = None

    @field_validator("motor")
    @classmethod
    def _motor(cls, v: str | None) -> str | None:
        return None if v is None else check_motor(v)

    @model_validator(mode="after")
    def _one(self) -> "WindingIndustrialParams":
        if self.motor is None and self.coil is None:
            raise ValueError("expected a motor type (motor = 'M1'..'M5') or explicit coil parameters (coil = {...})")
        return self

    def coil_params(self) -> CoilParams:
        if self.coil is not None:
            return self.coil
        from services.scheduler.jobs.common import coil_for_motor

        return coil_for_motor(self.motor or "")


class WindingIndustrialJob(Job):
    kind = "winding_industrial"
    Params = WindingIndustrialParams
    description = "pick a coil frame, wind it with tension control, cut, inspect, place it in the stator"

    @property
    def p(self) -> WindingIndustrialParams:
        return self.params  # type: ignore[return-value]

    def steps(self) -> list[Step]:
        return [Step("pick_frame", self.pick_frame), Step("place_on_stage", self.place_on_stage),
                Step("clamp_wire", self.clamp_wire), Step("wind", self.wind), Step("cut", self.cut),
                Step("inspect", self.inspect), Step("place_in_stator", self.place_in_stator)]

    def _coil_fields(self) -> dict[str, Any]:
        return {"motor": self.p.motor, "coil": self.p.coil_params().model_dump()}

    def pick_frame(self, ctx: JobContext) -> dict[str, Any]:
        return reply_dict(call(ctx, "planning", "pick_coil_frame", timeout=120, **self._coil_fields()))

    def place_on_stage(self, ctx: JobContext) -> dict[str, Any]:
        return reply_dict(call(ctx, "planning", "place_on_stage", timeout=120, **self._coil_fields()))

    def clamp_wire(self, ctx: JobContext) -> dict[str, Any]:
        return reply_dict(call(ctx, "toolchanger", "clamp_wire", timeout=30))

    def wind(self, ctx: JobContext) -> dict[str, Any]:
        coil = self.p.coil_params()
        plan = reply_dict(call(ctx, "planning", "plan_winding", timeout=120, **self._coil_fields()))
        with ctx.clients.record(keys.arm_state(ctx.clients.cell), ArmState) as arm, \
                ctx.clients.record(keys.tension(ctx.clients.cell), TensionReading) as tension:
            ex = reply_dict(call(ctx, "planning", "execute_winding", timeout=1800, plan_id=plan.get("plan_id"),
                                 tension_min_n=coil.tension_min_n, tension_max_n=coil.tension_max_n))
        if len(arm) < 3 or len(tension) < 2:
            raise _NoTrace(f"recorded {len(arm)} arm states and {len(tension)} tension readings during the "
                           "winding; the inspection needs the arm and tension streams")
        tcp = np.array([m.tcp_pose[:3] for m in arm])
        t_arm = np.array([m.stamp_ns for m in arm], dtype=float) * 1e-9
        t_ten = np.array([m.stamp_ns for m in tension], dtype=float) * 1e-9
        f = np.array([m.tension_n for m in tension])
        frame_T_base = np.asarray(plan.get("coil_T_base") or np.eye(4).tolist(), dtype=float).reshape(4, 4)
        path = (frame_T_base[:3, :3] @ tcp.T).T + frame_T_base[:3, 3]
        out_dir = ctx.data_dir / "coils"
        out_dir.mkdir(parents=True, exist_ok=True)
        trace_file = out_dir / f"job{ctx.job_id}.npz"
        np.savez_compressed(trace_file, path=path, t_arm=t_arm - t_ten[0], t=t_ten - t_ten[0], tension=f)
        return {"trace": str(trace_file), "samples": len(f), "plan": {k: v for k, v in plan.items() if k != "path"},
                **{k: v for k, v in ex.items() if isinstance(v, (int, float, str, bool))}}

    def cut(self, ctx: JobContext) -> dict[str, Any]:
        return reply_dict(call(ctx, "toolchanger", "cut_wire", timeout=30))

    def inspect(self, ctx: JobContext) -> dict[str, Any]:
        coil = self.p.coil_params()
        tr = np.load(ctx.results["wind"]["trace"])
        spec = coil.quality_spec()
        cycle_s = sum(float(r.get("sim_s", r.get("step_s", 0.0))) for r in ctx.results.values())
        rep = call(ctx, "quality", "inspect_coil", item_id=f"{self.p.stator_id}-slot{self.p.slot}-job{ctx.job_id}",
                   batch=self.p.batch or self.p.stator_id, spec=spec, path=tr["path"], t=tr["t"], tension=tr["tension"],
                   extra={"cycle_s": cycle_s, "motor": self.p.motor, "job_id": ctx.job_id})
        return reply_dict(rep)

    def place_in_stator(self, ctx: JobContext) -> dict[str, Any]:
        return reply_dict(call(ctx, "planning", "place_in_stator", timeout=120, slot=self.p.slot,
                               stator_id=self.p.stator_id))

    def summarize(self, results: dict[str, dict[str, Any]]) -> dict[str, Any]:
        ins = results.get("inspect", {})
        m = ins.get("metrics", {})
        return {"passed": ins.get("passed"), "reasons": ins.get("reasons", []), "turns": m.get("turns"),
                "cff": m.get("cff"), "tension_in_range": m.get("tension_in_range"), "slot": self.p.slot}


class StatorParams(JobParams):
    motor: str = Field(description="motor type of Table 1 (M1..M5)")
    stator_id: str = Field(default="stator-1", pattern=r"^[A-Za-z0-9_\-]+$")
    coils: int | None = Field(default=None, ge=1, le=99, description="coils to wind; default: the motor's slots")
    first_slot: int = Field(default=0, ge=0, le=99)

    @field_validator("motor")
    @classmethod
    def _motor(cls, v: str) -> str:
        return check_motor(v)


class StatorBatch(Job):
    """A whole stator: one winding_industrial job per coil, sharing a batch id (the stator id)."""

    kind = "stator"
    Params = StatorParams
    description = "wind every coil of a stator (a batch of winding_industrial jobs)"

    @classmethod
    def expand(cls, params: StatorParams) -> list[tuple[str, JobParams]]:  # type: ignore[override]
        n = params.coils or coils_per_stator(params.motor)
        return [("winding_industrial", WindingIndustrialParams(motor=params.motor, slot=params.first_slot + k,
                                                               stator_id=params.stator_id, batch=params.stator_id))
                for k in range(n)]

    @classmethod
    def batch_id(cls, params: StatorParams) -> str | None:  # type: ignore[override]
        return params.stator_id

    def steps(self) -> list[Step]:
        return []

"""``winding_lab`` (Sec. 4.1.2): wind the wire through the poles the operator showed, in the same order.

Steps:
1. ``demonstrate``   vision.track_demonstration(start) on the peg-grid plane, then the (simulated) operator
                     winds the wire over the peg grid, twice around each chosen pole, seen by the cameras
                     (operator.demonstrate_winding); the ground-truth pole sequence is the job's parameter.
2. ``track``         vision.track_demonstration(stop): the tool's (t, x, y) on the grid plane, marker-free;
                     the time it takes after the demonstration stops is the paper's Metric I (56.24 s).
                     The rows are saved under the data directory (``lab/job<id>.npz``).
3. ``select_poles``  planning.select_poles: the consensus algorithm of Fig. 14.
4. ``plan``          planning.plan_winding: entry/exit points from the learned model (Eq. 18) and a path
                     around the selected poles (two turns each).
5. ``wind``          the path executed with the tension kept in range; tension trace recorded.
6. ``verify``        correct only if the selected pole sequence matches the operator's exactly.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from pydantic import Field, field_validator, model_validator

from services.scheduler.context import JobContext
from services.scheduler.jobs.base import Job, JobParams, Step
from services.scheduler.jobs.common import call, reply_dict
from shared.errors import ValidationFailed

# The paper's lab protocol: 5 paths chosen by an external subject on a 25-peg grid (poles 1..25, row by
# row from the grid origin). These five are ours (the paper does not list its paths).
PAPER_PATHS: dict[int, list[int]] = {
    1: [1, 7, 13, 19, 25],
    2: [5, 9, 13, 17, 21],
    3: [3, 8, 12, 14, 18, 23],
    4: [11, 2, 15, 24, 6],
    5: [22, 16, 4, 10, 20, 12],
}


class WindingLabParams(JobParams):
    path: int | None = Field(default=None, ge=1, le=len(PAPER_PATHS), description="one of the 5 lab paths")
    poles: list[int] | None = Field(default=None, min_length=1, max_length=25, description="explicit pole sequence")
    tension_min_n: float = Field(default=1.0, ge=0)
    tension_max_n: float = Field(default=8.0, gt=0)
    duration_s: float = Field(default=60.0, gt=0, le=120, description="demonstration length (paper: <= 1 min)")
    seed: int | None = None

    @field_validator("poles")
    @classmethod
    def _poles(cls, v: list[int] | None) -> list[int] | None:
        if v is None:
            return v
        bad = [p for p in v if not 1 <= p <= 25]
        if bad:
            raise ValueError(f"poles are numbered 1..25 on the 5x5 grid, got {bad}")
        if len(set(v)) != len(v):
            raise ValueError(f"each pole once: {v} repeats a pole")
        return v

    def sequence(self) -> list[int]:
        if self.poles is not None:
            return list(self.poles)
        if self.path is not None:
            return list(PAPER_PATHS[self.path])
        raise ValidationFailed("a winding_lab job needs path (1..5) or poles")

    @model_validator(mode="after")
    def _check(self) -> "WindingLabParams":
        if self.tension_min_n >= self.tension_max_n:
            raise ValueError(f"tension range inverted or empty: expected tension_min_n < tension_max_n, got "
                             f"[{self.tension_min_n}, {self.tension_max_n}] N")
        if self.path is None and self.poles is None:
            raise ValueError("expected path (1..5, the paper's lab paths) or poles (a pole sequence)")
        return self


class WindingLabJob(Job):
    kind = "winding_lab"
    Params = WindingLabParams
    description = "learn a winding path from a demonstration seen by the cameras and wind it"

    @property
    def p(self) -> WindingLabParams:
        return self.params  # type: ignore[return-value]

    def steps(self) -> list[Step]:
        return [Step("demonstrate", self.demonstrate), Step("track", self.track),
                Step("select_poles", self.select_poles), Step("plan", self.plan), Step("wind", self.wind),
                Step("verify", self.verify)]

    def demonstrate(self, ctx: JobContext) -> dict[str, Any]:
        from shared.cell import load_cell

        call(ctx, "vision", "track_demonstration", timeout=30, action="start", plane_z=load_cell().peg_grid.plane_z)
        rep = call(ctx, "operator", "demonstrate_winding", timeout=self.p.duration_s * 4 + 30,
                   poles=self.p.sequence(), duration_s=self.p.duration_s, seed=self.p.seed)
        return {k: v for k, v in reply_dict(rep).items() if isinstance(v, (int, float, str, bool, list))}

    def track(self, ctx: JobContext) -> dict[str, Any]:
        t0 = time.monotonic()
        rep = call(ctx, "vision", "track_demonstration", timeout=300, action="stop")
        wall = time.monotonic() - t0
        rows = np.asarray(rep.rows, dtype=float)
        out_dir = ctx.data_dir / "lab"
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / f"job{ctx.job_id}.npz"
        np.savez_compressed(path, rows=rows)
        return {"file": str(path), "n_pairs": rep.n_pairs, "n_tracked": rep.n_tracked,
                "metric1_s": float(rep.extraction_s), "rpc_s": wall}

    def select_poles(self, ctx: JobContext) -> dict[str, Any]:
        rows = np.load(ctx.results["track"]["file"])["rows"]
        rep = reply_dict(call(ctx, "planning", "select_poles", timeout=60, t=rows[:, 0], x=rows[:, 1], y=rows[:, 2]))
        return {k: v for k, v in rep.items() if k in ("poles", "counts", "threshold")} | {"poles": list(rep["poles"])}

    def plan(self, ctx: JobContext) -> dict[str, Any]:
        poles = ctx.results["select_poles"]["poles"]
        return reply_dict(call(ctx, "planning", "plan_winding", timeout=120, poles=poles))

    def wind(self, ctx: JobContext) -> dict[str, Any]:
        plan = ctx.results["plan"]
        return reply_dict(call(ctx, "planning", "execute", timeout=600, plan_id=plan.get("plan_id"),
                               tension_range=[self.p.tension_min_n, self.p.tension_max_n]))

    def verify(self, ctx: JobContext) -> dict[str, Any]:
        shown = self.p.sequence()
        got = list(ctx.results["select_poles"]["poles"])
        wind = ctx.results["wind"]
        share = wind.get("tension_in_range")
        correct = got == shown and (share is None or share >= 0.95)
        return {"correct": correct, "poles_shown": shown, "poles_selected": got, "tension_in_range": share}

    def summarize(self, results: dict[str, dict[str, Any]]) -> dict[str, Any]:
        v = results.get("verify", {})
        return {"correct": v.get("correct"), "poles": v.get("poles_selected"),
                "metric1_s": results.get("track", {}).get("metric1_s")}

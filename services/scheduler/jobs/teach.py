"""``teach``: record a kinesthetic demonstration and update the task model with it (Sec. 2.3, 3.2.1).

Steps:
1. ``freedrive_on``      arm.freedrive(enable=True): the arm can be guided by hand.
2. ``demonstrate``       the (simulated) operator guides the arm through the task; the arm's own joint
                         stream is recorded (drivers: operator.demonstrate returns the recorded trial).
3. ``freedrive_off``     arm.freedrive(enable=False).
4. ``store_demo``        learning.add_demo: the trial is stored (SQLite index + file) under the task.
5. ``update_model``      learning.update (IGMM) with the new trial; ``update_s`` is the paper's Metric II
                         (2.20 s in the paper). A task without a model yet is fitted (learning.fit).
6. ``check_model``       learning.evaluate: does the updated model reproduce the demonstrated task
                         (correlation >= ``min_correlation`` between the model's GMR output and the trial)?
                         Metric III = the additional demonstrations needed: if it does not, steps 1-6 are
                         repeated (up to ``max_extra_demos`` times) inside this step.
"""

from __future__ import annotations

from typing import Any

from pydantic import Field

from services.scheduler.context import JobContext
from services.scheduler.jobs.base import Job, JobParams, Step
from services.scheduler.jobs.common import call, reply_dict
from shared.errors import NotConverged as _NotReproduced


class TeachParams(JobParams):
    task: str = Field(default="pick_insert", pattern=r"^[A-Za-z0-9_\-]+$", description="task (model) name")
    subject: str | None = Field(default=None, description="simulated operator's subject id (variability)")
    duration_s: float = Field(default=8.0, gt=0, le=600, description="length of the demonstration")
    min_correlation: float = Field(default=0.95, gt=0, le=1, description="reproduction test threshold")
    max_extra_demos: int = Field(default=3, ge=0, le=20)
    seed: int | None = None


class TeachJob(Job):
    kind = "teach"
    Params = TeachParams
    description = "record a kinesthetic demonstration, update the model (IGMM), check it reproduces the task"

    def steps(self) -> list[Step]:
        return [Step("freedrive_on", self.freedrive_on), Step("demonstrate", self.demonstrate),
                Step("freedrive_off", self.freedrive_off), Step("store_demo", self.store_demo),
                Step("update_model", self.update_model), Step("check_model", self.check_model)]

    @property
    def p(self) -> TeachParams:
        return self.params  # type: ignore[return-value]

    def freedrive_on(self, ctx: JobContext) -> dict[str, Any]:
        call(ctx, "arm", "freedrive", enable=True)
        return {"freedrive": True}

    def demonstrate(self, ctx: JobContext, attempt: int = 0) -> dict[str, Any]:
        rep = call(ctx, "operator", "demonstrate", timeout=self.p.duration_s * 4 + 30, task=self.p.task,
                   subject=self.p.subject, duration_s=self.p.duration_s,
                   seed=None if self.p.seed is None else self.p.seed + attempt)
        return reply_dict(rep)

    def freedrive_off(self, ctx: JobContext) -> dict[str, Any]:
        call(ctx, "arm", "freedrive", enable=False)
        return {"freedrive": False}

    def store_demo(self, ctx: JobContext, demo: dict[str, Any] | None = None) -> dict[str, Any]:
        demo = demo or ctx.results["demonstrate"]
        rep = call(ctx, "learning", "add_demo", task=self.p.task, demo=demo)
        return reply_dict(rep)

    def update_model(self, ctx: JobContext, demo_id: Any = None) -> dict[str, Any]:
        demo_id = demo_id if demo_id is not None else ctx.results["store_demo"].get("demo_id")
        rep = call(ctx, "learning", "update", timeout=120, model_id=self.p.task, demo_ids=[demo_id])
        return reply_dict(rep)

    def check_model(self, ctx: JobContext) -> dict[str, Any]:
        extra = int(ctx.checkpoint_data.get("extra_demos", 0))
        demo_id = ctx.checkpoint_data.get("demo_id", ctx.results["store_demo"].get("demo_id"))
        while True:
            ev = reply_dict(call(ctx, "learning", "evaluate", timeout=120, model_id=self.p.task, demo_ids=[demo_id]))
            corr = float(ev.get("correlation", 0.0))
            if corr >= self.p.min_correlation:
                return {"correlation": corr, "reproduces": True, "metric3_extra_demos": extra, **_pick(ev)}
            if extra >= self.p.max_extra_demos:
                raise _NotReproduced(f"the model reproduces the task with correlation {corr:.3f} < "
                                     f"{self.p.min_correlation} after {extra} additional demonstrations")
            extra += 1
            ctx.progress(0.0, f"model does not reproduce the task (r={corr:.3f}); additional demonstration {extra}")
            self.freedrive_on(ctx)
            demo = self.demonstrate(ctx, attempt=extra)
            self.freedrive_off(ctx)
            demo_id = self.store_demo(ctx, demo).get("demo_id")
            self.update_model(ctx, demo_id)
            ctx.save_checkpoint({"extra_demos": extra, "demo_id": demo_id})

    def summarize(self, results: dict[str, dict[str, Any]]) -> dict[str, Any]:
        upd = results.get("update_model", {})
        chk = results.get("check_model", {})
        return {"task": self.p.task, "metric2_s": upd.get("update_s"), "metric3_demos": chk.get("metric3_extra_demos"),
                "correlation": chk.get("correlation"), "n_components": upd.get("n_components")}


def _pick(d: dict[str, Any]) -> dict[str, Any]:
    return {k: d[k] for k in ("nmse", "n_components") if k in d}


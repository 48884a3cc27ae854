"""The quality process: RPCs inspect_coil, inspect_assembly, report; verdicts published on keys.quality."""

from __future__ import annotations

from services.quality.api import RPC_METHODS
from services.quality.service import QualityService
from shared.messages import keys
from shared.processes import ProcessContext


def run(ctx: ProcessContext) -> None:
    bus = ctx.bus
    if bus is None:
        raise RuntimeError("the quality process needs a bus")
    db = ctx.data_dir / ctx.options.db
    svc = QualityService(db, publish=lambda v: bus.publish(keys.quality(ctx.cell), v))
    bus.serve_methods("quality", RPC_METHODS, svc)
    ctx.log.info("quality: serving %s, verdicts in %s", sorted(RPC_METHODS), db)
    try:
        ctx.stop.wait()
    finally:
        svc.close()

"""The learning process: RPCs add_demonstration, fit, update, predict, list_models, get_model on
``keys.rpc(cell, "learning", method)``; a ModelEvent on ``keys.model_events(cell)`` when a model changes.

Options (the process's table in the deployment file): ``dir`` - sub-directory of the cell's data
directory holding the SQLite index and the files (default ``learning``).
"""

from __future__ import annotations

from services.learning.api import RPC_METHODS
from services.learning.service import LearningService
from shared.messages import keys
from shared.processes import ProcessContext


def run(ctx: ProcessContext) -> None:
    bus = ctx.bus
    if bus is None:
        raise RuntimeError("the learning process needs a bus")
    root = ctx.data_dir / ctx.options.dir
    svc = LearningService(root, publish=lambda ev: bus.publish(keys.model_events(ctx.cell), ev))
    bus.serve_methods("learning", RPC_METHODS, svc)
    ctx.log.info("learning: serving %s, data in %s", sorted(RPC_METHODS), root)
    try:
        ctx.stop.wait()
    finally:
        svc.close()

"""A Zenoh router as a flexcell process: a zenoh session in router mode (no zenohd binary needed)."""

from __future__ import annotations

from shared.bus import Bus
from shared.processes import ProcessContext


def run(ctx: ProcessContext) -> None:
    listen = list(ctx.options.get("listen") or ctx.deployment.router.listen)
    with Bus.open(ctx.deployment.zenoh, cell=ctx.cell, process=ctx.process.name, mode="router", listen=listen):
        ctx.log.info("router listening on %s", ", ".join(listen))
        ctx.stop.wait()


run.needs_bus = False  # type: ignore[attr-defined]

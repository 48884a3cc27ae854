"""A tiny process that proves the bus works end to end: it publishes a Ping once a second and answers
the ``ping`` RPC. Useful in deployments and tests; it has no other job."""

from __future__ import annotations

from shared.messages import Ack, Ping, keys
from shared.processes import ProcessContext


def run(ctx: ProcessContext) -> None:
    assert ctx.bus is not None
    bus = ctx.bus
    period = ctx.options.period_s
    bus.serve(keys.rpc(ctx.cell, ctx.process.name, "ping"), Ping, lambda req: Ack(detail=f"pong {len(req.payload)}"))
    key = keys.topic(ctx.cell, ctx.process.name, "ping")
    while not ctx.stop.wait(period):
        bus.publish(key, Ping())

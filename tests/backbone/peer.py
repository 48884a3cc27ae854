"""A second OS process for the bus tests: echoes ArmState from .../in to .../out and serves two RPCs."""

import sys
import threading

from shared.bus import Bus
from shared.errors import NotFound
from shared.messages import Ack, ArmState, Ping, keys
from shared.settings import ZenohConfig

endpoint, cell = sys.argv[1], sys.argv[2]
stop = threading.Event()
with Bus.open(ZenohConfig(connect=[endpoint]), cell=cell, process="peer") as bus:
    out = keys.topic(cell, "peer", "out")
    bus.subscribe(keys.topic(cell, "peer", "in"), ArmState, lambda m: bus.publish(out, m))

    def fail(req: Ping) -> Ack:
        raise NotFound(f"no model named {req.payload.decode()!r}", model=req.payload.decode())

    def crash(req: Ping) -> Ack:
        return 1 / 0

    bus.serve(keys.rpc(cell, "peer", "echo"), Ping, lambda req: Ack(detail=req.payload.decode()))
    bus.serve(keys.rpc(cell, "peer", "fail"), Ping, fail)
    bus.serve(keys.rpc(cell, "peer", "crash"), Ping, crash)
    bus.serve(keys.rpc(cell, "peer", "quit"), Ping, lambda req: (stop.set(), Ack())[1])
    print("ready", flush=True)
    stop.wait(60)

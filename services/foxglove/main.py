"""Process kind ``foxglove``: the Foxglove live view of the cell (see :mod:`services.foxglove.bridge`).

The 3D scene is the process's cell description (the deployment's ``[cell] file``).
Deployment options (``[[process]] kind = "foxglove"``)::

    host = "127.0.0.1"     # where the WebSocket server listens (loopback by default)
    port = 8765            # Foxglove's default port
    tf_hz = 30             # rate of the arm's frame transforms (the arm state itself goes at full rate)
    jpeg_quality = 80      # RGB frames are sent to Foxglove as JPEG
    log_dir = "var/sim/logs"    # process log files shown on /log (default <data_dir>/logs)
"""

from __future__ import annotations

from services.foxglove.kind import FoxgloveOptions
from shared.processes import ProcessContext


def options(ctx: ProcessContext) -> FoxgloveOptions:
    """The process's options (validated against FoxgloveOptions when the deployment was loaded)."""
    return ctx.options


def run(ctx: ProcessContext) -> None:
    from services.foxglove.bridge import FoxgloveBridge

    opt = options(ctx)
    assert ctx.bus is not None
    bridge = FoxgloveBridge(ctx.bus, ctx.deployment, host=opt.host, port=opt.port, cell=ctx.cell_description,
                            log_dir=opt.log_dir, tf_hz=opt.tf_hz, jpeg_quality=opt.jpeg_quality,
                            scene_period_s=opt.scene_period_s, name=ctx.process.name)
    with bridge:
        ctx.log.info("Foxglove live view: open ws://%s:%d in Foxglove (Open connection -> Foxglove WebSocket)",
                     opt.host, bridge.port)
        ctx.stop.wait()

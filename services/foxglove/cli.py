"""`flexcell foxglove`: the live view as a command (registered under ``flexcell.cli`` by services/foxglove/kind.py)."""

from __future__ import annotations

import typer

from shared.cli.tools import DEFAULT_DEPLOY, stop_on_signals


def foxglove_cmd(
    port: int = typer.Option(8765, "--port", "-p", min=0, max=65535, help="WebSocket port (0: any free one)"),
    host: str = typer.Option("127.0.0.1", "--host", help="listen address"),
    deploy: str = typer.Option(DEFAULT_DEPLOY, "--deploy", "-d"),
    tf_hz: float = typer.Option(30.0, "--tf-hz", min=0.1, help="rate of the arm's frame transforms"),
) -> None:
    """Serve the cell to Foxglove (ws://HOST:PORT) until Ctrl-C: images, 3D robot and cell, plots, logs."""
    from shared.cli import main as m
    from shared.errors import FlexcellError

    dep = m._deployment(deploy)
    bus = m._client(dep, "foxglove")
    stop = stop_on_signals()
    try:
        from services.foxglove.bridge import FoxgloveBridge

        with FoxgloveBridge(bus, dep, host=host, port=port, tf_hz=tf_hz) as bridge:
            m.console.print(f"Foxglove live view of cell {dep.cell.name} on ws://{host}:{bridge.port} "
                            f"(Foxglove: Open connection -> Foxglove WebSocket; layout: deploy/foxglove/cell-layout.json); "
                            "Ctrl-C stops it")
            stop.wait()
    except FlexcellError as exc:
        m.fail(str(exc))
    finally:
        bus.close()

"""`flexcell quality report` — the batch report (like the paper's Table 3) from the quality service."""

from __future__ import annotations

import json
import time

import typer
from rich.console import Console
from rich.table import Table

from services.quality.api import report_lines
from shared.errors import FlexcellError

app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                  help="Quality inspection reports.")
console = Console()


def print_report(rep: dict, table3: list[list[str]], title: str = "coil winding (paper's Table 3)") -> None:
    t = Table(title=title)
    for c in ("metric", "manufacturer", "paper's cell", "this run"):
        t.add_column(c)
    for row in table3:
        t.add_row(*row)
    console.print(t)
    for line in report_lines(rep):
        console.print(line)


@app.command()
def report(batch: str | None = typer.Option(None, "--batch", "-b", help="batch id (default: all verdicts)"),
           coils_per_stator: int = typer.Option(20, "--coils-per-stator", help="the motor's number of poles"),
           overhead_s: float = typer.Option(0.0, "--overhead-s", help="cell time outside the coil cycles"),
           as_json: bool = typer.Option(False, "--json"),
           deploy: str = typer.Option("deploy/sim.toml", "--deploy", "-d")) -> None:
    """Report of a batch of coils: stators per 8 h, correct coils, mean CFF, repeatability."""
    from services.quality.api import ReportReply, ReportRequest
    from shared.bus import Bus
    from shared.messages import keys
    from shared.settings import load_deployment

    try:
        dep = load_deployment(deploy)
        with Bus.open(dep.zenoh, cell=dep.cell.name, process=f"cli-quality-{int(time.time() * 1000) % 100000}",
                      alive=False, timeout=3.0) as bus:
            rep = bus.call(keys.rpc(bus.cell, "quality", "report"),
                           ReportRequest(batch=batch, coils_per_stator=coils_per_stator, overhead_s=overhead_s),
                           ReportReply, timeout=10)
    except FlexcellError as exc:
        Console(stderr=True).print(f"[red]error:[/red] {exc}")
        raise typer.Exit(2) from None
    if as_json:
        print(json.dumps(rep.report, indent=2))
    else:
        print_report(rep.report, rep.table3)

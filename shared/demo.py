"""`flexcell demo` (the README's main command): the whole simulated cell, end to end.

1. starts every process of the deployment as supervised OS processes (their logs go to
   ``<data_dir>/logs/<process>.log``; errors are echoed to the console),
2. waits until every process is alive on the bus and shows which keys are talking,
3. runs a demonstration script, ``script(deploy=..., quick=..., console=...) -> exit status``; the
   `flexcell demo` command (registered by the scheduler, services/scheduler/demo.py) passes the
   production demonstration: teaching, door assembly, the lab winding of the paper's five paths, a stator
   of one motor type, a changeover and the final report,
4. stops everything cleanly. The jobs stay in the scheduler's database (``flexcell job list``).
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import IO

from rich.console import Console
from rich.table import Table

from shared.bus import Bus
from shared.launcher import Supervisor

console = Console()


class _LogSink:
    """Per-process log files; lines that look like errors are echoed to the console as well."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.files: dict[str, IO[str]] = {}
        self.lock = threading.Lock()
        self.echo_all = False

    def __call__(self, name: str, color: str, line: str) -> None:
        with self.lock:
            f = self.files.get(name)
            if f is None:
                f = self.files[name] = open(self.folder / f"{name}.log", "a", buffering=1)  # noqa: SIM115
            f.write(line + "\n")
        if self.echo_all or name == "launcher" or line.startswith(("ERROR", "CRITICAL", "Traceback")):
            from rich.markup import escape

            console.print(f"[{color}]\\[{name}][/{color}] {escape(line)}", highlight=False)

    def close(self) -> None:
        for f in self.files.values():
            f.close()


def _wait_alive(bus: Bus, names: list[str], timeout: float) -> list[str]:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("[bold]starting the cell[/bold]"), BarColumn(), TextColumn("{task.completed}/{task.total} alive"),
                  TextColumn("{task.description}"), TimeElapsedColumn(), console=console, transient=True) as prog:
        task = prog.add_task("", total=len(names))
        deadline = time.monotonic() + timeout
        missing = list(names)
        while missing and time.monotonic() < deadline:
            live = set(bus.alive(timeout=0.5))
            missing = [n for n in names if n not in live]
            prog.update(task, completed=len(names) - len(missing), description="waiting for " + ", ".join(missing))
            if missing:
                time.sleep(0.3)
    return missing


def _talking(bus: Bus, seconds: float) -> Counter[str]:
    from shared.messages import keys

    # not flexcell/<cell>/**: a subscriber matching the camera keys would make the sim render every camera
    c = bus.cell
    exprs = [keys.arm_state(c), keys.wrench(c), keys.tension(c), keys.toolchanger(c), keys.safety(c),
             keys.process_status_all(c), keys.topic(c, "planning", "progress"), keys.job_events(c)]
    seen: Counter[str] = Counter()
    subs = [bus.subscribe_raw(e, lambda k, _p: seen.update([k])) for e in exprs]
    time.sleep(seconds)
    for sub in subs:
        sub.close()
    return seen


def _start_recording(bus: Bus, dep):  # noqa: ANN202 - a shared.record.Recorder
    """The demo's own recording, <data_dir>/demo/run.mcap: every non-camera stream (a camera subscriber
    would make the sim render all five cameras for the whole run)."""
    from shared.errors import FlexcellError
    from shared.record import Recorder
    from shared.topics import stream_exprs

    try:
        return Recorder(bus, dep.data_dir / "demo" / "run.mcap", stream_exprs(dep)).start()
    except FlexcellError as exc:  # a recording that cannot be written does not stop the demonstration
        console.print(f"[yellow]not recording the run: {exc}[/yellow]")
        return None


Script = Callable[..., int]


def _sequence(sup: Supervisor, quick: bool, result: list[int], done: threading.Event, record: bool = True,
              script: Script | None = None) -> None:
    dep = sup.dep
    try:
        with Bus.open(dep.zenoh, cell=dep.cell.name, process="demo", timeout=30.0) as bus:
            names = [c.cfg.name for c in sup.children]
            missing = _wait_alive(bus, names, timeout=240.0)
            if missing:
                console.print(f"[red]these processes did not come up: {missing}; see {sup_logs(sup)}[/red]")
                result.append(1)
                return
            seen = _talking(bus, 2.0)
            t = Table(title=f"cell '{dep.cell.name}': {len(names)} processes alive; keys heard in 2 s")
            t.add_column("key expression")
            t.add_column("messages", justify="right")
            for k, n in sorted(seen.items()):
                t.add_row(k, str(n))
            console.print(t)
            if script is None:
                console.print("no demonstration script: the cell is up and talking; stopping")
                result.append(0)
                return
            rec = _start_recording(bus, dep) if record else None
            try:
                result.append(int(script(deploy=str(sup.path), quick=quick, console=console) or 0))
            finally:
                if rec is not None:
                    st = rec.stop()
                    console.print(f"recorded {st.messages} messages to {rec.out} (open it in Foxglove; "
                                  f"`flexcell replay {rec.out}` plays it back)")
    except Exception as exc:  # noqa: BLE001 - report and stop the cell
        console.print_exception()
        console.print(f"[red]demo failed: {exc}[/red]")
        result.append(1)
    finally:
        done.set()


def sup_logs(sup: Supervisor) -> Path:
    return sup.dep.data_dir / "logs"


def run_demo(deploy: str | Path, *, quick: bool = False, record: bool = True, script: Script | None = None) -> int:
    sink: _LogSink | None = None
    sup = Supervisor(deploy, None, grace_s=5.0)
    sink = _LogSink(sup_logs(sup))
    sup._echo = sink  # the demo keeps the console for its progress view
    console.print(f"[bold]flexcell demo[/bold]: {len(sup.children)} processes from {deploy}; "
                  f"logs in {sup_logs(sup)}; router at {', '.join(sup.dep.router.listen)}")
    done = threading.Event()
    result: list[int] = []
    worker = threading.Thread(target=_sequence, args=(sup, quick, result, done, record, script), daemon=True)
    started = threading.Event()

    def until() -> bool:
        if not started.is_set():
            started.set()
            worker.start()
        return done.is_set()

    try:
        sup.run_forever(until=until)
    finally:
        sink.close()
    if not done.is_set():
        console.print("interrupted; all processes stopped")
        return 130
    console.print("all processes stopped")
    return result[0] if result else 1

"""A live progress view of jobs (rich), fed by JobEvent messages; used by `flexcell job watch` and the demo."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable

from rich.console import Group
from rich.live import Live
from rich.progress_bar import ProgressBar
from rich.table import Table
from rich.text import Text

from services.scheduler.queue import FINAL_STATES
from shared.messages import JobEvent

STATE_STYLE = {"queued": "dim", "running": "cyan", "paused": "yellow", "waiting_operator": "magenta",
               "interrupted": "red", "done": "green", "failed": "bold red", "cancelled": "dim red"}


class JobBoard:
    """The latest event of every job seen, thread-safe; renders as a rich table."""

    def __init__(self, title: str = "flexcell jobs") -> None:
        self.title = title
        self._jobs: dict[int, JobEvent] = {}
        self._lock = threading.Lock()
        self.changed = threading.Event()

    def update(self, ev: JobEvent) -> None:
        with self._lock:
            old = self._jobs.get(ev.job_id)
            # a progress event does not override a newer state change (events can arrive out of order)
            if old is None or ev.stamp_ns >= old.stamp_ns:
                self._jobs[ev.job_id] = ev
        self.changed.set()

    def get(self, job_id: int) -> JobEvent | None:
        with self._lock:
            return self._jobs.get(job_id)

    def all_final(self, ids: Iterable[int]) -> bool:
        with self._lock:
            return all(i in self._jobs and self._jobs[i].state in FINAL_STATES for i in ids)

    def render(self, only: Iterable[int] | None = None) -> Table:
        only_set = set(only) if only else None
        t = Table(title=self.title, expand=True)
        for col, kw in (("id", {"justify": "right"}), ("kind", {}), ("state", {}), ("step", {}),
                        ("progress", {"ratio": 1}), ("message", {"ratio": 2, "overflow": "fold"})):
            t.add_column(col, **kw)
        with self._lock:
            jobs = sorted(self._jobs.values(), key=lambda e: e.job_id)
        for ev in jobs:
            if only_set is not None and ev.job_id not in only_set:
                continue
            step = f"{min(ev.step_index + 1, ev.n_steps)}/{ev.n_steps} {ev.step or ''}" if ev.n_steps else ""
            bar = Group(ProgressBar(total=1.0, completed=ev.progress, width=None), Text(f"{100 * ev.progress:.0f}%"))
            msg = ev.message
            if ev.state == "done" and ev.result:
                msg = ", ".join(f"{k}={_fmt(v)}" for k, v in list(ev.result.items())[:6])
            t.add_row(str(ev.job_id), ev.kind, Text(ev.state, style=STATE_STYLE.get(ev.state, "")), step, bar, msg)
        return t


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    s = str(v)
    return s if len(s) < 40 else s[:37] + "..."


def live_until(board: JobBoard, ids: list[int] | None, console=None, timeout: float | None = None,
               refresh_hz: float = 4.0) -> bool:
    """Show the board until every job in ``ids`` is final (or forever/timeout); True if they all ended."""
    end = None if timeout is None else time.monotonic() + timeout
    with Live(board.render(ids), console=console, refresh_per_second=refresh_hz, transient=False) as live:
        while True:
            if ids and board.all_final(ids):
                live.update(board.render(ids))
                return True
            if end is not None and time.monotonic() > end:
                return False
            board.changed.wait(1.0 / refresh_hz)
            board.changed.clear()
            live.update(board.render(ids))

"""What the fault bench watches while it breaks the cell: the arm's motion, the jobs' states, the stores.

Everything here reads the cell from outside: the arm stream and job events on the bus, the scheduler's,
learning's and quality's SQLite files under the data dir read-only (they are WAL files: a reader never
blocks the writer), and the driver's log lines relayed by the launcher (which keep coming while the bus
is down, e.g. with the router killed).
"""

from __future__ import annotations

import re
import sqlite3
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.scheduler.faults.cell import LogLine, TempCell
from shared.messages import ArmState, JobEvent, keys

#: the arm counts as moving above this joint speed, at rest below REST [rad/s]
MOVING_RAD_S = 0.05
REST_RAD_S = 0.01
_AT_REST = re.compile(r"at rest (\d+) ms after process (\S+) was lost \((\d+) ms on the arm's clock\)")
_STAMP = re.compile(r"(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3})")


class ArmWatch:
    """The arm's joint speed and position over time, from its state stream."""

    def __init__(self, bus: Any, cell: str) -> None:
        self._lock = threading.Lock()
        self.samples: deque[tuple[float, float, tuple[float, ...]]] = deque(maxlen=20_000)
        bus.subscribe(keys.arm_state(cell), ArmState, self._on)

    def _on(self, m: ArmState) -> None:
        with self._lock:
            self.samples.append((time.monotonic(), max(abs(v) for v in m.dq), tuple(m.q)))

    def last(self) -> tuple[float, float, tuple[float, ...]] | None:
        with self._lock:
            return self.samples[-1] if self.samples else None

    def moving(self) -> bool:
        s = self.last()
        return s is not None and time.monotonic() - s[0] < 0.5 and s[1] > MOVING_RAD_S

    def speed_at(self, t: float) -> float | None:
        """The speed of the last sample before ``t`` (None without one in the 0.5 s before)."""
        with self._lock:
            before = [s for s in self.samples if t - 0.5 <= s[0] <= t]
        return before[-1][1] if before else None

    def window(self, t0: float, t1: float) -> list[tuple[float, float, tuple[float, ...]]]:
        with self._lock:
            return [s for s in self.samples if t0 <= s[0] <= t1]

    def rest_after(self, t: float, timeout: float = 3.0) -> tuple[float | None, str]:
        """ms from ``t`` to the first sample at rest; (ms to the last sample, why) when the stream stopped."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for at, speed, _q in self.window(t, time.monotonic()):
                if speed < REST_RAD_S:
                    return 1e3 * (at - t), "at rest on the arm's state stream"
            time.sleep(0.02)
        after = self.window(t, time.monotonic())
        if not after:
            last = self.last()
            return (max(0.0, 1e3 * (last[0] - t)) if last else None), "the arm's state stream stopped"
        return None, f"still moving {timeout:.0f} s later"


@dataclass
class JobWatch:
    """Job states over time: events from the bus and the scheduler's database polled (the events
    published while the router is down are lost; the database keeps the state)."""

    db_path: Path
    history: list[tuple[float, int, str, str]] = field(default_factory=list)  # (t, job, state, message)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _stop: threading.Event = field(default_factory=threading.Event)

    def start(self, bus: Any, cell: str) -> JobWatch:
        bus.subscribe(keys.job_events(cell), JobEvent, lambda e: self._add(e.job_id, e.state, e.message))
        threading.Thread(target=self._poll, name="faults-jobs", daemon=True).start()
        return self

    def _add(self, job_id: int, state: str, message: str) -> None:
        with self._lock:
            last = next((h for h in reversed(self.history) if h[1] == job_id), None)
            if last is None or (last[2], last[3]) != (state, message):
                self.history.append((time.monotonic(), job_id, state, message))

    def _poll(self) -> None:
        while not self._stop.wait(0.1):
            try:
                for job_id, state, message in self.rows("SELECT id, state, COALESCE(error, message) FROM jobs"):
                    self._add(int(job_id), str(state), str(message or ""))
            except sqlite3.Error:
                pass  # not created yet, or mid-checkpoint

    def rows(self, sql: str, args: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
        return query(self.db_path, sql, args)

    def since(self, t: float, job_id: int | None = None) -> list[tuple[float, int, str, str]]:
        with self._lock:
            return [h for h in self.history if h[0] >= t and (job_id is None or h[1] == job_id)]

    def state(self, job_id: int) -> str | None:
        with self._lock:
            last = next((h for h in reversed(self.history) if h[1] == job_id), None)
        return last[2] if last else None

    def running(self, step: str | None = None) -> int | None:
        """The running job (in step ``step`` when given)."""
        got = self.rows("SELECT j.id, s.name FROM jobs j JOIN steps s ON s.job_id = j.id AND s.idx = j.step_index "
                        "WHERE j.state='running' LIMIT 1")
        if not got or (step is not None and got[0][1] != step):
            return None
        return int(got[0][0])

    def stop(self) -> None:
        self._stop.set()


def query(path: Path, sql: str, args: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Rows of a read-only query on a SQLite file another process writes (missing file: no rows)."""
    if not path.exists():
        return []
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5.0)
    try:
        return db.execute(sql, args).fetchall()
    finally:
        db.close()


def rest_line(cell: TempCell, t: float, wall: float, timeout: float = 3.0) -> tuple[float | None, str]:
    """ms from the fault (monotonic ``t``, wall clock ``wall``) until the arm was at rest, by the time stamp
    of the driver's log line saying so (the record's own time: how long the line takes to be relayed to
    this process does not count)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for line in _lines_since(cell, t):
            if _AT_REST.search(line.text):
                stamp = _STAMP.search(line.text)
                at = _wall(stamp.group(1)) if stamp else None
                wall_ms = 1e3 * (at - wall) if at is not None else 1e3 * (line.at - t)
                seen = next((ln for ln in _lines_since(cell, t) if "was lost mid-motion" in ln.text), None)
                stamp = _STAMP.search(seen.text) if seen is not None else None
                if stamp is None:
                    return wall_ms, f"driver: {line.text.split(': ', 1)[-1]}"
                saw = 1e3 * (_wall(stamp.group(1)) - wall)
                brake = float(_AT_REST.search(line.text).group(3))  # type: ignore[union-attr]
                # the fault reaches the driver in wall time; the arm brakes in its own (simulated) time
                return saw + brake, (f"the driver saw the loss {saw:.0f} ms after the fault, the arm was at rest "
                                     f"{brake:.0f} ms later on its clock ({wall_ms:.0f} ms on the wall clock)")
        time.sleep(0.05)
    return None, "the driver logged no stop"


def _wall(stamp: str) -> float:
    """A logging time stamp (local time, ms) as time.time()."""
    from datetime import datetime

    return datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S,%f").timestamp()


def _lines_since(cell: TempCell, t: float) -> list[LogLine]:
    with cell._lock:
        return [ln for ln in cell.lines if ln.at >= t]


def lines_matching(cell: TempCell, t0: float, pattern: str) -> list[LogLine]:
    rx = re.compile(pattern)
    return [ln for ln in _lines_since(cell, t0) if rx.search(ln.text)]


def store_counts(data_dir: Path) -> dict[str, Any]:
    """What the cell's stores hold: jobs and their steps, learning's demonstrations and model versions
    (rows whose file is missing counted apart), quality's verdicts per item."""
    out: dict[str, Any] = {}
    out["jobs"] = dict(query(data_dir / "jobs.db", "SELECT id, state FROM jobs"))
    learn = data_dir / "learning"
    demos = query(learn / "learning.db", "SELECT id, path FROM demonstrations")
    models = query(learn / "learning.db", "SELECT model_id, version, path FROM models")
    out["demonstrations"] = len(demos)
    out["models"] = len(models)
    out["learning_files_missing"] = sum(1 for row in [*demos, *models] if not (learn / str(row[-1])).exists())
    items = query(data_dir / "quality.db", "SELECT item_id, COUNT(*) FROM verdicts GROUP BY item_id")
    out["verdicts"] = dict(items)
    return out

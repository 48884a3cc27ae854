"""`flexcell replay IN.mcap`: a recording's raw channels published back on the bus, with the recorded timing.

The raw channels of a `flexcell record` file (message encoding ``msgpack``, topic = the original key) are
published with their payloads unchanged, under the chosen cell (``flexcell/<cell>/...``; the CLI's
default is ``replay``, not the live cell), in log-time order (the capture stamps), ``rate`` times as fast, once or in a loop. So
services and dashboards run against a recording as they would against the cell (vision's tracker on a
recorded demonstration, the Foxglove bridge on yesterday's run).

The schedule is absolute (message i goes out at ``t0 + (log_time_i - log_time_0) / rate``), so a late
message does not delay the ones after it; the last millisecond before each is spun, not slept, to keep
inter-message timing within a few percent of the recording.

Commands to devices (``flexcell.ServoTarget`` on ``<arm>/servo``) are not replayed unless asked for
(``commands=True``, `--commands`): replayed into a cell with a live arm driver they would move the arm.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from shared.errors import ConfigError

RAW_ENCODING = "msgpack"
# streams a driver obeys: replaying them into a live cell would move the hardware
COMMAND_SCHEMAS = frozenset({"flexcell.ServoTarget"})


@dataclass
class ReplayStats:
    published: Counter[str] = field(default_factory=Counter)
    loops: int = 0
    late_max_ms: float = 0.0
    late_ms: list[float] = field(default_factory=list)
    skipped_commands: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def late_median_ms(self) -> float:
        s = sorted(self.late_ms)
        return s[len(s) // 2] if s else 0.0

    def as_dict(self) -> dict[str, Any]:
        return {"messages": sum(self.published.values()), "keys": len(self.published), "loops": self.loops,
                "late_max_ms": self.late_max_ms, "late_median_ms": self.late_median_ms, "seconds": self.seconds,
                "skipped_commands": self.skipped_commands, "published": dict(self.published)}


def _retarget(key: str, cell: str | None) -> str:
    parts = key.split("/", 2)
    if cell is None or len(parts) < 3 or parts[0] != "flexcell":
        return key
    return f"flexcell/{cell}/{parts[2]}"


def _matches(key: str, exprs: list[Any]) -> bool:
    return not exprs or any(e.intersects(key) for e in exprs)


class Recording:
    """The raw channels of an MCAP file written by `flexcell record`."""

    def __init__(self, path: str | Path) -> None:
        from mcap.reader import make_reader

        self.path = Path(path)
        if not self.path.is_file():
            raise ConfigError(f"recording {self.path} does not exist (expected an .mcap file from `flexcell record`)")
        self._f = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        try:
            self.reader = make_reader(self._f)
            summary = self.reader.get_summary()
        except Exception as exc:  # noqa: BLE001 - the mcap library raises several kinds
            self._f.close()
            raise ConfigError(f"{self.path}: expected an MCAP file ({type(exc).__name__}: {exc})") from None
        if summary is None:
            self._f.close()
            raise ConfigError(f"{self.path}: the MCAP file has no summary (was the recording cut off?); "
                              f"expected a file that `flexcell record` finished")
        self.summary = summary
        self.raw = {cid: ch for cid, ch in summary.channels.items() if ch.message_encoding == RAW_ENCODING}
        if not self.raw:
            raise ConfigError(f"{self.path}: no raw flexcell channels (message encoding 'msgpack'); "
                              f"expected a file written by `flexcell record`")
        st = summary.statistics
        self.start_ns = st.message_start_time if st else 0
        self.end_ns = st.message_end_time if st else 0
        self.counts = {self.raw[c].topic: n for c, n in (st.channel_message_counts.items() if st else []) if c in self.raw}

    def topics(self, exprs: list[Any], *, commands: bool = False) -> list[str]:
        return sorted(ch.topic for ch in self.raw.values() if _matches(ch.topic, exprs)
                      and (commands or self.schema_of(ch) not in COMMAND_SCHEMAS))

    def schema_of(self, channel: Any) -> str:
        sch = self.summary.schemas.get(channel.schema_id)
        return channel.metadata.get("flexcell_schema") or (sch.name if sch is not None else "?")

    def messages(self, topics: list[str]) -> Iterator[tuple[str, int, bytes]]:
        for _schema, channel, message in self.reader.iter_messages(topics=topics, log_time_order=True):
            if channel.message_encoding == RAW_ENCODING:
                yield channel.topic, message.log_time, message.data

    def close(self) -> None:
        self._f.close()


class _Prefetch:
    """Read messages on a thread, up to ``ahead`` of them queued: decompressing a chunk must not stall the
    schedule."""

    def __init__(self, it: Iterator[tuple[str, int, bytes]], stop: threading.Event, ahead: int = 4096) -> None:
        self.q: queue.Queue = queue.Queue(maxsize=ahead)
        self.stop = stop
        self.error: BaseException | None = None
        threading.Thread(target=self._run, args=(it,), daemon=True, name="replay-read").start()

    def _run(self, it: Iterator[tuple[str, int, bytes]]) -> None:
        try:
            for item in it:
                while not self.stop.is_set():
                    try:
                        self.q.put(item, timeout=0.2)
                        break
                    except queue.Full:  # the player is behind (a slow rate): wait for it
                        continue
                if self.stop.is_set():
                    return
        except BaseException as exc:  # noqa: BLE001 - handed to the player
            self.error = exc
        finally:
            self.q.put(None)

    def __iter__(self) -> Iterator[tuple[str, int, bytes]]:
        while True:
            item = self.q.get()
            if item is None:
                if self.error is not None:
                    raise ConfigError(f"reading the recording failed: {self.error}") from None
                return
            yield item


def _wait_until(t: float, stop: threading.Event) -> None:
    while True:
        d = t - time.perf_counter()
        if d <= 0:
            return
        if d > 0.002:
            if stop.wait(d - 0.0015):
                return
        # spin the last ~1.5 ms: sleep's wake-up jitter is of that order on a loaded machine


def replay(bus: Any, path: str | Path, *, rate: float = 1.0, loop: bool = False, keys: list[str] | None = None,
           cell: str | None = None, stop: threading.Event | None = None, progress: bool = True,
           commands: bool = False) -> ReplayStats:
    """Publish the recording's raw messages on ``bus`` (see the module doc); returns what was published."""
    import zenoh
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    if not rate > 0:
        raise ConfigError(f"expected --rate > 0 (1 = recorded speed), got {rate}")
    exprs = [zenoh.KeyExpr(k) for k in (keys or [])]
    rec = Recording(path)
    stop = stop or threading.Event()
    stats = ReplayStats()
    topics = rec.topics(exprs, commands=commands)
    stats.skipped_commands = sorted(set(rec.topics(exprs, commands=True)) - set(topics))
    if not topics:
        rec.close()
        raise ConfigError(f"no channel of {rec.path} matches {keys or 'everything'} (device commands left out unless "
                          f"--commands); it has {sorted(ch.topic for ch in rec.raw.values())}")
    span = max(rec.end_ns - rec.start_ns, 1) / 1e9 / rate
    cols = [TextColumn(f"[bold]replaying[/bold] {rec.path.name} as cell {cell or bus.cell}"), BarColumn(),
            TextColumn("{task.percentage:>3.0f}% {task.fields[msgs]} msgs, loop {task.fields[loop]}"), TimeElapsedColumn()]
    t_start = time.perf_counter()
    try:
        with Progress(*cols, console=Console(stderr=True), disable=not progress) as prog:
            task = prog.add_task("", total=span, msgs=0, loop=1)
            for t in topics:  # declare every publisher before the clock starts (the first put would pay it)
                bus.has_subscribers(_retarget(t, cell))
            while not stop.is_set():
                first: int | None = None
                n = 0
                source = _Prefetch(rec.messages(topics), stop)
                t0 = time.perf_counter() + 0.05  # a head start for the reader
                for key, log_time, payload in source:
                    if stop.is_set():
                        break
                    if first is None:
                        first = log_time
                    due = t0 + (log_time - first) / 1e9 / rate
                    _wait_until(due, stop)
                    late = (time.perf_counter() - due) * 1e3
                    stats.late_max_ms = max(stats.late_max_ms, late)
                    if len(stats.late_ms) < 100_000:
                        stats.late_ms.append(late)
                    out = _retarget(key, cell)
                    bus.publish_raw(out, payload, reliable=True)
                    stats.published[out] += 1
                    n += 1
                    if n % 50 == 0:
                        prog.update(task, completed=(log_time - first) / 1e9 / rate, msgs=sum(stats.published.values()))
                stats.loops += 1
                prog.update(task, completed=span, msgs=sum(stats.published.values()))
                if not loop:
                    break
                prog.reset(task, total=span, msgs=sum(stats.published.values()), loop=stats.loops + 1)
    except KeyboardInterrupt:
        pass
    finally:
        rec.close()
    stats.seconds = time.perf_counter() - t_start
    return stats

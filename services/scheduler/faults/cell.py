"""A throw-away simulated cell for the fault bench: deploy/sim.toml copied to a temp dir with a free router
port and its own data dir, supervised in this process (so the bench can kill -9 its children by pid).

Processes are named only through the deployment data (their ``kind`` and ``name``); nothing here imports a
service.
"""

from __future__ import annotations

import shutil
import tempfile
import threading
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from shared.launcher import Child, Supervisor
from shared.testing_bus import free_port, write_deployment

#: kinds the fault bench leaves out: browser front ends with fixed ports, no part in a job
FRONT_ENDS = ("foxglove", "console")


def copy_deployment(src: Path, folder: Path, *, drop_kinds: tuple[str, ...] = FRONT_ENDS,
                    options: dict[str, dict[str, Any]] | None = None) -> Path:
    """``src`` rewritten into ``folder/deploy.toml``: a free loopback port, ``folder/data`` as data dir,
    without the ``drop_kinds`` processes; ``options[name]`` are merged into that process's table."""
    raw = tomllib.loads(src.read_text())
    procs = [dict(p) for p in raw.get("process", []) if p.get("kind") not in drop_kinds]
    for p in procs:
        p.update((options or {}).get(p["name"], {}))
    return write_deployment(folder / "deploy.toml", free_port(), procs, cell=raw["cell"]["name"],
                            devices=raw.get("devices", {}), data_dir=folder / "data")


@dataclass
class LogLine:
    at: float  # time.monotonic() when the launcher relayed it
    process: str
    text: str


@dataclass
class TempCell:
    """A supervised cell in a temp dir; ``lines`` keeps every relayed output line (for the faults' checks)."""

    folder: Path
    deploy: Path
    sup: Supervisor
    lines: list[LogLine] = field(default_factory=list)
    _thread: threading.Thread | None = None
    _logs: dict[str, IO[str]] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    watchers: list[Callable[[LogLine], None]] = field(default_factory=list)

    def echo(self, name: str, _color: str, text: str) -> None:
        line = LogLine(time.monotonic(), name, text)
        with self._lock:
            self.lines.append(line)
            f = self._logs.get(name)
            if f is None:
                f = self._logs[name] = open(self.folder / f"{name}.log", "a", buffering=1)  # noqa: SIM115
            f.write(f"{time.strftime('%H:%M:%S')}.{int(time.time() * 1e3) % 1000:03d} {text}\n")
        for w in list(self.watchers):
            w(line)

    def child(self, name: str) -> Child:
        for c in self.sup.children:
            if c.cfg.name == name:
                return c
        raise KeyError(f"no process {name!r} in {self.deploy}")

    def names(self, kind: str | None = None) -> list[str]:
        return [c.cfg.name for c in self.sup.children if kind is None or c.cfg.kind == kind]

    def pids(self) -> dict[str, int]:
        """Process name -> pid of the running children."""
        return {c.cfg.name: c.popen.pid for c in self.sup.children
                if c.popen is not None and c.popen.poll() is None}

    def supervise(self) -> None:
        """Supervisor.run_forever's loop without its signal handlers (those need the main thread)."""
        last_status = 0.0
        try:
            while not self.sup.stopping.is_set():
                self.sup.poll()
                if time.monotonic() - last_status > 1.0:
                    self.sup.publish_status()
                    last_status = time.monotonic()
                self.sup.stopping.wait(0.1)
        finally:
            self.sup.stop()

    def stop(self) -> None:
        self.sup.stopping.set()
        if self._thread is not None:
            self._thread.join(60.0)
        for f in self._logs.values():
            f.close()


def start_cell(deploy: Path, *, keep: bool = False) -> TempCell:
    """Start every process of ``deploy`` (from :func:`copy_deployment`; its folder holds the logs),
    supervised in a background thread."""
    folder = deploy.parent
    cell = TempCell(folder, deploy, Supervisor(deploy, None, grace_s=5.0))
    cell.sup._echo = cell.echo
    cell.sup.start()
    cell._thread = threading.Thread(target=cell.supervise, name="faults-supervisor", daemon=True)
    cell._thread.start()
    if not keep:
        import atexit

        atexit.register(shutil.rmtree, folder, True)
    return cell


def temp_folder() -> Path:
    return Path(tempfile.mkdtemp(prefix="flexcell-faults-"))

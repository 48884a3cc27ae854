"""Process kinds a deployment file can name, and the context each process runs in.

Adding a service: write ``run(ctx: ProcessContext) -> None`` in its ``main.py`` and add one line to
:data:`PROCESS_KINDS`. ``run`` must return soon after ``ctx.stop`` is set.
"""

from __future__ import annotations

import difflib
import importlib
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shared.bus import Bus
from shared.errors import ConfigError
from shared.settings import Deployment, ProcessConfig

if TYPE_CHECKING:
    from shared.cell import Cell

PROCESS_KINDS: dict[str, str] = {
    "router": "shared.router:run",
    "linkproxy": "shared.linkproxy:run",
    "heartbeat": "shared.heartbeat:run",
    "drivers": "drivers.node:run",
    "learning": "services.learning.main:run",
    "planning": "services.planning.main:run",
    "vision": "services.vision.main:run",
    "quality": "services.quality.main:run",
    "scheduler": "services.scheduler.main:run",
    "foxglove": "services.foxglove.main:run",
    "console": "services.console.main:run",
}


@dataclass
class ProcessContext:
    deployment: Deployment
    process: ProcessConfig
    bus: Bus | None
    stop: threading.Event = field(default_factory=threading.Event)
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("flexcell"))

    @property
    def options(self) -> dict[str, Any]:
        return self.process.options

    @property
    def cell(self) -> str:
        return self.deployment.cell.name

    @cached_property
    def cell_description(self) -> Cell:
        """The cell description (deploy/cell.toml or the deployment's ``[cell] file``), read once per process:
        every part of the process takes it from here, so the sim, planning and vision see one world."""
        from shared.cell import load_cell, use_cell

        return use_cell(load_cell(self.deployment.cell_file))

    @property
    def data_dir(self) -> Path:
        d = self.deployment.data_dir
        d.mkdir(parents=True, exist_ok=True)
        return d


def resolve_kind(kind: str) -> Callable[[ProcessContext], None]:
    target = PROCESS_KINDS.get(kind)
    if target is None:
        close = difflib.get_close_matches(kind, PROCESS_KINDS, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ConfigError(f"unknown process kind {kind!r}: expected one of {sorted(PROCESS_KINDS)}{hint}")
    module, _, func = target.partition(":")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        raise ConfigError(f"process kind {kind!r} needs module {module}, which is not installed or not written yet ({exc})") from exc
    return getattr(mod, func)

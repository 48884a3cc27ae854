"""The process-wide World that sim backends attach to when none is passed explicitly.

All sim backends opened in one process share one :class:`~drivers.sim.world.World` (the arm carries the
FT sensor and the tool, the cameras see the arm). Tests pass ``world=`` to each backend; the driver node
calls :func:`set_shared_world` once and opens the devices by address.
"""

from __future__ import annotations

import threading
from typing import Any

from drivers.sim.world import World
from shared.cell import Cell, process_cell

_lock = threading.Lock()
_world: World | None = None


def shared_world() -> World:
    """The shared world, created (seed 0, default cell) on first use."""
    global _world
    with _lock:
        if _world is None:
            _world = World()
        return _world


def set_shared_world(world: World | None) -> None:
    global _world
    with _lock:
        _world = world


class SimBacked:
    """The world of a sim backend: the one passed as ``world=``, else the process's shared world (attached
    at connect). Its features come from the cell before any world exists: the world's, else the process's."""

    def __init__(self, address: Any, world: World | None = None, **kwargs: Any) -> None:
        self._world_arg = world
        self.world: World | None = None
        super().__init__(address, **kwargs)  # type: ignore[call-arg]

    @property
    def sim_cell(self) -> Cell:
        return self._world_arg.cell if self._world_arg is not None else process_cell()

    def _connect(self) -> None:
        self.world = self._world_arg or shared_world()

    def _close(self) -> None:
        pass

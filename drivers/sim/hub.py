"""The process-wide World that sim backends attach to when none is passed explicitly.

All sim backends opened in one process share one :class:`~drivers.sim.world.World` (the arm carries the
FT sensor and the tool, the cameras see the arm). Tests pass ``world=`` to each backend; the driver node
calls :func:`set_shared_world` once and opens the devices by address.
"""

from __future__ import annotations

import threading

from drivers.sim.world import World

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

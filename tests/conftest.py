"""The fixtures every test package shares: routers on loopback and deployments of service processes.

``router`` is a router of the test's own (a test that restarts or partitions it); ``session_router`` one
router for the whole session, for tests that only wire a service or two to it (each under a cell name
of its own, so their keys never meet). ``deployment_with`` writes a deployment of the given processes
(shared.testing_bus.write_deployment) with one of the two routers running; run its processes with
``start_process`` (real OS processes) or ``in_process`` (a thread, for wiring tests).
"""

import os
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from shared.settings import ZenohConfig
from shared.testing_bus import free_port, router_process, write_deployment


@pytest.fixture
def router():
    """A real `flexcell router` OS process on a free loopback port; yields its endpoint string."""
    with router_process(free_port()) as ep:
        yield ep


@pytest.fixture(scope="session")
def session_router() -> Iterator[str]:
    """One `flexcell router` process for the session; yields its endpoint string."""
    with router_process(free_port()) as ep:
        yield ep


@pytest.fixture
def zcfg(router) -> ZenohConfig:
    return ZenohConfig(mode="client", connect=[router], multicast_scouting=False)


@pytest.fixture
def deployment_with(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Callable[..., Path]]:
    """``make(processes, cell=..., devices=..., shared_router=False) -> deploy.toml`` in the test's tmp_path
    (data in tmp_path/data), with a router of its own running until the test ends, or the session's."""
    with ExitStack() as stack:
        def make(processes: list[dict[str, Any]], *, cell: str = "test", devices: dict[str, str] | None = None,
                 shared_router: bool = False) -> Path:
            if shared_router:
                port = int(request.getfixturevalue("session_router").rsplit(":", 1)[1])
            else:
                port = free_port()
                stack.enter_context(router_process(port))
            return write_deployment(tmp_path / "deploy.toml", port, processes, cell=cell, devices=devices,
                                    data_dir=tmp_path / "data")

        yield make

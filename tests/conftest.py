import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from shared.settings import ZenohConfig  # noqa: E402
from shared.testing_bus import free_port, router_process  # noqa: E402


@pytest.fixture
def router():
    """A real `flexcell router` OS process on a free loopback port; yields its endpoint string."""
    with router_process(free_port()) as ep:
        yield ep


@pytest.fixture
def zcfg(router) -> ZenohConfig:
    return ZenohConfig(mode="client", connect=[router], multicast_scouting=False)

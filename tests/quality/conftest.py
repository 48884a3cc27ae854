import time

import pytest


@pytest.fixture
def quality_bus(deployment_with):
    """A client bus of a cell whose quality service runs in this process (shared.testing_bus.in_process) on
    the session's router: what a test of the service's wiring needs."""
    from shared.bus import Bus
    from shared.settings import load_deployment
    from shared.testing_bus import in_process

    deploy = deployment_with([{"name": "quality", "kind": "quality"}], cell="qualitytest", shared_router=True)
    with in_process(deploy, "quality"), Bus.open(load_deployment(deploy).zenoh, cell="qualitytest", process="t") as bus:
        time.sleep(0.5)  # until the service's RPCs are declared
        yield bus

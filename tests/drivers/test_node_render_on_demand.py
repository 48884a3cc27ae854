"""Camera streams are rendered only while someone subscribes (zenoh matching status)."""

from __future__ import annotations

import time

from drivers.node import DriverNode
from shared.bus import Bus
from shared.messages import CameraFrame, keys
from shared.settings import ZenohConfig, load_deployment


def test_cameras_render_only_for_subscribers(zcfg: ZenohConfig) -> None:
    devices = {"camera_left": "sim://camera/left"}
    dep = load_deployment(None, cell={"name": "t"}, zenoh=zcfg.model_dump(), devices=devices)
    with Bus.open(zcfg, cell="t", process="drivers") as bus, Bus.open(zcfg, cell="t", process="viewer") as viewer:
        node = DriverNode(bus, dep, {"devices": ["camera_left"], "camera_fps": 10.0})
        cam = node.devices["camera_left"]
        node.start()
        try:
            time.sleep(1.0)
            assert cam._index == 0
            got: list[CameraFrame] = []
            viewer.subscribe(keys.camera("t", "left", "rgb"), CameraFrame, got.append)
            end = time.monotonic() + 10.0
            while len(got) < 3 and time.monotonic() < end:
                time.sleep(0.1)
            assert len(got) >= 3 and got[-1].data.shape == (480, 640, 3)
        finally:
            node.close()

"""A stand-in for the drivers and the scheduler: the cell's streams at the sim's rates, as real flexcell
messages on a real bus, without MuJoCo. For the bridge/record benchmarks and the tools tests, where
what matters is the traffic (rates, sizes, keys), not the physics.

    with SyntheticCell(bus, cameras={"left": "rgb", "depth": "depth"}, camera_fps=15):
        ...   # arm/state 125 Hz, ft/wrench 100 Hz, tension/reading 100 Hz, toolchanger 20 Hz, cameras, jobs 1 Hz

``python -m shared.synthetic_cell ENDPOINT CELL SECONDS [CAMERA_FPS]`` runs it as its own process and
prints one JSON line of what it published per key.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from collections import Counter
from typing import Any

import numpy as np

from shared.messages import (
    ArmState,
    CameraFrame,
    JobEvent,
    TensionReading,
    ToolChangerState,
    WireState,
    Wrench,
    keys,
)

JOINTS = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"]
HOME = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])


def test_pattern(size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """A frame that compresses like the sim's renders of the cell (smooth shading, a few objects, no sensor
    noise: MuJoCo adds none), not like white noise: zstd and JPEG costs then resemble the real streams'
    (measured: a render of camera left takes 24 KB and 0.6 ms per frame with zstd, this pattern 43 KB and 1.0 ms)."""
    import cv2

    h, w = size
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    texture = 12 * np.sin(xx / 5.0) * np.cos(yy / 3.0) * (yy > h / 2)  # a textured floor, like the cell's table
    base = np.stack([90 + 60 * yy / h + texture, 100 + 40 * xx / w + texture, 110 + 30 * (xx + yy) / (w + h)], axis=-1)
    img = np.ascontiguousarray(base.astype(np.uint8))
    for i in range(12):
        c = tuple(int(v) for v in rng.integers(30, 230, 3))
        x, y = int(rng.integers(0, w - 80)), int(rng.integers(0, h - 80))
        if i % 2:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(20, 120)), y + int(rng.integers(20, 90))), c, -1)
        else:
            cv2.circle(img, (x + 40, y + 40), int(rng.integers(8, 40)), c, -1)
    depth = (1.2 + 0.3 * yy / h).astype(np.float32)
    return img, depth


class SyntheticCell:
    def __init__(self, bus: Any, *, cameras: dict[str, str] | None = None, camera_fps: float = 15.0,
                 arm_hz: float = 125.0, sensor_hz: float = 100.0, size: tuple[int, int] = (480, 640),
                 only_cameras: bool = False) -> None:
        self.bus = bus
        self.cameras = dict(cameras or {})
        self.camera_fps = camera_fps
        self.arm_hz, self.sensor_hz = arm_hz, sensor_hz
        self.size = size
        self.only_cameras = only_cameras
        self.sent: Counter[str] = Counter()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._rgb, self._depth = test_pattern(size)

    def _loop(self, rate: float, fn: Any) -> None:
        period = 1.0 / rate
        t_next = time.perf_counter()
        i = 0
        while not self._stop.is_set():
            fn(i)
            i += 1
            t_next += period
            delay = t_next - time.perf_counter()
            if delay > 0:
                self._stop.wait(delay)
            elif delay < -1.0:  # far behind (a stalled machine): resynchronise rather than burst
                t_next = time.perf_counter()

    def _pub(self, key: str, msg: Any, reliable: bool = False) -> None:
        self.bus.publish(key, msg, reliable=reliable)
        self.sent[key] += 1

    def _arm(self, i: int) -> None:
        t = i / self.arm_hz
        q = HOME + 0.3 * np.sin(2 * math.pi * 0.2 * t + np.arange(6))
        self._pub(keys.arm_state(self.bus.cell), ArmState(joint_names=JOINTS, q=q.tolist(), dq=[0.0] * 6, tau=[0.0] * 6,
                                                          tcp_pose=[0.5, 0.1, 0.9, 0, 0, 0, 1], tool="winding_nozzle"))

    def _sensors(self, i: int) -> None:
        t = i / self.sensor_hz
        c = self.bus.cell
        self._pub(keys.wrench(c), Wrench(force=[0.1, -0.2, 5.0 + math.sin(t)], torque=[0.0, 0.01, 0.0]))
        self._pub(keys.tension(c), TensionReading(tension_n=4.0 + math.sin(2 * math.pi * 0.5 * t), state=WireState.in_range,
                                                  wire_out_m=0.01 * t, range_n=(1.5, 8.25)))

    def _slow(self, i: int) -> None:
        c = self.bus.cell
        self._pub(keys.toolchanger(c), ToolChangerState(locked=True, tool_present=True, tool="winding_nozzle"))
        if i % 20 == 0:
            self._pub(keys.job_events(c), JobEvent(job_id=1, kind="winding_lab", state="running", step="wind",
                                                   step_index=i // 20, n_steps=100, progress=min(i / 2000, 1.0)),
                      reliable=True)

    def _camera(self, cam: str, stream: str, i: int) -> None:
        K = [500.0, 0.0, 319.5, 0.0, 500.0, 239.5, 0.0, 0.0, 1.0]
        T = np.eye(4)
        T[:3, 3] = [1.0, 0.0, 1.5]
        data = self._rgb if stream == "rgb" else self._depth
        self._pub(keys.camera(self.bus.cell, cam, stream),  # type: ignore[arg-type]
                  CameraFrame(camera=cam, encoding="rgb8" if stream == "rgb" else "depth32f", data=data, K=K,
                              world_T_camera=T.ravel().tolist(), frame_index=i))

    def start(self) -> SyntheticCell:
        loops: list[tuple[float, Any]] = []
        if not self.only_cameras:
            loops += [(self.arm_hz, self._arm), (self.sensor_hz, self._sensors), (20.0, self._slow)]
        for cam, stream in self.cameras.items():
            for s in stream.split("+"):
                loops.append((self.camera_fps, lambda i, cam=cam, s=s: self._camera(cam, s, i)))
        for rate, fn in loops:
            th = threading.Thread(target=self._loop, args=(rate, fn), daemon=True)
            th.start()
            self._threads.append(th)
        return self

    def stop(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2.0)

    def __enter__(self) -> SyntheticCell:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main(argv: list[str]) -> int:
    from shared.bus import Bus
    from shared.settings import ZenohConfig

    endpoint, cell, seconds = argv[0], argv[1], float(argv[2])
    fps = float(argv[3]) if len(argv) > 3 else 15.0
    cams = json.loads(argv[4]) if len(argv) > 4 else {"left": "rgb", "right": "rgb", "depth": "rgb+depth",
                                                      "hand_left": "rgb", "hand_right": "rgb"}
    only = len(argv) > 5 and argv[5] == "cameras"
    with Bus.open(ZenohConfig(connect=[endpoint]), cell=cell, process="synthetic-cell") as bus:
        print("ready", flush=True)
        with SyntheticCell(bus, cameras=cams, camera_fps=fps, only_cameras=only) as sc:
            time.sleep(seconds)
        time.sleep(0.3)
        print(json.dumps(dict(sc.sent)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

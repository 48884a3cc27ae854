"""Steps a World from a background thread at a real-time factor (1.0 = wall clock, None = flat out)."""

from __future__ import annotations

import threading
import time

from drivers.sim.world import World


class WorldRunner:
    def __init__(self, world: World, rtf: float | None = 1.0, chunk_steps: int = 1) -> None:
        if rtf is not None and rtf <= 0:
            raise ValueError(f"expected a positive real-time factor or None, got {rtf}")
        self.world = world
        self.rtf = rtf
        self.chunk = max(1, int(chunk_steps))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.behind_s = 0.0  # how far the sim lagged the wall clock at the last check
        self._t_wall0 = 0.0
        self._t_sim0 = 0.0

    def start(self) -> WorldRunner:
        self._stop.clear()
        self._t_wall0, self._t_sim0 = time.perf_counter(), self.world.time
        self._thread = threading.Thread(target=self._loop, name="world-runner", daemon=True)
        self._thread.start()
        return self

    def _loop(self) -> None:
        w = self.world
        while not self._stop.is_set():
            w.step(self.chunk)
            if self.rtf is None:
                continue
            target_wall = self._t_wall0 + (w.time - self._t_sim0) / self.rtf
            ahead = target_wall - time.perf_counter()
            if ahead > 0.0005:
                time.sleep(ahead)
            elif ahead < -0.25:  # more than 250 ms behind: re-anchor rather than sprint
                self.behind_s = -ahead
                self._t_wall0, self._t_sim0 = time.perf_counter(), w.time

    def measured_rtf(self, seconds: float = 1.0) -> float:
        t0, s0 = time.perf_counter(), self.world.time
        time.sleep(seconds)
        return (self.world.time - s0) / (time.perf_counter() - t0)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

"""Vision's safety loop: a SafetyState on ``keys.safety(cell)`` for every depth frame, and periodically.

The newest depth frame goes to a worker thread that decides on it (:class:`services.vision.safety
.SafetyMonitor`): frames that arrive while it is busy replace each other, so the decision is always on the
latest frame and the latency never accumulates. A periodic tick repeats the last decision, or stops the
cell when the depth stream went silent for ``stale_stop_s``. Points near the arm (from ``ArmState`` and
the one robot model, :class:`shared.robot.Kinematics`, with the mounted tool's geometry and a held part)
are not a person.
"""

from __future__ import annotations

import bisect
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from services.vision import api
from services.vision.camera import PinholeCamera
from services.vision.frames import FrameCache
from services.vision.safety import SafetyMonitor, Zone, arm_filter
from shared.errors import ValidationFailed
from shared.messages import Ack, ArmState, CameraFrame, SafetyState, keys


class SafetyLoop:
    """The safety monitor's state: reference, last decision, the arm's recent joints for the self-filter."""

    def __init__(self, bus: Any, frames: FrameCache, log: Any, zone: Zone | None, depth_name: str = "depth",
                 stale_stop_s: float = 1.0, tick_period_s: float = 0.1, use_arm_filter: bool = True,
                 held_radius_m: float = 0.1, person_min_height_m: float = 0.5) -> None:
        self.bus, self.frames, self.log, self.zone = bus, frames, log, zone
        self.depth_name, self.stale_stop_s, self.tick_period_s = depth_name, stale_stop_s, tick_period_s
        self.use_arm_filter, self.held_radius_m = use_arm_filter, held_radius_m
        self.person_min_height_m = person_min_height_m
        self._last_tick: float | None = None
        self._stale_deferred = False
        self.monitor: SafetyMonitor | None = None
        self.last_depth_t = 0.0
        self.last_state: SafetyState | None = None
        self.arm_q: np.ndarray | None = None
        self.arm_tool: str | None = None  # the mounted tool (ArmState.tool), part of the self-filter
        self._tools: dict[str, Any] = {}
        self._kin: Any = None
        self._depth_cv = threading.Condition()
        self._publish_lock = threading.Lock()
        self._depth_next: CameraFrame | None = None
        self.arm_history: deque[tuple[int, np.ndarray, str | None]] = deque(maxlen=1000)  # 2 s at 500 Hz
        self._filters: list[tuple[np.ndarray, str | None, Any]] = []  # the last few self-filters built

    # ----------------------------------------------------------------------------------------- arm
    def on_arm(self, msg: ArmState) -> None:
        """Keep the arm's joint positions: the safety monitor must not take the arm for a person."""
        if len(msg.q) == 6:
            self.arm_q = np.asarray(msg.q, float)
            self.arm_tool = msg.tool
            self.arm_history.append((msg.stamp_ns, self.arm_q, msg.tool))

    def preload(self) -> None:
        """Load the arm model now, so the first safety decision does not wait for Pinocchio."""
        if self.use_arm_filter and self._kin is None:
            try:
                from shared.cell import process_cell
                from shared.robot import Kinematics
                cell = process_cell()  # the process's (ProcessContext.cell_description)
                self._kin = Kinematics(world_T_base=cell.robot_base)
                self._tools = dict(cell.tools)
            except Exception as exc:  # noqa: BLE001 - without the model the filter is off, and we say so
                self.use_arm_filter = False
                self.log.warning("arm self-filter off (no robot model: %s); the moving arm may trigger stops", exc)

    def _arm_at(self, stamp_ns: int) -> tuple[np.ndarray, str | None]:
        """The arm's joints and tool at ``stamp_ns`` (the state nearest in time, of the last 2 s)."""
        hist = list(self.arm_history)
        if not hist:
            assert self.arm_q is not None
            return self.arm_q, self.arm_tool
        i = bisect.bisect_left([h[0] for h in hist], stamp_ns)
        near = min(hist[max(i - 1, 0):i + 1], key=lambda h: abs(h[0] - stamp_ns))
        return near[1], near[2]

    def _filter_for(self, q: np.ndarray, tool: str | None) -> Any:
        for fq, ft, f in self._filters:
            if ft == tool and np.abs(q - fq).max() <= 1e-3:  # rebuilt only when the arm moved or the tool changed
                return f
        f = arm_filter(self._kin, q, tool=self._tools.get(tool) if tool else None,
                       held_radius_m=self.held_radius_m if tool else 0.0)
        self._filters = [*self._filters[-3:], (q, tool, f)]
        return f

    def _exclude(self, stamp_ns: int | None = None) -> Any:
        """The self-filter for a depth frame captured at ``stamp_ns``: the arm where it was then, and where
        it is now. On a loaded machine a frame is decided on after the arm has moved on; masked with the
        latest joints only, the arm's own image stopped the cell as a person in the zone."""
        if not self.use_arm_filter or self.arm_q is None:
            return None
        if self._kin is None:
            self.preload()
            if self._kin is None:
                return None
        now = self._filter_for(self.arm_q, self.arm_tool)
        if stamp_ns is None:
            return now
        q, tool = self._arm_at(stamp_ns)
        then = self._filter_for(q, tool)
        if then is now:
            return now
        return lambda pts: np.asarray(then(pts)) | np.asarray(now(pts))

    # ----------------------------------------------------------------------------------------- decisions
    def on_frame(self, stream: str, msg: CameraFrame) -> None:
        if stream == "depth" and msg.camera == self.depth_name:
            self.on_depth(msg)

    def on_depth(self, msg: CameraFrame) -> None:
        """Hand the newest depth frame to the safety worker (it replaces one not yet decided on)."""
        if msg.encoding != "depth32f" or msg.data.ndim != 2:
            return
        self.last_depth_t = time.monotonic()
        self._stale_deferred = False
        with self._depth_cv:
            self._depth_next = msg
            self._depth_cv.notify()

    def safety_worker(self, stop: threading.Event) -> None:
        """Thread: decide on the newest depth frame, publish SafetyState."""
        while not stop.is_set():
            with self._depth_cv:
                while self._depth_next is None and not stop.is_set():
                    self._depth_cv.wait(0.2)
                msg, self._depth_next = self._depth_next, None
            if msg is None:
                continue
            try:
                self.decide(msg)
            except Exception as exc:  # noqa: BLE001 - a bad frame must not end the safety loop
                self.log.warning("safety decision failed on frame %d: %s", msg.frame_index, exc)

    def start_worker(self, stop: threading.Event) -> threading.Thread:
        th = threading.Thread(target=self.safety_worker, args=(stop,), name="vision-safety", daemon=True)
        th.start()
        return th

    def decide(self, msg: CameraFrame) -> None:
        if self.monitor is None:
            self.capture_background(msg)
        assert self.monitor is not None
        self.monitor.exclude = self._exclude(msg.stamp_ns)
        d = self.monitor.update(np.asarray(msg.data, np.float32), msg.stamp_ns)
        self.publish_safety(SafetyState(stop=d.stop, zone_clear=d.zone_clear, reason=d.reason,
                                        min_distance_m=d.min_distance_m, source_frame_stamp_ns=msg.stamp_ns))

    def capture_background(self, msg: CameraFrame | None = None) -> None:
        msg = msg or self.frames.frame(self.depth_name, "depth", after=0.0)
        cam = PinholeCamera.from_frame(msg)
        if self.zone is None:
            raise ValidationFailed("expected a danger zone (cell description or option zone_radius_m)")
        self.monitor = SafetyMonitor(cam, np.asarray(msg.data, np.float32), self.zone,
                                     min_height_m=self.person_min_height_m)
        self.log.info("safety reference captured from %s frame %d", msg.camera, msg.frame_index)

    def publish_safety(self, state: SafetyState) -> None:
        with self._publish_lock:  # the worker and the periodic tick share the key (and its sequence)
            self.last_state = state
            self.bus.publish(keys.safety(self.bus.cell), state)

    def safety_tick(self, now: float | None = None) -> None:
        """Periodic state: repeat the last decision, or stop when the depth stream went silent.

        A tick that itself ran late (this process was not scheduled, e.g. the GIL held by other work) does
        not judge the stream on its own: the frames delivered during the stall have not been handed over
        yet. It waits one tick, once per silence; the next tick, late or not, stops."""
        now = time.monotonic() if now is None else now
        gap = now - self._last_tick if self._last_tick is not None else 0.0
        late = gap > 2.5 * self.tick_period_s
        self._last_tick = now
        if self.monitor is None:
            self.publish_safety(SafetyState(stop=False, zone_clear=False, reason="waiting for depth frames"))
        elif now - self.last_depth_t > self.stale_stop_s and late and not self._stale_deferred:
            self._stale_deferred = True
            self.log.info("safety tick %.0f ms after the last one; the depth stream is judged at the next tick",
                          gap * 1e3)
        elif now - self.last_depth_t > self.stale_stop_s:
            self.monitor.stopped = True
            self.publish_safety(SafetyState(stop=True, zone_clear=False,
                                            reason=f"no depth frame for {self.stale_stop_s:.1f} s"))
        elif self.last_state is not None:
            s = self.last_state
            self.publish_safety(SafetyState(stop=s.stop, zone_clear=s.zone_clear, reason=s.reason,
                                            min_distance_m=s.min_distance_m, source_frame_stamp_ns=s.source_frame_stamp_ns))

    def resume_safety(self, req: api.ResumeSafetyRequest) -> Ack:
        if self.monitor is None:
            return Ack(ok=False, detail="no safety reference yet")
        ok = self.monitor.resume()
        return Ack(ok=ok, detail="resumed" if ok else "zone not clear")

    def capture(self, req: api.CaptureBackgroundRequest) -> Ack:
        self.capture_background()
        return Ack(ok=True)

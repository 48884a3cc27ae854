"""Vision's frame cache: the latest frame per camera stream, subscribed on demand, judged by capture stamp.

RGB streams are taken on first use and dropped when nobody used them for ``idle_unsubscribe_s`` (the sim
renders only frames somebody subscribes to, and rendering is the cell's largest CPU cost). Every frame is
handed to ``listener(stream, frame)`` after it is kept (the safety loop takes depth frames, a tracking
session the stereo pair's RGB frames).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from services.vision.camera import PinholeCamera, StereoRig
from shared.errors import NotFound
from shared.messages import CameraFrame, keys


class FrameCache:
    """The latest frame of every subscribed (camera, stream)."""

    def __init__(self, bus: Any, frame_timeout_s: float = 3.0, idle_unsubscribe_s: float = 10.0,
                 listener: Callable[[str, CameraFrame], None] | None = None,
                 busy: Callable[[], bool] = lambda: False) -> None:
        self.bus = bus
        self.frame_timeout_s, self.idle_unsubscribe_s = frame_timeout_s, idle_unsubscribe_s
        self.listener = listener
        self.busy = busy  # while true (a tracking session runs) no stream is dropped
        self.lock = threading.Lock()
        self.latest: dict[tuple[str, str], CameraFrame] = {}
        self.subs: dict[tuple[str, str], list[Any]] = {}  # (camera, stream) -> [Subscription, last use]

    def subscribe(self, camera: str, stream: str) -> None:
        """Subscribe to a camera stream if not yet."""
        key = (camera, stream)
        with self.lock:
            if key in self.subs:
                self.subs[key][1] = time.monotonic()
                return
            self.subs[key] = [None, time.monotonic()]
        sub = self.bus.subscribe(keys.camera(self.bus.cell, camera, stream), CameraFrame,
                                 lambda m: self.on_frame(stream, m))
        with self.lock:
            self.subs[key][0] = sub

    def drop_idle_streams(self) -> None:
        """Unsubscribe RGB streams nobody used for ``idle_unsubscribe_s`` (not while busy)."""
        if self.busy():
            return
        now = time.monotonic()
        with self.lock:
            idle = [k for k, (sub, used) in self.subs.items()
                    if k[1] == "rgb" and sub is not None and now - used > self.idle_unsubscribe_s]
            subs = [self.subs.pop(k)[0] for k in idle]
            for k in idle:
                self.latest.pop(k, None)
        for sub in subs:
            sub.close()

    def on_frame(self, stream: str, msg: CameraFrame) -> None:
        with self.lock:
            self.latest[(msg.camera, stream)] = msg
        if self.listener is not None:
            self.listener(stream, msg)

    def frame(self, camera: str, stream: str = "rgb", after: float | None = None,
              timeout: float | None = None) -> CameraFrame:
        """The latest frame of a camera stream captured at or after wall-clock time ``after`` (seconds since
        the epoch; default: now, i.e. a view of the scene as it is when asked), subscribing on first use.

        Frames are judged by their capture stamp, not by when they arrive: a frame rendered just before
        the arm moved can arrive after the move, and a stereo pair with one such frame triangulates
        nonsense. This needs the camera host's clock synchronised with this one (NTP/PTP)."""
        self.subscribe(camera, stream)
        after_ns = time.time_ns() if after is None else int(after * 1e9)
        deadline = time.monotonic() + (self.frame_timeout_s if timeout is None else timeout)
        while True:
            with self.lock:
                f = self.latest.get((camera, stream))
            if f is not None and f.stamp_ns >= after_ns:
                return f
            if time.monotonic() > deadline:
                if f is not None:
                    raise NotFound(f"expected a {stream} frame from camera {camera!r} captured after the request, the "
                                   f"newest is stamped {(after_ns - f.stamp_ns) * 1e-9:.2f} s before it (camera stalled, "
                                   "or its host's clock is behind this one's?)", camera=camera)
                raise NotFound(f"expected a {stream} frame from camera {camera!r} on the bus, none received within "
                               f"{self.frame_timeout_s:.1f} s (is the camera driver running?)", camera=camera)
            time.sleep(0.005)

    def rig(self, pair: tuple[str, ...]) -> tuple[StereoRig, CameraFrame, CameraFrame]:
        """A stereo pair of frames both captured after now, and the rig their intrinsics and poses make."""
        now = time.time()
        left, right = pair
        self.subscribe(right, "rgb")
        fl, fr = self.frame(left, after=now), self.frame(right, after=now)
        return StereoRig(PinholeCamera.from_frame(fl), PinholeCamera.from_frame(fr)), fl, fr

"""Vision's tracking session (``track_demonstration``): the tool's tip over the peg-grid plane, marker-free.

``start`` takes the current stereo pair as the empty background; from then on every RGB frame of either
view is a sample: the tip in this view, paired with the other view's tip interpolated to this frame's
stamp (:class:`services.vision.tracking.TipSync`: the two cameras run on their own clocks, their frame
counters do not correspond), triangulated and projected on the plane. ``stop`` returns the (t, x, y) rows.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from services.vision import api
from services.vision.frames import FrameCache
from services.vision.tracking import TipSync, ToolTracker, TrackerConfig
from shared.errors import NotFound, ValidationFailed
from shared.messages import CameraFrame


class TrackingSession:
    """At most one tracking session at a time, fed by the frame cache's RGB frames of ``stereo``."""

    def __init__(self, frames: FrameCache, log: Any, stereo: tuple[str, ...] = ("left", "right"),
                 tip_radius_m: float = 0.014, diff_threshold: int = 20, pair_gap_ms: float = 400.0) -> None:
        self.frames, self.log, self.stereo = frames, log, stereo
        self.config = TrackerConfig(tip_radius_m=tip_radius_m, diff_threshold=diff_threshold)
        self.pair_gap_ms = pair_gap_ms
        self.lock = threading.Lock()
        self.tracker: ToolTracker | None = None
        self.rows: list[tuple[int, float, float]] = []  # (stamp_ns, x, y) of each tracked sample
        self.pairs = 0
        self.tip_sync: TipSync | None = None
        self.stats: dict[str, int] = {}

    @property
    def active(self) -> bool:
        return self.tracker is not None

    def track(self, req: api.TrackDemonstrationRequest) -> api.TrackDemonstrationReply:
        if req.action == "start":
            rig, fl, fr = self.frames.rig(self.stereo)
            tracker = ToolTracker(rig, np.asarray(fl.data), np.asarray(fr.data), np.array([0.0, 0.0, req.plane_z]),
                                  config=self.config)
            with self.lock:
                self.rows, self.pairs = [], 0
                self.stats = dict.fromkeys(("frames_left", "frames_right", "no_tip_left", "no_tip_right",
                                            "unmatched", "inconsistent"), 0)
                self.tip_sync = TipSync(max_gap_ns=int(self.pair_gap_ms * 1e6))
                self.tracker = tracker
            return api.TrackDemonstrationReply(action="start")
        t0 = time.perf_counter()
        with self.lock:
            if self.tracker is None:
                raise ValidationFailed("expected a tracking session started with action='start'")
            self.tracker = None
            raw = sorted(self.rows)  # (stamp_ns, x, y); samples resolve slightly out of order
            n_pairs = self.pairs
        stamps = np.array([r[0] for r in raw], np.int64)
        keep = np.r_[True, np.diff(stamps) > 0] if len(raw) else np.zeros(0, bool)
        rows = np.column_stack([(stamps - (stamps[0] if len(raw) else 0)) * 1e-9,
                                np.array([r[1:] for r in raw], float).reshape(-1, 2)])[keep]
        self.log.info("tracking: %d of %d samples tracked; %s", len(rows), n_pairs, self.stats)
        if len(rows) == 0:
            raise NotFound(f"expected the tool in the demonstration, it was not seen in any of {n_pairs} stereo pairs")
        return api.TrackDemonstrationReply(action="stop", rows=rows, n_pairs=n_pairs, n_tracked=len(rows),
                                           extraction_s=time.perf_counter() - t0)

    def on_frame(self, stream: str, msg: CameraFrame) -> None:
        """A sample per RGB frame of either view while a session runs."""
        tracker, sync = self.tracker, self.tip_sync
        if stream != "rgb" or tracker is None or sync is None or msg.camera not in self.stereo:
            return
        view = 0 if msg.camera == self.stereo[0] else 1
        tip = tracker.tip(np.asarray(msg.data), view)
        with self.lock:
            if self.tracker is not tracker:
                return
            st = self.stats
            st["frames_left" if view == 0 else "frames_right"] += 1
            st["no_tip_left" if view == 0 else "no_tip_right"] += tip is None
            resolved = sync.add(view, msg.stamp_ns, tip)
            for stamp, pl, pr in resolved:
                p = tracker.triangulate_tips(pl, pr)
                st["unmatched"] += pl is not None and pr is None
                st["inconsistent"] += pl is not None and pr is not None and p is None
                self.pairs += 1
                if p is not None:
                    xy = tracker.project_to_plane(p)
                    self.rows.append((stamp, float(xy[0]), float(xy[1])))

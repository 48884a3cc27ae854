"""The vision service process: thin bus wiring around the vision algorithms.

Subscribes to the camera drivers' frames (``keys.camera(cell, name, "rgb"|"depth")``), keeps the latest
per camera, serves the RPCs of ``services.vision.api`` under ``keys.rpc(cell, "vision", <method>)`` and
publishes ``SafetyState`` on ``keys.safety(cell)`` for every depth frame (and at ``safety_hz`` when
frames are missing). Options (deployment process table): ``stereo = ["left", "right"]``, ``depth =
"depth"``, ``safety_hz = 10``, ``zone_radius_m`` (default: the cell's danger zone), ``stale_stop_s = 1.0``,
``arm_filter = true`` (points near the arm, from ``ArmState`` and the UR10 model, its mounted tool's geometry
and a held part within ``held_part_radius_m = 0.1`` of the TCP, are not a person), ``person_min_height_m =
0.5`` (only foreground blobs at least this tall count as a person: not parts the robot moved),
``tool_tip_radius_m = 0.014`` and ``tool_diff_threshold = 20`` (the demonstration tool's size and contrast),
``pair_gap_ms = 400`` (longest gap between two right frames a left tip is interpolated across), ``opencv_threads = 1``.

Servoing needs a camera that moves with the arm; ``servo_to_object`` moves it by calling the RPC named by
option ``servo_move_rpc = "<service>/<method>"`` (e.g. "planning/move_camera") with
``api.MoveCameraRequest`` (displacement in the current camera frame) and waits for a fresh frame after each
move; without that option it answers Unreachable naming what is missing.

The servoing pair: option ``servo_stereo = ["hand_left", "hand_right"]`` (default: ``stereo``) names the
eye-in-hand pair. An object model whose name ends in option ``servo_suffix`` (default ``".hand"``, e.g.
``door.hand``) is trained from that pair (train_object), and located (locate_object) and servoed
(servo_to_object) in its left camera unless the request names another camera than the default; other models keep the fixed
``stereo`` pair. In the simulated cell (deploy/sim.toml) that is the flange-mounted pair and
``servo_move_rpc = "planning/move_camera"``.
"""

from __future__ import annotations

import bisect
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from services.vision import api
from services.vision.camera import PinholeCamera, StereoRig
from services.vision.kind import VisionOptions
from services.vision.locate import locate_object
from services.vision.safety import SafetyMonitor, Zone, arm_filter
from services.vision.servo import servo
from services.vision.stereo_model import ObjectModel, train_object
from services.vision.templates import find_templates
from services.vision.tracking import TipSync, ToolTracker, TrackerConfig
from shared.errors import NotFound, Unreachable, ValidationFailed
from shared.messages import Ack, ArmState, CameraFrame, SafetyState, keys


def _flat(T: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(T, float).reshape(16)]


class VisionService:
    """State of the running service: latest frames, trained models, safety monitor, tracking session."""

    def __init__(self, bus: Any, data_dir: Path, options: VisionOptions | dict[str, Any], zone: Zone | None,
                 log: Any) -> None:
        if not isinstance(options, VisionOptions):  # a dict (benches, tests): validated as at load
            options = VisionOptions.model_validate(options)
        self.bus, self.log, self.opts = bus, log, options
        self.stereo = options.stereo
        self.servo_stereo = options.servo_stereo or self.stereo
        self.servo_suffix = options.servo_suffix
        self.depth_name = options.depth
        self.stale_stop_s = options.stale_stop_s
        self.tick_period_s = 1.0 / options.safety_hz
        self._last_tick: float | None = None
        self._stale_deferred = False
        self.model_dir = Path(data_dir) / "vision" / "models"
        self.model_dir.mkdir(parents=True, exist_ok=True)
        self.models: dict[str, ObjectModel] = {}
        for p in sorted(self.model_dir.glob("*.npz")):
            try:
                self.models[p.stem] = ObjectModel.load(p)
            except Exception as exc:  # noqa: BLE001 - a corrupt file must not take the service down
                log.warning("skipping unreadable model %s: %s", p, exc)
        self.lock = threading.Lock()
        self.latest: dict[tuple[str, str], CameraFrame] = {}
        self.subs: dict[tuple[str, str], list[Any]] = {}  # (camera, stream) -> [Subscription, last use]
        self.frame_timeout_s = options.frame_timeout_s
        self.idle_unsubscribe_s = options.idle_unsubscribe_s
        self.settle_s = options.servo_settle_s
        self.zone = zone
        self.monitor: SafetyMonitor | None = None
        self.last_depth_t = 0.0
        self.last_state: SafetyState | None = None
        self.tracker: ToolTracker | None = None
        self.track_rows: list[tuple[int, float, float]] = []  # (stamp_ns, x, y) of each tracked sample
        self.track_pairs = 0
        self.tip_sync: TipSync | None = None
        self.track_stats: dict[str, int] = {}
        self.arm_q: np.ndarray | None = None
        self.arm_tool: str | None = None  # the mounted tool (ArmState.tool), part of the self-filter
        self._tools: dict[str, Any] = {}
        self._kin: Any = None
        self.use_arm_filter = options.arm_filter
        self.held_radius_m = options.held_part_radius_m
        self.person_min_height_m = options.person_min_height_m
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
                from services.planning.kinematics import Kinematics
                from shared.cell import process_cell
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

    # ----------------------------------------------------------------------------------------- frames
    def subscribe(self, camera: str, stream: str) -> None:
        """Subscribe to a camera stream if not yet (RGB streams are taken on demand: the sim renders only
        frames somebody subscribes to, and rendering is the cell's largest CPU cost)."""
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
        """Unsubscribe RGB streams nobody used for ``idle_unsubscribe_s`` (not while tracking)."""
        now = time.monotonic()
        with self.lock:
            if self.tracker is not None:
                return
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
        if stream == "depth" and msg.camera == self.depth_name:
            self.on_depth(msg)
        elif stream == "rgb" and self.tracker is not None and msg.camera in self.stereo:
            self.on_tracking_frame(msg)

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

    # ----------------------------------------------------------------------------------------- safety
    def on_depth(self, msg: CameraFrame) -> None:
        """Hand the newest depth frame to the safety worker (frames that arrive while it is busy replace
        each other: the decision is always on the latest frame, the latency never accumulates)."""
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
        msg = msg or self.frame(self.depth_name, "depth", after=0.0)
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

    # ----------------------------------------------------------------------------------------- objects
    def pair_for(self, name: str) -> tuple[str, ...]:
        """The stereo pair a model of this name is trained with: the servo pair for ``*<servo_suffix>``."""
        return self.servo_stereo if self.servo_suffix and name.endswith(self.servo_suffix) else self.stereo

    def camera_for(self, name: str, req: Any) -> str:
        """The left camera of the model's pair when the request carries the default camera ("left"; the
        wire does not tell a default from an explicit value), else the request's camera."""
        default = type(req).model_fields["camera"].default
        return self.pair_for(name)[0] if req.camera == default else req.camera

    def rig(self, pair: tuple[str, ...] | None = None) -> tuple[StereoRig, CameraFrame, CameraFrame]:
        now = time.time()
        left, right = pair or self.stereo
        self.subscribe(right, "rgb")
        fl, fr = self.frame(left, after=now), self.frame(right, after=now)
        return StereoRig(PinholeCamera.from_frame(fl), PinholeCamera.from_frame(fr)), fl, fr

    def train(self, req: api.TrainObjectRequest) -> api.TrainObjectReply:
        rig, fl, fr = self.rig(self.pair_for(req.name))
        left = req.left if req.left is not None else fl.data
        right = req.right if req.right is not None else fr.data
        model = train_object(req.name, np.asarray(left), np.asarray(right), rig, tuple(req.roi))  # type: ignore[arg-type]
        model.save(self.model_dir / f"{req.name}.npz")
        self.models[req.name] = model
        return api.TrainObjectReply(name=req.name, n_points=len(model.points_o), cd_T_o=_flat(model.cd_T_o),
                                    world_T_cd=_flat(model.world_T_cd), vvs_rms_px=model.vvs_rms_px)

    def model(self, name: str) -> ObjectModel:
        m = self.models.get(name)
        if m is None:
            raise NotFound(f"expected a trained object named {name!r}, known: {sorted(self.models)}", name=name)
        return m

    def locate(self, req: api.LocateObjectRequest) -> api.LocateObjectReply:
        m = self.model(req.name)
        f = self.frame(self.camera_for(req.name, req))
        img = np.asarray(req.image) if req.image is not None else f.data
        loc = locate_object(img, np.asarray(f.K).reshape(3, 3), m)
        world_T_c = np.asarray(f.world_T_camera).reshape(4, 4)
        t, r = loc.residual
        return api.LocateObjectReply(name=req.name, c_T_o=_flat(loc.c_T_o), c_T_cd=_flat(loc.c_T_cd),
                                     world_T_object=_flat(world_T_c @ loc.c_T_o), residual_mm=t * 1e3,
                                     residual_deg=r, n_matches=loc.n_matches, n_inliers=loc.n_inliers,
                                     rms_px=loc.rms_px, template_score=loc.template_score)

    def servo_to(self, req: api.ServoToObjectRequest) -> api.ServoToObjectReply:
        m = self.model(req.name)
        rpc = self.opts.servo_move_rpc
        if "/" not in rpc:
            raise Unreachable("expected option servo_move_rpc = '<service>/<method>' naming the RPC that moves the "
                              "servoing camera by a displacement (MoveCameraRequest -> Ack); none configured")
        service, method = rpc.split("/", 1)
        svc = self
        camera = self.camera_for(req.name, req)

        class BusPlant:
            """Moves through the configured RPC; each look uses a frame captured ``servo_settle_s`` after
            the move finished (a frame rendered during the move must not be taken for the new view)."""

            def __init__(self) -> None:
                self.after: float | None = None

            def grab(self) -> np.ndarray:
                return svc.frame(camera, after=self.after).data

            def move(self, c_T_target: np.ndarray) -> None:
                svc.bus.call(keys.rpc(svc.bus.cell, service, method),
                             api.MoveCameraRequest(camera=camera, c_T_target=_flat(c_T_target)), Ack,
                             timeout=svc.opts.servo_move_timeout_s)
                self.after = time.time() + svc.settle_s

        K = np.asarray(self.frame(camera).K).reshape(3, 3)
        res = servo(BusPlant(), m, K, req.tol_mm * 1e-3, req.tol_deg, req.max_iter)
        return api.ServoToObjectReply(name=req.name, converged=res.converged, iterations=res.iterations,
                                      residual_mm=res.residual_m * 1e3, residual_deg=res.residual_deg,
                                      residuals_mm=[s.trans_m * 1e3 for s in res.steps])

    def templates(self, req: api.FindTemplatesRequest) -> api.FindTemplatesReply:
        cam_frame = self.frame(req.camera, after=None if req.image is None else 0.0)  # intrinsics (and image)
        cam = PinholeCamera.from_frame(cam_frame)
        img = np.asarray(req.image) if req.image is not None else cam_frame.data
        plane = None
        if req.plane_point is not None and req.plane_normal is not None:
            plane = (np.asarray(req.plane_point), np.asarray(req.plane_normal))
        depth = np.asarray(req.depth, np.float32) if req.depth is not None else None
        if plane is None and depth is None:
            raise ValidationFailed("expected plane_point + plane_normal or a depth image registered to the camera")
        hits = find_templates(img, np.asarray(req.template), cam, depth=depth, plane=plane,
                              threshold=req.threshold, expected=req.expected)
        return api.FindTemplatesReply(hits=[api.TemplateHitMsg(u=h.u, v=h.v, score=h.score,
                                                               xyz=None if h.xyz is None else [float(v) for v in h.xyz])
                                            for h in hits])

    # ----------------------------------------------------------------------------------------- tracking
    def track(self, req: api.TrackDemonstrationRequest) -> api.TrackDemonstrationReply:
        if req.action == "start":
            rig, fl, fr = self.rig()
            cfg = TrackerConfig(tip_radius_m=self.opts.tool_tip_radius_m,
                                diff_threshold=self.opts.tool_diff_threshold)
            tracker = ToolTracker(rig, np.asarray(fl.data), np.asarray(fr.data), np.array([0.0, 0.0, req.plane_z]),
                                  config=cfg)
            with self.lock:
                self.track_rows, self.track_pairs = [], 0
                self.track_stats = dict.fromkeys(("frames_left", "frames_right", "no_tip_left", "no_tip_right",
                                                  "unmatched", "inconsistent"), 0)
                self.tip_sync = TipSync(max_gap_ns=int(self.opts.pair_gap_ms * 1e6))
                self.tracker = tracker
            return api.TrackDemonstrationReply(action="start")
        t0 = time.perf_counter()
        with self.lock:
            if self.tracker is None:
                raise ValidationFailed("expected a tracking session started with action='start'")
            self.tracker = None
            raw = sorted(self.track_rows)  # (stamp_ns, x, y); samples resolve slightly out of order
            n_pairs = self.track_pairs
        stamps = np.array([r[0] for r in raw], np.int64)
        keep = np.r_[True, np.diff(stamps) > 0] if len(raw) else np.zeros(0, bool)
        rows = np.column_stack([(stamps - (stamps[0] if len(raw) else 0)) * 1e-9,
                                np.array([r[1:] for r in raw], float).reshape(-1, 2)])[keep]
        self.log.info("tracking: %d of %d samples tracked; %s", len(rows), n_pairs, self.track_stats)
        if len(rows) == 0:
            raise NotFound(f"expected the tool in the demonstration, it was not seen in any of {n_pairs} stereo pairs")
        return api.TrackDemonstrationReply(action="stop", rows=rows, n_pairs=n_pairs, n_tracked=len(rows),
                                           extraction_s=time.perf_counter() - t0)

    def on_tracking_frame(self, msg: CameraFrame) -> None:
        """Tip of the tool in this view, paired with the other view's tip interpolated to this frame's
        stamp (:class:`TipSync`: the two cameras run on their own clocks, their frame counters do not
        correspond), triangulated and projected on the plane; a sample per frame of either view."""
        tracker, sync = self.tracker, self.tip_sync
        if tracker is None or sync is None:
            return
        view = 0 if msg.camera == self.stereo[0] else 1
        tip = tracker.tip(np.asarray(msg.data), view)
        with self.lock:
            if self.tracker is not tracker:
                return
            st = self.track_stats
            st["frames_left" if view == 0 else "frames_right"] += 1
            st["no_tip_left" if view == 0 else "no_tip_right"] += tip is None
            resolved = sync.add(view, msg.stamp_ns, tip)
            for stamp, pl, pr in resolved:
                p = tracker.triangulate_tips(pl, pr)
                st["unmatched"] += pl is not None and pr is None
                st["inconsistent"] += pl is not None and pr is not None and p is None
                self.track_pairs += 1
                if p is not None:
                    xy = tracker.project_to_plane(p)
                    self.track_rows.append((stamp, float(xy[0]), float(xy[1])))

def _zone(options: VisionOptions, cell: Any) -> Zone | None:
    if options.zone_radius_m is not None:
        return Zone(np.asarray(options.zone_center_xy, float), options.zone_radius_m)
    return Zone.from_cell(cell.danger_zone)


def wire(bus: Any, service: VisionService) -> None:
    """Subscriptions and RPC handlers of the service on an open bus (RGB streams are subscribed on demand)."""
    service.subscribe(service.depth_name, "depth")
    bus.subscribe(keys.arm_state(bus.cell), ArmState, service.on_arm)
    rpc = lambda method: keys.rpc(bus.cell, "vision", method)
    bus.serve(rpc("train_object"), api.TrainObjectRequest, service.train)
    bus.serve(rpc("locate_object"), api.LocateObjectRequest, service.locate)
    bus.serve(rpc("servo_to_object"), api.ServoToObjectRequest, service.servo_to)
    bus.serve(rpc("find_templates"), api.FindTemplatesRequest, service.templates)
    bus.serve(rpc("track_demonstration"), api.TrackDemonstrationRequest, service.track)
    bus.serve(rpc("resume_safety"), api.ResumeSafetyRequest, service.resume_safety)
    bus.serve(rpc("capture_background"), api.CaptureBackgroundRequest,
              lambda req: (service.capture_background(), Ack(ok=True))[1])


def run(ctx: Any) -> None:
    """Process entry point (``kind = "vision"``); returns soon after ``ctx.stop`` is set."""
    import cv2

    cv2.setNumThreads(ctx.options.opencv_threads)  # small images: pool hand-offs cost more
    service = VisionService(ctx.bus, ctx.data_dir, ctx.options, _zone(ctx.options, ctx.cell_description), ctx.log)
    service.preload()
    worker = service.start_worker(ctx.stop)
    wire(ctx.bus, service)
    period = service.tick_period_s
    ctx.log.info("vision service up: %d trained objects", len(service.models))
    while not ctx.stop.wait(period):
        service.safety_tick()
        service.drop_idle_streams()
    worker.join(2.0)

"""The vision service process: thin bus wiring of its four parts around the vision algorithms.

The parts: the frame cache (:mod:`services.vision.frames`), the safety loop
(:mod:`services.vision.safety_loop`), the object RPCs - train, teach, locate, servo, templates, holes
(:mod:`services.vision.objects`) - and the tracking session (:mod:`services.vision.tracking_session`).
The process's options are read in one place, :func:`read_options`.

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

import threading
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError as PydanticValidationError

from services.vision import api
from services.vision.frames import FrameCache
from services.vision.kind import VisionOptions
from services.vision.objects import ObjectService
from services.vision.safety import Zone
from services.vision.safety_loop import SafetyLoop
from services.vision.tracking_session import TrackingSession
from shared.errors import ValidationFailed
from shared.messages import ArmState, CameraFrame, keys


def read_options(options: VisionOptions | dict[str, Any]) -> VisionOptions:
    """The process's options (validated against VisionOptions when the deployment was loaded); a dict
    (benches, tests) is validated the same way, and ValidationFailed names the bad option."""
    if not isinstance(options, VisionOptions):
        try:
            options = VisionOptions.model_validate(options)
        except PydanticValidationError as exc:
            e = exc.errors()[0]
            raise ValidationFailed(f"option {'.'.join(str(p) for p in e['loc'])}: {e['msg']}") from None
    return options if options.servo_stereo is not None else options.model_copy(update={"servo_stereo": options.stereo})


def zone_of(options: VisionOptions, cell: Any) -> Zone | None:
    """The danger zone: option ``zone_radius_m`` (and ``zone_center_xy``), else the cell description's."""
    if options.zone_radius_m is not None:
        return Zone(np.asarray(options.zone_center_xy, float), float(options.zone_radius_m))
    return Zone.from_cell(cell.danger_zone)


class VisionService:
    """The four parts of the running service, wired to each other: frames go to the safety loop and to a
    running tracking session."""

    def __init__(self, bus: Any, data_dir: Path, options: VisionOptions | dict[str, Any], zone: Zone | None,
                 log: Any) -> None:
        o = read_options(options)
        self.options, self.log = o, log
        self.frames = FrameCache(bus, o.frame_timeout_s, o.idle_unsubscribe_s, listener=self.on_frame,
                                 busy=lambda: self.tracking.active)
        self.safety = SafetyLoop(bus, self.frames, log, zone, depth_name=o.depth, stale_stop_s=o.stale_stop_s,
                                 tick_period_s=1.0 / o.safety_hz, use_arm_filter=o.arm_filter,
                                 held_radius_m=o.held_part_radius_m, person_min_height_m=o.person_min_height_m)
        self.objects = ObjectService(bus, self.frames, log, Path(data_dir) / "vision" / "models", stereo=o.stereo,
                                     servo_stereo=o.servo_stereo, servo_suffix=o.servo_suffix,
                                     servo_move_rpc=o.servo_move_rpc, servo_move_timeout_s=o.servo_move_timeout_s,
                                     settle_s=o.servo_settle_s)
        self.tracking = TrackingSession(self.frames, log, stereo=o.stereo, tip_radius_m=o.tool_tip_radius_m,
                                        diff_threshold=o.tool_diff_threshold, pair_gap_ms=o.pair_gap_ms)

    def on_frame(self, stream: str, msg: CameraFrame) -> None:
        self.safety.on_frame(stream, msg)
        self.tracking.on_frame(stream, msg)

    def start_worker(self, stop: threading.Event) -> threading.Thread:
        return self.safety.start_worker(stop)


def wire(bus: Any, service: VisionService) -> None:
    """Subscriptions and RPC handlers of the service on an open bus (RGB streams are subscribed on demand)."""
    service.frames.subscribe(service.safety.depth_name, "depth")
    bus.subscribe(keys.arm_state(bus.cell), ArmState, service.safety.on_arm)
    rpc = lambda method: keys.rpc(bus.cell, "vision", method)
    obj, safety = service.objects, service.safety
    for method, req, handler in (
            ("train_object", api.TrainObjectRequest, obj.train),
            ("teach_object", api.TeachObjectRequest, obj.teach),
            ("object_reference", api.ObjectReferenceRequest, obj.reference),
            ("locate_object", api.LocateObjectRequest, obj.locate),
            ("servo_to_object", api.ServoToObjectRequest, obj.servo_to),
            ("find_templates", api.FindTemplatesRequest, obj.templates),
            ("find_holes", api.FindHolesRequest, obj.find_holes),
            ("track_demonstration", api.TrackDemonstrationRequest, service.tracking.track),
            ("resume_safety", api.ResumeSafetyRequest, safety.resume_safety),
            ("capture_background", api.CaptureBackgroundRequest, safety.capture)):
        bus.serve(rpc(method), req, handler)


def run(ctx: Any) -> None:
    """Process entry point (``kind = "vision"``); returns soon after ``ctx.stop`` is set."""
    import cv2

    service = VisionService(ctx.bus, ctx.data_dir, ctx.options, zone_of(ctx.options, ctx.cell_description), ctx.log)
    cv2.setNumThreads(service.options.opencv_threads)  # small images: pool hand-offs cost more
    service.safety.preload()
    worker = service.start_worker(ctx.stop)
    wire(ctx.bus, service)
    period = service.safety.tick_period_s
    ctx.log.info("vision service up: %d trained objects", len(service.objects.models))
    while not ctx.stop.wait(period):
        service.safety.safety_tick()
        service.frames.drop_idle_streams()
    worker.join(2.0)

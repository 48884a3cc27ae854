"""Vision's object RPCs: train, teach, locate and servo to objects; template matching and hole finding.

Trained models are kept as ``<name>.npz`` under the model directory; a part taught with ``teach_object``
also keeps ``<name>.ref.json``: the part's frame in the model's frame (vision's model frame is built from
triangulated points; the part's pose when taught is its reference) and the caller's view pose.

The servoing pair: a model whose name ends in ``servo_suffix`` (e.g. ``door.hand``) is trained from
``servo_stereo`` (the eye-in-hand pair) and located and servoed in its left camera unless the request names
another camera than the default; other models keep the fixed ``stereo`` pair. Servoing moves the camera
through the RPC ``servo_move_rpc = "<service>/<method>"`` (e.g. "planning/move_camera").
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from services.vision import api
from services.vision.camera import PinholeCamera
from services.vision.frames import FrameCache
from services.vision.locate import locate_object
from services.vision.servo import servo
from services.vision.stereo_model import ObjectModel, roi_of_points, train_object
from services.vision.templates import find_templates, hole_template
from shared.errors import NotFound, Unreachable, ValidationFailed
from shared.messages import Ack, keys


def _flat(T: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(T, float).reshape(16)]


def _mat(v: Any) -> np.ndarray:
    return np.asarray(v, dtype=float).reshape(4, 4)


class ObjectService:
    """Trained models and the RPCs that use them."""

    def __init__(self, bus: Any, frames: FrameCache, log: Any, model_dir: Path,
                 stereo: tuple[str, ...] = ("left", "right"), servo_stereo: tuple[str, ...] | None = None,
                 servo_suffix: str = ".hand", servo_move_rpc: str = "", servo_move_timeout_s: float = 30.0,
                 settle_s: float = 0.15) -> None:
        self.bus, self.frames, self.log = bus, frames, log
        self.stereo = stereo
        self.servo_stereo = servo_stereo or stereo
        self.servo_suffix, self.servo_move_rpc = servo_suffix, servo_move_rpc
        self.servo_move_timeout_s, self.settle_s = servo_move_timeout_s, settle_s
        self.model_dir = Path(model_dir)
        self.model_dir.mkdir(parents=True, exist_ok=True)
        self.models: dict[str, ObjectModel] = {}
        self.refs: dict[str, dict[str, Any]] = {}
        for p in sorted(self.model_dir.glob("*.npz")):
            try:
                self.models[p.stem] = ObjectModel.load(p)
                ref = p.with_suffix(".ref.json")
                if ref.exists():
                    self.refs[p.stem] = json.loads(ref.read_text())
            except Exception as exc:  # noqa: BLE001 - a corrupt file must not take the service down
                log.warning("skipping unreadable model %s: %s", p, exc)

    def pair_for(self, name: str) -> tuple[str, ...]:
        """The stereo pair a model of this name is trained with: the servo pair for ``*<servo_suffix>``."""
        return self.servo_stereo if self.servo_suffix and name.endswith(self.servo_suffix) else self.stereo

    def camera_for(self, name: str, req: Any) -> str:
        """The left camera of the model's pair when the request carries the default camera ("left"; the
        wire does not tell a default from an explicit value), else the request's camera."""
        default = type(req).model_fields["camera"].default
        return self.pair_for(name)[0] if req.camera == default else req.camera

    def model(self, name: str) -> ObjectModel:
        m = self.models.get(name)
        if m is None:
            raise NotFound(f"expected a trained object named {name!r}, known: {sorted(self.models)}", name=name)
        return m

    # ----------------------------------------------------------------------------------------- train, teach
    def train(self, req: api.TrainObjectRequest) -> api.TrainObjectReply:
        rig, fl, fr = self.frames.rig(self.pair_for(req.name))
        left = req.left if req.left is not None else fl.data
        right = req.right if req.right is not None else fr.data
        model = train_object(req.name, np.asarray(left), np.asarray(right), rig, tuple(req.roi))  # type: ignore[arg-type]
        model.save(self.model_dir / f"{req.name}.npz")
        self.models[req.name] = model
        self.refs.pop(req.name, None)  # a reference belongs to the model it was taught with
        self.model_dir.joinpath(f"{req.name}.ref.json").unlink(missing_ok=True)
        return api.TrainObjectReply(name=req.name, n_points=len(model.points_o), cd_T_o=_flat(model.cd_T_o),
                                    world_T_cd=_flat(model.world_T_cd), vvs_rms_px=model.vvs_rms_px)

    def teach(self, req: api.TeachObjectRequest) -> api.TeachObjectReply:
        """Train on the part's top face as the servo pair sees it now, locate it, keep the part's frame in
        the model's frame (the part's pose now is the reference)."""
        ref = _mat(req.world_T_part)
        if req.roi is not None:
            roi = [int(v) for v in req.roi]
        else:
            cam = PinholeCamera.from_frame(self.frames.frame(self.pair_for(req.name)[0]))
            hx, hy = req.half_size_m
            corners = np.array([[sx * hx, sy * hy, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
            roi = [int(v) for v in roi_of_points(cam, corners @ ref[:3, :3].T + ref[:3, 3], margin_px=req.margin_px)]
        tr = self.train(api.TrainObjectRequest(name=req.name, roi=roi))
        loc = self.locate(api.LocateObjectRequest(name=req.name))
        model_T_part = np.linalg.inv(_mat(loc.world_T_object)) @ ref
        stored = {"model_T_part": model_T_part.tolist(), "roi": roi, "n_points": tr.n_points,
                  "vvs_rms_px": tr.vvs_rms_px, "view": None if req.view is None else _mat(req.view).tolist()}
        self.model_dir.joinpath(f"{req.name}.ref.json").write_text(json.dumps(stored))
        self.refs[req.name] = stored
        ref = self.reference(api.ObjectReferenceRequest(name=req.name))
        return api.TeachObjectReply(**{k: getattr(ref, k) for k in api.ObjectReferenceReply.model_fields
                                       if k not in ("stamp_ns", "seq")})

    def reference(self, req: api.ObjectReferenceRequest) -> api.ObjectReferenceReply:
        r = self.refs.get(req.name)
        if r is None:
            raise NotFound(f"expected an object taught with teach_object named {req.name!r}, taught: "
                           f"{sorted(self.refs)}", name=req.name)
        return api.ObjectReferenceReply(name=req.name, model_T_part=np.asarray(r["model_T_part"]),
                                        view=None if r.get("view") is None else np.asarray(r["view"]),
                                        roi=r["roi"], n_points=int(r["n_points"]), vvs_rms_px=float(r["vvs_rms_px"]))

    # ----------------------------------------------------------------------------------------- locate, servo
    def locate(self, req: api.LocateObjectRequest) -> api.LocateObjectReply:
        m = self.model(req.name)
        f = self.frames.frame(self.camera_for(req.name, req))
        img = np.asarray(req.image) if req.image is not None else f.data
        loc = locate_object(img, np.asarray(f.K).reshape(3, 3), m)
        world_T_object = _mat(f.world_T_camera) @ loc.c_T_o
        ref = self.refs.get(req.name)
        t, r = loc.residual
        return api.LocateObjectReply(name=req.name, c_T_o=_flat(loc.c_T_o), c_T_cd=_flat(loc.c_T_cd),
                                     world_T_object=_flat(world_T_object), residual_mm=t * 1e3,
                                     residual_deg=r, n_matches=loc.n_matches, n_inliers=loc.n_inliers,
                                     rms_px=loc.rms_px, template_score=loc.template_score,
                                     world_T_part=None if ref is None else
                                     _flat(world_T_object @ np.asarray(ref["model_T_part"])))

    def servo_to(self, req: api.ServoToObjectRequest) -> api.ServoToObjectReply:
        m = self.model(req.name)
        rpc = self.servo_move_rpc
        if "/" not in rpc:
            raise Unreachable("expected option servo_move_rpc = '<service>/<method>' naming the RPC that moves the "
                              "servoing camera by a displacement (MoveCameraRequest -> Ack); none configured")
        service, method = rpc.split("/", 1)
        objs = self
        camera = self.camera_for(req.name, req)

        class BusPlant:
            """Moves through the configured RPC; each look uses a frame captured ``settle_s`` after the move
            finished (a frame rendered during the move must not be taken for the new view)."""

            def __init__(self) -> None:
                self.after: float | None = None

            def grab(self) -> np.ndarray:
                return objs.frames.frame(camera, after=self.after).data

            def move(self, c_T_target: np.ndarray) -> None:
                objs.bus.call(keys.rpc(objs.bus.cell, service, method),
                              api.MoveCameraRequest(camera=camera, c_T_target=_flat(c_T_target)), Ack,
                              timeout=objs.servo_move_timeout_s)
                self.after = time.time() + objs.settle_s

        K = np.asarray(self.frames.frame(camera).K).reshape(3, 3)
        res = servo(BusPlant(), m, K, req.tol_mm * 1e-3, req.tol_deg, req.max_iter)
        return api.ServoToObjectReply(name=req.name, converged=res.converged, iterations=res.iterations,
                                      residual_mm=res.residual_m * 1e3, residual_deg=res.residual_deg,
                                      residuals_mm=[s.trans_m * 1e3 for s in res.steps])

    # ----------------------------------------------------------------------------------------- templates
    def templates(self, req: api.FindTemplatesRequest) -> api.FindTemplatesReply:
        cam_frame = self.frames.frame(req.camera, after=None if req.image is None else 0.0)  # intrinsics (and image)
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

    def find_holes(self, req: api.FindHolesRequest) -> api.FindHolesReply:
        """Drawn disc templates at the camera's distance from the plane, each polarity in turn until every
        predicted point has a hit within ``match_tol_m``; one frame for all (the camera is at rest)."""
        predicted = np.asarray(req.predicted, dtype=float).reshape(-1, 3)
        f = self.frames.frame(req.camera)
        cam = PinholeCamera.from_frame(f)
        plane_point, normal = np.asarray(req.plane_point, float), np.asarray(req.plane_normal, float)
        dist = float(np.dot(cam.world_T_camera[:3, 3] - plane_point, normal))
        r_px = float(cam.K[1, 1]) * req.radius_m / max(dist, 1e-3)
        points: list[list[float] | None] = [None] * len(predicted)
        offsets: list[float | None] = [None] * len(predicted)
        notes = []
        for disc, face in req.polarities:
            tmpl = hole_template(r_px, hole=disc, face=face, size_factor=req.size_factor)
            try:
                hits = find_templates(f.data, tmpl, cam, plane=(plane_point, normal), threshold=req.threshold)
            except NotFound as exc:
                notes.append(f"template {disc}/{face}: {exc}")
                continue
            xyz = np.array([h.xyz for h in hits if h.xyz is not None]).reshape(-1, 3)
            nearest = []
            for i, p in enumerate(predicted):
                if len(xyz) == 0:
                    break
                dd = np.linalg.norm(xyz - p, axis=1)
                k = int(np.argmin(dd))
                nearest.append(round(float(dd[k]) * 1e3, 1))
                if dd[k] <= req.match_tol_m and points[i] is None:
                    points[i], offsets[i] = [float(v) for v in xyz[k]], float(dd[k]) * 1e3
            notes.append(f"template {disc}/{face} (r {r_px:.1f} px): {len(hits)} hits >= {req.threshold}, "
                         f"nearest to each predicted point at {nearest} mm")
            if all(pt is not None for pt in points):
                break
        return api.FindHolesReply(points=points, offsets_mm=offsets, notes=notes, view_distance_m=dist)

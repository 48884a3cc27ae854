"""One MuJoCo world per simulated cell, shared by every sim backend of the cell.

The arm backend writes servo targets, the FT backend reads the flange wrench, the cameras render it, the
tension backend reads the wire model driven by the nozzle, the tool changer switches welds, all on the
same ``MjModel``/``MjData``. Access from several threads goes through :attr:`World.lock` (an RLock).

Stepping: :meth:`World.step` runs ``mj_step1``, the arm servo (targets + feed-forward), ``mj_step2``,
then the tool rig (vacuum, screwdriver), the wire model and the person. With ``realtime=True`` stepping
is paced to the wall clock; otherwise it runs as fast as it can. Everything random draws from one
``numpy`` generator seeded at construction, so a seed gives the same episode every run.

Rendering uses MuJoCo's offscreen renderer (``MUJOCO_GL=egl`` works on CPU-only machines); shadows are
off (70 ms -> ~12 ms per 640x480 frame). Renderers are created lazily per thread and closed in
:meth:`close`. Cameras follow OpenCV's convention in :meth:`camera_spec`: x right, y down, z forward.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from drivers.sim.geometry import pose_from, pose_of_body, rel_pose_to_eq
from drivers.sim.plant import ArmServo
from drivers.sim.scene import JOINT_NAMES, build_model
from drivers.sim.tools import ToolRig
from drivers.sim.wire import Post, Wire
from shared.cell import CameraSpec, Cell, make_pose, process_cell, stator_slot_poses
from shared.errors import NotFound, ValidationFailed

OBJECT_NAMES_DOC = ("door, module, screw_1..3, coil_frame_<motor>, stator, person, winding_stage, tool_<tool>, "
                    "demo_tool, marker")


@dataclass
class _Walk:
    target: np.ndarray
    speed: float


class Person:
    """A simple person model (mocap body) that walks in straight lines at a set speed."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.body = mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_BODY, "person")
        self.mocap = int(world.model.body_mocapid[self.body])
        self._walk: _Walk | None = None

    @property
    def position(self) -> np.ndarray:
        """Floor position (x, y) of the person."""
        return self.world.data.mocap_pos[self.mocap, :2].copy()

    def move_to(self, xy: np.ndarray | list[float], speed: float | None = None) -> None:
        """Walk to ``xy`` at ``speed`` m/s (default: the cell's walking speed); 0 or inf teleports."""
        xy = np.asarray(xy, dtype=float)
        if xy.shape != (2,) or not np.all(np.isfinite(xy)):
            raise ValidationFailed(f"expected a floor position [x, y], got {xy.tolist()}")
        s = self.world.cell.person.walk_speed if speed is None else float(speed)
        if s < 0:
            raise ValidationFailed(f"expected a walking speed >= 0 m/s, got {s}")
        if s == 0 or math.isinf(s):
            with self.world.lock:
                self.world.data.mocap_pos[self.mocap, :2] = xy
            self._walk = None
        else:
            self._walk = _Walk(xy, s)

    @property
    def walking(self) -> bool:
        return self._walk is not None

    def step(self, dt: float) -> None:
        if self._walk is None:
            return
        p = self.world.data.mocap_pos[self.mocap, :2]
        d = self._walk.target - p
        dist = float(np.linalg.norm(d))
        stepl = self._walk.speed * dt
        if dist <= stepl:
            p[:] = self._walk.target
            self._walk = None
        else:
            p += d / dist * stepl


class _RGBDRenderer(mujoco.Renderer):
    """mujoco.Renderer that reads colour and depth of the same pass (MuJoCo's own renderer renders twice).

    Uses the parent's GL context, scene and rect, and its depth conversion (reversed-Z perspective)."""

    def render_rgbd(self) -> tuple[np.ndarray, np.ndarray]:
        if self._gl_context:
            self._gl_context.make_current()
        rgb = np.empty((self._height, self._width, 3), dtype=np.uint8)
        z = np.empty((self._height, self._width), dtype=np.float32)
        mujoco.mjr_render(self._rect, self._scene, self._mjr_context)
        mujoco.mjr_readPixels(rgb, z, self._rect, self._mjr_context)
        extent = self._model.stat.extent
        znear = np.float32(self._model.vis.map.znear * extent)
        zfar = np.float32(self._model.vis.map.zfar * extent)
        c_coef = -(zfar + znear) / (zfar - znear)
        d_coef = -(np.float32(2) * zfar * znear) / (zfar - znear)
        c_coef = np.float32(-0.5) * c_coef - np.float32(0.5)
        d_coef = np.float32(-0.5) * d_coef
        depth = (d_coef / (z.astype(np.float64) + c_coef)).astype(np.float32)
        return np.flipud(rgb).copy(), np.flipud(depth).copy()


class World:
    """The simulated cell: one MuJoCo model + data, the arm servo, tools, wire and person."""

    def __init__(self, cell: Cell | None = None, seed: int = 0, realtime: bool = False) -> None:
        self.cell = cell or process_cell()
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.realtime = realtime
        self.model = build_model(self.cell)
        self.data = mujoco.MjData(self.model)
        self.lock = threading.RLock()
        self.dt = float(self.model.opt.timestep)
        self.arm = ArmServo(self)
        self.tools = ToolRig(self)
        self.person = Person(self)
        self.wire = Wire(self.cell.wire, self._wire_posts(), tensioner=self.cell.winding.dancer)
        self._nozzle_site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "tcp_winding_nozzle")
        self._pre: list[Callable[[], None]] = []
        self._post: list[Callable[[float], None]] = []
        self._renderers: dict[tuple[int, int, int, object], mujoco.Renderer] = {}
        self._render_lock = threading.Lock()
        self._wall_anchor: tuple[float, float] | None = None
        self._closed = False
        self.steps = 0
        self.stator_motor = self.cell.winding.stator_motor
        self.arm.teleport(self.cell.home_q)
        mujoco.mj_forward(self.model, self.data)

    # ------------------------------------------------------------------------------------------ stepping
    @property
    def time(self) -> float:
        return float(self.data.time)

    def add_pre_step(self, fn: Callable[[], None]) -> None:
        """Call ``fn()`` every step before the physics (after mj_step1); backends set targets here."""
        with self.lock:  # never while another thread is inside step()
            self._pre.append(fn)

    def add_post_step(self, fn: Callable[[float], None]) -> None:
        """Call ``fn(dt)`` after every physics step (world lock held)."""
        with self.lock:
            self._post.append(fn)

    def remove_hook(self, fn: Callable) -> None:
        with self.lock:
            for lst in (self._pre, self._post):
                if fn in lst:
                    lst.remove(fn)

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps (``n * dt`` seconds)."""
        if n < 0:
            raise ValidationFailed(f"expected n >= 0 steps, got {n}")
        m, d = self.model, self.data
        for _ in range(n):
            with self.lock:
                mujoco.mj_step1(m, d)
                for fn in self._pre:
                    fn()
                self.arm.pre_step()
                mujoco.mj_step2(m, d)
                self.tools.post_step(self.dt)
                self._wire_step()
                self.person.step(self.dt)
                for fn2 in self._post:
                    fn2(self.dt)
                self.steps += 1
            if self.realtime:
                self._pace()

    def advance(self, seconds: float) -> None:
        """Advance the simulation by ``seconds`` (rounded to whole steps)."""
        if seconds < 0 or not math.isfinite(seconds):
            raise ValidationFailed(f"expected a duration >= 0 s, got {seconds}")
        self.step(int(round(seconds / self.dt)))

    def _pace(self) -> None:
        now = time.perf_counter()
        if self._wall_anchor is None:
            self._wall_anchor = (now, self.time)
            return
        w0, s0 = self._wall_anchor
        ahead = (self.time - s0) - (now - w0)
        if ahead > 0.002:
            time.sleep(ahead)
        elif ahead < -0.2:  # fell behind (e.g. a pause): re-anchor instead of racing to catch up
            self._wall_anchor = (now, self.time)

    # ---------------------------------------------------------------------------------------------- wire
    def _wire_posts(self) -> list[Post]:
        """What the wire can wrap round: the 25 poles, and the coil frames (wherever they are, e.g. on the
        winding stage). A frame's post is its core: the rectangle of the frame's half width and depth,
        rounded by the wire's radius (where the wire's centre lies on the first layer) and grown by one
        wire diameter per layer of the motor's coil (shared.motors.coil_spec with the cell's wire)."""
        from shared import motors

        g = self.cell.peg_grid
        posts = [Post(f"pole_{k}", g.pole_xy(k), g.peg_radius, g.plane_z, g.plane_z - g.peg_height)
                 for k in range(1, g.n_poles + 1)]
        self._coil_posts: list[tuple[int, Post, float]] = []
        d = self.cell.wire.diameter_mm / 1000.0
        for name, motor in self.cell.winding.motors.items():
            size = motor.coil_size
            try:  # turns per layer and layer pitch of the motor's layout (orthocyclic: alternate layers one
                # turn shorter, layers d sqrt(3)/2 apart; the post grows by the mean turns per layer)
                h = motors.coil_spec(motor, wire_diameter=d, layout=motor.layout).height
                per_layer = 0.5 * sum(motors.layer_capacities(h, d, motor.layout))
                step = motors.layer_pitch(d, motor.layout)
            except ValidationFailed:  # a wire that does not fit this coil: no layer build-up
                per_layer, step = 0, d
            body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, f"coil_frame_{name}")
            post = Post(f"coil_frame_{name}", np.zeros(2), 0.5 * d, 0.0, 0.0,
                        half_xy=(float(size[0]), float(size[1])), layer_turns=per_layer, layer_step=step)
            self._coil_posts.append((body, post, float(size[2])))
            posts.append(post)
        return posts

    def nozzle_tip(self) -> np.ndarray:
        return self.data.site_xpos[self._nozzle_site].copy()

    def _wire_step(self) -> None:
        if self.wire.clamp_point is not None:
            for body, post, half in self._coil_posts:  # coil frames move (hub -> stage -> stator)
                p = self.data.xpos[body]
                post.xy = p[:2].copy()
                R = self.data.xmat[body]
                post.yaw = math.atan2(float(R[3]), float(R[0]))
                post.top_z, post.bottom_z = float(p[2] + half), float(p[2] - half)
        self.wire.update(self.data.site_xpos[self._nozzle_site], self.dt)

    def wire_clamp(self, point: np.ndarray | None = None) -> None:
        """Clamp the wire's free end at ``point`` (default: right at the nozzle tip)."""
        with self.lock:
            tip = self.nozzle_tip()
            self.wire.clamp(tip if point is None else np.asarray(point, dtype=float), tip)

    # --------------------------------------------------------------------------------------------- arm
    def set_arm_q(self, q: np.ndarray | list[float]) -> None:
        """Teleport the arm to ``q`` at rest (tests, resets); the servo then holds it there."""
        q = np.asarray(q, dtype=float)
        if q.shape != (6,):
            raise ValidationFailed(f"expected 6 joint positions {list(JOINT_NAMES)}, got shape {q.shape}")
        with self.lock:
            self.arm.teleport(q)
            mujoco.mj_forward(self.model, self.data)

    def arm_q(self) -> np.ndarray:
        with self.lock:
            return self.arm.q()

    def flange_pose(self) -> np.ndarray:
        """World pose of the UR10 flange (tool0)."""
        with self.lock:
            return self.tools.flange_pose()

    def tcp_pose(self) -> np.ndarray:
        """World pose of the TCP of the mounted tool (the flange when no tool is mounted)."""
        with self.lock:
            return self.tools.tcp_pose()

    # ------------------------------------------------------------------------------------------ objects
    def _body(self, name: str) -> int:
        b = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
        if b < 0:
            raise NotFound(f"no object {name!r} in the sim; expected one of {OBJECT_NAMES_DOC}")
        return b

    def object_pose(self, name: str) -> np.ndarray:
        """World pose (4x4) of a named body's frame."""
        b = self._body(name)
        with self.lock:
            return pose_of_body(self.data, b)

    def set_object_pose(self, name: str, T: np.ndarray) -> None:
        """Place a named object at world pose ``T`` at rest (mocap or free body)."""
        T = np.asarray(T, dtype=float)
        if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
            raise ValidationFailed(f"expected a 4x4 rigid transform for {name}, got {T.tolist()}")
        b = self._body(name)
        m, d = self.model, self.data
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(T[:3, :3]).reshape(9))
        with self.lock:
            mid = int(m.body_mocapid[b])
            if mid >= 0:
                d.mocap_pos[mid] = T[:3, 3]
                d.mocap_quat[mid] = q
            else:
                jnt = int(m.body_jntadr[b])
                if jnt < 0 or m.jnt_type[jnt] != mujoco.mjtJoint.mjJNT_FREE:
                    raise ValidationFailed(f"{name} is not a movable object")
                a, v = m.jnt_qposadr[jnt], m.jnt_dofadr[jnt]
                d.qpos[a:a + 3] = T[:3, 3]
                d.qpos[a + 3:a + 7] = q
                d.qvel[v:v + 6] = 0.0
                # a weld that holds the object to the world (rack, feeder) follows it
                for i in range(m.neq):
                    if m.eq_type[i] == mujoco.mjtEq.mjEQ_WELD and m.eq_obj1id[i] == b and m.eq_obj2id[i] == 0:
                        rel_pose_to_eq(m, i, np.linalg.inv(T))
            mujoco.mj_forward(m, d)

    def randomize_episode(self) -> dict[str, np.ndarray]:
        """Displace door and module by a few cm and degrees (cell.toml ``randomize``); returns their poses."""
        c = self.cell.door
        r = self.rng

        def jitter(nominal: np.ndarray, xy: float, yaw: float, tilt: float = 0.0) -> np.ndarray:
            d = make_pose([r.uniform(-xy, xy), r.uniform(-xy, xy), 0.0],
                          [r.uniform(-tilt, tilt), r.uniform(-tilt, tilt), r.uniform(-yaw, yaw)])
            T = nominal.copy()
            T[:3, 3] += d[:3, 3]
            T[:3, :3] = d[:3, :3] @ nominal[:3, :3]
            return T

        rd, rm = c.door_randomize, c.module_randomize
        door = jitter(c.door_nominal_pose, rd["xy_m"], rd["yaw_deg"], rd["tilt_deg"])
        module = jitter(c.module_nominal_pose, rm["xy_m"], rm["yaw_deg"])
        with self.lock:
            self.tools.vacuum(False)
            self.data.eq_active[self.tools.eq_mount_module] = 0
            self.set_object_pose("door", door)
            self.set_object_pose("module", module)
            # a new episode starts with the screws back in the feeder (a driven screw stays welded to
            # the old door otherwise, and the next module would come down on it)
            t = self.tools
            for i in range(len(t.screws)):
                t._set_eq(t.eq_fasten[i], False)
                t._set_eq(t.eq_bit[i], False)
                t.screw_fastened[i] = False
                self.set_object_pose(f"screw_{i + 1}", c.screw_poses[i])
                t._set_eq(t.eq_hold[i], True)
            t.screw_on_bit = None
            t.screw_job = None
        return {"door": door, "module": module}

    # ------------------------------------------------------------------------------------------- stator
    def swap_stator(self, motor: str) -> str:
        """Put the stator of ``motor`` (M1..M5, Table 1) on the stand; returns the previous motor.

        The stator body keeps its name and pose (top face centre); its core and bore geoms are resized at
        run time (MuJoCo primitive sizes are model parameters) and :meth:`stator_slots` follows."""
        motors = self.cell.winding.motors
        if motor not in motors:
            raise ValidationFailed(f"expected a motor of {sorted(motors)}, got {motor!r}")
        m = motors[motor]
        r_out, r_in, half = m.ext_diam_mm / 2000, m.inner_diam_mm / 2000, m.act_length_mm / 2000
        model = self.model
        core = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "stator_core")
        bore = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "stator_bore")
        with self.lock:
            prev = self.stator_motor
            model.geom_size[core, :2] = [r_out, half]
            model.geom_pos[core, 2] = -half
            model.geom_rbound[core] = math.hypot(r_out, half)
            model.geom_size[bore, :2] = [r_in, half + 0.0005]
            model.geom_pos[bore, 2] = -half
            model.geom_rbound[bore] = math.hypot(r_in, half)
            self.stator_motor = motor
            mujoco.mj_forward(model, self.data)
        return prev

    # ------------------------------------------------------------------------------ checkpoint / restore

    #: the parts of the world with state beside MuJoCo's (their plain attributes are saved)
    _STATEFUL = ("arm", "tools", "person", "wire")
    #: attributes that are the world's structure, not its state
    _STRUCTURE = frozenset({"world", "cell", "model", "data", "spec", "posts", "dancer"})

    def checkpoint(self) -> dict[str, Any]:
        """The whole simulated state: MuJoCo's integration state (positions, velocities, actuators, mocap
        bodies, welds on or off, time) and the plain state of the arm servo, tool rig, person and wire (a
        coil half wound stays half wound), each attribute pickled while the lock is held (well under a
        millisecond: the physics waits for it). Picklable; :meth:`restore` puts it back."""
        import pickle

        with self.lock:
            spec = mujoco.mjtState.mjSTATE_INTEGRATION
            state = np.empty(mujoco.mj_stateSize(self.model, spec))
            mujoco.mj_getState(self.model, self.data, state, spec)
            parts: dict[str, dict[str, Any]] = {}
            for name in self._STATEFUL:
                keep: dict[str, Any] = {}
                for k, v in vars(getattr(self, name)).items():
                    if k in self._STRUCTURE or callable(v) or isinstance(v, (World, mujoco.MjModel, mujoco.MjData)):
                        continue
                    try:
                        keep[k] = pickle.dumps(v, protocol=pickle.HIGHEST_PROTOCOL)  # a copy, taken fast
                    except Exception:  # noqa: BLE001 - a lock, a renderer: not state
                        continue
                parts[name] = keep
            return {"format": 1, "seed": self.seed, "mj_state": state, "steps": self.steps,
                    "stator_motor": self.stator_motor, "rng": self.rng.bit_generator.state, "parts": parts}

    def restore(self, ckpt: dict[str, Any]) -> None:
        """Put back a :meth:`checkpoint` of a world of the same cell."""
        import pickle

        if ckpt.get("format") != 1:
            raise ValidationFailed(f"expected a world checkpoint of format 1, got {ckpt.get('format')!r}")
        with self.lock:
            if ckpt["stator_motor"] != self.stator_motor:
                self.swap_stator(ckpt["stator_motor"])
            spec = mujoco.mjtState.mjSTATE_INTEGRATION
            state = np.asarray(ckpt["mj_state"], dtype=float)
            if state.size != mujoco.mj_stateSize(self.model, spec):
                raise ValidationFailed(f"the world checkpoint has {state.size} state values, this model "
                                       f"{mujoco.mj_stateSize(self.model, spec)}: made for another cell")
            mujoco.mj_setState(self.model, self.data, state, spec)
            for name, attrs in ckpt["parts"].items():
                part = getattr(self, name)
                for k, v in attrs.items():
                    setattr(part, k, pickle.loads(v))
            self.steps = int(ckpt["steps"])
            self.rng.bit_generator.state = ckpt["rng"]
            mujoco.mj_forward(self.model, self.data)

    def stator_slots(self) -> list[np.ndarray]:
        """World poses of the slots of the stator on the stand (x radially outward, z up)."""
        return stator_slot_poses(self.cell.winding.motors[self.stator_motor], self.object_pose("stator"))

    def ground_truth(self) -> dict[str, np.ndarray]:
        """World poses of every named object (for tests, vision checks and the scheduler)."""
        names = ["door", "module", "stator", "person", "winding_stage", "screw_1", "screw_2", "screw_3"]
        names += [f"coil_frame_{n}" for n in self.cell.winding.motors]
        names += [f"tool_{t}" for t in self.cell.tools]
        with self.lock:
            return {n: pose_of_body(self.data, self._body(n)) for n in names}

    # ----------------------------------------------------------------------------------------- cameras
    def _camera_id(self, camera: str) -> int:
        cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cid < 0:
            raise NotFound(f"no camera {camera!r}; expected one of {sorted(self.cell.cameras)}")
        return cid

    def _camera_pose(self, cid: int) -> np.ndarray:
        """world_T_camera (OpenCV axes) of camera ``cid`` at the current state (world lock held)."""
        T = pose_from(self.data.cam_xpos[cid], self.data.cam_xmat[cid])
        T[:3, :3] = T[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # MuJoCo (y up, -z forward) -> OpenCV
        return T

    def camera_spec(self, name: str) -> CameraSpec:
        """Intrinsics and OpenCV-convention extrinsics of camera ``name`` exactly as MuJoCo renders it now.

        For a flange-mounted (eye-in-hand) camera the pose is the one at the arm's current state; frames
        carry the pose at their render time (:meth:`render_posed`)."""
        cid = self._camera_id(name)
        m = self.model
        w, h = (int(x) for x in m.cam_resolution[cid])
        with self.lock:
            T = self._camera_pose(cid)
        desc = self.cell.cameras.get(name)
        mount = desc.mount if desc is not None else "world"
        ftc = desc.flange_T_camera if desc is not None else None
        return CameraSpec(name=name, world_T_camera=T, width=w, height=h, fovy_deg=float(m.cam_fovy[cid]),
                          mount=mount, flange_T_camera=ftc)

    def _renderer(self, cid: int, kind: object) -> mujoco.Renderer:
        w, h = (int(x) for x in self.model.cam_resolution[cid])
        key = (threading.get_ident(), w, h, kind)
        r = self._renderers.get(key)
        if r is None:
            with self._render_lock:
                if kind == "rgbd":
                    r = _RGBDRenderer(self.model, height=h, width=w)
                else:
                    r = mujoco.Renderer(self.model, height=h, width=w)
                    if kind:
                        r.enable_depth_rendering()
                self._renderers[key] = r
        return r

    def render_posed(self, camera: str, depth: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(image, world_T_camera): the image as :meth:`render` gives it and the camera pose of the very
        state the scene was taken from (same lock section: right for cameras the arm carries)."""
        if self._closed:
            raise ValidationFailed("the world is closed")
        cid = self._camera_id(camera)
        r = self._renderer(cid, depth)
        with self.lock:
            r.update_scene(self.data, camera=cid)
            T = self._camera_pose(cid)
        out = r.render()
        return (out.astype(np.float32, copy=False) if depth else out), T

    def render(self, camera: str, depth: bool = False) -> np.ndarray:
        """RGB uint8 (H, W, 3) or depth float32 metres (H, W) from camera ``camera``."""
        return self.render_posed(camera, depth)[0]

    def render_rgbd_posed(self, camera: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb, depth, world_T_camera) from ONE render pass, the pose taken with the scene (see
        :meth:`render_posed`)."""
        if self._closed:
            raise ValidationFailed("the world is closed")
        cid = self._camera_id(camera)
        r = self._renderer(cid, "rgbd")
        with self.lock:
            r.update_scene(self.data, camera=cid)
            T = self._camera_pose(cid)
        rgb, depth = r.render_rgbd()  # type: ignore[attr-defined]
        return rgb, depth, T

    def render_rgbd(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """RGB and metric depth of camera ``camera`` from ONE render pass (the colour pass's depth buffer).

        Cheaper than ``render(c)`` + ``render(c, depth=True)`` for a camera that streams both. Depth is the
        distance along the optical axis in metres, like :meth:`render` with ``depth=True``."""
        rgb, depth, _ = self.render_rgbd_posed(camera)
        return rgb, depth

    def release_renderers(self) -> None:
        """Close the renderers this thread created (an EGL context can only be released by its thread).

        Threads that render (camera publishers) call this before they end."""
        me = threading.get_ident()
        with self._render_lock:
            for key in [k for k in self._renderers if k[0] == me]:
                self._renderers.pop(key).close()

    def close(self) -> None:
        """Free this thread's renderers; the world can still step but no longer render.

        Renderers of other threads must have been released by them (:meth:`release_renderers`); those
        left over are dropped without touching their GL contexts (which would fail from this thread)."""
        self._closed = True
        self.release_renderers()
        with self._render_lock:
            self._leaked = list(self._renderers.values())  # keep them referenced: no GC from a foreign thread
            self._renderers.clear()

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

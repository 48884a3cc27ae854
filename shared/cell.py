"""The cell description: geometry of the stations, tools and cameras, shared by sim and planning.

One TOML file (``deploy/cell.toml``) describes the cell; :func:`load_cell` turns it into a frozen
:class:`Cell`. The MuJoCo world (``drivers.sim.world``) is built from it and planning checks collisions
against ``cell.obstacles``, so what planning avoids is what the sim has.

Conventions: world frame z up; poses are 4x4 homogeneous numpy arrays ``world_T_<frame>``; TOML poses are
``{xyz = [..], rpy_deg = [roll, pitch, yaw]}`` with R = Rz(yaw) Ry(pitch) Rx(roll). Primitive sizes:
box = half extents (3,), cylinder = (radius, half_length) with its axis along local z, sphere = (radius,).
Camera frames are OpenCV's (x right, y down, z forward).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from shared.errors import ConfigError

DEFAULT_CELL_PATH = Path(__file__).resolve().parent.parent / "deploy" / "cell.toml"

SHAPES: dict[str, int] = {"box": 3, "cylinder": 2, "sphere": 1}
TOOL_NAMES = ("vacuum_gripper", "screwdriver", "winding_nozzle")
CAMERA_NAMES = ("left", "right", "depth")  # required; more cameras (e.g. the hand pair) may be described
CAMERA_MOUNTS = ("world", "flange")
MOTOR_LAYOUTS = ("orthogonal", "orthocyclic")  # coil layer layouts (shared/motors.py)


# ------------------------------------------------------------------------------------------ pose helpers


def make_pose(xyz: Any = (0.0, 0.0, 0.0), rpy_deg: Any = (0.0, 0.0, 0.0)) -> np.ndarray:
    """4x4 pose from a position and fixed-axis roll/pitch/yaw in degrees (R = Rz Ry Rx)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()
    T[:3, 3] = np.asarray(xyz, dtype=float)
    return T


def look_at(position: Any, target: Any, up: Any = (0.0, 0.0, 1.0)) -> np.ndarray:
    """world_T_camera of an OpenCV camera (x right, y down, z forward) at ``position`` facing ``target``."""
    p = np.asarray(position, dtype=float)
    z = np.asarray(target, dtype=float) - p
    if np.linalg.norm(z) < 1e-9:
        raise ValueError("look_at target coincides with the camera position")
    z /= np.linalg.norm(z)
    u = np.asarray(up, dtype=float)
    x = np.cross(z, u)  # right = forward x up
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("camera 'up' hint is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # down
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, p
    return T


# ----------------------------------------------------------------------------------------------- records


@dataclass(frozen=True, eq=False)
class Primitive:
    """A collision/visual primitive: box (half extents), cylinder (radius, half length), sphere (radius)."""

    name: str
    shape: str
    size: np.ndarray
    pose: np.ndarray  # 4x4, in the frame of its owner (world for obstacles, flange for tool geometry)


@dataclass(frozen=True, eq=False)
class Tool:
    name: str
    mass: float
    flange_T_tcp: np.ndarray
    geometry: list[Primitive]
    rack_pose: np.ndarray  # world pose of the flange frame when the tool hangs in the rack
    extra: dict[str, Any] = field(default_factory=dict)  # tool-specific (cups, max torque, ...)


@dataclass(frozen=True, eq=False)
class CameraSpec:
    """A pinhole camera of the cell. ``mount = "world"``: fixed, ``world_T_camera`` is its pose.
    ``mount = "flange"``: carried by the arm (eye-in-hand), ``flange_T_camera`` is fixed and its world pose
    depends on the arm: take it from :meth:`posed` with the flange pose (the sim's
    ``World.camera_spec(name)`` does that with the current pose); ``world_T_camera`` is then NaN."""

    name: str
    world_T_camera: np.ndarray  # OpenCV convention: x right, y down, z forward
    width: int
    height: int
    fovy_deg: float
    mount: str = "world"
    flange_T_camera: np.ndarray | None = None  # only for mount == "flange"

    @property
    def fy(self) -> float:
        return 0.5 * self.height / math.tan(math.radians(self.fovy_deg) / 2.0)

    @property
    def K(self) -> np.ndarray:
        """Pinhole intrinsics (square pixels). MuJoCo's image centre is at ((W-1)/2, (H-1)/2) in OpenCV's
        pixel convention (pixel centres at integers), measured on the cell's marker: (W/2, H/2) was off
        by (-0.43, -0.54) px, (W-1)/2 by (0.07, -0.04) px."""
        f = self.fy
        return np.array([[f, 0.0, (self.width - 1) / 2.0], [0.0, f, (self.height - 1) / 2.0], [0.0, 0.0, 1.0]])

    def posed(self, world_T_flange: np.ndarray) -> CameraSpec:
        """This camera with ``world_T_camera`` for the arm's flange at ``world_T_flange`` (flange cameras)."""
        if self.mount != "flange" or self.flange_T_camera is None:
            raise ConfigError(f"camera {self.name!r} is mounted on the {self.mount}, not on the flange")
        T = np.asarray(world_T_flange, dtype=float) @ self.flange_T_camera
        return CameraSpec(self.name, T, self.width, self.height, self.fovy_deg, "flange", self.flange_T_camera)

    def project(self, p_world: Any) -> np.ndarray:
        """Pixel (u, v) of world points (..., 3), OpenCV convention (u right, v down, origin top-left)."""
        if not np.all(np.isfinite(self.world_T_camera)):
            raise ConfigError(f"camera {self.name!r} is flange-mounted: its world pose depends on the arm; "
                              f"project with spec.posed(world_T_flange) or the sim's World.camera_spec()")
        p = np.asarray(p_world, dtype=float)
        T = np.linalg.inv(self.world_T_camera)
        pc = p @ T[:3, :3].T + T[:3, 3]
        uvw = pc @ self.K.T
        return uvw[..., :2] / uvw[..., 2:3]


@dataclass(frozen=True, eq=False)
class PegGrid:
    """Lab winding scenario. Pole k (1-based): row (k-1)//cols, col (k-1)%cols, xy = origin + (c, r)*pitch."""

    rows: int
    cols: int
    pitch: float
    origin_xy: np.ndarray
    plane_z: float  # z of the peg tops
    peg_radius: float
    peg_height: float

    @property
    def n_poles(self) -> int:
        return self.rows * self.cols

    def pole_xy(self, k: int) -> np.ndarray:
        if not 1 <= k <= self.n_poles:
            raise ValueError(f"expected a pole number 1..{self.n_poles}, got {k}")
        r, c = divmod(k - 1, self.cols)
        return self.origin_xy + np.array([c * self.pitch, r * self.pitch])

    def poles_xy(self) -> np.ndarray:
        """(n_poles, 2) world xy of poles 1..n."""
        return np.array([self.pole_xy(k) for k in range(1, self.n_poles + 1)])


@dataclass(frozen=True, eq=False)
class DoorStation:
    door_nominal_pose: np.ndarray  # world_T_door (centre of the door's top face)
    door_size: np.ndarray  # half extents of the panel
    door_mass: float
    door_T_module_mount: np.ndarray  # where the module frame sits when inserted
    slots: np.ndarray  # (n, 2) door-frame xy of the pin slots
    slot_half_size: np.ndarray
    screw_holes: np.ndarray  # (3, 3) door frame
    screw_hole_radius: float
    door_randomize: dict[str, float]
    module_nominal_pose: np.ndarray  # world_T_module (centre of its top face)
    module_size: np.ndarray
    module_mass: float
    module_pins: np.ndarray  # (n, 2) module frame xy
    pin_radius: float
    pin_length: float
    module_screw_holes: np.ndarray  # (3, 3) module frame
    module_randomize: dict[str, float]
    screw_poses: list[np.ndarray]  # world pose of the top of each screw head in the feeder
    screw_shaft_radius: float
    screw_shaft_length: float
    screw_head_radius: float
    screw_head_height: float
    screw_mass: float


@dataclass(frozen=True, eq=False)
class Motor:
    name: str
    ext_diam_mm: float
    inner_diam_mm: float
    act_length_mm: float
    poles: int
    layout: str = "orthogonal"  # the coil's layer layout: "orthogonal" | "orthocyclic" (shared/motors.py)

    @property
    def coil_size(self) -> np.ndarray:
        """Half extents (tangential width, radial depth, axial height) of this motor's coil frame [m]."""
        pitch = math.pi * self.inner_diam_mm / self.poles / 1000.0
        depth = (self.ext_diam_mm - self.inner_diam_mm) / 2000.0 * 0.6
        return np.array([0.5 * 0.7 * pitch, 0.5 * depth, 0.5 * (self.act_length_mm / 1000.0 + 0.006)])


TENSIONERS = ("braked_spool", "servo_dancer")


@dataclass(frozen=True, eq=False)
class ServoDancerSpec:
    """A production wire tensioner (drivers/sim/wire.py, drivers/README.md): a dancer arm loaded with the
    set tension, its position held at mid-travel by a servo-driven spool (closed-loop bandwidth)."""

    set_frac: float = 0.5  # set tension as a fraction of the prescribed range
    dancer_rate_n_per_m: float = 20.0  # the arm's spring rate about its set load
    dancer_travel_m: float = 0.06
    friction_n: float = 0.1  # pivot and pulley friction, speed-independent
    bandwidth_hz: float = 5.0  # closed loop of the spool servo on the dancer position
    max_payout_mps: float = 3.0


@dataclass(frozen=True, eq=False)
class WindingStation:
    hub_frame: np.ndarray
    coil_slots: dict[str, np.ndarray]  # coil size (motor name) -> world pose of its slot on the hub
    stage_pose: np.ndarray
    stage_height_range: tuple[float, float]
    stator_motor: str
    stator_pose: np.ndarray
    stator_slots: list[np.ndarray]  # world poses: x radial outward, z up, at the top face
    motors: dict[str, Motor]
    spool_eyelet: np.ndarray
    tensioner: str = "braked_spool"  # TENSIONERS: the [wire] braked spool, or the servo dancer
    servo_dancer: ServoDancerSpec = field(default_factory=ServoDancerSpec)

    @property
    def dancer(self) -> ServoDancerSpec | None:
        """The servo dancer when it is the station's tensioner, else None (the braked spool)."""
        return self.servo_dancer if self.tensioner == "servo_dancer" else None


@dataclass(frozen=True, eq=False)
class WireSpec:
    diameter_mm: float
    brake_tension_n: float
    viscous_n_s_per_m: float
    compliance_n_per_m: float  # the dancer's spring, over its travel
    breaking_load_n: float
    default_range_n: tuple[float, float]
    dancer_travel_m: float = 0.16  # beyond it the wire itself stretches
    wire_stiffness_n_per_m: float = 10000.0  # EA/L of the free span (0.5 mm copper over ~2 m)

    def tension_at(self, stretch_m: float) -> float:
        """Tension for a stretch ``stretch_m`` of the span between the spool and the nozzle."""
        k, T0 = self.stiffness_at(stretch_m)
        return T0 + k * max(stretch_m, 0.0)

    def stiffness_at(self, stretch_m: float) -> tuple[float, float]:
        """(k, T0): tension = T0 + k * stretch in the regime ``stretch_m`` is in (dancer, or wire)."""
        if stretch_m <= self.dancer_travel_m:
            return self.compliance_n_per_m, 0.0
        k = self.wire_stiffness_n_per_m
        return k, (self.compliance_n_per_m - k) * self.dancer_travel_m


@dataclass(frozen=True, eq=False)
class DangerZone:
    center_xy: np.ndarray
    radius: float

    def contains(self, xy: Any) -> bool:
        return bool(np.linalg.norm(np.asarray(xy, dtype=float)[:2] - self.center_xy) <= self.radius)


@dataclass(frozen=True, eq=False)
class PersonSpec:
    start_xy: np.ndarray
    height: float
    radius: float
    walk_speed: float
    handling: dict[str, float] = field(default_factory=dict)  # [person.handling]: shared/operator_model.py


@dataclass(frozen=True, eq=False)
class Cell:
    name: str
    source: Path
    robot_model: str
    robot_base: np.ndarray  # world_T_base_link
    reach: float
    home_q: np.ndarray
    obstacles: list[Primitive]  # fixed parts incl. the pegs of the grid, in world
    peg_grid: PegGrid
    tools: dict[str, Tool]
    cameras: dict[str, CameraSpec]
    door: DoorStation
    winding: WindingStation
    danger_zone: DangerZone
    wire: WireSpec
    ft_rate_hz: float
    person: PersonSpec

    def obstacle(self, name: str) -> Primitive:
        for p in self.obstacles:
            if p.name == name:
                return p
        raise KeyError(f"no obstacle {name!r}; the cell has {[p.name for p in self.obstacles]}")

    @cached_property
    def base_T_world(self) -> np.ndarray:
        return np.linalg.inv(self.robot_base)


# ----------------------------------------------------------------------------------------------- parsing


class _Reader:
    """Reads typed fields out of nested TOML tables, naming the full field path in every error."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, where: str, expected: str, got: Any) -> ConfigError:
        return ConfigError(f"{self.source}: {where}: expected {expected}, got {got!r}", field=where)

    def table(self, d: dict, key: str, where: str) -> dict:
        v = d.get(key)
        if not isinstance(v, dict):
            raise self.fail(f"{where}.{key}" if where else key, "a table", v)
        return v

    def num(self, d: dict, key: str, where: str, *, positive: bool = False, default: Any = ...) -> float:
        path = f"{where}.{key}" if where else key
        if key not in d:
            if default is not ...:
                return default
            raise self.fail(path, "a number", None)
        v = d[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(path, "a number", v)
        if positive and v <= 0:
            raise self.fail(path, "a positive number", v)
        return float(v)

    def int_(self, d: dict, key: str, where: str, *, positive: bool = True) -> int:
        path = f"{where}.{key}" if where else key
        v = d.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or (positive and v <= 0):
            raise self.fail(path, "a positive integer" if positive else "an integer", v)
        return v

    def vec(self, d: dict, key: str, where: str, n: int | None, *, positive: bool = False) -> np.ndarray:
        path = f"{where}.{key}" if where else key
        v = d.get(key)
        ok = isinstance(v, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
        if not ok or (n is not None and len(v) != n):
            raise self.fail(path, f"a list of {n} numbers" if n else "a list of numbers", v)
        arr = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(arr)) or (positive and np.any(arr <= 0)):
            raise self.fail(path, "finite" + (" positive" if positive else "") + " numbers", v)
        return arr

    def points(self, d: dict, key: str, where: str, dim: int) -> np.ndarray:
        path = f"{where}.{key}" if where else key
        v = d.get(key)
        if not isinstance(v, list) or not v:
            raise self.fail(path, f"a non-empty list of [{', '.join('xyz'[:dim])}] points", v)
        return np.array([self.vec({"p": p}, "p", f"{path}[{i}]", dim) for i, p in enumerate(v)])

    def pose(self, d: dict, key: str, where: str) -> np.ndarray:
        path = f"{where}.{key}" if where else key
        v = d.get(key)
        if not isinstance(v, dict) or set(v) - {"xyz", "rpy_deg"} or "xyz" not in v:
            raise self.fail(path, "a pose table {xyz = [x, y, z], rpy_deg = [r, p, y]}", v)
        xyz = self.vec(v, "xyz", path, 3)
        rpy = self.vec(v, "rpy_deg", path, 3) if "rpy_deg" in v else np.zeros(3)
        return make_pose(xyz, rpy)

    def str_(self, d: dict, key: str, where: str, choices: tuple[str, ...] | None = None) -> str:
        path = f"{where}.{key}" if where else key
        v = d.get(key)
        if not isinstance(v, str) or not v or (choices and v not in choices):
            raise self.fail(path, f"one of {list(choices)}" if choices else "a non-empty string", v)
        return v

    def primitive(self, d: Any, where: str) -> Primitive:
        if not isinstance(d, dict):
            raise self.fail(where, "a primitive table {name, shape, size, pose}", d)
        name = self.str_(d, "name", where)
        shape = self.str_(d, "shape", where, tuple(SHAPES))
        size = self.vec(d, "size", where, SHAPES[shape], positive=True)
        return Primitive(name=name, shape=shape, size=size, pose=self.pose(d, "pose", where))


def stator_slot_poses(motor: Motor, stator_pose: np.ndarray) -> list[np.ndarray]:
    """One pose per stator slot: on the bore's top face, x pointing radially outward, z up."""
    r = (motor.inner_diam_mm / 2000.0) + 0.6 * (motor.ext_diam_mm - motor.inner_diam_mm) / 4000.0
    out = []
    for k in range(motor.poles):
        a = 2.0 * math.pi * k / motor.poles
        local = make_pose([r * math.cos(a), r * math.sin(a), 0.0], [0.0, 0.0, math.degrees(a)])
        out.append(stator_pose @ local)
    return out


def parse_cell(data: dict[str, Any], source: str = "<cell>") -> Cell:
    """Build a :class:`Cell` from the parsed TOML mapping; raises ConfigError naming the bad field."""
    rd = _Reader(source)
    robot = rd.table(data, "robot", "")
    home_q = rd.vec(robot, "home_q", "robot", 6)
    dz = rd.table(data, "danger_zone", "")
    obstacles = data.get("obstacles")
    if not isinstance(obstacles, list) or not obstacles:
        raise rd.fail("obstacles", "a non-empty array of tables [[obstacles]]", obstacles)
    prims = [rd.primitive(o, f"obstacles[{i}]") for i, o in enumerate(obstacles)]

    pg = rd.table(data, "peg_grid", "")
    grid = PegGrid(
        rows=rd.int_(pg, "rows", "peg_grid"),
        cols=rd.int_(pg, "cols", "peg_grid"),
        pitch=rd.num(pg, "pitch", "peg_grid", positive=True),
        origin_xy=rd.vec(pg, "origin_xy", "peg_grid", 2),
        plane_z=rd.num(pg, "plane_z", "peg_grid"),
        peg_radius=rd.num(pg, "peg_radius", "peg_grid", positive=True),
        peg_height=rd.num(pg, "peg_height", "peg_grid", positive=True),
    )
    if grid.peg_radius * 2 >= grid.pitch:
        raise rd.fail("peg_grid.peg_radius", f"less than pitch/2 = {grid.pitch / 2}", grid.peg_radius)
    for k in range(1, grid.n_poles + 1):
        xy = grid.pole_xy(k)
        prims.append(Primitive(f"peg_{k}", "cylinder", np.array([grid.peg_radius, grid.peg_height / 2]),
                               make_pose([xy[0], xy[1], grid.plane_z - grid.peg_height / 2])))
    names = [p.name for p in prims]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise rd.fail("obstacles", "unique obstacle names", sorted(dup))

    tools_t = rd.table(data, "tools", "")
    tools: dict[str, Tool] = {}
    for tname in TOOL_NAMES:
        t = rd.table(tools_t, tname, "tools")
        where = f"tools.{tname}"
        geo = t.get("geometry")
        if not isinstance(geo, list) or not geo:
            raise rd.fail(f"{where}.geometry", "a non-empty list of primitives", geo)
        extra = {k: v for k, v in t.items() if k not in {"mass_kg", "tcp", "rack_pose", "geometry"}}
        if tname == "vacuum_gripper":
            extra["cups"] = rd.points(t, "cups", where, 2)
            extra["cup_radius"] = rd.num(t, "cup_radius", where, positive=True)
            extra["cup_height"] = rd.num(t, "cup_height", where, positive=True)
            if len(extra["cups"]) != 6:
                raise rd.fail(f"{where}.cups", "six suction cups", len(extra["cups"]))
        if tname == "screwdriver":
            extra["max_torque_nm"] = rd.num(t, "max_torque_nm", where, positive=True)
            extra["speed_rps"] = rd.num(t, "speed_rps", where, positive=True)
        prims_t = [rd.primitive(g, f"{where}.geometry[{i}]") for i, g in enumerate(geo)]
        tcp = rd.pose(t, "tcp", where)
        if tname == "vacuum_gripper":
            # the cups are part of the tool's collision volume: their rims are at the TCP
            r, h = extra["cup_radius"], extra["cup_height"]
            prims_t += [Primitive(f"cup_{i}", "cylinder", np.array([r, h / 2]),
                                  make_pose([x, y, tcp[2, 3] - h / 2])) for i, (x, y) in enumerate(extra["cups"], 1)]
        tools[tname] = Tool(
            name=tname,
            mass=rd.num(t, "mass_kg", where, positive=True),
            flange_T_tcp=tcp,
            geometry=prims_t,
            rack_pose=rd.pose(t, "rack_pose", where),
            extra=extra,
        )
    unknown_tools = set(tools_t) - set(TOOL_NAMES)
    if unknown_tools:
        raise rd.fail("tools", f"only the tools {list(TOOL_NAMES)}", sorted(unknown_tools))

    cams_t = rd.table(data, "cameras", "")
    cameras: dict[str, CameraSpec] = {}
    missing = [c for c in CAMERA_NAMES if c not in cams_t]
    if missing:
        raise rd.fail(f"cameras.{missing[0]}", "a table", None)
    for cname in list(CAMERA_NAMES) + [c for c in cams_t if c not in CAMERA_NAMES]:
        c = rd.table(cams_t, cname, "cameras")
        where = f"cameras.{cname}"
        mount = rd.str_(c, "mount", where, CAMERA_MOUNTS) if "mount" in c else "world"
        try:  # world cameras: pose in the world; flange cameras: pose in the flange frame (tool0)
            T = look_at(rd.vec(c, "position", where, 3), rd.vec(c, "look_at", where, 3),
                        rd.vec(c, "up", where, 3) if "up" in c else (0.0, 0.0, 1.0))
        except ValueError as exc:
            raise rd.fail(where, "a camera pose with distinct position/look_at and a usable up", str(exc)) from exc
        fovy = rd.num(c, "fovy_deg", where, positive=True)
        if fovy >= 170:
            raise rd.fail(f"{where}.fovy_deg", "a vertical field of view below 170 degrees", fovy)
        w, h = rd.int_(c, "width", where), rd.int_(c, "height", where)
        if mount == "flange":
            cameras[cname] = CameraSpec(cname, np.full((4, 4), np.nan), w, h, fovy, "flange", T)
        else:
            cameras[cname] = CameraSpec(cname, T, w, h, fovy)

    door_t = rd.table(data, "door", "")
    mod_t = rd.table(data, "module", "")
    sf = rd.table(data, "screw_feeder", "")
    screws = rd.points(sf, "screws", "screw_feeder", 3)
    door_holes = rd.points(door_t, "screw_holes", "door", 3)
    mod_holes = rd.points(mod_t, "screw_holes", "module", 3)
    if len(door_holes) != 3 or len(mod_holes) != 3 or len(screws) != 3:
        raise rd.fail("door.screw_holes", "three screw holes in door, module and feeder",
                      (len(door_holes), len(mod_holes), len(screws)))
    door = DoorStation(
        door_nominal_pose=rd.pose(door_t, "nominal_pose", "door"),
        door_size=rd.vec(door_t, "size", "door", 3, positive=True),
        door_mass=rd.num(door_t, "mass_kg", "door", positive=True),
        door_T_module_mount=rd.pose(door_t, "module_mount", "door"),
        slots=rd.points(door_t, "slots", "door", 2),
        slot_half_size=rd.vec(door_t, "slot_half_size", "door", 2, positive=True),
        screw_holes=door_holes,
        screw_hole_radius=rd.num(door_t, "screw_hole_radius", "door", positive=True),
        door_randomize=_randomize(rd, door_t, "door", ("xy_m", "yaw_deg", "tilt_deg")),
        module_nominal_pose=rd.pose(mod_t, "nominal_pose", "module"),
        module_size=rd.vec(mod_t, "size", "module", 3, positive=True),
        module_mass=rd.num(mod_t, "mass_kg", "module", positive=True),
        module_pins=rd.points(mod_t, "pins", "module", 2),
        pin_radius=rd.num(mod_t, "pin_radius", "module", positive=True),
        pin_length=rd.num(mod_t, "pin_length", "module", positive=True),
        module_screw_holes=mod_holes,
        module_randomize=_randomize(rd, mod_t, "module", ("xy_m", "yaw_deg")),
        screw_poses=[make_pose(p) for p in screws],
        screw_shaft_radius=rd.num(sf, "shaft_radius", "screw_feeder", positive=True),
        screw_shaft_length=rd.num(sf, "shaft_length", "screw_feeder", positive=True),
        screw_head_radius=rd.num(sf, "head_radius", "screw_feeder", positive=True),
        screw_head_height=rd.num(sf, "head_height", "screw_feeder", positive=True),
        screw_mass=rd.num(sf, "mass_kg", "screw_feeder", positive=True),
    )

    w = rd.table(data, "winding", "")
    motors_t = rd.table(w, "motors", "winding")
    motors: dict[str, Motor] = {}
    for mname, m in motors_t.items():
        where = f"winding.motors.{mname}"
        if not isinstance(m, dict):
            raise rd.fail(where, "a motor table", m)
        motors[mname] = Motor(mname, rd.num(m, "ext_diam_mm", where, positive=True),
                              rd.num(m, "inner_diam_mm", where, positive=True),
                              rd.num(m, "act_length_mm", where, positive=True), rd.int_(m, "poles", where),
                              rd.str_(m, "layout", where, MOTOR_LAYOUTS) if "layout" in m else "orthogonal")
        if motors[mname].inner_diam_mm >= motors[mname].ext_diam_mm:
            raise rd.fail(f"{where}.inner_diam_mm", "less than ext_diam_mm", motors[mname].inner_diam_mm)
    stator_motor = rd.str_(w, "stator_motor", "winding", tuple(motors))
    hub = rd.pose(w, "hub_frame", "winding")
    n = len(motors)
    # the slots lie along the hub's x, ``hub_pitch_m`` apart (default 0.065 m). The vacuum gripper picks a
    # frame with one cup; its other cups and plate reach 72/90 mm to either side, over the neighbours
    # at 0.065 m (a pitch >= 0.11 m clears them)
    pitch = rd.num(w, "hub_pitch_m", "winding", positive=True, default=0.065)
    coil_slots = {name: hub @ make_pose([(i - (n - 1) / 2) * pitch, 0.0, 0.0]) for i, name in enumerate(motors)}
    stator_pose = rd.pose(w, "stator_pose", "winding")
    rng = rd.vec(w, "stage_height_range_m", "winding", 2)
    winding = WindingStation(
        hub_frame=hub,
        coil_slots=coil_slots,
        stage_pose=rd.pose(w, "stage_pose", "winding"),
        stage_height_range=(float(rng[0]), float(rng[1])),
        stator_motor=stator_motor,
        stator_pose=stator_pose,
        stator_slots=stator_slot_poses(motors[stator_motor], stator_pose),
        motors=motors,
        spool_eyelet=rd.vec(w, "spool_eyelet", "winding", 3),
        tensioner=rd.str_(w, "tensioner", "winding", TENSIONERS) if "tensioner" in w else "braked_spool",
        servo_dancer=_servo_dancer(rd, w),
    )

    wire_t = rd.table(data, "wire", "")
    wr = rd.vec(wire_t, "default_range_n", "wire", 2)
    wire = WireSpec(
        diameter_mm=rd.num(wire_t, "diameter_mm", "wire", positive=True),
        brake_tension_n=rd.num(wire_t, "brake_tension_n", "wire", positive=True),
        viscous_n_s_per_m=rd.num(wire_t, "viscous_n_s_per_m", "wire", positive=True),
        compliance_n_per_m=rd.num(wire_t, "compliance_n_per_m", "wire", positive=True),
        breaking_load_n=rd.num(wire_t, "breaking_load_n", "wire", positive=True),
        default_range_n=(float(wr[0]), float(wr[1])),
        dancer_travel_m=rd.num(wire_t, "dancer_travel_m", "wire", positive=True, default=WireSpec.dancer_travel_m),
        wire_stiffness_n_per_m=rd.num(wire_t, "wire_stiffness_n_per_m", "wire", positive=True,
                                      default=WireSpec.wire_stiffness_n_per_m),
    )
    if not 0 <= wr[0] < wr[1] < wire.breaking_load_n:
        raise rd.fail("wire.default_range_n", f"0 <= low < high < breaking_load_n ({wire.breaking_load_n})", list(wr))

    person_t = rd.table(data, "person", "")
    cell = Cell(
        name=rd.str_(data, "name", ""),
        source=Path(source),
        robot_model=rd.str_(robot, "model", "robot"),
        robot_base=rd.pose(robot, "base", "robot"),
        reach=rd.num(robot, "reach_m", "robot", positive=True),
        home_q=home_q,
        obstacles=prims,
        peg_grid=grid,
        tools=tools,
        cameras=cameras,
        door=door,
        winding=winding,
        danger_zone=DangerZone(rd.vec(dz, "center_xy", "danger_zone", 2),
                               rd.num(dz, "radius_m", "danger_zone", positive=True)),
        wire=wire,
        ft_rate_hz=rd.num(rd.table(data, "ft_sensor", ""), "rate_hz", "ft_sensor", positive=True),
        person=PersonSpec(rd.vec(person_t, "start_xy", "person", 2), rd.num(person_t, "height_m", "person", positive=True),
                          rd.num(person_t, "radius_m", "person", positive=True),
                          rd.num(person_t, "walk_speed_mps", "person", positive=True), _handling(rd, person_t)),
    )
    _check_reach(cell, rd)
    return cell


def _handling(rd: _Reader, person_t: dict) -> dict[str, float]:
    from shared.operator_model import HANDLING_KEYS

    if "handling" not in person_t:
        return {}
    t = rd.table(person_t, "handling", "person")
    extra = set(t) - set(HANDLING_KEYS)
    if extra:
        raise rd.fail("person.handling", f"only the keys {list(HANDLING_KEYS)}", sorted(extra))
    out: dict[str, float] = {}
    for k in t:
        out[k] = rd.int_(t, k, "person.handling") if k == "clamps" else rd.num(t, k, "person.handling", positive=True)
    return out


def _servo_dancer(rd: _Reader, w: dict) -> ServoDancerSpec:
    if "servo_dancer" not in w:
        return ServoDancerSpec()
    t = rd.table(w, "servo_dancer", "winding")
    where = "winding.servo_dancer"
    keys = ("set_frac", "dancer_rate_n_per_m", "dancer_travel_m", "friction_n", "bandwidth_hz", "max_payout_mps")
    extra = set(t) - set(keys)
    if extra:
        raise rd.fail(where, f"only the keys {list(keys)}", sorted(extra))
    d = ServoDancerSpec()
    vals = {k: rd.num(t, k, where, default=getattr(d, k)) for k in keys}
    for k in ("dancer_travel_m", "bandwidth_hz", "max_payout_mps"):
        if vals[k] <= 0:
            raise rd.fail(f"{where}.{k}", "a positive number", vals[k])
    if not 0 < vals["set_frac"] < 1:
        raise rd.fail(f"{where}.set_frac", "a fraction of the range in (0, 1)", vals["set_frac"])
    if vals["dancer_rate_n_per_m"] < 0 or vals["friction_n"] < 0:
        raise rd.fail(where, "dancer_rate_n_per_m and friction_n >= 0", [vals["dancer_rate_n_per_m"], vals["friction_n"]])
    return ServoDancerSpec(**vals)


def _randomize(rd: _Reader, d: dict, where: str, keys: tuple[str, ...]) -> dict[str, float]:
    t = rd.table(d, "randomize", where)
    extra = set(t) - set(keys)
    if extra:
        raise rd.fail(f"{where}.randomize", f"only the keys {list(keys)}", sorted(extra))
    return {k: rd.num(t, k, f"{where}.randomize", default=0.0) for k in keys}


def _check_reach(cell: Cell, rd: _Reader) -> None:
    """Every station the arm must work at lies within the UR10's reach from its base."""
    shoulder = cell.robot_base @ np.array([0.0, 0.0, 0.1273, 1.0])
    targets: dict[str, np.ndarray] = {
        "door.nominal_pose": cell.door.door_nominal_pose[:3, 3],
        "module.nominal_pose": cell.door.module_nominal_pose[:3, 3],
        "winding.stage_pose": cell.winding.stage_pose[:3, 3],
        "winding.stator_pose": cell.winding.stator_pose[:3, 3],
    }
    for i, p in enumerate(cell.door.screw_poses):
        targets[f"screw_feeder.screws[{i}]"] = p[:3, 3]
    for k in (1, cell.peg_grid.cols, cell.peg_grid.n_poles - cell.peg_grid.cols + 1, cell.peg_grid.n_poles):
        targets[f"peg_grid pole {k}"] = np.r_[cell.peg_grid.pole_xy(k), cell.peg_grid.plane_z]
    for name, t in cell.tools.items():
        targets[f"tools.{name}.rack_pose"] = t.rack_pose[:3, 3]
    for name, p in cell.winding.coil_slots.items():
        targets[f"winding coil slot {name}"] = p[:3, 3]
    for name, p in targets.items():
        d = float(np.linalg.norm(p - shoulder[:3]))
        if d > cell.reach:
            raise rd.fail(name, f"a point within the robot's reach ({cell.reach} m from the shoulder)", f"{d:.3f} m")


def load_cell(path: str | Path | None = None) -> Cell:
    """Read the cell description (default ``deploy/cell.toml`` of this repository)."""
    src = Path(path) if path is not None else DEFAULT_CELL_PATH
    try:
        data = tomllib.loads(src.read_text())
    except FileNotFoundError as exc:
        raise ConfigError(f"cell description {src} does not exist") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{src}: expected TOML ({exc})") from exc
    return parse_cell(data, str(src))

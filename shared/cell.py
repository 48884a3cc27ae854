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
import threading
import tomllib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    create_model,
    field_validator,
    model_validator,
)
from scipy.spatial.transform import Rotation

from shared.errors import ConfigError

DEFAULT_CELL_PATH = Path(__file__).resolve().parent.parent / "deploy" / "cell.toml"

SHAPES: dict[str, int] = {"box": 3, "cylinder": 2, "sphere": 1}
TOOL_NAMES = ("vacuum_gripper", "screwdriver", "winding_nozzle")
CAMERA_NAMES = ("left", "right", "depth")  # required; more cameras (e.g. the hand pair) may be described
CAMERA_MOUNTS = ("world", "flange")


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
    # the rest of the motor's column of Table 1, as given (rated_power_w, cont_torque_nm, ... MotorTable)
    datasheet: dict[str, Any] = field(default_factory=dict)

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

    def motor(self, name: str) -> Motor:
        """A motor type of the cell by name ("M3", case-insensitive); unknown names name the closest one."""
        if name in self.motors:
            return self.motors[name]
        key = str(name).strip().upper()
        if key in self.motors:
            return self.motors[key]
        import difflib

        from shared.errors import NotFound

        close = difflib.get_close_matches(key, list(self.motors), n=1, cutoff=0.0)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise NotFound(f"unknown motor type {name!r}: expected one of {sorted(self.motors)}{hint}", name=str(name))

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


def stator_slot_poses(motor: Motor, stator_pose: np.ndarray) -> list[np.ndarray]:
    """One pose per stator slot: on the bore's top face, x pointing radially outward, z up."""
    r = (motor.inner_diam_mm / 2000.0) + 0.6 * (motor.ext_diam_mm - motor.inner_diam_mm) / 4000.0
    out = []
    for k in range(motor.poles):
        a = 2.0 * math.pi * k / motor.poles
        local = make_pose([r * math.cos(a), r * math.sin(a), 0.0], [0.0, 0.0, math.degrees(a)])
        out.append(stator_pose @ local)
    return out


# ------------------------------------------------------------------------------------ the file's schema
# pydantic models of deploy/cell.toml, one per table; ``CellFile.build`` turns a validated file into the
# frozen records above (numpy poses). Field order matters where a validator reads an earlier field.

Num = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Pos = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)]
PosInt = Annotated[int, Field(strict=True, gt=0)]
Name = Annotated[str, Field(strict=True, min_length=1)]


def _list(item: Any, n: int | None = None, at_least: int = 0) -> Any:
    """A list of ``n`` items (or of at least ``at_least``)."""
    if n is None:
        return Annotated[list[item], Field(min_length=at_least)]

    def exactly(v: list[Any]) -> list[Any]:
        if len(v) != n:
            raise ValueError(f"expected a list of {n} items")
        return v

    return Annotated[list[item], AfterValidator(exactly)]


Vec2, Vec3 = _list(Num, 2), _list(Num, 3)


class _Table(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PoseTable(_Table):
    xyz: Vec3
    rpy_deg: Vec3 = [0.0, 0.0, 0.0]

    @property
    def T(self) -> np.ndarray:
        return make_pose(self.xyz, self.rpy_deg)


class PrimitiveTable(_Table):
    name: Name
    shape: Literal["box", "cylinder", "sphere"]
    size: list[Pos]
    pose: PoseTable

    @field_validator("size")
    @classmethod
    def _size(cls, v: list[float], info: ValidationInfo) -> list[float]:
        n = SHAPES.get(info.data.get("shape", ""))
        if n is not None and len(v) != n:
            raise ValueError(f"expected {n} positive numbers for a {info.data['shape']}")
        return v

    def build(self) -> Primitive:
        return Primitive(self.name, self.shape, np.array(self.size), self.pose.T)


class RobotTable(_Table):
    model: Name
    base: PoseTable
    reach_m: Pos
    home_q: _list(Num, 6)


class DangerZoneTable(_Table):
    center_xy: Vec2
    radius_m: Pos


class PegGridTable(_Table):
    rows: PosInt
    cols: PosInt
    pitch: Pos
    origin_xy: Vec2
    plane_z: Num
    peg_radius: Pos
    peg_height: Pos

    @field_validator("peg_radius")
    @classmethod
    def _fits(cls, v: float, info: ValidationInfo) -> float:
        pitch = info.data.get("pitch")
        if pitch is not None and 2 * v >= pitch:
            raise ValueError(f"expected less than pitch/2 = {pitch / 2}")
        return v


class ToolTable(_Table):
    mass_kg: Pos
    tcp: PoseTable
    rack_pose: PoseTable
    geometry: _list(PrimitiveTable, at_least=1)

    def build(self, name: str) -> Tool:
        extra = self.model_dump(exclude={"mass_kg", "tcp", "rack_pose", "geometry"})
        return Tool(name, self.mass_kg, self.tcp.T, [g.build() for g in self.geometry], self.rack_pose.T, extra)


class VacuumGripperTable(ToolTable):
    cups: _list(Vec2, 6)
    cup_radius: Pos
    cup_height: Pos

    def build(self, name: str) -> Tool:
        tool = super().build(name)
        tool.extra["cups"] = np.array(self.cups)
        # the cups are part of the tool's collision volume: their rims are at the TCP
        r, h, z = self.cup_radius, self.cup_height, tool.flange_T_tcp[2, 3]
        tool.geometry.extend(Primitive(f"cup_{i}", "cylinder", np.array([r, h / 2]), make_pose([x, y, z - h / 2]))
                             for i, (x, y) in enumerate(self.cups, 1))
        return tool


class ScrewdriverTable(ToolTable):
    max_torque_nm: Pos
    speed_rps: Pos


class ToolsTable(_Table):
    vacuum_gripper: VacuumGripperTable
    screwdriver: ScrewdriverTable
    winding_nozzle: ToolTable


class CameraTable(_Table):
    """World cameras: pose in the world; flange cameras: pose in the flange frame (tool0)."""

    mount: Literal["world", "flange"] = "world"
    position: Vec3
    look_at: Vec3
    up: Vec3 = [0.0, 0.0, 1.0]
    fovy_deg: Annotated[float, Field(strict=True, gt=0, lt=170)]
    width: PosInt
    height: PosInt

    @model_validator(mode="after")
    def _pose(self) -> CameraTable:
        self.pose()
        return self

    def pose(self) -> np.ndarray:
        try:
            return look_at(self.position, self.look_at, self.up)
        except ValueError as exc:
            raise ValueError(f"expected a camera pose with distinct position/look_at and a usable up ({exc})") from exc

    def build(self, name: str) -> CameraSpec:
        if self.mount == "flange":
            return CameraSpec(name, np.full((4, 4), np.nan), self.width, self.height, self.fovy_deg, "flange", self.pose())
        return CameraSpec(name, self.pose(), self.width, self.height, self.fovy_deg)


class DoorRandomize(_Table):
    xy_m: Num = 0.0
    yaw_deg: Num = 0.0
    tilt_deg: Num = 0.0


class ModuleRandomize(_Table):
    xy_m: Num = 0.0
    yaw_deg: Num = 0.0


class DoorTable(_Table):
    nominal_pose: PoseTable
    size: _list(Pos, 3)
    mass_kg: Pos
    module_mount: PoseTable
    slots: _list(Vec2, at_least=1)
    slot_half_size: _list(Pos, 2)
    screw_holes: _list(Vec3, 3)
    screw_hole_radius: Pos
    randomize: DoorRandomize


class ModuleTable(_Table):
    nominal_pose: PoseTable
    size: _list(Pos, 3)
    mass_kg: Pos
    pins: _list(Vec2, at_least=1)
    pin_radius: Pos
    pin_length: Pos
    screw_holes: _list(Vec3, 3)
    randomize: ModuleRandomize


class ScrewFeederTable(_Table):
    screws: _list(Vec3, 3)
    shaft_radius: Pos
    shaft_length: Pos
    head_radius: Pos
    head_height: Pos
    mass_kg: Pos


class MotorTable(_Table):
    ext_diam_mm: Pos
    inner_diam_mm: Pos
    act_length_mm: Pos
    poles: PosInt
    layout: Literal["orthogonal", "orthocyclic"] = "orthogonal"
    # the datasheet columns of Table 1 (optional): Motor.datasheet
    rated_power_w: Pos | None = None
    cont_torque_nm: Pos | None = None
    peak_torque_nm: Pos | None = None
    rated_speed_rpm: Pos | None = None
    noload_speed_rpm: Pos | None = None
    inertia_kgm2: Pos | None = None
    weight_kg: Pos | None = None
    phase_connection: Literal["Y", "D"] | None = None

    @field_validator("inner_diam_mm")
    @classmethod
    def _inside(cls, v: float, info: ValidationInfo) -> float:
        if "ext_diam_mm" in info.data and v >= info.data["ext_diam_mm"]:
            raise ValueError(f"expected less than ext_diam_mm ({info.data['ext_diam_mm']})")
        return v


class ServoDancerTable(_Table):
    set_frac: Annotated[float, Field(strict=True, gt=0, lt=1)] = ServoDancerSpec.set_frac
    dancer_rate_n_per_m: Annotated[float, Field(strict=True, ge=0)] = ServoDancerSpec.dancer_rate_n_per_m
    dancer_travel_m: Pos = ServoDancerSpec.dancer_travel_m
    friction_n: Annotated[float, Field(strict=True, ge=0)] = ServoDancerSpec.friction_n
    bandwidth_hz: Pos = ServoDancerSpec.bandwidth_hz
    max_payout_mps: Pos = ServoDancerSpec.max_payout_mps


class WindingTable(_Table):
    hub_frame: PoseTable
    # the slots lie along the hub's x, ``hub_pitch_m`` apart. The vacuum gripper picks a frame with one
    # cup; its other cups and plate reach 72/90 mm to either side, over the neighbours at 0.065 m
    # (a pitch >= 0.11 m clears them)
    hub_pitch_m: Pos = 0.065
    stage_pose: PoseTable
    stage_height_range_m: Vec2
    motors: Annotated[dict[str, MotorTable], Field(min_length=1)]
    stator_motor: Name
    stator_pose: PoseTable
    spool_eyelet: Vec3
    tensioner: Literal["braked_spool", "servo_dancer"] = "braked_spool"
    servo_dancer: ServoDancerTable = ServoDancerTable()

    @field_validator("stator_motor")
    @classmethod
    def _known(cls, v: str, info: ValidationInfo) -> str:
        motors = info.data.get("motors")
        if motors is not None and v not in motors:
            raise ValueError(f"expected one of the motors {list(motors)}")
        return v

    def build(self) -> WindingStation:
        core = ("ext_diam_mm", "inner_diam_mm", "act_length_mm", "poles", "layout")
        motors = {n: Motor(n, **m.model_dump(include=set(core)),
                           datasheet=m.model_dump(exclude=set(core), exclude_none=True)) for n, m in self.motors.items()}
        hub, n = self.hub_frame.T, len(motors)
        slots = {name: hub @ make_pose([(i - (n - 1) / 2) * self.hub_pitch_m, 0.0, 0.0]) for i, name in enumerate(motors)}
        stator = self.stator_pose.T
        lo, hi = self.stage_height_range_m
        return WindingStation(hub, slots, self.stage_pose.T, (lo, hi), self.stator_motor, stator,
                              stator_slot_poses(motors[self.stator_motor], stator), motors,
                              np.array(self.spool_eyelet), self.tensioner, ServoDancerSpec(**self.servo_dancer.model_dump()))


class WireTable(_Table):
    diameter_mm: Pos
    brake_tension_n: Pos
    viscous_n_s_per_m: Pos
    compliance_n_per_m: Pos
    breaking_load_n: Pos
    dancer_travel_m: Pos = WireSpec.dancer_travel_m
    wire_stiffness_n_per_m: Pos = WireSpec.wire_stiffness_n_per_m
    default_range_n: Vec2

    @field_validator("default_range_n")
    @classmethod
    def _range(cls, v: list[float], info: ValidationInfo) -> list[float]:
        brk = info.data.get("breaking_load_n")
        if brk is not None and not 0 <= v[0] < v[1] < brk:
            raise ValueError(f"expected 0 <= low < high < breaking_load_n ({brk})")
        return v

    def build(self) -> WireSpec:
        d = self.model_dump()
        return WireSpec(**{**d, "default_range_n": tuple(d["default_range_n"])})


def _handling_table() -> type[BaseModel]:
    """[person.handling]: any of shared.operator_model's handling keys, each optional."""
    from shared.operator_model import HANDLING_KEYS

    return create_model("HandlingTable", __base__=_Table,
                        **{k: (PosInt | None if k == "clamps" else Pos | None, None) for k in HANDLING_KEYS})


class PersonTable(_Table):
    start_xy: Vec2
    height_m: Pos
    radius_m: Pos
    walk_speed_mps: Pos
    handling: _handling_table() | None = None  # type: ignore[valid-type]

    def build(self) -> PersonSpec:
        handling = self.handling.model_dump(exclude_none=True) if self.handling is not None else {}
        return PersonSpec(np.array(self.start_xy), self.height_m, self.radius_m, self.walk_speed_mps, handling)


class FtSensorTable(_Table):
    rate_hz: Pos


class CellFile(_Table):
    """deploy/cell.toml as a whole."""

    name: Name
    robot: RobotTable
    danger_zone: DangerZoneTable
    obstacles: _list(PrimitiveTable, at_least=1)
    peg_grid: PegGridTable
    tools: ToolsTable
    cameras: dict[str, CameraTable]
    door: DoorTable
    module: ModuleTable
    screw_feeder: ScrewFeederTable
    winding: WindingTable
    wire: WireTable
    ft_sensor: FtSensorTable
    person: PersonTable

    @field_validator("cameras")
    @classmethod
    def _required_cameras(cls, v: dict[str, CameraTable]) -> dict[str, CameraTable]:
        missing = [c for c in CAMERA_NAMES if c not in v]
        if missing:
            raise ValueError(f"expected the cameras {list(CAMERA_NAMES)} (and any more), missing {missing}")
        return v

    def build(self, source: str) -> Cell:
        g = self.peg_grid
        grid = PegGrid(g.rows, g.cols, g.pitch, np.array(g.origin_xy), g.plane_z, g.peg_radius, g.peg_height)
        prims = [o.build() for o in self.obstacles]
        for k in range(1, grid.n_poles + 1):  # the pegs are obstacles too
            x, y = grid.pole_xy(k)
            prims.append(Primitive(f"peg_{k}", "cylinder", np.array([g.peg_radius, g.peg_height / 2]),
                                   make_pose([x, y, g.plane_z - g.peg_height / 2])))
        names = [p.name for p in prims]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise _fail(source, "obstacles", "unique obstacle names", dup)
        d, m, sf = self.door, self.module, self.screw_feeder
        door = DoorStation(
            d.nominal_pose.T, np.array(d.size), d.mass_kg, d.module_mount.T, np.array(d.slots),
            np.array(d.slot_half_size), np.array(d.screw_holes), d.screw_hole_radius, d.randomize.model_dump(),
            m.nominal_pose.T, np.array(m.size), m.mass_kg, np.array(m.pins), m.pin_radius, m.pin_length,
            np.array(m.screw_holes), m.randomize.model_dump(), [make_pose(p) for p in sf.screws],
            sf.shaft_radius, sf.shaft_length, sf.head_radius, sf.head_height, sf.mass_kg)
        r = self.robot
        cameras = {n: self.cameras[n].build(n) for n in [*CAMERA_NAMES, *(c for c in self.cameras if c not in CAMERA_NAMES)]}
        cell = Cell(
            name=self.name, source=Path(source), robot_model=r.model, robot_base=r.base.T, reach=r.reach_m,
            home_q=np.array(r.home_q), obstacles=prims, peg_grid=grid,
            tools={n: getattr(self.tools, n).build(n) for n in TOOL_NAMES}, cameras=cameras, door=door,
            winding=self.winding.build(),
            danger_zone=DangerZone(np.array(self.danger_zone.center_xy), self.danger_zone.radius_m),
            wire=self.wire.build(), ft_rate_hz=self.ft_sensor.rate_hz, person=self.person.build())
        _check_reach(cell, source)
        return cell


# ---------------------------------------------------------------------------------------------- errors


def _fail(source: str, where: str, expected: str, got: Any) -> ConfigError:
    return ConfigError(f"{source}: {where}: expected {expected}, got {got!r}", field=where)


def _where(loc: tuple[Any, ...]) -> str:
    out = ""
    for p in loc:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "<file>"


def _expected(err: Any) -> str:
    """The expected form of a field, in words, from a pydantic error."""
    t, ctx = err["type"], err.get("ctx") or {}
    words = {
        "float_type": "a number", "float_parsing": "a number", "finite_number": "a finite number",
        "int_type": "an integer", "int_parsing": "an integer", "int_from_float": "an integer",
        "string_type": "a string", "string_too_short": "a non-empty string", "model_type": "a table",
        "dict_type": "a table", "list_type": "a list", "missing": "this field (it is missing)",
    }
    if t in words:
        return words[t]
    if t == "greater_than" and ctx["gt"] == 0:
        return "a positive number"
    limits = {"greater_than": ("a number above {}", "gt"), "greater_than_equal": ("a number >= {}", "ge"),
              "less_than": ("a number < {}", "lt"), "less_than_equal": ("a number <= {}", "le"),
              "literal_error": ("one of {}", "expected"), "too_short": ("at least {} items", "min_length"),
              "too_long": ("at most {} items", "max_length")}
    if t in limits:
        form, key = limits[t]
        return form.format(ctx[key])
    msg = str(err["msg"])
    return msg.removeprefix("Value error, ").removeprefix("expected ")


def _config_error(source: str, exc: ValidationError) -> ConfigError:
    """One line for the first bad field: which field, the expected form, what it got."""
    err = exc.errors()[0]
    got, where = err.get("input"), _where(err["loc"])
    if err["type"] == "extra_forbidden":
        return ConfigError(f"{source}: {where}: unexpected key (misspelt? deploy/cell.toml lists the known fields)",
                           field=where)
    if err["type"] == "missing" or isinstance(got, dict):
        return ConfigError(f"{source}: {where}: expected {_expected(err)}", field=where)
    text = repr(got)
    return _fail(source, _where(err["loc"]), _expected(err), got if len(text) <= 120 else text[:117] + "...")


def _check_reach(cell: Cell, source: str) -> None:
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
            raise _fail(source, name, f"a point within the robot's reach ({cell.reach} m from the shoulder)", f"{d:.3f} m")


# --------------------------------------------------------------------------------------------- loading


def parse_cell(data: dict[str, Any], source: str = "<cell>") -> Cell:
    """Build a :class:`Cell` from the parsed TOML mapping; raises ConfigError naming the bad field."""
    try:
        table = CellFile.model_validate(data)
    except ValidationError as exc:
        raise _config_error(source, exc) from None
    return table.build(source)


def load_cell(path: str | Path | None = None) -> Cell:
    """Read a cell description file (default: the shipped ``deploy/cell.toml``).

    A process reads its cell once, from its deployment's ``[cell] file``: ``ProcessContext.cell_description``;
    library code takes the :class:`Cell` as an argument. Calling this directly is for CLIs and tests."""
    src = Path(path) if path is not None else DEFAULT_CELL_PATH
    try:
        data = tomllib.loads(src.read_text())
    except FileNotFoundError as exc:
        raise ConfigError(f"cell description {src} does not exist") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{src}: expected TOML ({exc})") from exc
    return parse_cell(data, str(src))


_process_cell: Cell | None = None
_process_cell_lock = threading.Lock()


def use_cell(cell: Cell) -> Cell:
    """Make ``cell`` this process's cell (:func:`process_cell`); ProcessContext.cell_description does it."""
    global _process_cell
    with _process_cell_lock:
        _process_cell = cell
    return cell


def process_cell() -> Cell:
    """The cell of this process: the one its ProcessContext read from the deployment's ``[cell] file``.

    For code that runs where no cell can be handed in (a pydantic validator of job parameters, a sim
    backend opened without a world). In a CLI or a test with no context it is the shipped
    ``deploy/cell.toml``, read once."""
    global _process_cell
    with _process_cell_lock:
        if _process_cell is None:
            _process_cell = load_cell()
        return _process_cell

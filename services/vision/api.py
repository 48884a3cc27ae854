"""RPC request/reply models of the vision service (``keys.rpc(cell, "vision", <method>)``).

Poses travel as 16 floats (4x4 row major); images as NDArray (RGB uint8 HxWx3 or mono uint8 HxW).
When a request carries no image, the service uses the latest frame it received from the camera drivers.
"""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

from pydantic import Field

from shared.messages import Message, NDArray

Pose16 = Annotated[list[float], Field(min_length=16, max_length=16, description="4x4 pose, row major")]
Roi = Annotated[list[int], Field(min_length=4, max_length=4, description="x, y, w, h in pixels")]


class TrainObjectRequest(Message):
    """Train (or re-train) an object from the current stereo pair; the arm is at the desired pose."""

    schema_name: ClassVar[str] = "flexcell.vision.TrainObjectRequest"
    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    roi: Roi
    left: NDArray | None = None
    right: NDArray | None = None


class TrainObjectReply(Message):
    schema_name: ClassVar[str] = "flexcell.vision.TrainObjectReply"
    name: str
    n_points: int
    cd_T_o: Pose16
    world_T_cd: Pose16
    vvs_rms_px: float


class LocateObjectRequest(Message):
    schema_name: ClassVar[str] = "flexcell.vision.LocateObjectRequest"
    name: str
    camera: str = "left"
    image: NDArray | None = None


class LocateObjectReply(Message):
    schema_name: ClassVar[str] = "flexcell.vision.LocateObjectReply"
    name: str
    c_T_o: Pose16 = Field(description="object pose in the current camera frame")
    c_T_cd: Pose16 = Field(description="Eq. 15: desired camera pose in the current camera frame")
    world_T_object: Pose16
    residual_mm: float
    residual_deg: float
    n_matches: int
    n_inliers: int
    rms_px: float
    template_score: float
    world_T_part: Pose16 | None = Field(default=None, description="the part's own frame, for an object taught "
                                        "with teach_object (world_T_object @ model_T_part); else None")


class ServoToObjectRequest(Message):
    schema_name: ClassVar[str] = "flexcell.vision.ServoToObjectRequest"
    name: str
    camera: str = "left"
    tol_mm: float = Field(default=1.0, gt=0)
    tol_deg: float = Field(default=0.2, gt=0)
    max_iter: int = Field(default=12, ge=1, le=100)


class ServoToObjectReply(Message):
    schema_name: ClassVar[str] = "flexcell.vision.ServoToObjectReply"
    name: str
    converged: bool
    iterations: int
    residual_mm: float
    residual_deg: float
    residuals_mm: list[float] = Field(default_factory=list, description="measured residual before each move")


class TemplateHitMsg(Message):
    schema_name: ClassVar[str] = "flexcell.vision.TemplateHit"
    u: float
    v: float
    score: float
    xyz: list[float] | None = None


class FindTemplatesRequest(Message):
    schema_name: ClassVar[str] = "flexcell.vision.FindTemplatesRequest"
    camera: str = "left"
    template: NDArray = Field(description="mono or RGB uint8 template (e.g. a screw head or a hole)")
    threshold: float = Field(default=0.75, gt=0, lt=1)
    expected: int | None = Field(default=None, ge=1)
    plane_point: list[float] | None = Field(default=None, min_length=3, max_length=3)
    plane_normal: list[float] | None = Field(default=None, min_length=3, max_length=3)
    image: NDArray | None = None
    depth: NDArray | None = None


class FindTemplatesReply(Message):
    schema_name: ClassVar[str] = "flexcell.vision.FindTemplatesReply"
    hits: list[TemplateHitMsg]


class TrackDemonstrationRequest(Message):
    """start: take the current stereo pair as the empty background and track every pair from now on;
    stop: return the (t, x, y) rows since start (t in s from the first tracked frame)."""

    schema_name: ClassVar[str] = "flexcell.vision.TrackDemonstrationRequest"
    action: Literal["start", "stop"]
    plane_z: float = Field(default=0.0, description="height of the peg-grid plane in the world")


class TrackDemonstrationReply(Message):
    schema_name: ClassVar[str] = "flexcell.vision.TrackDemonstrationReply"
    action: Literal["start", "stop"]
    rows: NDArray | None = Field(default=None, description="(N, 3) float64 rows t [s], x [m], y [m]")
    n_pairs: int = 0
    n_tracked: int = 0
    extraction_s: float = Field(default=0.0, description="time from the stop request to the trajectory (Metric I)")


class ResumeSafetyRequest(Message):
    """Operator resume after a safety stop; refused (ok=false) while the zone is not clear."""

    schema_name: ClassVar[str] = "flexcell.vision.ResumeSafetyRequest"
    operator: str = ""


class CaptureBackgroundRequest(Message):
    """Take the current depth frame as the empty-cell reference of the safety monitor."""

    schema_name: ClassVar[str] = "flexcell.vision.CaptureBackgroundRequest"


class MoveCameraRequest(Message):
    """Served by whoever moves the servoing camera (the planning service in the cell): move ``camera`` by
    ``c_T_target``, the target camera pose expressed in the current camera frame; reply flexcell.Ack."""

    schema_name: ClassVar[str] = "flexcell.vision.MoveCameraRequest"
    camera: str
    c_T_target: Pose16


class TeachObjectRequest(Message):
    """Teach an unknown part on the spot (Sec. 3.2.2, training phase) from the servo pair as it looks now:
    train ``name`` on the part's top face (the rectangle of half extents ``half_size_m`` about the part's
    frame, z up, projected into the left camera, or ``roi``), locate it, and keep the part's frame in the
    model's frame (vision's frame is built from triangulated points; the part's pose now, ``world_T_part``,
    is its reference: a known pose). ``view`` (e.g. the flange pose the pair looked from) is kept with it
    and given back by ``object_reference``; later ``locate_object`` replies carry ``world_T_part``."""

    schema_name: ClassVar[str] = "flexcell.vision.TeachObjectRequest"
    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    world_T_part: NDArray = Field(description="4x4 reference pose of the part's frame now")
    half_size_m: list[float] = Field(min_length=2, max_length=2, description="half extents of the top face (x, y)")
    roi: Roi | None = Field(default=None, description="image region to train on instead of the projected face")
    margin_px: int = Field(default=10, ge=0, le=100, description="the projected face shrunk by this much")
    view: NDArray | None = Field(default=None, description="4x4 pose kept with the reference (the caller's view)")


class ObjectReferenceRequest(Message):
    schema_name: ClassVar[str] = "flexcell.vision.ObjectReferenceRequest"
    name: str


class ObjectReferenceReply(Message):
    """A taught part: its frame in the model's frame, the view it was taught from, what it was trained on."""

    schema_name: ClassVar[str] = "flexcell.vision.ObjectReferenceReply"
    name: str
    model_T_part: NDArray
    view: NDArray | None = None
    roi: Roi
    n_points: int
    vvs_rms_px: float = 0.0


class TeachObjectReply(ObjectReferenceReply):
    """What ``teach_object`` taught (as ``object_reference`` gives it back later)."""

    schema_name: ClassVar[str] = "flexcell.vision.TeachObjectReply"


class FindHolesRequest(Message):
    """Round features (screw heads, holes) at predicted places, by 2D template matching in ``camera``'s
    newest frame: a drawn disc of ``radius_m`` at the camera's distance from the plane (polarity ``(disc,
    face)`` grey levels, each in turn until every point is found), hits placed on the plane; each predicted
    point takes the nearest hit within ``match_tol_m``."""

    schema_name: ClassVar[str] = "flexcell.vision.FindHolesRequest"
    camera: str = "left"
    predicted: NDArray = Field(description="(n, 3) world positions where the model puts the features")
    plane_point: list[float] = Field(min_length=3, max_length=3)
    plane_normal: list[float] = Field(min_length=3, max_length=3)
    radius_m: float = Field(gt=0, le=0.1)
    polarities: list[Annotated[list[int], Field(min_length=2, max_length=2)]] = Field(
        default_factory=lambda: [[15, 215]], min_length=1, description="(disc, face) grey levels to try in order")
    threshold: float = Field(default=0.5, gt=0, lt=1, description="NCC a hit needs")
    size_factor: float = Field(default=1.4, gt=1, le=4, description="template side / disc diameter")
    match_tol_m: float = Field(default=0.006, gt=0, le=0.05)


class FindHolesReply(Message):
    schema_name: ClassVar[str] = "flexcell.vision.FindHolesReply"
    points: list[list[float] | None] = Field(description="per predicted point: the hit on the plane, or None")
    offsets_mm: list[float | None] = Field(description="per predicted point: the hit's distance from it")
    notes: list[str] = Field(default_factory=list, description="what each template found")
    view_distance_m: float = Field(description="the camera's distance from the plane")

"""Process kind ``vision`` (entry point in pyproject.toml): its options, its role, its commands.

The options are described in :mod:`services.vision.main`.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator

from shared.acl import Grants, RoleContext, own_liveliness
from shared.cli.registry import SubCommand
from shared.messages import keys
from shared.processes import ProcessKind


class VisionOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    stereo: tuple[str, str] = Field(default=("left", "right"), description="the fixed stereo pair [left, right]")
    servo_stereo: tuple[str, str] | None = Field(default=None, description="the eye-in-hand pair "
                                                 "(default: stereo)")
    servo_suffix: str = Field(default=".hand", description="object models ending in this are trained from "
                              "and located in the servoing pair")
    servo_move_rpc: str = Field(default="", description="'<service>/<method>' that moves the servoing camera, "
                                "e.g. 'planning/move_camera' (empty: servo_to_object answers Unreachable)")
    servo_move_timeout_s: float = Field(default=30.0, gt=0, description="longest wait for one camera move")
    servo_settle_s: float = Field(default=0.15, ge=0, description="wait after each camera move")
    depth: str = Field(default="depth", description="the depth camera's name")
    safety_hz: float = Field(default=10.0, gt=0, description="safety state rate when frames are missing")
    stale_stop_s: float = Field(default=1.0, gt=0, description="stop when no depth frame came for this long")
    frame_timeout_s: float = Field(default=3.0, gt=0, description="longest wait for a fresh frame")
    idle_unsubscribe_s: float = Field(default=10.0, gt=0, description="an RGB stream nobody asked for in this "
                                      "long is unsubscribed")
    zone_radius_m: float | None = Field(default=None, gt=0, description="danger zone radius (default: the cell's)")
    zone_center_xy: tuple[float, float] = Field(default=(0.0, 0.0), description="danger zone centre (with "
                                                "zone_radius_m)")
    arm_filter: bool = Field(default=True, description="points near the arm, its tool and a held part are "
                             "not a person")
    held_part_radius_m: float = Field(default=0.1, ge=0, description="a held part within this of the TCP "
                                      "is not a person")
    person_min_height_m: float = Field(default=0.5, ge=0, description="only foreground blobs at least this "
                                       "tall count as a person")
    tool_tip_radius_m: float = Field(default=0.014, gt=0, description="the demonstration tool's tip size")
    tool_diff_threshold: int = Field(default=20, ge=0, description="the demonstration tool's contrast")
    pair_gap_ms: float = Field(default=400.0, gt=0, description="longest gap between two right frames a left "
                               "tip is interpolated across")
    opencv_threads: int = Field(default=1, ge=0, description="OpenCV threads (small images: pool hand-offs "
                                "cost more than they save)")

    @field_validator("stereo", "servo_stereo")
    @classmethod
    def _names(cls, v: tuple[str, str] | None) -> tuple[str, str] | None:
        if v is not None and not all(v):
            raise ValueError(f"expected two camera names [left, right], got {list(v)}")
        return v

    @field_validator("servo_move_rpc")
    @classmethod
    def _rpc(cls, v: str) -> str:
        if v and (v.count("/") != 1 or not all(v.split("/"))):
            raise ValueError(f"expected '<service>/<method>' such as 'planning/move_camera', got {v!r}")
        return v


def _grants(ctx: RoleContext) -> Grants:
    # vision may stream servo targets (position-based visual servoing with the arm's lease); the driver
    # still refuses every target that does not carry the lease's token
    g = Grants(serve=[keys.rpc_pattern(ctx.cell, "vision", "*")], publish=[keys.safety(ctx.cell), keys.arm_servo(ctx.cell)],
               subscribe=[keys.topic_pattern(ctx.cell, "camera_$*", "rgb"), keys.topic_pattern(ctx.cell, "camera_$*", "depth"),
                          keys.arm_state(ctx.cell)], liveliness=own_liveliness(ctx))
    move = (ctx.options.servo_move_rpc if ctx.options is not None else "") or "planning/move_camera"
    service, method = move.split("/", 1)  # the RPC that moves the servoing camera (PBVS)
    g.call.append(keys.rpc(ctx.cell, service, method))
    return g


KIND = ProcessKind(run="services.vision.main:run", options=VisionOptions, grants=_grants,
                   role_help="serves vision/rpc/*, the only publisher of vision/safety, may stream arm/servo (with "
                             "the arm's lease), hears camera frames and arm/state",
                   summary="object identification, servoing, tracking and the safety monitor")
CLI = SubCommand("services.vision.cli:app", "Camera calibration and demonstration tracking.")

"""Process kind ``foxglove`` (entry point in pyproject.toml): the live view's options, role and commands."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from shared.cli.registry import SubCommand
from shared.processes import ProcessKind


class FoxgloveOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    host: str = Field(default="127.0.0.1", description="listen address of the WebSocket server")
    port: int = Field(default=8765, ge=0, lt=65536, description="the WebSocket port (Foxglove's default 8765)")
    tf_hz: float = Field(default=30.0, gt=0, description="rate of the arm's frame transforms")
    jpeg_quality: int = Field(default=80, ge=1, le=100, description="RGB frames go to Foxglove as JPEG")
    cell: Path | None = Field(default=None, description="the cell description shown as the 3D scene "
                              "(default: the packaged one)")
    log_dir: Path | None = Field(default=None, description="process log files shown on /log "
                                 "(default <data_dir>/logs)")
    scene_period_s: float = Field(default=5.0, gt=0, description="how often the scene is sent again")


KIND = ProcessKind(run="services.foxglove.main:run", options=FoxgloveOptions, role="dashboard",
                   summary="the Foxglove live view of the cell")
CLI = SubCommand("services.foxglove.cli:foxglove_cmd",
                 "Serve the cell to Foxglove (ws://HOST:PORT) until Ctrl-C: images, 3D robot and cell, plots, logs.")

"""Process kind ``foxglove`` (entry point in pyproject.toml): the live view's options, role and commands."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from shared.cli.registry import SubCommand
from shared.processes import ProcessKind


class FoxgloveOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    host: str = Field(default="127.0.0.1", description="listen address of the WebSocket server")
    port: int = Field(default=8765, ge=0, lt=65536)
    tf_hz: float = Field(default=30.0, gt=0)
    jpeg_quality: int = Field(default=80, ge=1, le=100)
    cell: Path | None = None
    log_dir: Path | None = None
    scene_period_s: float = Field(default=5.0, gt=0)


KIND = ProcessKind(run="services.foxglove.main:run", options=FoxgloveOptions, role="dashboard",
                   summary="the Foxglove live view of the cell")
CLI = SubCommand("services.foxglove.cli:foxglove_cmd",
                 "Serve the cell to Foxglove (ws://HOST:PORT) until Ctrl-C: images, 3D robot and cell, plots, logs.")

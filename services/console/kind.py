"""Process kind ``console`` (entry point in pyproject.toml): the operator's web console's options and role."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared.processes import ProcessKind


class ConsoleOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    host: str = "127.0.0.1"
    port: int = Field(default=8080, ge=1, le=65535)
    users: str = "services/console/sim_users.toml"
    tls_cert: str | None = None
    tls_key: str | None = None
    session_hours: float = Field(default=12.0, gt=0, le=24 * 30)
    camera_width: int = Field(default=320, ge=64, le=1280)

    @model_validator(mode="after")
    def _tls_pair(self) -> ConsoleOptions:
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("HTTPS needs both tls_cert and tls_key (PEM files)")
        return self


KIND = ProcessKind(run="services.console.main:run", options=ConsoleOptions, role="operator",
                   summary="the operator's web console")

"""Process kind ``console`` (entry point in pyproject.toml): the operator's web console's options and role."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared.processes import ProcessKind


class ConsoleOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    host: str = Field(default="127.0.0.1", description="where the web server listens")
    port: int = Field(default=8080, ge=1, le=65535, description="the web server's port")
    users: str = Field(default="services/console/sim_users.toml", description="the users file (scrypt hashes); "
                       "a relative path is resolved like cell.data_dir")
    tls_cert: str | None = Field(default=None, description="PEM certificate: with tls_key, HTTPS only")
    tls_key: str | None = Field(default=None, description="PEM private key of tls_cert")
    session_hours: float = Field(default=12.0, gt=0, le=24 * 30, description="how long a login lasts")
    camera_width: int = Field(default=320, ge=64, le=1280, description="width of the JPEG frames sent to browsers")

    @model_validator(mode="after")
    def _tls_pair(self) -> ConsoleOptions:
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("HTTPS needs both tls_cert and tls_key (PEM files)")
        return self


KIND = ProcessKind(run="services.console.main:run", options=ConsoleOptions, role="operator",
                   summary="the operator's web console")

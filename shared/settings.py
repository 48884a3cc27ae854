"""Cell settings: a TOML deployment file, with environment overrides.

A deployment file (see deploy/sim.toml) has these tables::

    [cell]    name, data_dir
    [zenoh]   mode, connect, listen, multicast_scouting
    [router]  listen                       (the process of kind "router" listens here)
    [devices] <device> = "<address>"       (e.g. arm = "sim://ur10", arm = "rtde://10.0.0.5")
    [[process]] name, kind, host, + options of that process

Environment overrides use the prefix ``FLEXCELL_`` and ``__`` as the nesting separator, for example
``FLEXCELL_CELL__NAME=line2`` or ``FLEXCELL_ZENOH__CONNECT='["tcp/127.0.0.1:7500"]'`` or
``FLEXCELL_DEVICES__ARM=rtde://127.0.0.1``.
"""

from __future__ import annotations

import os
import re
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from shared.errors import ConfigError

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream|ws)/(\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.\-]+):(\d{1,5})$")
_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


def check_endpoint(value: str) -> str:
    m = _ENDPOINT.match(value)
    if not m or not 0 < int(m.group(3)) < 65536:
        raise ValueError(f"expected a Zenoh endpoint like 'tcp/127.0.0.1:7447', got {value!r}")
    return value


class CellConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(default="sim", description="cell name; the second segment of every key expression")
    data_dir: Path = Field(default=Path("var/sim"), description="where models, demonstrations and jobs live")

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        if not _NAME.match(v):
            raise ValueError(f"expected letters, digits, '_' or '-', got {v!r}")
        return v


class ZenohConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    mode: Literal["client", "peer", "router"] = "client"
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    listen: list[str] = Field(default_factory=list)
    multicast_scouting: bool = Field(default=False, description="off unless a user turns it on on purpose")
    timeout_s: float = Field(default=5.0, gt=0, description="how long to wait for the router at open")

    _ep = field_validator("connect", "listen")(lambda v: [check_endpoint(e) for e in v])


class RouterConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])

    _ep = field_validator("listen")(lambda v: [check_endpoint(e) for e in v])


class ProcessConfig(BaseModel):
    """One process of a deployment; fields beyond name/kind/host are the process's own options."""

    model_config = ConfigDict(extra="allow")
    name: str
    kind: str
    host: str = "localhost"
    restart: Literal["always", "on-failure", "never"] = "on-failure"
    env: dict[str, str] = Field(default_factory=dict)

    @field_validator("name", "host")
    @classmethod
    def _name(cls, v: str) -> str:
        if not _NAME.match(v):
            raise ValueError(f"expected letters, digits, '_' or '-', got {v!r}")
        return v

    @property
    def options(self) -> dict[str, Any]:
        return dict(self.model_extra or {})


class Deployment(BaseSettings):
    """A parsed deployment file (plus FLEXCELL_* environment overrides)."""

    model_config = SettingsConfigDict(env_prefix="FLEXCELL_", env_nested_delimiter="__", extra="forbid")

    cell: CellConfig = Field(default_factory=CellConfig)
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    router: RouterConfig = Field(default_factory=RouterConfig)
    devices: dict[str, str] = Field(default_factory=dict, description="device name -> address (sim://ur10 ...)")
    process: list[ProcessConfig] = Field(default_factory=list)
    source: Path | None = Field(default=None, exclude=True)

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (env_settings, init_settings)  # the environment overrides the file

    @model_validator(mode="after")
    def _unique_names(self) -> "Deployment":
        seen: set[str] = set()
        for p in self.process:
            if p.name in seen:
                raise ValueError(f"process names must be unique, {p.name!r} appears twice")
            seen.add(p.name)
        for dev, addr in self.devices.items():
            if "://" not in addr:
                raise ValueError(f"devices.{dev}: expected an address like 'sim://ur10' or 'rtde://10.0.0.5', got {addr!r}")
        return self

    def processes_for(self, host: str | None) -> list[ProcessConfig]:
        return [p for p in self.process if host is None or p.host == host]

    def process_named(self, name: str) -> ProcessConfig:
        for p in self.process:
            if p.name == name:
                return p
        raise ConfigError(f"no process named {name!r}; the deployment has {[p.name for p in self.process]}")

    @property
    def data_dir(self) -> Path:
        d = self.cell.data_dir
        from shared.deploy_files import installed_data_root, is_installed_copy

        if not d.is_absolute() and self.source is not None and is_installed_copy(self.source):
            d = installed_data_root() / d  # the installed package's deploy/: not into site-packages
        elif not d.is_absolute() and self.source is not None:
            d = (self.source.parent.parent / d) if self.source.parent.name == "deploy" else (self.source.parent / d)
        return d.resolve()


def _format_errors(path: str, exc: ValidationError) -> str:
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        got = err.get("input")
        got_s = "" if isinstance(got, dict) else f" (got {got!r})"
        lines.append(f"  {loc or '<file>'}: {err['msg']}{got_s}")
    return f"{path}: invalid deployment file\n" + "\n".join(lines)


def load_deployment(path: str | os.PathLike[str] | None = None, **overrides: Any) -> Deployment:
    """Read a deployment TOML file; FLEXCELL_* environment variables override its values."""
    data: dict[str, Any] = {}
    src: Path | None = None
    if path is not None:
        from shared.deploy_files import resolve_deploy_path

        src = resolve_deploy_path(path)  # deploy/<file> falls back to the packaged copy
        try:
            data = tomllib.loads(src.read_text())
        except FileNotFoundError as exc:
            raise ConfigError(f"deployment file {src} does not exist") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{src}: expected TOML ({exc})") from exc
    data.update(overrides)
    try:
        dep = Deployment(**data)
    except ValidationError as exc:
        raise ConfigError(_format_errors(str(src or "<settings>"), exc)) from exc
    dep.source = src.resolve() if src else None
    return dep

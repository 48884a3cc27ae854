"""Process kind ``quality`` (entry point in pyproject.toml): its options, its role, its commands."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from shared.acl import Grants, RoleContext, own_liveliness
from shared.cli.registry import SubCommand
from shared.messages import keys
from shared.processes import ProcessKind


class QualityOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    db: str = Field(default="quality.db", description="the verdicts' SQLite file, in the cell's data directory")


def _grants(ctx: RoleContext) -> Grants:
    return Grants(serve=[keys.rpc_pattern(ctx.cell, "quality", "*")], publish=[keys.quality(ctx.cell)],
                  liveliness=own_liveliness(ctx))


KIND = ProcessKind(run="services.quality.main:run", options=QualityOptions, grants=_grants,
                   role_help="serves quality/rpc/*, publishes quality/verdicts", summary="inspection and reports")
CLI = SubCommand("services.quality.cli:app", "Quality inspection reports.")

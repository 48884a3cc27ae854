"""Process kind ``learning`` (entry point in pyproject.toml): its options, its role, its commands."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from shared.acl import Grants, RoleContext, own_liveliness
from shared.cli.registry import SubCommand
from shared.messages import keys
from shared.processes import ProcessKind


class LearningOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    dir: str = Field(default="learning", description="sub-directory of the cell's data directory holding the "
                     "SQLite index and the demonstration and model files")


def _grants(ctx: RoleContext) -> Grants:
    return Grants(serve=[keys.rpc_pattern(ctx.cell, "learning", "*")], publish=[keys.model_events(ctx.cell)],
                  liveliness=own_liveliness(ctx))


KIND = ProcessKind(run="services.learning.main:run", options=LearningOptions, grants=_grants,
                   role_help="serves learning/rpc/*, publishes learning/models",
                   summary="demonstrations and GMM/GMR models")
CLI = SubCommand("services.learning.cli:app", "Fit, update, predict and evaluate GMM/GMR models on files.")

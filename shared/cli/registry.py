"""Sub-commands of `flexcell` that packages register (entry-point group ``flexcell.cli``).

An entry's name is the command (``flexcell <name> ...``) and its value a :class:`SubCommand`, declared
in a light module of the package that owns the command, e.g. ``learn = "services.learning.kind:CLI"``.
The command's own module (``target``: a typer app, or one function for a single command) is imported
only when that command runs, so that `flexcell status` does not pay for importing MuJoCo or Pinocchio.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any

from shared.errors import ConfigError
from shared.plugins import import_target

ENTRY_POINT_GROUP = "flexcell.cli"


@dataclass(frozen=True)
class SubCommand:
    target: str  # "module:attr": a typer.Typer (a command group) or a function (a single command)
    help: str

    def load(self) -> Any:
        return import_target(self.target, "command")


@functools.cache
def subcommands() -> dict[str, SubCommand]:
    out: dict[str, SubCommand] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        obj = ep.load()
        if not isinstance(obj, SubCommand):
            raise ConfigError(f"entry point {ep.name!r} in group {ENTRY_POINT_GROUP} is {ep.value}, "
                              "expected a shared.cli.registry.SubCommand")
        out[ep.name] = obj
    return dict(sorted(out.items()))


# shared's own command group, registered by entry point like every package's
PKI = SubCommand("shared.cli.pki:app", "The cell CA, identity certificates, client configurations, the ACL.")

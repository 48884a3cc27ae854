"""Import what a registry entry names: ``"package.module:attribute"`` (entry points, driver backends)."""

from __future__ import annotations

import importlib
from typing import Any

from shared.errors import ConfigError


def import_target(target: str, what: str) -> Any:
    """The attribute ``target`` names; a missing module or attribute is one ConfigError naming ``what``."""
    module, _, attr = target.partition(":")
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        raise ConfigError(f"{what} ({target}) cannot be imported: {exc}") from exc
    obj = getattr(mod, attr, None)
    if obj is None:
        raise ConfigError(f"{what}: module {module} has no {attr!r}")
    return obj

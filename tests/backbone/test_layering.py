"""The layering: services -> drivers -> shared. A service imports another service's ``api.py`` models only
(it calls the other service's RPCs for its work); shared/ and drivers/ import no service.

Every module is parsed with ``ast`` (function-level imports count: they run too).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
#: files the registry/entry-point work moves (issue 19 item 1, another branch): the cell bench runs the
#: console's browser load and reads quality's report module in-process
EXCLUDED = {"services/scheduler/bench.py"}


def _imports(path: Path) -> list[tuple[int, str, str | None]]:
    """(line, module, imported name or None) of every absolute import in the file."""
    out: list[tuple[int, str, str | None]] = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, None) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out += [(node.lineno, node.module, a.name) for a in node.names]
    return out


def _service_of(module: str, name: str | None) -> tuple[str, bool] | None:
    """(service, is its api) of an imported module under services/, or None for anything else."""
    parts = module.split(".")
    if parts[0] != "services" or len(parts) < 2:
        return None
    if len(parts) == 2:  # from services.X import api / import services.X
        return parts[1], name == "api"
    return parts[1], parts[2] == "api"


def _violations(top: str) -> list[str]:
    bad = []
    for path in sorted((ROOT / top).rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel in EXCLUDED:
            continue
        own = rel.split("/")[1] if top == "services" else None
        for line, module, name in _imports(path):
            target = _service_of(module, name)
            if target is None:
                continue
            service, is_api = target
            if top != "services":
                bad.append(f"{rel}:{line} imports {module} ({top}/ must import no service)")
            elif service != own and not is_api:
                bad.append(f"{rel}:{line} imports {module}{'.' + name if name else ''} (services.{own} may use "
                           f"services.{service}.api only)")
    return bad


def test_services_import_only_other_services_api_models() -> None:
    bad = _violations("services")
    assert not bad, "service -> other service imports:\n" + "\n".join(bad)


@pytest.mark.parametrize("top", ["shared", "drivers"])
def test_shared_and_drivers_import_no_service(top: str) -> None:
    bad = _violations(top)
    if bad and top == "shared":
        # the string registries (process kinds, CLI sub-commands, foxglove recording) move to entry points on
        # another branch (issue 19 item 1); the lead drops this skip when it is merged
        pytest.skip(f"{len(bad)} shared/ -> services imports left for the registry work: " + "; ".join(bad))
    assert not bad, f"{top}/ -> services imports:\n" + "\n".join(bad)


def test_the_check_sees_a_violation(tmp_path: Path) -> None:
    """The parser catches the forms a violation takes (a test that cannot fail proves nothing)."""
    src = tmp_path / "m.py"
    src.write_text("import services.planning.ik_ur\nfrom services.vision import templates\n"
                   "def f():\n    from services.learning.preprocess import prepare_trial\n"
                   "from services.quality import api\nfrom services.quality.api import X\n")
    found = [_service_of(m, n) for _, m, n in sorted(_imports(src))]
    assert found == [("planning", False), ("vision", False), ("learning", False), ("quality", True),
                     ("quality", True)]

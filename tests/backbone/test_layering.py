"""shared/ and drivers/ know no service (issue 19 item 1): no import of services, no "services.x" module
path in a string table; each service registers its process kind, commands, API and benches by entry point."""

from __future__ import annotations

import ast
from importlib.metadata import entry_points

from shared.testing_bus import REPO


def _python_files(*dirs: str):
    for d in dirs:
        yield from sorted((REPO / d).rglob("*.py"))


def test_shared_and_drivers_import_no_service():
    bad = []
    for path in _python_files("shared", "drivers"):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            elif isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value.startswith(
                    ("services.", "services:")):
                names = [node.value]  # a module path in a table or importlib.import_module("services.x")
            bad += [f"{path.relative_to(REPO)}:{node.lineno}: {n}" for n in names
                    if n == "services" or n.startswith(("services.", "services:"))]
    assert not bad, "\n".join(bad)


def test_every_registry_is_filled_from_entry_points():
    from shared.benchmark import bench_areas
    from shared.cli.registry import subcommands
    from shared.messages import api_modules
    from shared.processes import kinds

    assert {"router", "drivers", "learning", "planning", "vision", "quality", "scheduler"} <= set(kinds())
    assert {"learn", "plan", "poles", "vision", "job", "quality", "drivers", "pki", "demo", "foxglove"} <= set(subcommands())
    assert "services.scheduler.api" in api_modules() and "drivers.api" in api_modules()
    assert {"bus", "cell", "sim"} <= set(bench_areas())
    # every entry of every group resolves (a typo in pyproject.toml fails here, not in a user's hands)
    for group in ("flexcell.processes", "flexcell.cli", "flexcell.api", "flexcell.views"):
        for ep in entry_points(group=group):
            assert ep.load() is not None, ep
    for kind in kinds().values():
        module = kind.run.partition(":")[0]
        assert (REPO / (module.replace(".", "/") + ".py")).exists(), kind.run


def test_every_process_kind_has_an_options_model_that_forbids_unknown_options():
    from shared.processes import kinds

    for name, kind in kinds().items():
        assert kind.options.model_config.get("extra") == "forbid", name
        undocumented = [f for f, info in kind.options.model_fields.items() if not info.description]
        assert not undocumented, f"kind {name}: options without a description: {undocumented}"

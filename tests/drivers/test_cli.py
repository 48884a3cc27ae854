"""`flexcell drivers` commands (called through typer's test runner)."""

from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

from drivers.cli import app


def test_backends_lists_sim_and_can() -> None:
    r = CliRunner().invoke(app, ["backends"])
    assert r.exit_code == 0 and "sim://ur10" in r.output and "can" in r.output


def test_check_a_sim_device() -> None:
    r = CliRunner().invoke(app, ["check", "sim://tension"])
    assert r.exit_code == 0, r.output
    assert "tension.range" in r.output and "FAIL" not in r.output


def test_check_unknown_scheme_fails_with_hint() -> None:
    r = CliRunner().invoke(app, ["check", "sm://ur10"])
    assert r.exit_code == 2 and "did you mean" in r.output and "Traceback" not in r.output


def test_render_writes_png(tmp_path: Path) -> None:
    out = tmp_path / "left.png"
    r = CliRunner().invoke(app, ["render", "left", str(out)])
    assert r.exit_code == 0, r.output
    assert out.stat().st_size > 10_000

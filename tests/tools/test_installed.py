"""The CLI as an installed package (a wheel built from this tree, installed into a fresh directory), run
outside the repository: deploy/ ships with it, `--version` names the installed version, `flexcell init`
copies the deployment files, and a packaged deployment keeps its data out of site-packages."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib

import pytest

from shared.testing_bus import REPO

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    import shutil

    tmp = tmp_path_factory.mktemp("wheel")
    # build from a copy: setuptools builds in the source tree, and a stale build/ there would leak into wheels
    src = tmp / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(".git", ".venv", "var", "build", "*.egg-info", "__pycache__",
                                                             ".pytest_cache", ".ruff_cache", "schema"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-q", "-w", str(tmp / "dist")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    wheel = next((tmp / "dist").glob("flexcell-*.whl"))
    target = tmp / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return target


def _cli(target, args, cwd, **env):
    e = dict(os.environ, PYTHONPATH=str(target), **env)
    return subprocess.run([sys.executable, "-m", "shared.cli.main", *args], cwd=cwd, env=e, capture_output=True,
                          text=True, timeout=120)


def test_installed_cli_outside_the_repo(installed, tmp_path, router):
    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    r = _cli(installed, ["--version"], tmp_path)
    assert r.returncode == 0 and r.stdout.strip() == f"flexcell {version}", r.stdout + r.stderr
    for rel in ("sim.toml", "cell.toml", "foxglove/cell-layout.json", "systemd/flexcell@.service"):
        assert (installed / "deploy" / rel).is_file(), rel
    r = _cli(installed, ["init", str(tmp_path / "mine")], tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "mine" / "deploy" / "foxglove" / "cell-layout.json").is_file()
    # the packaged deploy/sim.toml, found from a directory with no deploy/ of its own
    r = _cli(installed, ["status", "--wait", "0.5", "--json"], tmp_path, FLEXCELL_ZENOH__CONNECT=json.dumps([router]))
    assert r.returncode == 0, r.stderr
    code = ("import json; from shared.settings import load_deployment; d = load_deployment('deploy/sim.toml'); "
            "print(json.dumps([str(d.source), str(d.data_dir)]))")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, PYTHONPATH=str(installed), XDG_DATA_HOME=str(tmp_path / "xdg")))
    source, data_dir = json.loads(out.stdout)
    assert source.startswith(str(installed)) and data_dir == str(tmp_path / "xdg" / "flexcell" / "var" / "sim")

"""`flexcell keys`, `flexcell hz`, `flexcell echo --json`, `flexcell init`, `--version` and the packaged
deploy/ fallback, as real CLI processes (a real router, real flexcell messages)."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib

import pytest

from shared.bus import Bus
from shared.deploy_files import packaged_deploy_dir
from shared.synthetic_cell import SyntheticCell
from shared.testing_bus import REPO, write_deployment

CLI = [sys.executable, "-m", "shared.cli.main"]


@pytest.fixture
def cell(tmp_path, router, zcfg):
    port = int(router.rsplit(":", 1)[1])
    dep = write_deployment(tmp_path / "deploy.toml", port, [], cell="tt",
                           devices={"arm": "sim://ur10", "tension": "sim://tension", "camera_left": "sim://camera/left"})
    with Bus.open(zcfg, cell="tt", process="synthetic") as bus:
        with SyntheticCell(bus, cameras={"left": "rgb"}, camera_fps=10) as sc:
            yield dep, sc


def _run(args, cwd=REPO, env=None, timeout=60):
    return subprocess.run([*CLI, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


def test_keys_lists_types_and_rates_without_rendering_cameras(cell):
    dep, sc = cell
    r = _run(["keys", "--deploy", str(dep), "--seconds", "2", "--json"])
    assert r.returncode == 0, r.stderr
    rows = {row["key"]: row for row in json.loads(r.stdout)}
    arm = rows["flexcell/tt/arm/state"]
    assert arm["schema"] == "flexcell.ArmState" and 100 <= arm["rate_hz"] <= 140, arm
    assert rows["flexcell/tt/tension/reading"]["schema"] == "flexcell.TensionReading"
    assert 80 <= rows["flexcell/tt/tension/reading"]["rate_hz"] <= 115
    assert rows["flexcell/tt/scheduler/jobs"]["schema"] == "flexcell.JobEvent"
    cam = rows["flexcell/tt/camera_left/rgb"]
    assert cam["rate_hz"] is None  # listed, not subscribed (the sim would render it)
    r = _run(["keys", "--deploy", str(dep), "--seconds", "2", "--json", "--cameras"])
    cam = {row["key"]: row for row in json.loads(r.stdout)}["flexcell/tt/camera_left/rgb"]
    assert cam["schema"] == "flexcell.CameraFrame" and 7 <= cam["rate_hz"] <= 12, cam


def test_hz_measures_the_rate(cell):
    dep, _ = cell
    r = _run(["hz", "flexcell/tt/tension/reading", "--deploy", str(dep), "--duration", "3", "--json"])
    assert r.returncode == 0, r.stderr
    reports = [json.loads(line) for line in r.stdout.splitlines()]
    last = reports[-1]
    assert last["key"] == "flexcell/tt/tension/reading" and 75 <= last["rate_hz"] <= 125, last  # 100 Hz, loaded box
    assert 0 < last["min_s"] <= 1 / last["rate_hz"] <= last["max_s"] and last["std_s"] >= 0
    r = _run(["hz", "flexcell/tt/arm/state", "--deploy", str(dep), "--duration", "2"])
    assert "average rate" in r.stdout and "std dev" in r.stdout


def test_echo_keeps_its_json_mode(cell):
    dep, _ = cell
    r = _run(["echo", "flexcell/tt/arm/state", "--deploy", str(dep), "--json", "-n", "3", "--timeout", "10"])
    assert r.returncode == 0, r.stderr
    recs = [json.loads(line) for line in r.stdout.splitlines()]
    assert len(recs) == 3 and all(x["schema"] == "flexcell.ArmState" and len(x["body"]["q"]) == 6 for x in recs)


def test_version_and_init(tmp_path):
    r = _run(["--version"])
    assert r.returncode == 0 and r.stdout.startswith("flexcell ")
    r = _run(["init", str(tmp_path / "site")])
    assert r.returncode == 0, r.stderr
    sim = tmp_path / "site" / "deploy" / "sim.toml"
    assert tomllib.loads(sim.read_text())["cell"]["name"] == "sim"
    for rel in ("cell.toml", "foxglove/cell-layout.json", "zenoh/client.json5"):
        assert (tmp_path / "site" / "deploy" / rel).is_file(), rel
    assert (tmp_path / "site" / "deploy" / "sim.toml").read_text() == (packaged_deploy_dir() / "sim.toml").read_text()
    r = _run(["init", str(tmp_path / "site")])
    assert r.returncode == 2 and "already has" in r.stderr and "--force" in r.stderr


def test_commands_find_the_packaged_deployment_outside_the_repo(tmp_path, router):
    """`cd /tmp; flexcell status` used to fail on `deploy/sim.toml does not exist`."""
    env = dict(__import__("os").environ, PYTHONPATH=str(REPO), FLEXCELL_ZENOH__CONNECT=json.dumps([router]))
    r = _run(["status", "--wait", "0.5", "--json"], cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    # found deploy/sim.toml in the package (cell "sim") and reached the router: only its token is alive
    assert [row["process"] for row in json.loads(r.stdout)] == ["router"]
    r = _run(["status", "--deploy", "deploy/nosuch.toml"], cwd=tmp_path, env=env)
    assert r.returncode == 2
    line = r.stderr.strip()
    assert "looked in" in line and str(tmp_path) in line and str(packaged_deploy_dir()) in line and "flexcell init" in line
    assert len(line.splitlines()) == 1


@pytest.mark.parametrize("args, expected", [
    (["drivers", "check", "nonsense"], "expected a device address"),
    (["drivers", "check"], "Missing argument 'address'"),
    (["job", "show", "abc"], "Invalid value for 'job_id'"),
    (["nosuch"], "No such command 'nosuch'"),
    (["bench", "nosuch"], "unknown benchmark area"),
    (["foxglove", "--port", "70000"], "--port"),
    (["schema", "--out", "/proc/flexcell-cannot-write"], "error:"),
])
def test_every_command_fails_on_one_line(args, expected):
    r = _run(args)
    assert r.returncode != 0
    assert expected in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr

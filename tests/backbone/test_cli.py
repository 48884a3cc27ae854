import json
import subprocess
import sys

import pytest

from shared.bus import Bus
from shared.messages import Wrench, keys
from shared.testing_bus import REPO, write_deployment


def flexcell(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "shared.cli.main", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture
def dep(router, tmp_path):
    port = int(router.rsplit(":", 1)[1])
    return write_deployment(tmp_path / "d.toml", port, [{"name": "x", "kind": "heartbeat"}], cell="cli")


def test_echo_prints_decoded_json_lines(dep, zcfg):
    p = subprocess.Popen([sys.executable, "-m", "shared.cli.main", "echo", "flexcell/cli/**", "--deploy", str(dep),
                          "--json", "-n", "2", "--timeout", "20"], cwd=REPO, stdout=subprocess.PIPE, text=True)
    with Bus.open(zcfg, cell="cli", process="pub") as bus:
        from shared.testing_bus import wait_until

        # the echo process subscribes once it has started (seconds on a loaded machine)
        assert wait_until(lambda: bus.has_subscribers(keys.wrench("cli")), 30), "flexcell echo never subscribed"
        bus.publish_raw(keys.wrench("cli"), b"\x00garbage")
        bus.publish(keys.wrench("cli"), Wrench(force=[0, 0, -9.81], torque=[0, 0, 0]))
        out, _ = p.communicate(timeout=30)
    lines = [json.loads(x) for x in out.strip().splitlines()]
    assert lines[0]["key"] == "flexcell/cli/ft/wrench" and "error" in lines[0]
    assert lines[1]["schema"] == "flexcell.Wrench" and lines[1]["body"]["force"][2] == -9.81


def test_echo_refuses_a_bad_key_expression(dep):
    r = flexcell("echo", "flexcell//bad", "--deploy", str(dep), "--timeout", "1")
    assert r.returncode == 2 and "expected a key expression" in r.stderr


def test_status_without_router_is_a_clear_error(tmp_path):
    from shared.testing_bus import free_port

    d = write_deployment(tmp_path / "d.toml", free_port(), [{"name": "x", "kind": "heartbeat"}])
    r = flexcell("status", "--deploy", str(d))
    assert r.returncode == 2 and "Is `flexcell router` running there" in r.stderr


def test_schema_command_writes_files(tmp_path):
    r = flexcell("schema", "--out", str(tmp_path / "s"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "s" / "flexcell.ArmState.schema.json").exists()
    assert "flexcell/<cell>/vision/safety" in (tmp_path / "s" / "keys.md").read_text()


def test_bench_unknown_area_suggests(tmp_path):
    r = flexcell("bench", "learnin")
    assert r.returncode == 2 and "did you mean 'learning'" in r.stderr


def test_demo_talking_check_listens_without_rendering_cameras(zcfg):
    from shared.demo import _talking

    with Bus.open(zcfg, cell="cli", process="pub") as bus:
        seen = _talking(bus, 0.3)
        assert not any("camera_" in k for k in seen)
        assert not bus.has_subscribers(keys.camera("cli", "left"))

"""Two hosts in network namespaces this test makes: the router and one service on host a, another
service on host b; each host runs its own `flexcell up --host`, and b sees a's processes."""

import json
import os
import shutil
import subprocess
import sys
import time

import pytest

from shared.testing_bus import REPO, stop_process, write_deployment

pytestmark = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None,
                                reason="needs root and iproute2 for network namespaces")

A_IP, B_IP = "10.231.7.1", "10.231.7.2"


def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True)


@pytest.fixture
def two_hosts():
    tag = f"{os.getpid() % 10000}"
    a, b = f"fca{tag}", f"fcb{tag}"
    va, vb = f"va{tag}", f"vb{tag}"
    try:
        sh("ip", "netns", "add", a)
        sh("ip", "netns", "add", b)
        sh("ip", "link", "add", va, "type", "veth", "peer", "name", vb)
        sh("ip", "link", "set", va, "netns", a)
        sh("ip", "link", "set", vb, "netns", b)
        for ns, dev, ip in ((a, va, A_IP), (b, vb, B_IP)):
            sh("ip", "-n", ns, "addr", "add", f"{ip}/24", "dev", dev)
            sh("ip", "-n", ns, "link", "set", dev, "up")
            sh("ip", "-n", ns, "link", "set", "lo", "up")
        yield a, b
    finally:
        for ns in (a, b):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def test_processes_on_two_hosts_find_each_other_through_the_router(two_hosts, tmp_path):
    ns_a, ns_b = two_hosts
    port = 7447
    dep = write_deployment(tmp_path / "lab.toml", port, [
        {"name": "router", "kind": "router", "host": "a"},
        {"name": "hb_a", "kind": "heartbeat", "host": "a", "period_s": 0.2},
        {"name": "hb_b", "kind": "heartbeat", "host": "b", "period_s": 0.2},
    ], cell="lab", address=A_IP)
    ups = [subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "shared.cli.main", "up", str(dep),
                             "--host", host], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
           for ns, host in ((ns_a, "a"), (ns_b, "b"))]
    try:
        deadline = time.monotonic() + 40
        rows = []
        while time.monotonic() < deadline:
            r = subprocess.run(["ip", "netns", "exec", ns_b, sys.executable, "-m", "shared.cli.main", "status",
                                "--deploy", str(dep), "--json", "--wait", "1.2"], cwd=REPO, capture_output=True,
                               text=True, timeout=30)
            if r.returncode == 0:
                rows = json.loads(r.stdout)
                alive = {x["process"] for x in rows if x["alive"]}
                if {"router", "hb_a", "hb_b"} <= alive:
                    break
            time.sleep(0.5)
        alive = {x["process"]: x for x in rows if x["alive"]}
        assert {"router", "hb_a", "hb_b"} <= set(alive), rows
        assert {alive["hb_a"]["host"], alive["hb_b"]["host"]} == {"a", "b"}
    finally:
        for p in ups:
            stop_process(p, timeout=8)
    for p in ups:
        assert p.returncode == 0

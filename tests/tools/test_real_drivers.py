"""The tools against a real drivers process (the MuJoCo cell streaming real messages): `flexcell record`
matches a subscriber message for message, and the Foxglove bridge shows the sim's camera and arm."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections import defaultdict

import msgpack
import pytest
from mcap.reader import make_reader

from shared.bus import Bus
from shared.testing_bus import REPO, free_port, start_process, stop_process, wait_port, write_deployment
from tests.tools.fox_client import watch

pytestmark = pytest.mark.slow

DEVICES = {"arm": "sim://ur10", "ft": "sim://ft", "tension": "sim://tension", "toolchanger": "sim://toolchanger",
           "camera_left": "sim://camera/left"}


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from shared.testing_bus import router_process

    tmp = tmp_path_factory.mktemp("real")
    port, ws_port = free_port(), free_port()
    with router_process(port) as ep:
        dep = write_deployment(tmp / "dep.toml", port, [
            {"name": "drivers", "kind": "drivers", "devices": list(DEVICES), "camera_fps": 5.0},
            {"name": "fox", "kind": "foxglove", "port": ws_port}], cell="real", devices=DEVICES)
        procs = [start_process(dep, "drivers", env={"OMP_NUM_THREADS": "1"}), start_process(dep, "fox")]
        try:
            from shared.settings import ZenohConfig

            with Bus.open(ZenohConfig(connect=[ep]), cell="real", process="tester") as bus:
                assert bus.wait_for(["drivers", "fox"], timeout=90.0) == [], (tmp / "drivers.log").read_text()[-2000:]
                assert wait_port(f"tcp/127.0.0.1:{ws_port}", 30.0)
                yield dep, bus, ws_port, tmp
        finally:
            for p in procs:
                stop_process(p, timeout=15)


def test_record_matches_a_subscriber_on_the_real_sim(sim):
    dep, bus, _ws, tmp = sim
    seen: dict[str, set[int]] = defaultdict(set)
    bus.subscribe_raw("flexcell/real/**", lambda k, p: seen[k].add(msgpack.unpackb(p)["body"]["seq"]))
    time.sleep(1.0)
    out = tmp / "sim.mcap"
    r = subprocess.run([sys.executable, "-m", "shared.cli.main", "record", str(out), "--duration", "4", "--deploy",
                        str(dep), "--json"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    got: dict[str, set[int]] = defaultdict(set)
    with open(out, "rb") as f:
        reader = make_reader(f)
        s = reader.get_summary()
        assert all(ch.schema_id != 0 for ch in s.channels.values())
        for _sch, ch, m in reader.iter_messages():
            if ch.message_encoding == "msgpack":
                got[ch.topic].add(msgpack.unpackb(m.data)["body"]["seq"])
    for key in ("flexcell/real/arm/state", "flexcell/real/ft/wrench", "flexcell/real/tension/reading",
                "flexcell/real/camera_left/rgb"):
        assert got[key], f"nothing recorded on {key}: {sorted(got)}"
    for key, seqs in got.items():
        lo, hi = min(seqs), max(seqs)
        assert seqs == {q for q in seen[key] if lo <= q <= hi}, key
    stats = json.loads(r.stdout.strip().splitlines()[-1])
    assert stats["messages"] == sum(len(v) for v in got.values())


def test_bridge_shows_the_sims_camera_and_arm(sim):
    import cv2
    import numpy as np

    from tests.tools.test_foxglove import _proto_field

    _dep, _bus, ws_port, _tmp = sim
    s = watch(ws_port, subscribe=["/camera_left/rgb", "/arm/state", "/tf", "/ft/wrench"],
              wait_topics=["/camera_left/rgb", "/arm/state"], seconds=4.0)
    frames = s.messages.get("/camera_left/rgb", [])
    assert frames, "no camera frame from the sim"
    img = cv2.imdecode(np.frombuffer(_proto_field(frames[-1][1], 2), np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape == (480, 640, 3) and img.std() > 5  # a render, not a blank
    q = json.loads(s.messages["/arm/state"][-1][1])["q"]
    assert len(q) == 6
    assert b"wrist_3_link" in b"".join(p for _t, p in s.messages["/tf"])

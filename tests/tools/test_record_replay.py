"""`flexcell record` / `flexcell replay` as real CLI processes against a real router: the MCAP read back
with the `mcap` library has a schema on every channel and exactly the messages a subscriber saw in the
same window; a replay is received with the same payloads in the same order, over the recorded span
(how closely it keeps the timing is `flexcell bench bus`'s ``replay_interval_error_ms``)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections import defaultdict

import msgpack
import pytest
from mcap.reader import make_reader

from shared.bus import Bus
from shared.synthetic_cell import SyntheticCell
from shared.testing_bus import REPO, write_deployment

CLI = [sys.executable, "-m", "shared.cli.main"]


def _deploy(tmp_path, router, cell="rec"):
    port = int(router.rsplit(":", 1)[1])
    return write_deployment(tmp_path / "deploy.toml", port, [], cell=cell,
                            devices={"arm": "sim://ur10", "tension": "sim://tension", "camera_left": "sim://camera/left"})


class Seen:
    """A plain subscriber: every (key, seq) -> payload and receive time."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.msgs: dict[str, dict[int, tuple[bytes, float]]] = defaultdict(dict)

    def __call__(self, key: str, payload: bytes) -> None:
        seq = msgpack.unpackb(payload)["body"]["seq"]
        with self.lock:
            self.msgs[key][seq] = (payload, time.perf_counter())


def _record(dep, out, seconds, extra=()):
    return subprocess.run([*CLI, "record", str(out), "--duration", str(seconds), "--deploy", str(dep), "--json", *extra],
                          cwd=REPO, capture_output=True, text=True, timeout=120)


def test_record_has_schemas_and_the_subscribers_messages(tmp_path, router, zcfg):
    dep = _deploy(tmp_path, router)
    out = tmp_path / "run.mcap"
    seen = Seen()
    with Bus.open(zcfg, cell="rec", process="watcher") as watcher, Bus.open(zcfg, cell="rec", process="cell") as bus:
        watcher.subscribe_raw("flexcell/rec/**", seen)
        with SyntheticCell(bus, cameras={"left": "rgb"}, camera_fps=10):
            r = _record(dep, out, 4.0)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    with open(out, "rb") as f:
        reader = make_reader(f)
        s = reader.get_summary()
        assert s is not None
        for ch in s.channels.values():
            assert ch.schema_id != 0, f"channel {ch.topic} has no schema"
            sch = s.schemas[ch.schema_id]
            assert sch.encoding in ("jsonschema", "protobuf") and sch.data
        raw = {c.id: c for c in s.channels.values() if c.message_encoding == "msgpack"}
        topics = {c.topic for c in raw.values()}
        assert {"flexcell/rec/arm/state", "flexcell/rec/tension/reading", "flexcell/rec/camera_left/rgb",
                "flexcell/rec/scheduler/jobs"} <= topics
        view = {c.topic: c for c in s.channels.values() if c.message_encoding != "msgpack"}
        assert view["/arm/state"].message_encoding == "json"
        assert s.schemas[view["/camera_left/rgb"].schema_id].name == "foxglove.CompressedImage"
        assert s.schemas[view["/tf"].schema_id].name == "foxglove.FrameTransforms"
        assert "/scene" in view and "/robot" in view
        got: dict[str, dict[int, bytes]] = defaultdict(dict)
        for _sch, ch, m in reader.iter_messages(topics=sorted(topics)):
            env = msgpack.unpackb(m.data)
            assert m.log_time == env["body"]["stamp_ns"]  # the capture stamp is the log time
            got[ch.topic][env["body"]["seq"]] = bytes(m.data)
    assert sum(len(v) for v in got.values()) == summary["messages"]
    for key, recs in got.items():
        lo, hi = min(recs), max(recs)
        window = {q: p for q, (p, _t) in seen.msgs[key].items() if lo <= q <= hi}
        assert set(recs) == set(window), f"{key}: recorder {len(recs)}, subscriber {len(window)} in the same window"
        assert all(recs[q] == window[q] for q in recs), f"{key}: payloads differ"
        assert len(recs) == hi - lo + 1, f"{key}: gaps in the recorded sequence"
    assert len(got["flexcell/rec/arm/state"]) > 3 * 125 * 0.8


@pytest.mark.slow
def test_replay_same_payloads_and_timing(tmp_path, router, zcfg):
    """Payloads and their order exactly; the timing only as a behaviour (the replay takes the recording's
    time, not a burst): how closely it keeps millisecond intervals is a figure of `flexcell bench bus`
    (``replay_interval_error_ms``), not a pass/fail of a test on a shared machine."""
    dep = _deploy(tmp_path, router)
    out = tmp_path / "run.mcap"
    with Bus.open(zcfg, cell="rec", process="cell") as bus, SyntheticCell(bus):
        r = _record(dep, out, 3.0, ["--keys", "flexcell/rec/arm/**,flexcell/rec/tension/**"])
    assert r.returncode == 0, r.stderr
    recorded: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
    with open(out, "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages(log_time_order=True):
            if ch.message_encoding == "msgpack":
                recorded[ch.topic.replace("flexcell/rec/", "")].append((m.log_time, bytes(m.data)))
    seen = Seen()
    with Bus.open(zcfg, cell="again", process="watcher") as watcher:
        watcher.subscribe_raw("flexcell/again/**", seen)
        time.sleep(0.5)
        p = subprocess.run([*CLI, "replay", str(out), "--cell", "again", "--deploy", str(dep), "--json"],
                           cwd=REPO, capture_output=True, text=True, timeout=120)
        time.sleep(0.5)
    assert p.returncode == 0, p.stderr
    stats = json.loads(p.stdout.strip().splitlines()[-1])
    for rest in ("arm/state", "tension/reading"):
        rec = recorded[rest]
        assert len(rec) > 200, f"{rest}: only {len(rec)} messages recorded"
        got = sorted(seen.msgs[f"flexcell/again/{rest}"].items())
        assert [pl for _t, pl in rec] == [pl for _q, (pl, _r) in got], f"{rest}: replayed payloads differ"
        span_rec = (rec[-1][0] - rec[0][0]) / 1e9
        # the schedule is absolute, so the replayer cannot finish before the recording's span has passed; a
        # replay that ignored the stamps would put the ~700 messages out in a few tens of milliseconds
        assert stats["seconds"] >= 0.95 * span_rec, (stats["seconds"], span_rec)
        span_got = got[-1][1][1] - got[0][1][1]
        assert span_got >= 0.5 * span_rec, f"{rest}: received over {span_got:.2f} s, recorded over {span_rec:.2f} s"


@pytest.mark.parametrize("args, expected", [
    (["record", "x.txt", "--duration", "1"], "expected an output file ending in .mcap"),
    (["record", "x.mcap", "--keys", "arm/state"], "expected a key expression under 'flexcell/'"),
    (["replay", "missing.mcap"], "does not exist"),
    (["replay", "MCAP", "--rate", "0"], "--rate: expected a number > 0"),
    (["replay", "MCAP", "--cell", "a/b"], "--cell: expected letters"),
    (["replay", "NOTMCAP"], "expected an MCAP file"),
    (["hz", "flexcell/rec/**/x**y"], "expected a key expression"),
    (["init", "EXISTING"], "already has"),
])
def test_bad_input_is_one_clean_line(tmp_path, router, args, expected):
    dep = _deploy(tmp_path, router)
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    (tmp_path / "EXISTING" / "deploy").mkdir(parents=True)
    (tmp_path / "EXISTING" / "deploy" / "sim.toml").write_text("")
    mcap_ok = tmp_path / "ok.mcap"
    from mcap.writer import Writer

    with open(mcap_ok, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("flexcell.Ping", "jsonschema", b"{}")
        cid = w.register_channel("flexcell/rec/x/ping", "msgpack", sid)
        w.add_message(cid, log_time=1, data=b"\x80", publish_time=1)
        w.finish()
    args = [str(tmp_path / a) if a in ("x.txt", "x.mcap", "missing.mcap", "EXISTING") else a for a in args]
    args = [str(mcap_ok) if a == "MCAP" else str(tmp_path / "junk.mcap") if a == "NOTMCAP" else a for a in args]
    r = subprocess.run([*CLI, *args, *([] if args[0] == "init" else ["--deploy", str(dep)])], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    err = " ".join(r.stderr.split())
    assert expected in err, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) <= 2, r.stderr


def test_the_demo_records_every_stream_but_the_cameras(tmp_path, router, zcfg):
    """`flexcell demo` records to <data_dir>/demo/run.mcap (unless --no-record) without holding a camera
    subscription, which would make the sim render every camera for the whole run."""
    from shared.demo import _start_recording
    from shared.messages import keys
    from shared.settings import load_deployment

    dep = load_deployment(_deploy(tmp_path, router))
    with Bus.open(zcfg, cell="rec", process="cell") as bus:
        with SyntheticCell(bus, cameras={"left": "rgb"}, camera_fps=10):
            rec = _start_recording(bus, dep)
            time.sleep(1.5)
            cam = keys.camera("rec", "left", "rgb")
            assert not bus.has_subscribers(cam, reliable=False)
            probe = bus.subscribe_raw(cam, lambda k, p: None)  # the check can tell: a subscriber shows
            time.sleep(0.5)
            assert bus.has_subscribers(cam, reliable=False)
            probe.close()
            stats = rec.stop()
    out = dep.data_dir / "demo" / "run.mcap"
    assert rec.out == out and out.is_file() and stats.messages > 100
    with open(out, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert "flexcell/rec/arm/state" in topics and not any("camera_" in t for t in topics)
    r = subprocess.run([*CLI, "demo", "--help"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert "--no-record" in r.stdout


@pytest.mark.slow
def test_replay_leaves_device_commands_out_unless_asked(tmp_path, router, zcfg):
    """A replayed ServoTarget stream would move a live arm: it is replayed only with --commands."""
    from shared.messages import ServoTarget, TensionReading, keys

    dep = _deploy(tmp_path, router)
    out = tmp_path / "servo.mcap"
    stop = threading.Event()
    with Bus.open(zcfg, cell="rec", process="planner") as bus:
        def stream() -> None:
            while not stop.is_set():
                bus.publish(keys.arm_servo("rec"), ServoTarget(q=[0.0] * 6))
                bus.publish(keys.tension("rec"), TensionReading(tension_n=2.0, state="in_range"))
                time.sleep(0.01)
        th = threading.Thread(target=stream, daemon=True)
        th.start()
        r = _record(dep, out, 1.5)
        stop.set()
        th.join()
    assert r.returncode == 0, r.stderr
    for extra, servo_expected in (([], False), (["--commands"], True)):
        seen = Seen()
        with Bus.open(zcfg, cell="again", process="watcher") as watcher:
            watcher.subscribe_raw("flexcell/again/**", seen)
            time.sleep(0.3)
            p = subprocess.run([*CLI, "replay", str(out), "--cell", "again", "--deploy", str(dep), "--json", *extra],
                               cwd=REPO, capture_output=True, text=True, timeout=60)
            time.sleep(0.3)
        assert p.returncode == 0, p.stderr
        stats = json.loads(p.stdout.strip().splitlines()[-1])
        assert seen.msgs["flexcell/again/tension/reading"]
        assert bool(seen.msgs.get("flexcell/again/arm/servo")) is servo_expected, extra
        assert stats["skipped_commands"] == ([] if servo_expected else ["flexcell/rec/arm/servo"])


@pytest.mark.slow
def test_record_until_ctrl_c_leaves_a_complete_file(tmp_path, router, zcfg):
    import signal

    dep = _deploy(tmp_path, router)
    out = tmp_path / "open.mcap"
    with Bus.open(zcfg, cell="rec", process="cell") as bus, SyntheticCell(bus):
        p = subprocess.Popen([*CLI, "record", str(out), "--deploy", str(dep), "--json"], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 60
        while not (out.exists() and out.stat().st_size > 100_000) and time.monotonic() < deadline:
            time.sleep(0.2)  # the file grows chunk by chunk once messages flow
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 0, stderr
    stats = json.loads(stdout.strip().splitlines()[-1])
    with open(out, "rb") as f:
        s = make_reader(f).get_summary()
    assert s is not None and s.statistics is not None
    raw = sum(n for c, n in s.statistics.channel_message_counts.items() if s.channels[c].message_encoding == "msgpack")
    assert raw == stats["messages"] > 0

"""Fuzzing of `flexcell bench faults`: bad payloads on every subscribed key and as every RPC request of an
idle cell. No process may crash, the arm may not move, every bad message is refused and counted (a
subscriber logs a key's bad payloads once per minute; an RPC answers each with an error).

The targets are found on the bus, not from a list of services:

- RPCs: a wildcard query on ``flexcell/<cell>/**`` is refused by every queryable of the cell with an error
  that names its key (shared/bus.py: a wildcard query fires no handler);
- subscribed keys: the keys heard for a few seconds on the cell's non-camera sources and its camera keys
  (shared.topics), plus the command streams nobody publishes while idle (the arm's servo stream, the
  safety stream), kept where a subscriber matches (zenoh's matching status).

Each target gets, in this order: an out-of-range message of its own schema (NaN and negative numbers, an
image claiming 10^9 pixels) -- first, so that the subscriber's one log line of the minute is the hardest
case --, valid msgpack with the wrong schema, msgpack truncated, random bytes.
"""

from __future__ import annotations

import math
import random
import re
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import msgpack

from services.scheduler.faults.watch import lines_matching

if TYPE_CHECKING:
    from services.scheduler.faults.bench import FaultBench, FaultRow

_RPC_KEY = re.compile(r"^(\S+) answers only a query addressed exactly to it")
_SCHEMA = re.compile(r"expected schema (\S+), got")
_DROP = re.compile(r"dropping malformed payload on (\S+): (.*) \((\d+) dropped")
VARIANTS = ("out-of-range values", "wrong schema", "truncated msgpack", "random bytes")
#: an image of 10^9 pixels, claimed by its shape (the data is what a real sender could afford)
HUGE_SHAPE = [31623, 31623, 1]


@dataclass
class FuzzResult:
    messages: int = 0
    crashes: int = 0
    rows: list[FaultRow] = field(default_factory=list)
    notes: dict[str, Any] = field(default_factory=dict)


def rpc_keys(bus: Any, cell: str) -> list[str]:
    out = []
    for rep in bus.session.get(f"flexcell/{cell}/**", timeout=3.0):
        if rep.err is None:
            continue
        try:
            from shared.messages import RpcError

            m = _RPC_KEY.match(RpcError.decode(rep.err.payload.to_bytes(), expected=RpcError).message)
        except Exception:  # noqa: BLE001 - not one of ours
            continue
        if m:
            out.append(m.group(1))
    return sorted(set(out))


def subscribed_keys(bench: FaultBench, listen_s: float = 3.0) -> dict[str, bytes | None]:
    """Key -> a payload heard on it (None: nothing published there while we listened)."""
    from shared.messages import keys
    from shared.topics import camera_streams, stream_exprs, subscribe_all

    heard: dict[str, bytes | None] = {}
    subs = subscribe_all(bench.bus, stream_exprs(bench.dep), lambda k, p: heard.setdefault(k, bytes(p)))
    time.sleep(listen_s)
    for s in subs:
        s.close()
    cell = bench.dep.cell.name
    for k in [keys.arm_servo(cell), keys.safety(cell), *camera_streams(bench.dep)]:
        heard.setdefault(k, None)
    return heard


def _bad_value(prop: dict[str, Any], negative: bool) -> Any:
    """An out-of-range value of a JSON-schema property's type."""
    kinds = [prop.get("type")] + [a.get("type") for a in prop.get("anyOf", [])]
    if "number" in kinds:
        return -1e9 if negative else math.nan
    if "integer" in kinds:
        return -10**9
    if "array" in kinds:
        n = max(int(prop.get("minItems", 0) or 0), 6)
        return [-1e9 if negative else math.nan] * n
    if prop.get("title") == "NDArray" or "dtype" in str(prop):
        return {"dtype": "|u1", "shape": HUGE_SHAPE, "data": b"\0" * 64}
    if "boolean" in kinds:
        return True
    if "string" in kinds:
        return "\x00" * 3
    return {"dtype": "<f8", "shape": HUGE_SHAPE, "data": b""}


def out_of_range(cls: Any, sample: bytes | None, negative: bool) -> bytes | None:
    """``cls``'s envelope with every field out of range (from a heard ``sample`` when there is one)."""
    if sample is not None:
        env = msgpack.unpackb(sample, raw=False)
        env["body"] = _mutate(env["body"], negative)
        return msgpack.packb(env, use_bin_type=True)
    props = cls.model_json_schema().get("properties", {})
    if not props:
        return None  # nothing in it can be out of range
    body = {name: _bad_value(p, negative) for name, p in props.items()}
    return msgpack.packb({"schema": cls.schema_name, "v": cls.schema_version, "body": body}, use_bin_type=True)


def _mutate(v: Any, negative: bool) -> Any:
    if isinstance(v, bool):
        return v
    if isinstance(v, (int, float)):
        return (-abs(v) - 1e9) if negative else math.nan
    if isinstance(v, list):
        return [_mutate(x, negative) for x in v]
    if isinstance(v, dict):
        if {"dtype", "shape", "data"} <= v.keys():
            return {**v, "shape": HUGE_SHAPE}
        return {k: _mutate(x, negative) for k, x in v.items()}
    return v


def payloads(cls: Any | None, sample: bytes | None, rng: random.Random) -> list[tuple[str, bytes]]:
    from shared.messages import Ack

    out: list[tuple[str, bytes]] = []
    if cls is not None:
        for negative in (False, True):
            bad = out_of_range(cls, sample, negative)
            if bad is not None:
                out.append((VARIANTS[0], bad))
    wrong = Ack(ok=True, detail="fuzz").encode()
    out.append((VARIANTS[1], wrong))
    whole = sample if sample is not None else wrong
    out += [(VARIANTS[2], whole[: max(1, len(whole) // n)]) for n in (2, 3)]
    out += [(VARIANTS[3], rng.randbytes(n)) for n in (1, 17, 4096)]
    return out


def _schema_of(sample: bytes | None) -> Any | None:
    from shared.messages import _REGISTRY  # noqa: PLC2701 - the schema registry is the decoder's own table

    if sample is None:
        return None
    try:
        name = msgpack.unpackb(sample, raw=False).get("schema")
    except Exception:  # noqa: BLE001
        return None
    return _REGISTRY.get(name)


def _rpc_schema(bus: Any, key: str) -> Any | None:
    """The request model of the RPC on ``key``, from the error its server gives a wrong-schema request."""
    from shared.messages import _REGISTRY, Ack, RpcError  # noqa: PLC2701

    for rep in bus.session.get(key, payload=Ack().encode(), timeout=3.0):
        if rep.err is not None:
            try:
                m = _SCHEMA.search(RpcError.decode(rep.err.payload.to_bytes(), expected=RpcError).message)
            except Exception:  # noqa: BLE001
                return None
            return _REGISTRY.get(m.group(1)) if m else None
    return None


def _import_apis(bench: FaultBench) -> None:
    """The request models must be registered in this process to build out-of-range requests."""
    from shared.messages import all_message_types

    all_message_types()  # imports every registered API module (entry-point group flexcell.api)


def fuzz_cell(bench: FaultBench, seed: int = 0) -> FuzzResult:
    from services.scheduler.faults.bench import FaultRow

    res = FuzzResult()
    rng = random.Random(seed)
    cell = bench.dep.cell.name
    _import_apis(bench)
    bench.wait_idle()
    children0 = {c.cfg.name: (c.restarts, c.popen.pid if c.popen else None) for c in bench.cell.sup.children}
    rpcs = rpc_keys(bench.bus, cell)
    heard = subscribed_keys(bench)
    for k in heard:
        bench.bus.has_subscribers(k)  # declares the publisher: its matching status arrives a moment later
    time.sleep(1.5)
    subs = {k: p for k, p in heard.items() if bench.bus.has_subscribers(k)}
    t0 = time.monotonic()
    q0 = bench.arm.last()
    sent: dict[str, int] = dict.fromkeys(VARIANTS, 0)
    rpc_ok: list[str] = []  # RPCs that answered a bad request with a reply instead of an error
    for key, sample in sorted(subs.items()):
        for variant, payload in payloads(_schema_of(sample), sample, rng):
            bench.bus.publish_raw(key, payload)
            sent[variant] += 1
            time.sleep(0.002)
    for key in rpcs:
        for variant, payload in payloads(_rpc_schema(bench.bus, key), None, rng):
            sent[variant] += 1
            for rep in bench.bus.session.get(key, payload=payload, timeout=5.0):
                if rep.ok is not None:
                    rpc_ok.append(f"{key} ({variant})")
    time.sleep(2.0)  # the last messages reach their subscribers
    t1 = time.monotonic()
    res.messages = sum(sent.values())
    # crashes: a process that exited (the launcher restarted it) during the fuzzing
    crashed = [c.cfg.name for c in bench.cell.sup.children
               if (c.restarts, c.popen.pid if c.popen else None) != children0[c.cfg.name]]
    res.crashes = len(crashed)
    moved = _moved(bench, q0, t0, t1)
    logged: dict[tuple[str, str], int] = {}
    for line in lines_matching(bench.cell, t0, _DROP.pattern):
        m = _DROP.search(line.text)
        if m:
            logged[(line.process, m.group(1))] = logged.get((line.process, m.group(1)), 0) + 1
    keys_logged = {k for _p, k in logged}
    minutes = max(1, math.ceil((t1 - t0) / 60.0))
    flooded = {f"{p} {k}": n for (p, k), n in logged.items() if n > minutes}
    refused_sub = [k for k in subs if k in keys_logged]
    refused_rpc = [k for k in rpcs if k in keys_logged]
    res.notes = {"subscribed_keys": sorted(subs), "rpc_keys": len(rpcs), "sent": sent, "crashed": crashed,
                 "arm_moved_rad": moved, "rpc_answered_bad_request": rpc_ok, "log_lines_over_once_a_minute": flooded,
                 "subscribed_keys_logged": len(refused_sub), "rpc_keys_logged": len(refused_rpc),
                 "subscribed_keys_not_logged": sorted(set(subs) - keys_logged)}
    ok_common = not crashed and moved < 1e-3 and not flooded
    for variant in VARIANTS:
        row = FaultRow(f"fuzz: {variant}", "every message refused and counted, logged once per key per minute; "
                       "no process crashes; the arm does not move")
        bad_rpc = [r for r in rpc_ok if r.endswith(f"({variant})")]
        row.observed = (f"{sent[variant]} messages on {len(subs)} subscribed keys and {len(rpcs)} RPCs; "
                        f"{len(bad_rpc)} RPC answered one; crashed: {', '.join(crashed) or 'none'}; "
                        f"arm moved {moved:.4f} rad; log lines per key and process at most {minutes}/min: "
                        f"{'yes' if not flooded else 'no ' + str(flooded)}")
        row.arm_stop_ms = None
        row.passed = ok_common and not bad_rpc and sent[variant] > 0
        res.rows.append(row)
    return res


def _moved(bench: FaultBench, q0: Any, t0: float, t1: float) -> float:
    """The largest joint displacement from the start over the fuzzing window [rad]."""
    if q0 is None:
        return float("nan")
    window = bench.arm.window(t0, t1 + 0.5)
    return max((max(abs(a - b) for a, b in zip(s[2], q0[2])) for s in window), default=0.0)

"""Which keys a cell publishes, and the `flexcell keys` / `flexcell hz` measurements.

Why not just subscribe to ``flexcell/<cell>/**``: the drivers render a camera only while someone subscribes
to its key (zenoh matching status), so a catch-all subscriber makes the sim render every camera, a core's
worth of work. Tools that watch "everything" therefore subscribe to each non-camera *source* of the cell
(``flexcell/<cell>/<source>/**``: the deployment's devices and processes, and the services' own sources)
and to camera streams only on request.
"""

from __future__ import annotations

import math
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from shared.messages import keys
from shared.settings import Deployment

CAMERA_PREFIX = "camera_"
# sources that publish without being a device or a process name of the deployment
SERVICE_SOURCES = ("launcher", "vision", "learning", "planning", "scheduler", "quality", "sim", "operator", "demo")


def stream_sources(dep: Deployment) -> list[str]:
    """Every non-camera source segment the cell's keys can have (``flexcell/<cell>/<source>/...``)."""
    names: set[str] = set(SERVICE_SOURCES)
    names.update(dep.devices)
    for p in dep.process:
        names.update((p.name, p.kind))
    names.discard("router")
    return sorted(n for n in names if not n.startswith(CAMERA_PREFIX) and n not in ("alive",))


def stream_exprs(dep: Deployment) -> list[str]:
    """Key expressions covering every non-camera stream, without overlap."""
    cell = dep.cell.name
    return [f"{keys.ROOT}/{cell}/{s}/**" for s in stream_sources(dep)]


def camera_streams(dep: Deployment) -> dict[str, str]:
    """Camera key -> stream ("rgb" | "depth") for the deployment's cameras (depth where a drivers process
    lists the camera in ``depth_cameras``, default camera_depth)."""
    drivers = [p for p in dep.process if p.kind == "drivers"]
    depth: set[str] = set() if drivers else {"camera_depth"}  # the drivers' default when no process says
    for p in drivers:
        depth.update(p.options.depth_cameras)
    out: dict[str, str] = {}
    for dev in sorted(dep.devices):
        if dev.startswith(CAMERA_PREFIX):
            cam = dev[len(CAMERA_PREFIX):]
            out[keys.camera(dep.cell.name, cam, "rgb")] = "rgb"
            if dev in depth:
                out[keys.camera(dep.cell.name, cam, "depth")] = "depth"
    return out


def parse_key_list(text: str | None) -> list[str]:
    """``--keys`` value: one or more key expressions separated by commas (or None: caller's default)."""
    if text is None:
        return []
    out = [k.strip() for k in text.split(",") if k.strip()]
    if not out:
        raise ValueError(f"expected one or more key expressions separated by commas, got {text!r}")
    for k in out:
        if not k.startswith(f"{keys.ROOT}/") and k != "**":
            raise ValueError(f"expected a key expression under '{keys.ROOT}/' such as 'flexcell/sim/**', got {k!r}")
        try:
            import zenoh

            zenoh.KeyExpr(k)
        except Exception as exc:  # noqa: BLE001 - zenoh names what is wrong
            raise ValueError(f"expected a key expression such as 'flexcell/sim/arm/*', got {k!r} ({exc})") from None
    return out


# ------------------------------------------------------------------------------------------ rates


@dataclass
class KeyRate:
    schema: str = "?"
    stamps: list[float] = field(default_factory=list)  # receive times (monotonic s)
    count: int = 0
    bytes: int = 0

    def add(self, t: float, schema: str, size: int, window: int) -> None:
        self.count += 1
        self.bytes += size
        self.schema = schema
        self.stamps.append(t)
        if len(self.stamps) > window:
            del self.stamps[: len(self.stamps) - window]

    def stats(self) -> dict[str, Any]:
        """rate [Hz] and interval min/max/std [s] over the window (like `ros2 topic hz`)."""
        s = self.stamps
        if len(s) < 2:
            return {"rate_hz": 0.0, "min_s": None, "max_s": None, "std_s": None, "window": len(s)}
        dts = [b - a for a, b in zip(s, s[1:])]
        mean = sum(dts) / len(dts)
        std = math.sqrt(sum((d - mean) ** 2 for d in dts) / len(dts))
        return {"rate_hz": (1.0 / mean) if mean > 0 else 0.0, "min_s": min(dts), "max_s": max(dts), "std_s": std,
                "window": len(s)}


class RateMeter:
    """Counts messages per key from raw subscriptions; ``schema`` from the envelope (cheap peek)."""

    def __init__(self, window: int = 1000) -> None:
        self.window = window
        self.lock = threading.Lock()
        self.keys: dict[str, KeyRate] = defaultdict(KeyRate)
        self.t0 = time.monotonic()

    def on_raw(self, key: str, payload: bytes) -> None:
        t = time.monotonic()
        schema = peek_schema(payload)
        with self.lock:
            self.keys[key].add(t, schema, len(payload), self.window)

    def snapshot(self) -> dict[str, dict[str, Any]]:
        with self.lock:
            return {k: {"schema": v.schema, "count": v.count, "bytes": v.bytes, **v.stats()} for k, v in sorted(self.keys.items())}


def peek_schema(payload: bytes) -> str:
    """The envelope's schema name without unpacking the (possibly camera-sized) body."""
    import msgpack

    try:
        up = msgpack.Unpacker(raw=False, max_buffer_size=len(payload) + 1)
        up.feed(payload)
        n = up.read_map_header()
        for _ in range(n):
            k = up.unpack()
            if k == "schema":
                v = up.unpack()
                return v if isinstance(v, str) else "?"
            up.skip()
    except Exception:  # noqa: BLE001 - not a flexcell envelope
        return "?"
    return "?"


def subscribe_all(bus: Any, exprs: list[str], callback: Callable[[str, bytes], None]) -> list[Any]:
    return [bus.subscribe_raw(e, callback) for e in exprs]

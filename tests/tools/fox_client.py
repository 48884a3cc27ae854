"""A minimal Foxglove WebSocket client (protocol foxglove.websocket.v1) with plain `websockets`: no
foxglove import, the way a third-party viewer talks to the bridge."""

from __future__ import annotations

import asyncio
import json
import struct
import time
from dataclasses import dataclass, field
from typing import Any

import websockets

SUBPROTOCOL = "foxglove.websocket.v1"


@dataclass
class Session:
    server_info: dict[str, Any] | None = None
    channels: dict[str, dict[str, Any]] = field(default_factory=dict)  # topic -> advertised channel
    messages: dict[str, list[tuple[int, bytes]]] = field(default_factory=dict)  # topic -> [(log_time, payload)]
    other_ops: list[str] = field(default_factory=list)


async def _run(url: str, subscribe: list[str] | None, wait_topics: list[str], seconds: float,
               advertise_timeout: float) -> Session:
    s = Session()
    sub_ids: dict[int, str] = {}
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None) as ws:
        if ws.subprotocol != SUBPROTOCOL:
            raise AssertionError(f"server chose subprotocol {ws.subprotocol!r}")
        deadline = time.monotonic() + advertise_timeout
        subscribed = False
        end = None
        while True:
            now = time.monotonic()
            if end is not None and now >= end:
                break
            if end is None and now >= deadline:
                break
            timeout = (end if end is not None else deadline) - now
            try:
                raw = await asyncio.wait_for(ws.recv(), timeout=max(timeout, 0.01))
            except TimeoutError:
                continue
            if isinstance(raw, str):
                msg = json.loads(raw)
                op = msg.get("op")
                if op == "serverInfo":
                    s.server_info = msg
                elif op == "advertise":
                    for ch in msg["channels"]:
                        s.channels[ch["topic"]] = ch
                elif op == "unadvertise":
                    for cid in msg.get("channelIds", []):
                        for t, ch in list(s.channels.items()):
                            if ch["id"] == cid:
                                del s.channels[t]
                else:
                    s.other_ops.append(op)
                if not subscribed and all(t in s.channels for t in wait_topics):
                    topics = list(s.channels) if subscribe is None else [t for t in subscribe if t in s.channels]
                    subs = []
                    for i, t in enumerate(topics, start=1):
                        sub_ids[i] = t
                        subs.append({"id": i, "channelId": s.channels[t]["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    subscribed = True
                    end = time.monotonic() + seconds
            else:
                if raw[0] == 0x01:  # message data: op u8, subscription u32, log time u64, payload
                    sid, t = struct.unpack_from("<IQ", raw, 1)
                    s.messages.setdefault(sub_ids.get(sid, f"?{sid}"), []).append((t, bytes(raw[13:])))
    return s


def watch(port: int, *, subscribe: list[str] | None = None, wait_topics: list[str] = (), seconds: float = 3.0,
          advertise_timeout: float = 20.0, host: str = "127.0.0.1") -> Session:
    """Connect, wait until ``wait_topics`` are advertised, subscribe to ``subscribe`` (None: all), and
    collect messages for ``seconds``."""
    return asyncio.run(_run(f"ws://{host}:{port}", subscribe, list(wait_topics), seconds, advertise_timeout))

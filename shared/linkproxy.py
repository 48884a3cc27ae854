"""A TCP proxy that delays every chunk it forwards by ``delay`` +- ``jitter`` (uniform), keeping order.

tc netem is not available on these machines, so a slow or jittery network link is put into a deployment
as a process (``kind = "linkproxy"``) between a host's processes and the router: the drivers process of
``deploy/sim-delayed.toml`` connects to the proxy, and the proxy to the router. TCP keeps the byte order,
so a chunk is never delivered before the one read ahead of it (a late chunk holds back the next ones, as a
real link's head-of-line blocking does).

Options (the process's table): ``listen = "127.0.0.1:7450"``, ``to = "127.0.0.1:7447"``,
``delay_ms = 10``, ``jitter_ms = 5``, ``seed = 0``. Also ``flexcell linkproxy --listen ... --to ...``.
"""

from __future__ import annotations

import asyncio
import random
import threading
import time
from dataclasses import dataclass, field
from typing import Self

from pydantic import BaseModel, Field, field_validator

from shared.errors import ConfigError


def _hostport(v: str) -> tuple[str, int]:
    host, _, port = v.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"expected host:port, got {v!r}")
    return host, int(port)


class LinkProxyOptions(BaseModel):
    """Options of a ``linkproxy`` process."""

    model_config = {"extra": "forbid"}
    listen: str = Field(description="host:port to accept connections on")
    to: str = Field(description="host:port to forward them to (the router)")
    delay_ms: float = Field(default=10.0, ge=0.0, le=10_000.0, description="mean one-way delay added")
    jitter_ms: float = Field(default=5.0, ge=0.0, le=10_000.0, description="spread of the delay")
    seed: int = Field(default=0, description="seed of the delay's randomness")

    @field_validator("listen", "to")
    @classmethod
    def _addr(cls, v: str) -> str:
        _hostport(v)
        return v


@dataclass
class LinkStats:
    chunks: int = 0
    bytes: int = 0
    connections: int = 0
    delays_ms: list[float] = field(default_factory=list)


class DelayProxy:
    """Runs an asyncio loop in a thread; ``with DelayProxy(...) as p:`` or start()/stop()."""

    def __init__(self, listen: str, to: str, delay_ms: float = 10.0, jitter_ms: float = 5.0, seed: int = 0) -> None:
        self.listen, self.to = _hostport(listen), _hostport(to)
        self.delay, self.jitter = delay_ms / 1e3, jitter_ms / 1e3
        self.rng = random.Random(seed)
        self.stats = LinkStats()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.base_events.Server | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._writers: set[asyncio.StreamWriter] = set()
        self._cut_until = 0.0

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="linkproxy", daemon=True)
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None:
            raise ConfigError(f"linkproxy: cannot listen on {self.listen[0]}:{self.listen[1]}: {self._error}")

    def stop(self) -> None:
        loop = self._loop
        if loop is not None and loop.is_running():
            loop.call_soon_threadsafe(loop.stop)
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            self._server = loop.run_until_complete(asyncio.start_server(self._client, *self.listen))
        except OSError as exc:
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            loop.run_forever()
        finally:
            self._server.close()
            pending = asyncio.all_tasks(loop)
            for t in pending:
                t.cancel()
            if pending:  # gather() of nothing asks for this thread's current loop, which it has none of
                loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            loop.run_until_complete(self._server.wait_closed())
            loop.close()

    def cut(self, seconds: float) -> None:
        """The cable pulled for ``seconds``: every open connection is closed now and new ones are refused
        (accepted and closed at once) until the time is up."""
        loop = self._loop
        if loop is None:
            raise ConfigError("linkproxy: cut() before start()")
        self._cut_until = time.monotonic() + seconds

        def close_all() -> None:
            for w in list(self._writers):
                w.transport.abort()  # a reset, not an orderly close: as the link going away looks to TCP

        loop.call_soon_threadsafe(close_all)

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if time.monotonic() < self._cut_until:
            writer.transport.abort()
            return
        try:
            up_r, up_w = await asyncio.open_connection(*self.to)
        except OSError:
            writer.close()
            return
        self.stats.connections += 1
        self._writers.update((writer, up_w))
        try:
            await asyncio.gather(self._pump(reader, up_w), self._pump(up_r, writer), return_exceptions=True)
        finally:
            self._writers.difference_update((writer, up_w))

    async def _pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()
        loop = asyncio.get_running_loop()

        async def deliver() -> None:
            while True:
                at, data = await queue.get()
                if not data:
                    break
                wait = at - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                writer.write(data)
                await writer.drain()

        task = asyncio.create_task(deliver())
        last = 0.0
        try:
            while True:
                data = await reader.read(65536)
                if not data:
                    break
                d = max(0.0, self.delay + self.rng.uniform(-self.jitter, self.jitter))
                at = max(last, loop.time() + d)  # in order: never before the chunk read ahead of it
                last = at
                self.stats.chunks += 1
                self.stats.bytes += len(data)
                if len(self.stats.delays_ms) < 100_000:
                    self.stats.delays_ms.append((at - loop.time()) * 1e3)
                queue.put_nowait((at, data))
        except (ConnectionError, OSError):
            pass
        finally:
            queue.put_nowait((0.0, b""))
            await asyncio.gather(task, return_exceptions=True)
            writer.close()


def run(ctx: object) -> None:
    """Process entry point (``kind = "linkproxy"``): forward until ``ctx.stop`` is set."""
    opts: LinkProxyOptions = ctx.options  # type: ignore[attr-defined]  # validated at load
    with DelayProxy(opts.listen, opts.to, opts.delay_ms, opts.jitter_ms, opts.seed) as p:
        ctx.log.info("linkproxy %s -> %s, delay %.1f +- %.1f ms", opts.listen, opts.to,  # type: ignore[attr-defined]
                     opts.delay_ms, opts.jitter_ms)
        t0 = time.monotonic()
        while not ctx.stop.wait(60.0):  # type: ignore[attr-defined]
            ctx.log.info("linkproxy: %d connections, %d chunks, %.1f MB in %.0f s",  # type: ignore[attr-defined]
                         p.stats.connections, p.stats.chunks, p.stats.bytes / 1e6, time.monotonic() - t0)


"""The one thin wrapper over zenoh-python 1.x that every flexcell process uses.

    with Bus.open(deployment.zenoh, cell="sim", process="learning") as bus:
        bus.publish(keys.model_events(bus.cell), ModelEvent(...))
        bus.subscribe(keys.arm_state(bus.cell), ArmState, on_state)
        bus.serve(keys.rpc(bus.cell, "learning", "fit"), FitRequest, fit)
        reply = bus.call(keys.rpc(bus.cell, "learning", "fit"), FitRequest(...), FitReply, timeout=30)

- Messages are :class:`shared.messages.Message` models encoded with msgpack.
- A payload that does not decode is counted (``bus.stats``), logged once per key, and dropped; a callback
  that raises is logged and counted too. Nothing raises into zenoh's threads.
- RPC handlers run on a small thread pool (not on zenoh's callback threads), so a long fit does not
  stall the process's subscriptions. A handler raising a FlexcellError sends an ``RpcError`` reply and
  ``call`` re-raises the same class on the caller side.
- Payloads of camera size go through zenoh's shared-memory transport when both ends are on one host
  (zenoh does this itself for payloads >= 3 KiB); ``publish`` hands zenoh the encoded buffer without a
  further copy.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, TypeVar

import zenoh

from shared.errors import ConfigError, DecodeError, FlexcellError, RemoteError, RpcTimeout, error_from_code
from shared.messages import Message, RpcError, keys
from shared.settings import ZenohConfig

log = logging.getLogger("flexcell.bus")

M = TypeVar("M", bound=Message)
R = TypeVar("R", bound=Message)


def zenoh_config(cfg: ZenohConfig, *, mode: str | None = None, listen: list[str] | None = None) -> zenoh.Config:
    """A zenoh.Config from our settings. Multicast scouting stays off unless the settings turn it on."""
    zc = zenoh.Config()
    mode = mode or cfg.mode
    zc.insert_json5("mode", json.dumps(mode))
    zc.insert_json5("scouting/multicast/enabled", json.dumps(bool(cfg.multicast_scouting)))
    connect = [] if mode == "router" and listen is not None else list(cfg.connect)
    if connect:
        zc.insert_json5("connect/endpoints", json.dumps(connect))
    lst = list(listen if listen is not None else cfg.listen)
    if lst:
        zc.insert_json5("listen/endpoints", json.dumps(lst))
    if mode == "router":
        # a router with no peers to scout should not try to gossip to the multicast group either
        zc.insert_json5("scouting/gossip/enabled", "true")
    return zc


@dataclass
class BusStats:
    received: Counter[str] = field(default_factory=Counter)
    dropped: Counter[str] = field(default_factory=Counter)
    callback_errors: Counter[str] = field(default_factory=Counter)
    published: Counter[str] = field(default_factory=Counter)
    rpc_served: Counter[str] = field(default_factory=Counter)
    rpc_errors: Counter[str] = field(default_factory=Counter)


class Subscription:
    def __init__(self, bus: "Bus", key: str, sub: Any) -> None:
        self.bus, self.key, self._sub = bus, key, sub

    def close(self) -> None:
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:  # noqa: BLE001 - session may already be closed
                pass
            self._sub = None


class Bus:
    """An open zenoh session bound to one cell and one process name."""

    def __init__(self, session: zenoh.Session, cell: str, process: str, *, rpc_workers: int = 4) -> None:
        self.session = session
        self.cell = cell
        self.process = process
        self.stats = BusStats()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._seq: Counter[str] = Counter()
        self._warned: set[str] = set()
        self._lock = threading.Lock()
        self._entities: list[Any] = []
        self._pool = ThreadPoolExecutor(max_workers=rpc_workers, thread_name_prefix=f"rpc-{process}")
        self._token: zenoh.LivelinessToken | None = None
        self._closed = False

    # ------------------------------------------------------------------ lifecycle

    @classmethod
    def open(
        cls,
        cfg: ZenohConfig,
        *,
        cell: str,
        process: str,
        alive: bool = True,
        mode: str | None = None,
        listen: list[str] | None = None,
        timeout: float | None = None,
    ) -> "Bus":
        """Open a session, retrying until the router answers or ``timeout`` (default cfg.timeout_s)."""
        zc = zenoh_config(cfg, mode=mode, listen=listen)
        deadline = time.monotonic() + (cfg.timeout_s if timeout is None else timeout)
        last: Exception | None = None
        while True:
            try:
                session = zenoh.open(zc)
                break
            except zenoh.ZError as exc:
                last = exc
                if time.monotonic() > deadline:
                    where = listen if (mode or cfg.mode) == "router" else cfg.connect
                    raise ConfigError(
                        f"could not open a zenoh {(mode or cfg.mode)} session on {where}: {exc}. "
                        "Is `flexcell router` running there (or is the port taken)?"
                    ) from last
                time.sleep(0.2)
        bus = cls(session, cell, process)
        if alive:
            bus._token = session.liveliness().declare_token(keys.alive(cell, process))
        return bus

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._pool.shutdown(wait=False, cancel_futures=True)
        for ent in [*self._entities, *self._publishers.values()]:
            try:
                ent.undeclare()
            except Exception:  # noqa: BLE001
                pass
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:  # noqa: BLE001
                pass
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass

    @property
    def closed(self) -> bool:
        return self._closed

    # ------------------------------------------------------------------ pub/sub

    def _publisher(self, key: str, reliable: bool) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            with self._lock:
                pub = self._publishers.get(key)
                if pub is None:
                    cc = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
                    pub = self.session.declare_publisher(key, congestion_control=cc)
                    self._publishers[key] = pub
        return pub

    def publish(self, key: str, msg: Message, *, reliable: bool = True) -> None:
        """Publish ``msg`` on ``key``; its ``seq`` becomes this publisher's next number on that key."""
        self._seq[key] += 1
        msg.seq = self._seq[key]
        self._publisher(key, reliable).put(msg.encode())
        self.stats.published[key] += 1

    def has_subscribers(self, key: str, *, reliable: bool = True) -> bool:
        """Whether any subscriber matches ``key`` now (zenoh's matching status), e.g. to render a camera
        only while someone watches it."""
        return bool(self._publisher(key, reliable).matching_status.matching)

    def publish_raw(self, key: str, payload: bytes, *, reliable: bool = True) -> None:
        self._publisher(key, reliable).put(payload)

    def _bad_payload(self, key: str, err: Exception) -> None:
        self.stats.dropped[key] += 1
        if key not in self._warned:
            self._warned.add(key)
            log.warning("dropping malformed payload on %s: %s (further ones on this key are counted only)", key, err)

    def subscribe(self, key: str, msg_type: type[M], callback: Callable[[M], None]) -> Subscription:
        """Call ``callback(msg)`` for every message of ``msg_type`` on ``key`` (a key expression)."""

        def on_sample(sample: zenoh.Sample) -> None:
            k = str(sample.key_expr)
            try:
                msg = msg_type.decode(sample.payload.to_bytes(), expected=msg_type)
            except DecodeError as exc:
                self._bad_payload(k, exc)
                return
            except Exception as exc:  # noqa: BLE001 - never raise into zenoh
                self._bad_payload(k, exc)
                return
            self.stats.received[k] += 1
            try:
                callback(msg)
            except Exception:  # noqa: BLE001
                self.stats.callback_errors[k] += 1
                log.exception("subscriber callback for %s failed", k)

        sub = self.session.declare_subscriber(key, on_sample)
        self._entities.append(sub)
        return Subscription(self, key, sub)

    def subscribe_raw(self, key: str, callback: Callable[[str, bytes], None]) -> Subscription:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:  # noqa: BLE001
                self.stats.callback_errors[str(sample.key_expr)] += 1
                log.exception("raw subscriber callback for %s failed", sample.key_expr)

        sub = self.session.declare_subscriber(key, on_sample)
        self._entities.append(sub)
        return Subscription(self, key, sub)

    # ------------------------------------------------------------------ RPC

    def serve(self, key: str, request_type: type[M], handler: Callable[[M], Message]) -> None:
        """Answer queries on ``key``: decode a ``request_type``, run ``handler`` on the pool, reply."""

        def work(query: zenoh.Query) -> None:
            try:
                payload = query.payload
                if payload is None:
                    raise DecodeError(f"expected a {request_type.schema_name} request payload, got none")
                req = request_type.decode(payload.to_bytes(), expected=request_type)
                reply = handler(req)
                if not isinstance(reply, Message):
                    raise TypeError(f"handler for {key} returned {type(reply).__name__}, expected a Message")
                query.reply(key, reply.encode())
                self.stats.rpc_served[key] += 1
            except FlexcellError as exc:
                self.stats.rpc_errors[key] += 1
                if isinstance(exc, DecodeError):
                    self._bad_payload(key, exc)
                details = {k: v for k, v in exc.details.items() if isinstance(v, (str, int, float, bool, list))}
                query.reply_err(RpcError(code=exc.code, message=exc.message, details=details).encode())
            except Exception as exc:  # noqa: BLE001
                self.stats.rpc_errors[key] += 1
                log.exception("RPC handler for %s failed", key)
                query.reply_err(RpcError(code=RemoteError.code, message=f"{type(exc).__name__}: {exc}").encode())
            finally:
                query.drop()

        def on_query(query: zenoh.Query) -> None:
            try:
                self._pool.submit(work, query)
            except RuntimeError:  # pool shut down: we are closing
                pass

        qbl = self.session.declare_queryable(key, on_query)
        self._entities.append(qbl)

    def serve_methods(self, service: str, methods: dict[str, tuple[type[Message], type[Message]]],
                      handlers: object) -> None:
        """Serve every ``method -> (Request, Reply)`` of a service's API table on
        ``keys.rpc(cell, service, method)``; the handler is ``handlers[method]`` for a mapping, else the
        attribute of that name."""
        for method, (req_type, _reply) in methods.items():
            handler = handlers[method] if isinstance(handlers, dict) else getattr(handlers, method)
            self.serve(keys.rpc(self.cell, service, method), req_type, handler)

    def call(self, key: str, request: Message, reply_type: type[R], timeout: float = 5.0) -> R:
        """Send ``request`` to the queryable on ``key`` and return its typed reply (or raise its error)."""
        replies = self.session.get(key, payload=request.encode(), timeout=timeout,
                                   target=zenoh.QueryTarget.BEST_MATCHING)
        t0 = time.monotonic()
        for reply in replies:
            if reply.ok is not None:
                return reply_type.decode(reply.ok.payload.to_bytes(), expected=reply_type)
            err = reply.err
            raw = err.payload.to_bytes() if err is not None else b""
            if raw == b"Timeout":  # zenoh's own reply when the query's timeout expires
                raise RpcTimeout(f"no reply from {key} within {timeout:.1f} s", key=key)
            try:
                e = RpcError.decode(raw, expected=RpcError)
            except DecodeError:
                raise RemoteError(f"{key} replied with an error that is not an RpcError: {raw[:200]!r}") from None
            raise error_from_code(e.code, e.message, e.details)
        waited = time.monotonic() - t0
        if waited < timeout * 0.5:
            raise RpcTimeout(f"no service answers {key} (nothing is serving it; is the process running? "
                             "see `flexcell status`)", key=key)
        raise RpcTimeout(f"no reply from {key} within {timeout:.1f} s", key=key)

    # ------------------------------------------------------------------ presence

    def alive(self, timeout: float = 1.0) -> list[str]:
        """Names of the processes of this cell whose liveliness tokens are visible now."""
        prefix = keys.alive(self.cell, "x")[:-1]
        out = []
        for reply in self.session.liveliness().get(keys.alive_all(self.cell), timeout=timeout):
            if reply.ok is not None:
                k = str(reply.ok.key_expr)
                out.append(k[len(prefix):] if k.startswith(prefix) else k)
        return sorted(set(out))

    def watch_alive(self, callback: Callable[[str, bool], None]) -> None:
        """``callback(process, is_alive)`` on every appearance/disappearance (current ones first)."""
        prefix = keys.alive(self.cell, "x")[:-1]

        def on_sample(sample: zenoh.Sample) -> None:
            name = str(sample.key_expr)[len(prefix):]
            try:
                callback(name, sample.kind == zenoh.SampleKind.PUT)
            except Exception:  # noqa: BLE001
                log.exception("liveliness callback failed")

        sub = self.session.liveliness().declare_subscriber(keys.alive_all(self.cell), on_sample, history=True)
        self._entities.append(sub)

    def wait_for(self, processes: list[str], timeout: float = 30.0) -> list[str]:
        """Wait until all ``processes`` are alive; return those still missing at the timeout."""
        deadline = time.monotonic() + timeout
        missing = list(processes)
        while missing and time.monotonic() < deadline:
            live = set(self.alive(timeout=0.5))
            missing = [p for p in processes if p not in live]
            if missing:
                time.sleep(0.2)
        return missing

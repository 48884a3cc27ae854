"""The delaying TCP proxy that stands in for tc netem: delay +- jitter on every chunk, bytes in order."""

from __future__ import annotations

import socket
import statistics
import threading
import time

import pytest

from shared.errors import ConfigError
from shared.linkproxy import DelayProxy, LinkProxyOptions
from shared.testing_bus import free_port


def _echo_server(port: int, stop: threading.Event) -> threading.Thread:
    srv = socket.create_server(("127.0.0.1", port))
    srv.settimeout(0.2)

    def serve() -> None:
        conns = []
        while not stop.is_set():
            try:
                c, _ = srv.accept()
            except TimeoutError:
                continue
            conns.append(c)
            threading.Thread(target=lambda c=c: _echo(c), daemon=True).start()
        srv.close()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    return th


def _echo(c: socket.socket) -> None:
    with c:
        while data := c.recv(65536):
            c.sendall(data)


def test_every_chunk_is_delayed_and_order_is_kept() -> None:
    up, mid = free_port(), free_port()
    stop = threading.Event()
    _echo_server(up, stop)
    try:
        with DelayProxy(f"127.0.0.1:{mid}", f"127.0.0.1:{up}", delay_ms=10.0, jitter_ms=5.0, seed=1) as proxy:
            s = socket.create_connection(("127.0.0.1", mid))
            rtts, got = [], b""
            for i in range(40):
                msg = f"{i:04d}".encode()
                t0 = time.perf_counter()
                s.sendall(msg)
                while len(got) < 4 * (i + 1):
                    got += s.recv(64)
                rtts.append((time.perf_counter() - t0) * 1e3)
            s.close()
            assert got == b"".join(f"{i:04d}".encode() for i in range(40))
            # two one-way delays of 10 +- 5 ms each
            assert 14.0 < statistics.median(rtts) < 45.0, rtts
            assert min(rtts) >= 9.5
            d = proxy.stats.delays_ms
            assert len(d) >= 80 and 4.9 <= min(d) and max(d) <= 15.1 + 5.0
    finally:
        stop.set()


def test_a_cut_resets_the_connections_and_refuses_new_ones_until_it_is_over() -> None:
    """The cable pulled for a while: an open connection is reset at once, a new one is closed while the cut
    lasts, and after it a connection goes through again."""
    up, mid = free_port(), free_port()
    stop = threading.Event()
    _echo_server(up, stop)
    try:
        with DelayProxy(f"127.0.0.1:{mid}", f"127.0.0.1:{up}", delay_ms=0.0, jitter_ms=0.0) as proxy:
            s = socket.create_connection(("127.0.0.1", mid))
            s.sendall(b"ping")
            assert s.recv(4) == b"ping"
            t0 = time.monotonic()
            proxy.cut(1.0)
            s.settimeout(2.0)
            with pytest.raises((ConnectionError, OSError)):
                while s.recv(64):
                    pass
                raise ConnectionResetError("closed")  # an orderly close counts as the link gone too
            assert time.monotonic() - t0 < 0.5
            r = socket.create_connection(("127.0.0.1", mid))
            r.settimeout(2.0)
            assert r.recv(64) == b"", "a connection during the cut is closed at once"
            time.sleep(max(0.0, 1.1 - (time.monotonic() - t0)))
            a = socket.create_connection(("127.0.0.1", mid))
            a.sendall(b"back")
            assert a.recv(4) == b"back"
            a.close()
    finally:
        stop.set()


def test_bad_options_say_what_is_expected() -> None:
    with pytest.raises(ValueError, match="expected host:port"):
        LinkProxyOptions(listen="nowhere", to="127.0.0.1:7447")
    port = free_port()
    blocker = socket.create_server(("127.0.0.1", port))
    try:
        with pytest.raises(ConfigError, match="cannot listen on 127.0.0.1"):
            DelayProxy(f"127.0.0.1:{port}", "127.0.0.1:1").start()
    finally:
        blocker.close()

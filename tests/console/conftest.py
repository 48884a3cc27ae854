"""Fixtures of the console tests: real processes (router, scheduler, console) and headless chromium."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from shared import testing_bus

CHROMIUM = os.environ.get("FLEXCELL_CHROMIUM", "/usr/bin/chromium")
USERS = Path(__file__).resolve().parents[2] / "services" / "console" / "sim_users.toml"  # viewer/viewer, operator/operator


@dataclass
class Console:
    url: str
    deploy: Path
    cell: str
    tmp: Path


def http_up(url: str) -> bool:
    import ssl
    import urllib.error
    import urllib.request

    unverified = ssl._create_unverified_context()  # a test's self-signed certificate
    try:
        with urllib.request.urlopen(url + "/api/me", timeout=1.0, context=unverified):
            return True
    except urllib.error.HTTPError as exc:
        return exc.code == 401  # up, and asking for a login
    except OSError:
        return False


@contextmanager
def console_processes(tmp: Path, processes: list[dict[str, Any]], *, cell: str, devices: dict[str, str] | None = None,
                      console_options: dict[str, Any] | None = None, scheme: str = "http") -> Iterator[Console]:
    """Router + the given processes + a console on a free port, each a real OS process."""
    port, http = testing_bus.free_port(), testing_bus.free_port()
    procs_cfg = [*processes, {"name": "console", "kind": "console", "port": http, "users": str(USERS),
                              **(console_options or {})}]
    dep = testing_bus.write_deployment(tmp / "deploy.toml", port, procs_cfg, cell=cell, devices=devices, data_dir=tmp / "data")
    url = f"{scheme}://127.0.0.1:{http}"
    with testing_bus.router_process(port):
        procs = [testing_bus.start_process(dep, p["name"], env={"OMP_NUM_THREADS": "1"}) for p in procs_cfg]
        try:
            assert testing_bus.wait_until(lambda: http_up(url), 40, 0.2), (tmp / "console.log").read_text()
            yield Console(url=url, deploy=dep, cell=cell, tmp=tmp)
        finally:
            for p in reversed(procs):
                testing_bus.stop_process(p, timeout=8.0)


@pytest.fixture(scope="module")
def browser():
    # per module: Playwright's sync API runs an event loop in the main thread while it is open, and later
    # tests of the session (the Foxglove client) start their own with asyncio.run
    pw_api = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no chromium at {CHROMIUM} (apt-get install -y chromium)")
    with pw_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--no-sandbox"])
        yield b
        b.close()


def login(browser: Any, url: str, user: str, password: str | None = None) -> Any:
    """A fresh browser context (its own cookies) logged in as ``user``; returns the page."""
    ctx = browser.new_context(viewport={"width": 1400, "height": 900}, ignore_https_errors=True)
    page = ctx.new_page()
    page.goto(url + "/")
    page.fill("#login-user", user)
    page.fill("#login-password", password if password is not None else user)
    page.click("#login-submit")
    page.wait_for_selector("#app:not([hidden])", timeout=10000)
    page.wait_for_selector("#conn.live", timeout=10000)
    return page

"""The console process (``kind = "console"``): a web server for the operator, a client of the bus.

Options (the process's table in the deployment file):

- ``host`` (default ``127.0.0.1``), ``port`` (default 8080): where the web server listens;
- ``users``: the users file (scrypt hashes, see services/console/auth.py); relative paths are resolved
  like ``cell.data_dir`` (from the repository root for a file in deploy/);
- ``tls_cert``, ``tls_key``: PEM files; with both the console serves HTTPS only and its cookie is Secure;
- ``session_hours`` (12), ``camera_width`` (320 px, the JPEG width sent to browsers).
"""

from __future__ import annotations

import threading
from pathlib import Path

from pydantic import ValidationError

from services.console.kind import ConsoleOptions
from shared.errors import ConfigError
from shared.processes import ProcessContext


def parse_options(name: str, raw: dict | ConsoleOptions) -> ConsoleOptions:
    if isinstance(raw, ConsoleOptions):
        return raw  # validated when the deployment was loaded
    try:
        return ConsoleOptions.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err["loc"]) or "<options>"
        raise ConfigError(f"process {name!r} (console): {loc}: {err['msg'].removeprefix('Value error, ')}") from None


def resolve_path(ctx: ProcessContext, value: str) -> Path:
    """A relative path as the deployment's data_dir is resolved: from the repository root for a file in
    deploy/, else from the deployment file's folder."""
    p = Path(value)
    src = ctx.deployment.source
    if p.is_absolute() or src is None:
        return p
    base = src.parent.parent if src.parent.name == "deploy" else src.parent
    return (base / p).resolve()


def build(ctx: ProcessContext):
    """The hub (bus side) and the web app of this process, not yet serving."""
    from services.console.app import make_app
    from services.console.auth import Sessions, load_users
    from services.console.hub import Hub

    opts = parse_options(ctx.process.name, ctx.options)
    users = load_users(resolve_path(ctx, opts.users))
    cameras = sorted(k.removeprefix("camera_") for k in ctx.deployment.devices if k.startswith("camera_"))
    assert ctx.bus is not None
    hub = Hub(ctx.bus, data_dir=ctx.data_dir, cameras=cameras)
    hub.start()
    app = make_app(hub, Sessions(users, opts.session_hours * 3600.0), secure_cookie=opts.tls_cert is not None,
                   camera_width=opts.camera_width, deployment_name=str(ctx.deployment.source or ""))
    return opts, hub, app


def run(ctx: ProcessContext) -> None:
    try:
        import fastapi  # noqa: F401
        import sse_starlette  # noqa: F401
        import uvicorn
    except ModuleNotFoundError as exc:
        raise ConfigError(f"the console needs fastapi, uvicorn and sse-starlette ({exc}); "
                          "`pip install -e .` installs them") from None

    if ctx.bus is None:
        raise RuntimeError("the console process needs a bus")
    ctx.cell_description  # noqa: B018 - read once: the reports' coils per stator are this deployment's motors
    opts, _hub, app = build(ctx)
    ssl = {}
    if opts.tls_cert and opts.tls_key:
        cert, key = resolve_path(ctx, opts.tls_cert), resolve_path(ctx, opts.tls_key)
        for p in (cert, key):
            if not p.is_file():
                raise ConfigError(f"process {ctx.process.name!r} (console): TLS file {p} does not exist")
        ssl = {"ssl_certfile": str(cert), "ssl_keyfile": str(key)}
    config = uvicorn.Config(app, host=opts.host, port=opts.port, log_level="warning", access_log=False,
                            loop="asyncio", http="h11", ws="none", lifespan="on", **ssl)
    server = uvicorn.Server(config)
    # uvicorn runs on its own thread (it installs no signal handlers there); ctx.stop ends it
    th = threading.Thread(target=server.run, name="console-http", daemon=True)
    th.start()
    scheme = "https" if ssl else "http"
    ctx.log.info("console: %s://%s:%d/ (users from %s)", scheme, opts.host, opts.port, opts.users)
    while not ctx.stop.wait(0.5):
        if not th.is_alive():
            raise ConfigError(f"the console's web server stopped (is {opts.host}:{opts.port} taken?)")
    server.should_exit = True
    th.join(timeout=5.0)

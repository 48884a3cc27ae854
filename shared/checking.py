"""`flexcell check DEPLOY [--host NAME]`: validate a deployment file and say what each host would run."""

from __future__ import annotations

import os
from typing import Any

from shared.launcher import pick_host
from shared.processes import get_kind
from shared.settings import Deployment, ProcessConfig, load_deployment


def _endpoints(dep: Deployment, p: ProcessConfig) -> list[str]:
    kind = get_kind(p.kind)
    opts = p.options
    out: list[str] = []
    if p.kind == "router":
        out += [f"listens {e}" for e in (opts.listen or dep.router.listen)]
    elif not kind.needs_bus and hasattr(opts, "listen") and hasattr(opts, "to"):
        out.append(f"listens {opts.listen} -> {opts.to}")  # a proxy in front of another endpoint
    if kind.needs_bus:
        out += [f"connects {e}" for e in dep.zenoh.connect]
    if hasattr(opts, "host") and hasattr(opts, "port"):  # a server of its own (console, Foxglove)
        out.append(f"serves {opts.host}:{opts.port}")
    return out


def _devices(dep: Deployment, p: ProcessConfig) -> dict[str, str]:
    if not hasattr(p.options, "devices"):  # a process that serves devices (drivers)
        return {}
    names = p.options.devices
    return {n: dep.devices[n] for n in (names if names is not None else dep.devices)}


def plan(path: str | os.PathLike[str], host: str | None = None) -> list[dict[str, Any]]:
    """One row per process (of ``host``, or of every host): everything checked, device options included."""
    dep = load_deployment(path)
    dep.check(deep=True)
    if host is not None:
        pick_host(dep, host)
    rows = []
    for p in sorted(dep.processes_for(host), key=lambda p: p.host):
        role = get_kind(p.kind).role or p.kind
        rows.append({"host": p.host, "process": p.name, "kind": p.kind,
                     "identity": f"{dep.identity_of(p.name)} ({role})" if dep.security.tls else "-",
                     "endpoints": _endpoints(dep, p), "devices": _devices(dep, p), "restart": p.restart})
    return rows

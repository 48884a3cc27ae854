"""Roles and the router's access-control list, generated from the deployment.

Each process kind (and each client role) declares here, in one table, what it publishes, what it
subscribes to, which RPCs it serves and which it calls (:data:`ROLES`). Every key expression comes from
``shared.messages.keys``. :func:`access_control` turns the grants of every identity of a deployment into
zenoh's ``access_control`` section (subjects matched by certificate common name; ``default_permission:
"deny"``), which the router loads; :class:`shared.bus.Bus` checks its own calls against the same table so
that a denied key fails at once with the identity and the endpoint named.

How zenoh applies it (measured on eclipse-zenoh 1.10, see tests/backbone/test_security.py): the router
checks each message where it enters (``ingress``, from the sender's link) and where it leaves
(``egress``, to the receiver's link). A put reaches a subscriber only if the publisher may put it and the
subscriber may receive it; a query reaches a queryable only if the caller may send it and the server
may receive it. So a grant below becomes rules on both flows.

Safety invariants, checked on every generated list (:func:`check_invariants`): only the vision role
publishes ``vision/safety``; only the operator and scheduler roles call a reset (``*/rpc/reset$*`` and
``vision/rpc/resume_safety``); only the driver role serves device RPCs or publishes ``arm/servo``'s
consumer streams.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pydantic import BaseModel, Field

from shared.errors import ConfigError
from shared.messages import keys


class Grants(BaseModel):
    """What one identity may do on the bus; key expressions with the cell filled in."""

    publish: list[str] = Field(default_factory=list)
    subscribe: list[str] = Field(default_factory=list)
    serve: list[str] = Field(default_factory=list)
    call: list[str] = Field(default_factory=list)
    liveliness: list[str] = Field(default_factory=list, description="liveliness tokens it may declare")
    watch_liveliness: list[str] = Field(default_factory=list, description="liveliness keys it may read")

    def allows(self, what: str, key: str) -> bool:
        """Whether ``key`` (a concrete key or a pattern) lies wholly inside one of the ``what`` grants."""
        import zenoh

        k = zenoh.KeyExpr(key)
        return any(zenoh.KeyExpr(g).includes(k) for g in getattr(self, what))


@dataclass
class RoleContext:
    """What a role's grants may depend on: the cell, the identity's process (its options, its devices)."""

    cell: str
    identity: str
    process: str | None = None
    options: dict[str, Any] = field(default_factory=dict)
    devices: dict[str, str] = field(default_factory=dict)  # device name -> address (a drivers process)


# ------------------------------------------------------------------------------------ the roles

# streams a device may publish under its own name (``keys.topic(cell, <device>, <stream>)``): never
# ``servo``, the arm's command stream, which it consumes. Cameras publish under ``camera_<camera name>``
# (the backend's name, not necessarily the device's), so the driver role gets the camera pattern.
_DEVICE_STREAMS = ("state", "wrench", "reading", "trajectory/feedback", "trajectory/result")
# the arm driver's trajectory goals, which planning's execute forwards (its controller runs in the driver)
_GOAL_CALLS = ("follow_trajectory", "trajectory_result", "pause_trajectory", "resume_trajectory", "cancel_trajectory")


def _reset_calls(cell: str) -> list[str]:
    """The RPCs that clear a safety stop: only an operator (or the scheduler acting for one) calls them."""
    return [keys.rpc_pattern(cell, "*", "reset$*"), keys.rpc(cell, "vision", "resume_safety")]


def _own(ctx: RoleContext) -> list[str]:
    return [keys.alive(ctx.cell, ctx.process or ctx.identity)]


def _driver(ctx: RoleContext) -> Grants:
    devs = list(ctx.options.get("devices") or ctx.devices)
    g = Grants(subscribe=[keys.safety(ctx.cell)], liveliness=_own(ctx),
               publish=[keys.topic_pattern(ctx.cell, "camera_$*", "rgb"), keys.topic_pattern(ctx.cell, "camera_$*", "depth")])
    for d in devs:
        g.serve.append(keys.rpc_pattern(ctx.cell, d, "*"))
        if d.startswith("camera"):
            continue
        g.publish += [keys.topic(ctx.cell, d, s) for s in _DEVICE_STREAMS]
        g.subscribe.append(keys.arm_servo(ctx.cell, d))  # only an arm's carries traffic; reading is harmless
    if any(ctx.devices.get(d, "").startswith("sim://") for d in devs):
        # the MuJoCo world's own RPCs, and its simulated operator (demonstrations, stator swaps)
        g.serve += [keys.rpc_pattern(ctx.cell, "sim", "*"), keys.rpc_pattern(ctx.cell, "operator", "*")]
    return g


def _learning(ctx: RoleContext) -> Grants:
    return Grants(serve=[keys.rpc_pattern(ctx.cell, "learning", "*")], publish=[keys.model_events(ctx.cell)],
                  liveliness=_own(ctx))


def _planning(ctx: RoleContext) -> Grants:
    return Grants(serve=[keys.rpc_pattern(ctx.cell, "planning", "*")],
                  publish=[keys.topic(ctx.cell, "planning", "progress")],
                  call=[keys.rpc(ctx.cell, "arm", m) for m in _GOAL_CALLS],
                  subscribe=[keys.arm_state(ctx.cell), keys.safety(ctx.cell)], liveliness=_own(ctx))


def _vision(ctx: RoleContext) -> Grants:
    # vision may stream servo targets (position-based visual servoing with the arm's lease); the driver
    # still refuses every target that does not carry the lease's token
    g = Grants(serve=[keys.rpc_pattern(ctx.cell, "vision", "*")], publish=[keys.safety(ctx.cell), keys.arm_servo(ctx.cell)],
               subscribe=[keys.topic_pattern(ctx.cell, "camera_$*", "rgb"), keys.topic_pattern(ctx.cell, "camera_$*", "depth"),
                          keys.arm_state(ctx.cell)], liveliness=_own(ctx))
    move = str(ctx.options.get("servo_move_rpc", "planning/move_camera"))
    if "/" in move:  # the RPC that moves the servoing camera (PBVS), named in the process's options
        service, method = move.split("/", 1)
        g.call.append(keys.rpc(ctx.cell, service, method))
    return g


def _quality(ctx: RoleContext) -> Grants:
    return Grants(serve=[keys.rpc_pattern(ctx.cell, "quality", "*")], publish=[keys.quality(ctx.cell)],
                  liveliness=_own(ctx))


def _scheduler(ctx: RoleContext) -> Grants:
    # job steps call any service or device by name (ctx.call(service, method)), send trajectory goals for
    # scripted motions and windings and record device streams; a resume resets the latched stops for the operator
    return Grants(serve=[keys.rpc_pattern(ctx.cell, "scheduler", "*")],
                  publish=[keys.job_events(ctx.cell)],
                  subscribe=[keys.everything(ctx.cell)], call=[keys.rpc_pattern(ctx.cell, "*", "*")],
                  liveliness=_own(ctx), watch_liveliness=[keys.alive_all(ctx.cell)])


def _operator(ctx: RoleContext) -> Grants:
    # a person at the cell: the job RPCs, the quality report, the simulated operator and the resets
    return Grants(call=[keys.rpc_pattern(ctx.cell, "scheduler", "*"), keys.rpc_pattern(ctx.cell, "quality", "*"),
                        keys.rpc_pattern(ctx.cell, "operator", "*"), *_reset_calls(ctx.cell)],
                  subscribe=[keys.everything(ctx.cell)], liveliness=_own(ctx),
                  watch_liveliness=[keys.alive_all(ctx.cell)])


def _dashboard(ctx: RoleContext) -> Grants:
    return Grants(subscribe=[keys.everything(ctx.cell)], watch_liveliness=[keys.alive_all(ctx.cell)])


def _launcher(ctx: RoleContext) -> Grants:
    return Grants(publish=[keys.process_status_all(ctx.cell)], liveliness=_own(ctx),
                  watch_liveliness=[keys.alive_all(ctx.cell)])


def _heartbeat(ctx: RoleContext) -> Grants:
    name = ctx.process or ctx.identity
    return Grants(serve=[keys.rpc_pattern(ctx.cell, name, "*")], publish=[keys.topic(ctx.cell, name, "ping")],
                  liveliness=_own(ctx))


def _router(ctx: RoleContext) -> Grants:
    return Grants()  # the router's own session is local to it: access control does not filter it


ROLES: dict[str, Callable[[RoleContext], Grants]] = {
    "router": _router,
    "driver": _driver,
    "learning": _learning,
    "planning": _planning,
    "vision": _vision,
    "quality": _quality,
    "scheduler": _scheduler,
    "operator": _operator,
    "dashboard": _dashboard,
    "launcher": _launcher,
    "heartbeat": _heartbeat,
}

ROLE_OF_KIND: dict[str, str] = {"drivers": "driver"}
"""A process kind's role (the kind's own name unless listed here)."""

ROLE_HELP: dict[str, str] = {
    "router": "the cell's router (its own session is not filtered)",
    "driver": "publishes device streams, serves <device>/rpc/* (and sim/*, operator/* in simulation), hears arm/servo and vision/safety",
    "learning": "serves learning/rpc/*, publishes learning/models",
    "planning": "serves planning/rpc/*, sends the arm's trajectory goals (arm/rpc/*_trajectory), hears arm/state and vision/safety",
    "vision": "serves vision/rpc/*, the only publisher of vision/safety, may stream arm/servo (with the arm's lease), hears camera frames and arm/state",
    "quality": "serves quality/rpc/*, publishes quality/verdicts",
    "scheduler": "serves scheduler/rpc/*, publishes scheduler/jobs, calls any RPC (trajectory goals, the resets for `job resume`), reads everything",
    "operator": "calls scheduler/rpc/*, quality/rpc/*, operator/rpc/* and the resets (*/rpc/reset*, vision/rpc/resume_safety); reads everything",
    "dashboard": "reads flexcell/<cell>/** and liveliness; no put, no query",
    "launcher": "publishes launcher/status/*",
    "heartbeat": "a test process: serves <name>/rpc/*, publishes <name>/ping",
}


def role_of_kind(kind: str) -> str:
    return ROLE_OF_KIND.get(kind, kind)


def grants(role: str, ctx: RoleContext) -> Grants:
    fn = ROLES.get(role)
    if fn is None:
        raise ConfigError(f"unknown role {role!r}: expected one of {sorted(ROLES)}")
    return fn(ctx)


# ------------------------------------------------------------------------------------ zenoh's ACL

# message kinds of zenoh's access control, per grant and flow (as the router sees them)
_RULES: dict[str, list[tuple[str, list[str]]]] = {
    # a publisher must also hear which subscribers match (egress declare_subscriber): zenoh's publishers
    # skip sending while they know of none (measured: without it only the first put got through), and
    # the drivers render a camera only while someone subscribes (matching status)
    "publish": [("ingress", ["put", "delete"]), ("egress", ["declare_subscriber"])],
    "subscribe": [("ingress", ["declare_subscriber"]), ("egress", ["put", "delete"])],
    "serve": [("ingress", ["declare_queryable", "reply"]), ("egress", ["query"])],
    "call": [("ingress", ["query"]), ("egress", ["reply", "declare_queryable"])],
    "liveliness": [("ingress", ["liveliness_token"])],
    "watch_liveliness": [("ingress", ["declare_liveliness_subscriber", "liveliness_query"]),
                         ("egress", ["liveliness_token", "reply"])],
}


def _intersects(a: str, b: str) -> bool:
    import zenoh

    return zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))


def check_invariants(cell: str, table: dict[str, tuple[str, Grants]]) -> None:
    """Refuse a list that would break a safety invariant (see the module docstring), naming the grant."""
    safety = keys.safety(cell)
    resets = _reset_calls(cell)
    for ident, (role, g) in table.items():
        if role != "vision" and any(_intersects(k, safety) for k in g.publish):
            raise ConfigError(f"identity {ident!r} (role {role}) would be allowed to publish {safety}: only the "
                              "vision role may")
        if role not in ("operator", "scheduler"):
            for k in g.call:
                hit = next((r for r in resets if _intersects(k, r)), None)
                if hit is not None:
                    raise ConfigError(f"identity {ident!r} (role {role}) would be allowed to call {k}, which "
                                      f"includes the reset {hit}: only the operator (and the scheduler) may")


def access_control(table: dict[str, tuple[str, Grants]]) -> dict[str, Any]:
    """zenoh's ``access_control`` section for ``{identity: (role, grants)}``: one subject per identity
    (its certificate's common name), its rules, default deny."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for ident, (_role, g) in sorted(table.items()):
        ids: list[str] = []
        for what, flows in _RULES.items():
            kes = sorted(set(getattr(g, what)))
            if not kes:
                continue
            for flow, messages in flows:
                rid = f"{ident}:{what}:{flow}"
                rules.append({"id": rid, "messages": messages, "flows": [flow], "permission": "allow",
                              "key_exprs": kes})
                ids.append(rid)
        if not ids:
            continue  # an identity with no grant is denied everything anyway
        subjects.append({"id": f"cn:{ident}", "cert_common_names": [ident]})
        policies.append({"id": f"policy:{ident}", "rules": ids, "subjects": [f"cn:{ident}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}

"""The job forms of the console, from the scheduler's own parameter models.

The browser gets each kind's fields (from the JSON Schema of the kind's parameter model, the scheduler's
``kinds`` RPC) and posts the values it collected; the scheduler's ``validate`` RPC parses them with the
model ``submit`` uses. A refusal names each bad field and nothing is submitted.
"""

from __future__ import annotations

from typing import Any

import services.scheduler.api as sched_api
from shared.errors import ValidationFailed

#: the kinds the console offers, in the order of the paper's production cases (``wait`` is the scheduler's
#: no-motion job for maintenance and deployment checks)
FORM_KINDS: tuple[str, ...] = ("winding_lab", "winding_industrial", "stator", "door_assembly", "changeover",
                               "teach", "wait")
MOTOR_FIELDS = {"motor", "frame", "from_motor", "to_motor"}


def _field(name: str, prop: dict[str, Any], required: bool, defs: dict[str, Any]) -> dict[str, Any]:
    """One form field: ``input`` is number, integer, text, bool, select, list (comma separated integers)
    or json (nested objects such as explicit coil parameters)."""
    options = [o for o in prop.get("anyOf", [prop]) if o.get("type") != "null"]
    nullable = len(options) < len(prop.get("anyOf", [prop]))
    t = options[0] if options else {}
    if "$ref" in t:
        t = {"type": "object", **defs.get(t["$ref"].rsplit("/", 1)[-1], {})}
    kind = t.get("type", "string")
    out: dict[str, Any] = {"name": name, "label": prop.get("title", name), "help": prop.get("description", ""),
                           "required": required, "nullable": nullable, "default": prop.get("default")}
    if "enum" in t:
        out.update(input="select", choices=list(t["enum"]))
    elif kind == "boolean":
        out["input"] = "bool"
    elif kind in ("integer", "number"):
        out["input"] = kind
        out["bounds"] = {k: t[k] for k in ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum") if k in t}
    elif kind == "array" and t.get("items", {}).get("type") == "integer":
        out["input"] = "list"
    elif kind in ("object", "array"):
        out["input"] = "json"
    else:
        out["input"] = "text"
        if name in MOTOR_FIELDS:
            out["suggest"] = list(_motor_names())
    return out


def _motor_names() -> list[str]:
    """Motor types of the cell description (deploy/cell.toml, Table 1 of the paper: M1..M5)."""
    from shared.cell import process_cell

    return list(process_cell().winding.motors)


def job_forms(hub: Any) -> list[dict[str, Any]]:
    """The forms of the kinds the console offers that the scheduler knows (``hub.job_kinds()``)."""
    kinds = hub.job_kinds()
    forms = []
    for kind in FORM_KINDS:
        if kind not in kinds:
            continue
        schema = kinds[kind]["params"]
        req = set(schema.get("required", []))
        defs = schema.get("$defs", {})
        fields = [_field(n, p, n in req, defs) for n, p in schema.get("properties", {}).items()]
        forms.append({"kind": kind, "description": kinds[kind]["description"], "fields": fields})
    return forms


def validate(hub: Any, kind: str, params: dict[str, Any]) -> dict[str, Any]:
    """The parameters as the scheduler will see them, or ValidationFailed (one line naming each bad field;
    unknown kinds too, with "did you mean"). Returned: the submitted fields only, so the scheduler applies
    its own defaults."""
    rep = hub.sched("validate", sched_api.ValidateRequest(kind=kind, params=params))
    if rep.kind != kind:
        raise ValidationFailed(f"the scheduler validated a {rep.kind} job, expected {kind}")
    return dict(rep.params)

"""The job forms of the console, from the scheduler's own parameter models.

The browser gets each kind's fields (from ``Job.Params``'s JSON Schema) and posts the values it collected;
the console parses them with the same pydantic model the scheduler validates with
(``services.scheduler.jobs.job_class(kind).validate``). A refusal names each bad field and nothing goes to
the scheduler.
"""

from __future__ import annotations

from typing import Any

from services.scheduler.jobs import JOB_KINDS, job_class
from services.scheduler.jobs.common import motor_names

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
            out["suggest"] = list(motor_names())
    return out


def job_forms() -> list[dict[str, Any]]:
    forms = []
    for kind in FORM_KINDS:
        if kind not in JOB_KINDS:
            continue
        cls = job_class(kind)
        schema = cls.Params.model_json_schema()
        req = set(schema.get("required", []))
        defs = schema.get("$defs", {})
        fields = [_field(n, p, n in req, defs) for n, p in schema.get("properties", {}).items()]
        forms.append({"kind": kind, "description": cls.description, "fields": fields})
    return forms


def validate(kind: str, params: dict[str, Any]) -> dict[str, Any]:
    """The parameters as the scheduler will see them, or ValidationFailed (one line naming each bad field).

    Unknown kinds raise ValidationFailed too ("did you mean"). Returned: the submitted fields only, so the
    scheduler applies its own defaults.
    """
    cls = job_class(kind)
    model = cls.validate(params)
    return model.model_dump(mode="json", exclude_unset=True)

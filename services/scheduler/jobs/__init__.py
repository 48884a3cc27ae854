"""The registry of job kinds: kind name -> "module:Class", imported on first use."""

from __future__ import annotations

import difflib
import importlib
from typing import TYPE_CHECKING

from shared.errors import ValidationFailed

if TYPE_CHECKING:
    from services.scheduler.jobs.base import Job

JOB_KINDS: dict[str, str] = {
    "teach": "services.scheduler.jobs.teach:TeachJob",
    "door_assembly": "services.scheduler.jobs.door_assembly:DoorAssemblyJob",
    "winding_lab": "services.scheduler.jobs.winding_lab:WindingLabJob",
    "winding_industrial": "services.scheduler.jobs.winding_industrial:WindingIndustrialJob",
    "stator": "services.scheduler.jobs.winding_industrial:StatorBatch",
    "changeover": "services.scheduler.jobs.changeover:ChangeoverJob",
    "wait": "services.scheduler.jobs.wait:WaitJob",
}


def job_class(kind: str) -> type[Job]:
    """The class of job ``kind``, or ValidationFailed listing the known kinds and the closest one."""
    target = JOB_KINDS.get(kind)
    if target is None:
        close = difflib.get_close_matches(kind, list(JOB_KINDS), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ValidationFailed(f"unknown job kind {kind!r}; expected one of {sorted(JOB_KINDS)}{hint}")
    module, _, cls_name = target.partition(":")
    cls = getattr(importlib.import_module(module), cls_name)
    return cls

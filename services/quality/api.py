"""RPC request/reply models of the quality service (``flexcell/<cell>/quality/rpc/<method>``).

Methods: ``inspect_coil``, ``inspect_assembly``, ``report`` (table :data:`RPC_METHODS`). Every verdict is
stored (SQLite under the data directory) and published as :class:`shared.messages.QualityVerdict` on
``keys.quality(cell)``.
"""

from __future__ import annotations

from typing import Any, ClassVar

from pydantic import Field

from services.quality.assembly import AssemblySpec, ScrewResult
from services.quality.coil import CoilSpec
from shared.messages import Message, NDArray


class InspectCoilRequest(Message):
    """A wound coil: its spec, the wound path (N x 3, coil-frame coordinates, m) and the tension trace."""

    schema_name: ClassVar[str] = "flexcell.quality.InspectCoilRequest"
    item_id: str = Field(min_length=1)
    batch: str | None = None
    spec: CoilSpec
    path: NDArray
    t: NDArray = Field(description="tension sample times [s]")
    tension: NDArray = Field(description="tension samples [N]")
    extra: dict[str, Any] = Field(default_factory=dict, description="stored with the verdict, e.g. cycle_s, motor")


class VerdictReply(Message):
    schema_name: ClassVar[str] = "flexcell.quality.VerdictReply"
    verdict_id: int
    item_id: str
    kind: str
    passed: bool
    reasons: list[str] = Field(default_factory=list)
    metrics: dict[str, float] = Field(default_factory=dict)


class InspectCoilReply(VerdictReply):
    schema_name: ClassVar[str] = "flexcell.quality.InspectCoilReply"


class InspectAssemblyRequest(Message):
    schema_name: ClassVar[str] = "flexcell.quality.InspectAssemblyRequest"
    item_id: str = Field(min_length=1)
    batch: str | None = None
    spec: AssemblySpec = Field(default_factory=AssemblySpec)
    pin_offsets_mm: list[float]
    screws: list[ScrewResult]
    extra: dict[str, Any] = Field(default_factory=dict)


class InspectAssemblyReply(VerdictReply):
    schema_name: ClassVar[str] = "flexcell.quality.InspectAssemblyReply"


class ReportRequest(Message):
    schema_name: ClassVar[str] = "flexcell.quality.ReportRequest"
    batch: str | None = Field(default=None, description="batch to report; None: every verdict stored")
    coils_per_stator: int = Field(gt=0, description="coils of one stator (the motor's number of poles)")
    overhead_s: float = Field(default=0.0, ge=0, description="cell time outside the coils' cycles (changeover...)")


class ReportReply(Message):
    schema_name: ClassVar[str] = "flexcell.quality.ReportReply"
    report: dict[str, Any]
    table3: list[list[str]] = Field(description="rows: metric, manufacturer, paper's cell, this run")


RPC_METHODS: dict[str, tuple[type[Message], type[Message]]] = {
    "inspect_coil": (InspectCoilRequest, InspectCoilReply),
    "inspect_assembly": (InspectAssemblyRequest, InspectAssemblyReply),
    "report": (ReportRequest, ReportReply),
}

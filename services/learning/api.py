"""RPC request/reply models of the learning service.

Keys: ``keys.rpc(cell, "learning", method)`` for the methods in :data:`RPC_METHODS`; model changes are
published as :class:`shared.messages.ModelEvent` on ``keys.model_events(cell)``. Errors come back as the
caller-side ``shared.errors`` classes: ``ValidationFailed`` (bad request), ``NotFound`` (unknown model or
demonstration), ``DecodeError`` (undecodable payload).
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

from pydantic import BaseModel, Field

from shared.messages import Message, NDArray


class ModelInfo(BaseModel):
    """What a model is, without its parameters."""

    model_id: str
    version: int = Field(ge=1, description="increases with every fit or update of this model_id")
    task: str
    n_components: int
    dims: list[str]
    inputs: list[str]
    outputs: list[str]
    n_samples: int
    n_trials: int
    subjects: list[str] = Field(default_factory=list)
    log_likelihood: float | None = None
    created_ns: int


class AddDemonstrationRequest(Message):
    """One recorded trial: ``data`` is (T, C) with columns ``channels``."""

    schema_name: ClassVar[str] = "flexcell.learning.AddDemonstrationRequest"
    task: str = Field(min_length=1, description="task the trial demonstrates, e.g. 'pick_and_insert'")
    subject: str = Field(min_length=1, description="who demonstrated it")
    channels: list[str]
    units: list[str] = Field(default_factory=list)
    rate_hz: float | None = Field(default=None, gt=0, description="sampling rate; None for unordered samples")
    data: NDArray
    meta: dict[str, Any] = Field(default_factory=dict)


class AddDemonstrationReply(Message):
    schema_name: ClassVar[str] = "flexcell.learning.AddDemonstrationReply"
    demo_id: int
    task: str
    n_samples: int
    n_task_demos: int = Field(description="demonstrations stored for this task, this one included")


class FitRequest(Message):
    """Fit ``model_id`` (default: the task name) from the stored demonstrations of ``task``."""

    schema_name: ClassVar[str] = "flexcell.learning.FitRequest"
    task: str
    model_id: str | None = None
    subjects: list[str] | None = Field(default=None, description="restrict to these subjects")
    n_components: int | None = Field(default=None, ge=1, description="None: choose K by the criterion")
    k_min: int = Field(default=1, ge=1)
    k_max: int = Field(default=15, ge=1)
    criterion: Literal["bic", "aic"] = "bic"
    preprocess: dict[str, Any] = Field(default_factory=dict, description="PreprocessConfig fields")
    inputs: list[str] | None = None
    outputs: list[str] | None = None
    cov_mode: Literal["paper", "linear", "total"] = "paper"
    seed: int = 0


class FitReply(Message):
    schema_name: ClassVar[str] = "flexcell.learning.FitReply"
    model: ModelInfo
    fit_s: float
    selection: dict[str, Any] = Field(default_factory=dict)


class UpdateRequest(Message):
    """Update ``model_id`` with demonstrations (default: the task's demonstrations it has not seen)."""

    schema_name: ClassVar[str] = "flexcell.learning.UpdateRequest"
    model_id: str
    demo_ids: list[int] | None = None
    method: Literal["auto", "generative", "direct"] = "auto"
    n: int | None = Field(default=None, ge=2, description="trials in the generative update set")
    seed: int = 0


class UpdateReply(Message):
    schema_name: ClassVar[str] = "flexcell.learning.UpdateReply"
    model: ModelInfo
    method: str
    alpha: float
    n1: int
    n2: int
    n_iter: int
    update_s: float


class PredictRequest(Message):
    """GMR query (Eq. 7-8): ``x`` is (M, n_in) or (n_in,) in recorded units."""

    schema_name: ClassVar[str] = "flexcell.learning.PredictRequest"
    model_id: str
    x: NDArray
    version: int | None = None
    inputs: list[str] | None = Field(default=None, description="override the model's input split")
    outputs: list[str] | None = None
    cov_mode: Literal["paper", "linear", "total"] | None = None
    return_cov: bool = True


class PredictReply(Message):
    schema_name: ClassVar[str] = "flexcell.learning.PredictReply"
    model_id: str
    version: int
    inputs: list[str]
    outputs: list[str]
    mean: NDArray
    cov: NDArray | None = None


class ListModelsRequest(Message):
    schema_name: ClassVar[str] = "flexcell.learning.ListModelsRequest"
    task: str | None = None


class ListModelsReply(Message):
    schema_name: ClassVar[str] = "flexcell.learning.ListModelsReply"
    models: list[ModelInfo]


class GetModelRequest(Message):
    schema_name: ClassVar[str] = "flexcell.learning.GetModelRequest"
    model_id: str
    version: int | None = None


class GetModelReply(Message):
    """The full model: mixture parameters plus the metadata of its file (see model_io.py)."""

    schema_name: ClassVar[str] = "flexcell.learning.GetModelReply"
    model: ModelInfo
    weights: NDArray
    means: NDArray
    covariances: NDArray
    meta: dict[str, Any] = Field(default_factory=dict)


class ReproduceRequest(Message):
    """How well a model reproduces one recorded trial: the trial preprocessed as the model's demonstrations
    were (the model's stored preprocessing: smoothing, still periods removed, resampled) and the model's
    GMR mean over normalised time on the same grid, compared channel by channel (Eq. 10 correlation)."""

    schema_name: ClassVar[str] = "flexcell.learning.ReproduceRequest"
    model_id: str
    version: int | None = None
    data: NDArray = Field(description="(n, c) the trial in recorded units, one column per channel")
    rate_hz: float = Field(gt=0, description="the trial's sampling rate")
    channels: list[str] = Field(min_length=1, description="the model outputs the trial's columns are")


class ReproduceReply(Message):
    schema_name: ClassVar[str] = "flexcell.learning.ReproduceReply"
    model_id: str
    version: int
    channels: list[str]
    trial: NDArray = Field(description="(T, c) the preprocessed trial")
    mean: NDArray = Field(description="(T, c) the model's GMR mean at the same normalised times")
    correlation: list[float] = Field(description="per channel, Eq. 10")
    correlation_weighted: float = Field(description="the channels' correlations weighted by each channel's variance "
                                        "in the trial (a channel that hardly moves is mostly noise)")


RPC_METHODS: dict[str, tuple[type[Message], type[Message]]] = {
    "add_demonstration": (AddDemonstrationRequest, AddDemonstrationReply),
    "fit": (FitRequest, FitReply),
    "update": (UpdateRequest, UpdateReply),
    "predict": (PredictRequest, PredictReply),
    "list_models": (ListModelsRequest, ListModelsReply),
    "get_model": (GetModelRequest, GetModelReply),
    "reproduce": (ReproduceRequest, ReproduceReply),
}

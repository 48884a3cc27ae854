"""What a job kind is: a pydantic parameter model, an ordered list of named steps, and optional expansion.

A step is a method ``step(ctx) -> dict`` taking a :class:`services.scheduler.context.JobContext`. It must
be safe to run again from the start after an interruption (the scheduler re-runs the step it was in when
it resumes a job); results of earlier steps are in ``ctx.results``. A step calls ``ctx.checkpoint()``
between motions so that a safety stop, a pause or a cancel takes effect between them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Generic, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from shared.errors import ValidationFailed

if TYPE_CHECKING:
    from services.scheduler.context import JobContext

StepFn = Callable[["JobContext"], dict[str, Any]]


class JobParams(BaseModel):
    """Base of every job's parameter model: unknown fields are refused."""

    model_config = ConfigDict(extra="forbid")


@dataclass(frozen=True)
class Step:
    """A named step. ``collaborative``: a person is expected in the danger zone during it (kinesthetic
    teaching with the arm in freedrive), so a safety stop does not pause the job while it runs; the
    arm driver still holds the arm in a protective stop for any commanded motion."""

    name: str
    fn: StepFn
    collaborative: bool = False


def format_validation(kind: str, exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "<params>"
        msg = err["msg"]
        msg = msg.removeprefix("Value error, ")
        got = err.get("input")
        got_s = "" if isinstance(got, dict) or err["type"] == "missing" else f" (got {got!r})"
        parts.append(f"{loc}: {msg}{got_s}")
    return f"bad parameters for a {kind} job: " + "; ".join(parts)


P = TypeVar("P", bound="JobParams")


class Job(Generic[P]):
    """Base class of a job kind. Subclasses (``class X(Job[XParams])``) set ``kind``, ``Params`` and
    implement :meth:`steps`; ``self.p`` is the job's parameters as their model."""

    kind: ClassVar[str] = "job"
    Params: ClassVar[type[JobParams]] = JobParams
    description: ClassVar[str] = ""

    def __init__(self, params: P) -> None:
        self.params = params

    @property
    def p(self) -> P:
        return self.params

    @classmethod
    def validate(cls, params: dict[str, Any] | None) -> JobParams:
        """Parse ``params`` into the job's model or raise ValidationFailed naming every bad field."""
        try:
            return cls.Params.model_validate(params or {})
        except ValidationError as exc:
            raise ValidationFailed(format_validation(cls.kind, exc)) from None

    @classmethod
    def expand(cls, params: JobParams) -> list[tuple[str, JobParams]]:
        """The jobs one submission becomes; a batch kind returns several (kind, params) pairs."""
        return [(cls.kind, params)]

    @classmethod
    def batch_id(cls, params: JobParams) -> str | None:
        return None

    #: the job's steps in order, each a method of the same name (or override :meth:`steps`)
    step_order: ClassVar[tuple[str, ...]] = ()
    #: steps during which a person is expected in the danger zone (see :class:`Step`)
    collaborative_steps: ClassVar[frozenset[str]] = frozenset()

    def steps(self) -> list[Step]:
        if not self.step_order:
            raise NotImplementedError(f"{type(self).__name__} defines no steps")
        return [Step(n, getattr(self, n), collaborative=n in self.collaborative_steps) for n in self.step_order]

    def summarize(self, results: dict[str, dict[str, Any]]) -> dict[str, Any]:
        """The job's result from its steps' results (default: the last step's result)."""
        names = self.step_names()
        return dict(results.get(names[-1], {})) if names else {}

    def step_names(self) -> list[str]:
        return [s.name for s in self.steps()]

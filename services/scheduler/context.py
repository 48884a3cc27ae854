"""What a running job step sees: parameters, earlier results, service clients and the control hooks.

Control flow out of a step is by exception, caught by the runner:

- :class:`PauseRequested` (operator pause or a safety stop): the step is marked interrupted, the job paused;
  on resume the step runs again from its start, with whatever it saved by :meth:`JobContext.save_checkpoint`.
- :class:`OperatorNeeded` (:meth:`JobContext.wait_for_operator`): the job waits for ``flexcell job resume``.
- :class:`JobCancelled`: the job ends cancelled.
Any other exception fails the job with that error on that step.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shared.cell import process_cell
from shared.errors import FlexcellError

if TYPE_CHECKING:
    from services.scheduler.clients import Clients
    from services.scheduler.jobs.base import JobParams
    from services.scheduler.queue import JobQueue
    from shared.cell import Cell


class PauseRequested(FlexcellError):
    code = "job_paused"


class OperatorNeeded(FlexcellError):
    code = "job_waiting_operator"


class JobCancelled(FlexcellError):
    code = "job_cancelled"


class ServiceMissing(FlexcellError):
    """A job needs an RPC that the service does not offer (yet)."""

    code = "service_missing"


@dataclass
class JobControl:
    """Flags the runner (and its safety subscriber) set and a running step observes."""

    pause_reason: str | None = None
    cancel_reason: str | None = None
    safety_stop: str | None = None
    collaborative: bool = False
    person_seen: str | None = None
    wake: threading.Event = field(default_factory=threading.Event)

    def request_pause(self, reason: str) -> None:
        self.pause_reason = reason
        self.wake.set()

    def request_cancel(self, reason: str) -> None:
        self.cancel_reason = reason
        self.wake.set()


class JobContext:
    """The API a step function uses. One per (job, step run)."""

    def __init__(self, *, job_id: int, kind: str, params: JobParams, results: dict[str, dict[str, Any]],
                 step_index: int, step_name: str, n_steps: int, queue: JobQueue, control: JobControl,
                 clients: Clients, publish_progress: Callable[[float, str], None], checkpoint: dict[str, Any],
                 data_dir: Path, log: logging.Logger | None = None, time_scale: float = 1.0,
                 reset_safety: Callable[[], tuple[bool | None, str]] | None = None, cell: Cell | None = None) -> None:
        self.job_id = job_id
        self.kind = kind
        self.params = params
        self.results = results
        self.step_index = step_index
        self.step_name = step_name
        self.n_steps = n_steps
        self.clients = clients
        self.data_dir = data_dir
        self.log = log or logging.getLogger(f"flexcell.scheduler.job{job_id}")
        self.time_scale = time_scale
        self._queue = queue
        self._control = control
        self._publish_progress = publish_progress
        self._checkpoint = dict(checkpoint)
        self._reset_safety = reset_safety
        self._cell = cell

    @property
    def cell(self) -> Cell:
        """The scheduler process's cell description (its deployment's ``[cell] file``)."""
        return self._cell if self._cell is not None else process_cell()

    # ------------------------------------------------------------------------------------------ control

    def check_safety(self) -> None:
        """Raise PauseRequested if a safety stop is active (the runner then pauses the job)."""
        if self._control.safety_stop is not None:
            raise PauseRequested(f"safety stop: {self._control.safety_stop}")

    def reset_safety(self, timeout: float = 30.0) -> str:
        """Wait until nobody is in the danger zone and reset the latched stop (vision monitor + arm).

        Used by collaborative steps between demonstrations and at their end.

        Returns what the safety monitor said; raises PauseRequested (operator needed) after ``timeout``.
        """
        if self._reset_safety is None:
            return "no safety reset available"
        end = time.monotonic() + timeout
        detail = ""
        while time.monotonic() < end:
            self.wait_if_paused()
            ok, detail = self._reset_safety()
            if ok is not False:
                self._control.person_seen = None
                return detail
            self._control.wake.wait(0.5)
        raise PauseRequested(f"the danger zone is still not clear after the collaborative step ({detail}); "
                             "resume the job once it is")

    def wait_if_paused(self) -> None:
        """Raise JobCancelled / PauseRequested if an operator asked for that; return otherwise."""
        if self._control.cancel_reason is not None:
            raise JobCancelled(self._control.cancel_reason)
        if self._control.pause_reason is not None:
            raise PauseRequested(self._control.pause_reason)

    def checkpoint(self) -> None:
        """Both hooks; call between motions and inside long loops."""
        self.wait_if_paused()
        self.check_safety()

    def sleep(self, seconds: float) -> None:
        """Sleep, waking at once for a pause, cancel or safety stop (which then raise)."""
        end = time.monotonic() + max(0.0, seconds)
        while True:
            self.checkpoint()
            left = end - time.monotonic()
            if left <= 0:
                return
            self._control.wake.wait(min(left, 0.05))

    def wait_for_operator(self, prompt: str, key: str = "operator") -> None:
        """Stop the job in ``waiting_operator`` until an operator resumes it; returns on the re-run."""
        confirmed = self._checkpoint.get("_confirmed", [])
        if key in confirmed:
            return
        self.save_checkpoint({"_awaiting": key})
        raise OperatorNeeded(prompt)

    # ----------------------------------------------------------------------------------- step progress

    def progress(self, fraction: float, message: str = "") -> None:
        """Report progress inside this step (0..1); published as a JobEvent."""
        self._publish_progress(min(1.0, max(0.0, float(fraction))), message)

    @property
    def checkpoint_data(self) -> dict[str, Any]:
        """What this step saved before it was interrupted last time (empty on the first run)."""
        return {k: v for k, v in self._checkpoint.items() if not k.startswith("_")}

    def save_checkpoint(self, data: dict[str, Any]) -> None:
        """Persist partial progress of this step (e.g. turns wound so far) so a re-run can continue."""
        self._checkpoint.update(data)
        self._queue.save_checkpoint(self.job_id, self.step_index, self._checkpoint)

    # ------------------------------------------------------------------------------------------ services

    def call(self, service: str, method: str, /, timeout: float = 30.0, **fields: Any) -> Any:
        """Call ``method`` of ``service`` with the request built from ``fields``; returns the reply."""
        self.checkpoint()
        return self.clients.call(service, method, timeout=timeout, **fields)

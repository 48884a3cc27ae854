"""One exception hierarchy for every flexcell process.

Each error carries a stable ``code`` so that it can travel over the bus as an RPC error reply and be
re-raised as the same class on the caller's side (see :func:`error_from_code`).
"""

from __future__ import annotations


class FlexcellError(Exception):
    """Base of every error flexcell raises on purpose."""

    code: str = "flexcell"

    def __init__(self, message: str, **details: object) -> None:
        super().__init__(message)
        self.message = message
        self.details = details

    def __str__(self) -> str:
        return self.message


class ConfigError(FlexcellError):
    code = "config"


class BusUnavailable(ConfigError):
    """A zenoh session could not be opened: no router answers yet, the port is taken, a TLS handshake was
    refused. A ConfigError for callers (one line, what to check), but not a mistake in the file: a
    supervised process that hits it exits to be restarted, unlike other configuration errors."""

    code = "bus_unavailable"


class DecodeError(FlexcellError):
    """A payload or file could not be decoded into the expected message/format."""

    code = "decode"


class ValidationFailed(FlexcellError):
    """A request, message or argument is well-formed but its values are not acceptable."""

    code = "validation"


class RpcTimeout(FlexcellError):
    code = "timeout"


class RemoteError(FlexcellError):
    """The remote handler failed with an exception that is not a FlexcellError."""

    code = "remote"


class NotFound(FlexcellError):
    code = "not_found"


class Unreachable(FlexcellError):
    code = "unreachable"


class InCollision(FlexcellError):
    code = "in_collision"


class PlanningTimeout(FlexcellError):
    code = "planning_timeout"


class LimitViolation(FlexcellError):
    code = "limit_violation"


class DeviceError(FlexcellError):
    code = "device"


class NotConverged(FlexcellError):
    code = "not_converged"


class TooFewMatches(FlexcellError):
    code = "too_few_matches"


class SafetyStop(FlexcellError):
    code = "safety_stop"


class LeaseHeld(FlexcellError):
    """The arm is leased to another holder (servo streams and goals from anyone else are refused)."""

    code = "lease_held"


class JobError(FlexcellError):
    code = "job"


class AccessDenied(FlexcellError):
    """The cell's access control does not let this identity do that (the message names both)."""

    code = "access_denied"


def _all_subclasses(cls: type[FlexcellError]) -> list[type[FlexcellError]]:
    out: list[type[FlexcellError]] = []
    for sub in cls.__subclasses__():
        out.append(sub)
        out.extend(_all_subclasses(sub))
    return out


def error_from_code(code: str, message: str, details: dict | None = None) -> FlexcellError:
    """Rebuild the error class named by ``code``; unknown codes become :class:`RemoteError`."""
    for cls in [FlexcellError, *_all_subclasses(FlexcellError)]:
        if cls.code == code:
            err = cls(message, **(details or {}))
            return err
    return RemoteError(f"[{code}] {message}", **(details or {}))

"""How every `flexcell` sub-command reports a user's mistake: one line on stderr, exit code 2."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

import typer
from rich.console import Console

from shared.errors import FlexcellError

F = TypeVar("F", bound=Callable[..., Any])

err_console = Console(stderr=True)


def clean_errors(fn: F) -> F:
    """Turn flexcell errors and unreadable files into one ``error:`` line on stderr and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except (FlexcellError, OSError) as exc:
            err_console.print(f"[red]error:[/red] {exc}", highlight=False, soft_wrap=True)
            raise typer.Exit(2) from None

    return wrapper  # type: ignore[return-value]

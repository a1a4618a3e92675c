"""What every deepvo command shares: one-line errors for known failures, exit code 1."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import TypeVar

import typer

from ..errors import DeepVOError

F = TypeVar("F", bound=Callable)


def make_app(help_text: str) -> typer.Typer:
    """A single-command typer app; unknown errors still show a (locals-free) traceback."""
    return typer.Typer(help=help_text, add_completion=False, pretty_exceptions_show_locals=False)


def reports_errors(prog: str) -> Callable[[F], F]:
    """Turn a :class:`DeepVOError` raised by a command into ``prog: error: ...`` and exit 1."""

    def decorate(command: F) -> F:
        @functools.wraps(command)
        def wrapper(*args, **kwargs):
            try:
                return command(*args, **kwargs)
            except DeepVOError as exc:
                message = " ".join(str(exc).split())  # one line, whatever the message holds
                print(f"{prog}: error: {message}", file=sys.stderr)
                raise typer.Exit(1) from None

        return wrapper  # type: ignore[return-value]

    return decorate

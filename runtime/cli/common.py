"""What every deepvo command shares: one-line errors for known failures, exit code 1."""

from __future__ import annotations

import functools
import re
import sys
from collections.abc import Callable
from typing import TypeVar

import typer
from typer.core import TyperCommand

from ..errors import DeepVOError

F = TypeVar("F", bound=Callable)


# What rich reads as a markup tag (rich.markup.escape's pattern): "[map]" in "deepvo[map]" would
# vanish from the help. An odd run of backslashes before it means the text escaped it already.
_MARKUP_TAG = re.compile(r"(\\*)(\[[a-z#/@][^[]*?])")


def _literal(text: str | None) -> str | None:
    """``text`` escaped for rich, so that the help shows every square bracket as written."""
    if not text:
        return text
    return _MARKUP_TAG.sub(lambda m: m[0] if len(m[1]) % 2 else f"{m[1]}{m[1]}\\{m[2]}", text)


class _LiteralHelpCommand(TyperCommand):
    """A command whose help texts are plain text, not rich markup."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.help = _literal(self.help)
        for param in self.params:
            if getattr(param, "help", None):
                param.help = _literal(param.help)


class _App(typer.Typer):
    def command(self, *args, cls: type[TyperCommand] | None = None, **kwargs):
        return super().command(*args, cls=cls or _LiteralHelpCommand, **kwargs)


def make_app(help_text: str) -> typer.Typer:
    """A single-command typer app whose help shows square brackets as written (``pip install 'deepvo[map]'``).

    Rich still draws the help; unknown errors still show a (locals-free) traceback.
    """
    return _App(help=help_text, add_completion=False, pretty_exceptions_show_locals=False)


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

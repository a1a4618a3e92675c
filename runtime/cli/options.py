"""Command-line options made from dataclass fields: one declaration for a setting, its flag and its help.

A :class:`Flag` names a field of a (frozen) config dataclass; :func:`with_flags` adds one typer
option per flag to a command, typed and defaulted as the field is, and the command reads the values
back with :func:`flag_values` (all of them) or :func:`given_flags` (those typed on the command line,
from the command's ``typer.Context``).
"""

from __future__ import annotations

import dataclasses
import inspect
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Annotated, Any

import typer


@dataclass(frozen=True)
class Flag:
    """``--name`` for ``config.field``: its help, ``parse`` when the command line spells it as text, its help panel."""

    name: str
    config: type
    field: str
    help: str
    parse: Callable[[str], Any] | None = None
    panel: str | None = None

    @property
    def declaration(self) -> str:
        flag = "--" + self.name.replace("_", "-")
        return f"{flag}/--no-{flag[2:]}" if self.kind is bool else flag

    @property
    def kind(self) -> type:
        """The option's type: the field's, without None; text where ``parse`` reads it."""
        if self.parse is not None:
            return str
        hint = typing.get_type_hints(self.config)[self.field]
        return next((a for a in typing.get_args(hint) if a is not type(None)), hint)  # X | None -> X

    @property
    def default(self) -> Any:
        """The field's default, as the command line spells it (a tuple joined with commas)."""
        spec = next(f for f in dataclasses.fields(self.config) if f.name == self.field)
        value = spec.default if spec.default is not dataclasses.MISSING else spec.default_factory()
        return ",".join(map(str, value)) if isinstance(value, tuple) else value

    def parameter(self) -> inspect.Parameter:
        """A keyword parameter typer turns into the option, showing the field's default (none when None)."""
        default = self.default
        option = typer.Option(
            self.declaration, help=self.help, show_default=default is not None, rich_help_panel=self.panel
        )
        return inspect.Parameter(
            self.name,
            inspect.Parameter.KEYWORD_ONLY,
            default=default,
            annotation=Annotated[self.kind | None, option],
        )

    def read(self, value: Any) -> Any:
        return self.parse(value) if self.parse is not None and isinstance(value, str) else value


def dataclass_flags(config: type, *, exclude: Iterable[str] = ()) -> list[Flag]:
    """A flag for each field whose metadata holds a ``flag`` and a ``help``."""
    exclude = set(exclude)
    return [
        Flag(
            name=f.metadata["flag"].replace("-", "_"),
            config=config,
            field=f.name,
            help=f.metadata["help"],
            parse=f.metadata.get("parse"),
        )
        for f in dataclasses.fields(config)
        if "flag" in f.metadata and f.name not in exclude
    ]


def with_flags(command: Callable, flags: Sequence[Flag], *, after: str | None = None) -> Callable:
    """``command`` (which takes ``**flags``) with one option per flag, placed after its parameter ``after``."""
    own = [
        p.replace(kind=inspect.Parameter.KEYWORD_ONLY)
        for p in inspect.signature(command, eval_str=True).parameters.values()
        if p.kind is not inspect.Parameter.VAR_KEYWORD
    ]
    cut = next(i + 1 for i, p in enumerate(own) if p.name == after) if after is not None else 0
    parameters = [*own[:cut], *(flag.parameter() for flag in flags), *own[cut:]]
    command.__signature__ = inspect.Signature(parameters)
    command.__annotations__ = {p.name: p.annotation for p in parameters}
    return command


def flag_values(flags: Sequence[Flag], values: Mapping[str, Any]) -> dict[str, Any]:
    """Field name -> value of every flag (its default where not given), text parsed."""
    return {flag.field: flag.read(values[flag.name]) for flag in flags}


def given_flags(flags: Sequence[Flag], values: Mapping[str, Any], context: typer.Context) -> dict[str, Any]:
    """Field name -> value of the flags typed on the command line (a preset or a saved run sets the rest)."""
    return {
        flag.field: flag.read(values[flag.name])
        for flag in flags
        if getattr(context.get_parameter_source(flag.name), "name", None) == "COMMANDLINE"
    }

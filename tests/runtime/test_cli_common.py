"""Known errors become one line and exit 1; unknown ones keep their traceback."""

from __future__ import annotations

import importlib

import pytest
import typer
from typer.testing import CliRunner

from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.errors import ContractError, InputError


def build(exc: Exception):
    app = make_app("test app")

    @app.command()
    @reports_errors("vo-test")
    def main() -> None:
        raise exc

    return app


@pytest.mark.parametrize("exc", [InputError("bad\ninput file"), ContractError("graph mismatch")])
def test_known_errors_are_one_line_exit_1(exc):
    result = CliRunner().invoke(build(exc), [])
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vo-test: error: ")
    assert "Traceback" not in result.output


def test_unknown_errors_propagate():
    result = CliRunner().invoke(build(RuntimeError("boom")), [])
    assert result.exit_code == 1 and isinstance(result.exception, RuntimeError)


def test_help_shows_square_brackets_as_written(help_text):
    app = make_app("test app")

    @app.command()
    def main(
        where: str = typer.Option("", help="Needs pip install 'deepvo[map]'; holds \\[lon, lat] and [0, 1)."),
    ) -> None:
        """Writes [default] files."""

    text = help_text(app)
    assert "pip install 'deepvo[map]'" in text and "holds [lon, lat] and [0, 1)" in text
    assert "Writes [default] files." in text and "\\" not in text


@pytest.mark.parametrize(
    ("module", "phrase"),
    [
        ("deepvo.runtime.cli.run", "pip install 'deepvo[map]'"),
        ("deepvo.runtime.cli.eval", "pip install 'deepvo[map]'"),
        ("deepvo.runtime.cli.batch", "deepvo[batch]"),
        ("deepvo.runtime.cli.synth", "--sequences"),
        ("deepvo.training.cli", "--preset"),
        ("deepvo.export.cli", "--check-parity"),
    ],
)
def test_every_command_help_renders_with_its_brackets(module, phrase, help_text):
    if not module.startswith("deepvo.runtime."):
        pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")
    text = help_text(importlib.import_module(module).app, columns=400)
    assert phrase in text and "\\[" not in text

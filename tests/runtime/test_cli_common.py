"""Known errors become one line and exit 1; unknown ones keep their traceback."""

from __future__ import annotations

import pytest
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

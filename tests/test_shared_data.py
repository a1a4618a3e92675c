"""The shared_data fixture: a clone without ../shared/data skips those tests, CI (DEEPVO_REQUIRE_DATA=1) fails them."""

from __future__ import annotations

from pathlib import Path

import pytest

CONFTEST = Path(__file__).with_name("conftest.py")


@pytest.mark.parametrize(("require", "outcome"), [(None, {"skipped": 1}), ("1", {"errors": 1})])
def test_missing_data_skips_unless_required(require, outcome, pytester, monkeypatch):
    # pytester's folder has no ../shared/data beside it.
    pytester.makeconftest(CONFTEST.read_text())
    pytester.makepyfile("def test_needs_data(shared_data):\n    assert shared_data.is_dir()\n")
    monkeypatch.delenv("DEEPVO_REQUIRE_DATA", raising=False)
    if require is not None:
        monkeypatch.setenv("DEEPVO_REQUIRE_DATA", require)
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider")
    result.assert_outcomes(**outcome)
    if require:
        result.stdout.fnmatch_lines(["*DEEPVO_REQUIRE_DATA=1 requires it*"])

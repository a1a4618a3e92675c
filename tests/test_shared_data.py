"""shared_data and shared_file: without the real data a test skips; in CI (DEEPVO_REQUIRE_DATA=1) it fails."""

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


@pytest.mark.parametrize(
    ("present", "require", "outcome"),
    [(False, None, {"skipped": 1}), (False, "1", {"failed": 1}), (True, "1", {"passed": 1})],
)
def test_a_file_missing_from_the_data_skips_naming_it_unless_required(
    present, require, outcome, pytester, monkeypatch
):
    # The data folder is there (here, beside the conftest) but may lack the file a test asks for.
    pytester.makeconftest(CONFTEST.read_text() + '\nSHARED_DATA = Path(__file__).parent / "data"\n')
    (pytester.path / "data" / "video").mkdir(parents=True)
    if present:
        (pytester.path / "data" / "video" / "x.mp4").write_bytes(b"video")
    pytester.makepyfile(
        "def test_needs_video(shared_file):\n    assert shared_file('video/x.mp4').is_file()\n"
    )
    monkeypatch.delenv("DEEPVO_REQUIRE_DATA", raising=False)
    if require is not None:
        monkeypatch.setenv("DEEPVO_REQUIRE_DATA", require)
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider", "-rs")
    result.assert_outcomes(**outcome)
    if not present:
        result.stdout.fnmatch_lines(["*data/video/x.mp4 is not in the real test data*"])

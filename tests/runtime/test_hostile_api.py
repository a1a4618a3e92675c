"""Hostile arguments to the entry points: every option of vo-run and vo-synth out of range, in one line.

Each case states the arguments and the fragment its one-line ``vo-xxx: error: ...`` must hold.
"""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from deepvo.runtime.cli.synth import app as synth_app

pytest.importorskip("onnx")


# ---------------------------------------------------------------- vo-run: options and sources


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--threads", "0"], "--threads must be between 1 and"),
        (["--threads", "2000"], "--threads must be between 1 and"),
        (["--fps", "nan"], "--fps must be a positive finite number"),
        (["--fps", "inf"], "--fps must be a positive finite number"),
        (["--fps", "-1"], "--fps must be a positive finite number"),
        (["--max-frames", "0"], "--max-frames must be a positive finite number"),
        (["--heading", "nan"], "--heading must be a finite number"),
        (["--origin", "91,0"], "latitude must be within"),
        (["--origin", "0,nan"], "longitude must be within"),
        (["--provider", "tpu"], "unknown provider"),
        (["--realtime"], "--realtime applies to live sources"),
    ],
)
def test_every_numeric_option_is_validated_in_one_line(
    work, args, fragment, snapshot, assert_only_changed, assert_one_line_error, vo_run
):
    before = snapshot(work)
    assert_one_line_error(vo_run(work / "frames", "--model", work / "model", *args), "vo-run", fragment)
    assert_only_changed(before, work)


# ---------------------------------------------------------------- vo-synth


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--frames", "1"], "--frames must be at least 2"),
        (["--width", "0"], "out of range"),
        (["--height", "100000"], "out of range"),
        (["--seed", "-1"], "--seed must be 0 or more"),
        (["--sequences", ","], "bad --sequences"),
    ],
)
def test_synth_options_are_validated_in_one_line(tmp_path, args, fragment, assert_one_line_error):
    result = CliRunner().invoke(synth_app, [str(tmp_path / "data"), "--quiet", *args])
    assert_one_line_error(result, "vo-synth", fragment)
    assert not (tmp_path / "data").exists()

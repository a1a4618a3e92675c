"""Hostile arguments to the entry points: vo-run and vo-synth options out of range, frames the API does not take.

Each case states the input and the one-line ``vo-xxx: error: ...``, the InputError or the rows expected.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from deepvo import InputError, track_frames
from deepvo.runtime.cli.synth import app as synth_app

pytest.importorskip(
    "onnx", reason="builds its test models with onnx: pip install 'deepvo[export]' (or onnx alone)"
)


# ---------------------------------------------------------------- vo-run: options and sources


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--threads", "0"], "--threads must be between 1 and"),
        (["--threads", "2000"], "--threads must be between 1 and"),
        (["--fps", "nan"], "--fps must be a frame rate from 1/3600 to 100000 frames per second"),
        (["--fps", "inf"], "--fps must be a frame rate from 1/3600 to 100000 frames per second"),
        (["--fps", "-1"], "--fps must be a frame rate from 1/3600 to 100000 frames per second"),
        (["--max-frames", "0"], "--max-frames must be a positive whole number"),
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


# ---------------------------------------------------------------- the Python API: the frames it takes


def textured(dtype, channels: int, *, height: int = 64, width: int = 192, seed: int = 0) -> list[np.ndarray]:
    """Four frames of a panning texture as ``dtype`` (floats in [0, 1]) with 0 (gray), 1, 3 or 4 channels."""
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.random((height, width + 12)), (5, 5), 0)
    frames = []
    for k in range(4):
        gray = base[:, 3 * k : 3 * k + width]
        image = gray if channels == 0 else np.repeat(gray[:, :, None], channels, axis=2)
        if dtype == np.uint8:
            image = np.round(image * 255).astype(np.uint8)
        elif dtype == np.uint16:
            image = np.round(image * 65535).astype(np.uint16)
        frames.append(np.ascontiguousarray(image.astype(dtype)))
    return frames


@pytest.mark.parametrize(
    ("dtype", "channels"),
    [(np.float64, 3), (np.float32, 3), (np.float64, 0), (np.float32, 4), (np.uint16, 4), (np.uint8, 1)],
)
def test_every_documented_frame_kind_runs_both_motion_modes(tiny_model, dtype, channels):
    # Input: 4 frames of each documented dtype and layout. Expected: 4 rows, no error, no skipped frame
    # (float64 BGR once raised a raw cv2.error from cvtColor in the hybrid road tracking).
    for motion in ("hybrid", "deepvo"):
        with track_frames(
            textured(dtype, channels), model=tiny_model, motion=motion, hfov_deg=90, on_warning=lambda m: None
        ) as poses:
            rows = list(poses)
        assert [r.motion for r in rows][0] == "start" and len(rows) == 4
        assert poses.stats.skipped == 0


@pytest.mark.parametrize(
    ("frame", "fragment"),
    [
        (
            np.zeros((64, 192, 3), np.int32),
            "expected a frame of dtype uint8, uint16, float32, float64, got int32",
        ),
        (np.zeros((64, 192), bool), "got bool"),
        (np.zeros((64, 192), np.complex64), "got complex64"),
        (np.zeros((64, 192, 2), np.uint8), "got (64, 192, 2)"),
        (np.zeros((2, 64, 192, 3), np.uint8), "got (2, 64, 192, 3)"),
        (np.full((64, 192, 3), 255.0), "expected float pixel values in [0, 1], got 255 to 255"),
        (np.full((64, 192), -0.5, np.float32), "got -0.5 to -0.5"),
        (np.zeros((2, 60000), np.uint8), "frame of 60000x2 px is too small"),
        (np.zeros((100, 6000), np.uint8), "aspect ratio of 60.0; expected at most 8:1"),
        (np.zeros((8, 8, 3), np.uint8), "expected at least 16 px a side"),
        ([[0, 1], [2, 3]], "expected a numpy array image, got list"),
    ],
)
def test_frames_the_api_does_not_take_are_one_input_error(tiny_model, frame, fragment):
    # Input: one good frame, then the bad one. Expected: InputError "frame 1: ..." naming what came.
    good = textured(np.uint8, 3)[0]
    with pytest.raises(InputError) as caught:
        list(track_frames([good, frame], model=tiny_model, motion="deepvo"))
    assert str(caught.value).startswith("frame 1: ") and fragment in str(caught.value)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_frames_are_skipped_rows_with_their_reason(tiny_model, bad):
    # Input: frames 0-3 with frame 1 all NaN and frame 2 holding one infinite pixel. Expected: rows
    # start, skipped, skipped, head; the reason in the warnings and the summary; no numpy cast warning.
    frames = textured(np.float64, 3)
    frames[1] = np.full_like(frames[1], bad)
    frames[2][5, 7, 1] = bad
    warnings = []
    with track_frames(frames, model=tiny_model, motion="deepvo", on_warning=warnings.append) as poses:
        rows = list(poses)
    assert [r.motion for r in rows] == ["start", "skipped", "skipped", "head"]
    assert [r.frame for r in rows] == [0, 1, 2, 3]
    assert "frame 1: 36864 of 36864 pixel values are not finite (NaN or infinity)" in warnings[0]
    assert "frame 2: 1 of 36864 pixel values are not finite" in warnings[1]
    assert any("the first skipped: frame 1: 36864 of 36864" in line for line in poses.stats.summary())


def test_float_rounding_just_past_one_is_clipped_not_refused(tiny_model):
    # Input: float frames reaching 1 + 1e-4 (resampling overshoot). Expected: 4 rows, nothing skipped.
    frames = [f * (1 + 1e-4) / f.max() for f in textured(np.float32, 3)]
    with track_frames(frames, model=tiny_model, motion="deepvo") as poses:
        assert len(list(poses)) == 4 and poses.stats.skipped == 0


def test_the_api_passes_the_no_intrinsics_warning_to_on_warning(tiny_model):
    # Input: track_frames in hybrid mode without calib/intrinsics/hfov. Expected: on_warning gets
    # vo-run's "no camera intrinsics given" line once, before the first row; with hfov_deg it does not.
    warnings = []
    with track_frames(textured(np.uint8, 3), model=tiny_model, on_warning=warnings.append) as poses:
        next(poses)
        assert sum("no camera intrinsics given" in w for w in warnings) == 1
        list(poses)
    assert sum("no camera intrinsics given" in w for w in warnings) == 1
    quiet = []
    list(track_frames(textured(np.uint8, 3), model=tiny_model, hfov_deg=80, on_warning=quiet.append))
    assert not any("intrinsics" in w for w in quiet)


def test_vo_run_says_the_no_intrinsics_warning_once(work, vo_run):
    # Input: vo-run on a folder, no intrinsics. Expected: the warning once (from the API, not twice).
    result = vo_run(work / "frames", "--model", work / "model", "--out", work / "o")
    assert result.exit_code == 0, result.output
    assert result.stderr.count("no camera intrinsics given") == 1


@pytest.mark.parametrize(
    ("frame", "fragment"),
    [
        (np.zeros((2, 600), np.uint8), "frame of 600x2 px is too small"),
        (np.zeros((20, 400, 3), np.uint8), "frame of 400x20 px has an aspect ratio of 20.0"),
    ],
)
def test_a_degenerate_image_in_a_folder_is_a_skipped_row_with_its_reason(work, vo_run, frame, fragment):
    # Input: frames/000003.png replaced by a degenerate image. Expected: exit 0, 6 rows, row 3 skipped,
    # the reason in the warning.
    cv2.imwrite(str(work / "frames" / "000003.png"), frame)
    result = vo_run(work / "frames", "--model", work / "model", "--out", work / "o", "--motion", "deepvo")
    assert result.exit_code == 0, result.output
    assert f"skipped 000003.png: {fragment}" in result.stderr
    motions = [r.split(",")[12] for r in (work / "o.csv").read_text().splitlines()[1:]]
    assert motions[3] == "skipped" and len(motions) == 6


def test_a_degenerate_video_is_refused_in_one_line(
    work, video_writer, snapshot, assert_only_changed, assert_one_line_error, vo_run
):
    # Input: a 1000x40 video (25:1). Expected: one line naming the video and the ratio, nothing written.
    video_writer(work / "strip.avi", [np.zeros((40, 1000, 3), np.uint8)] * 3, fourcc="MJPG")
    before = snapshot(work)
    result = vo_run(work / "strip.avi", "--model", work / "model", "--out", work / "o")
    assert_one_line_error(result, "vo-run", "strip.avi: frame of 1000x40 px has an aspect ratio of 25.0")
    assert_only_changed(before, work)

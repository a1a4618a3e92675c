"""The evaluation PNG: a real image with both trajectories, and a clear error without matplotlib."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from deepvo.runtime.errors import InputError
from deepvo.runtime.evaluation.alignment import aligned_positions
from deepvo.runtime.evaluation.metrics import evaluate
from deepvo.runtime.outputs.plots import (
    GT_COLOUR,
    PRED_COLOUR,
    run_figure,
    save_evaluation_plot,
    save_run_plot,
    segment_speeds,
)
from deepvo.runtime.poses.se3 import relative_to_absolute

PLOT_EXTRA = "needs the plot extra: pip install 'deepvo[plot]'"

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def drive_and_prediction(n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    motions = np.zeros((n_frames - 1, 6))
    motions[:, 0] = 0.01
    motions[:, 5] = 1.0
    gt = relative_to_absolute(motions)
    motions[:, 0] = 0.011  # the prediction turns a little too much
    motions[:, 5] = 0.95
    return gt, relative_to_absolute(motions)


def colour_pixels(image_rgba: np.ndarray, hex_colour: str) -> int:
    rgb = np.array([int(hex_colour[i : i + 2], 16) for i in (1, 3, 5)]) / 255.0
    return int(np.sum(np.all(np.abs(image_rgba[..., :3] - rgb) < 0.02, axis=-1)))


@pytest.mark.parametrize("n_frames", [400, 60])
def test_plot_is_a_png_with_both_trajectories(tmp_path, n_frames):
    matplotlib_image = pytest.importorskip("matplotlib.image", reason=PLOT_EXTRA)
    gt, pred = drive_and_prediction(n_frames)
    result = evaluate(gt, pred)
    gt_xyz, pred_xyz = aligned_positions(gt, pred)
    out = save_evaluation_plot(
        tmp_path / "eval.png", gt_positions_xyz=gt_xyz, pred_positions_xyz=pred_xyz, result=result
    )
    assert out.read_bytes()[:8] == PNG_SIGNATURE
    image = matplotlib_image.imread(out)  # (H, W, 4) floats in [0, 1]
    assert image.shape == (650, 1300, 4)
    # Both trajectories are drawn in the left panel: the markers and legend alone give ~330 pixels of each
    # colour, a 60 m line adds ~600 more.
    top_down = image[:, :700]
    assert colour_pixels(top_down, GT_COLOUR) > 600
    assert colour_pixels(top_down, PRED_COLOUR) > 600


def test_unwritable_plot_path_is_an_input_error(tmp_path):
    pytest.importorskip("matplotlib", reason=PLOT_EXTRA)
    gt, pred = drive_and_prediction(30)
    gt_xyz, pred_xyz = aligned_positions(gt, pred)
    with pytest.raises(InputError, match="cannot write the plot"):
        save_evaluation_plot(
            tmp_path / "missing" / "eval.png",
            gt_positions_xyz=gt_xyz,
            pred_positions_xyz=pred_xyz,
            result=evaluate(gt, pred),
        )


def test_missing_matplotlib_names_the_extra(tmp_path, monkeypatch):
    for module in ("matplotlib", "matplotlib.figure", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, module, None)  # None in sys.modules makes the import fail
    gt, pred = drive_and_prediction(30)
    gt_xyz, pred_xyz = aligned_positions(gt, pred)
    with pytest.raises(InputError, match=r"pip install 'deepvo\[plot\]'"):
        save_evaluation_plot(
            tmp_path / "eval.png",
            gt_positions_xyz=gt_xyz,
            pred_positions_xyz=pred_xyz,
            result=evaluate(gt, pred),
        )
    assert not (tmp_path / "eval.png").exists()


def straight_run(n_frames: int, *, speed_m_s: float = 5.0) -> dict:
    """A drive straight ahead (+z) at a constant speed, 10 Hz."""
    times = np.arange(n_frames) / 10.0
    positions = np.zeros((n_frames, 3))
    positions[:, 2] = speed_m_s * times
    return {"positions_xyz": positions, "times_s": times, "distance_m": positions[:, 2].copy()}


def test_segment_speeds_are_metres_per_second_and_nan_where_time_stands_still():
    speeds = segment_speeds(np.array([0.0, 0.1, 0.1, 0.3]), np.array([0.0, 1.0, 1.5, 2.5]))
    np.testing.assert_allclose(speeds[[0, 2]], [10.0, 5.0])
    assert np.isnan(speeds[1])


def test_run_plot_is_north_up_with_an_origin_and_camera_x_z_without():
    pytest.importorskip("matplotlib", reason=PLOT_EXTRA)
    run = straight_run(50)
    camera_view = run_figure(**run).axes[0]
    east_view = run_figure(**run, heading_deg=90.0).axes[0]  # the camera looked east at frame 0
    (camera_line,) = camera_view.collections
    (east_line,) = east_view.collections
    camera_ends = np.array([camera_line.get_segments()[0][0], camera_line.get_segments()[-1][1]])
    east_ends = np.array([east_line.get_segments()[0][0], east_line.get_segments()[-1][1]])
    np.testing.assert_allclose(camera_ends, [[0, 0], [0, 24.5]], atol=1e-9)  # up the z axis
    np.testing.assert_allclose(east_ends, [[0, 0], [24.5, 0]], atol=1e-9)  # to the right: east
    assert east_view.get_ylabel() == "north [m]" and "forward" in camera_view.get_ylabel()
    assert [t.get_text() for t in east_view.texts] == ["N"] and len(camera_view.texts) == 0
    # Coloured by speed (5 m/s everywhere), and the title says how far and how long.
    np.testing.assert_allclose(camera_line.get_array(), 5.0)
    assert camera_view.get_title() == "50 frames, 24.5 m in 4.9 s"


def test_run_plot_marks_held_and_skipped_frames():
    pytest.importorskip("matplotlib", reason=PLOT_EXTRA)
    run = straight_run(30)
    marks = {"held": run["positions_xyz"][[5, 6]], "skipped": run["positions_xyz"][[20]]}
    ax = run_figure(**run, marks=marks, title="drive.mp4").axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["start", "end", "held (2)", "skipped (1)"]
    assert ax.get_title().startswith("drive.mp4: 30 frames")


@pytest.mark.parametrize("suffix", [".png", ".svg", ".pdf"])
def test_run_plot_is_written_in_the_format_its_suffix_names(tmp_path, suffix):
    pytest.importorskip("matplotlib", reason=PLOT_EXTRA)
    out = save_run_plot(tmp_path / f"run{suffix}", **straight_run(20))
    head = out.read_bytes()[:8]
    assert {".png": head == PNG_SIGNATURE, ".svg": b"<?xml" in head, ".pdf": head.startswith(b"%PDF")}[suffix]


def test_a_run_plot_of_one_frame_or_a_bad_suffix(tmp_path):
    pytest.importorskip("matplotlib", reason=PLOT_EXTRA)
    assert save_run_plot(tmp_path / "one.png", **straight_run(1)).read_bytes()[:8] == PNG_SIGNATURE
    with pytest.raises(InputError, match=r"expected a file ending in \.png, \.pdf, \.svg, got \.jpg"):
        save_run_plot(tmp_path / "run.jpg", **straight_run(5))

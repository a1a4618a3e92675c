"""The evaluation PNG: a real image with both trajectories, and a clear error without matplotlib."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from deepvo.runtime.core.errors import InputError
from deepvo.runtime.core.geometry import relative_to_absolute
from deepvo.runtime.evaluation.metrics import aligned_positions, evaluate
from deepvo.runtime.evaluation.plots import GT_COLOUR, PRED_COLOUR, save_evaluation_plot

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
    matplotlib_image = pytest.importorskip("matplotlib.image")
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
    pytest.importorskip("matplotlib")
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

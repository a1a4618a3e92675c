"""Hostile inputs to vo-eval: tolerances, extreme and degenerate trajectories, plot names, pose files.

Each case states the input and the one-line ``vo-eval: error: ...`` or the report expected.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepvo.runtime.poses.formats import write_kitti_poses
from deepvo.runtime.poses.se3 import relative_to_absolute

# ---------------------------------------------------------------- vo-eval


@pytest.fixture()
def pair(tmp_path):
    gt, pred = tmp_path / "gt.txt", tmp_path / "pred.txt"
    write_kitti_poses(gt, relative_to_absolute(np.tile([0.01, 0, 0, 0, 0, 1.0], (60, 1))))
    write_kitti_poses(pred, relative_to_absolute(np.tile([0.012, 0, 0, 0, 0, 1.1], (60, 1))))
    return gt, pred


@pytest.mark.parametrize("value", ["nan", "inf", "-1"])
def test_eval_tolerance_must_be_finite(
    tmp_path, pair, value, snapshot, assert_only_changed, assert_one_line_error, vo_eval
):
    before = snapshot(tmp_path)
    result = vo_eval("--gt", pair[0], "--pred", pair[1], "--format", "tum", "--t-tol", value)
    assert_one_line_error(result, "vo-eval", "--t-tol to be a finite number")
    assert_only_changed(before, tmp_path)


def test_eval_json_is_valid_with_extreme_values(tmp_path, vo_eval):
    gt, pred = tmp_path / "gt.txt", tmp_path / "pred.txt"
    write_kitti_poses(gt, relative_to_absolute(np.tile([0.0, 0, 0, 0, 0, 1.0], (20, 1))))
    write_kitti_poses(pred, relative_to_absolute(np.tile([0.0, 0, 0, 0, 0, 1e300], (20, 1))))
    result = vo_eval("--gt", gt, "--pred", pred, "--json", tmp_path / "m.json")
    assert result.exit_code == 0, result.output
    text = (tmp_path / "m.json").read_text()
    report = json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} is not JSON"))
    assert report["ate_rmse_m"] is None and "not finite" in report["reasons"]["ate_rmse_m"]


@pytest.mark.parametrize("align", ["sim3", "scale"])
def test_scale_alignment_against_a_static_ground_truth_is_degenerate(tmp_path, align, vo_eval):
    gt, pred = tmp_path / "gt.txt", tmp_path / "pred.txt"
    write_kitti_poses(gt, np.tile(np.eye(4), (30, 1, 1)))
    write_kitti_poses(pred, relative_to_absolute(np.tile([0.0, 0, 0, 0, 0, 1.0], (29, 1))))
    result = vo_eval("--gt", gt, "--pred", pred, "--align", align, "--json", tmp_path / "m.json")
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "m.json").read_text())
    assert report["scale"] is None and report["ate_rmse_m"] is None  # never "perfect"
    assert "the ground truth does not move" in report["reasons"]["ate_rmse_m"]


@pytest.mark.parametrize(("suffix", "magic"), [("png", b"\x89PNG"), ("pdf", b"%PDF"), ("svg", b"<?xml")])
def test_eval_plot_honours_the_extension(tmp_path, pair, suffix, magic, vo_eval):
    pytest.importorskip("matplotlib", reason="needs the plot extra: pip install 'deepvo[plot]'")
    plot = tmp_path / f"plot.{suffix}"
    result = vo_eval("--gt", pair[0], "--pred", pair[1], "--plot", plot)
    assert result.exit_code == 0, result.output
    assert plot.read_bytes().startswith(magic)


def test_eval_plot_refuses_an_unknown_extension(
    tmp_path, pair, snapshot, assert_only_changed, assert_one_line_error, vo_eval
):
    before = snapshot(tmp_path)
    assert_one_line_error(
        vo_eval("--gt", pair[0], "--pred", pair[1], "--plot", tmp_path / "plot.jpg"),
        "vo-eval",
        "expected a file ending in",
    )
    assert_only_changed(before, tmp_path)


def test_eval_outputs_never_overwrite_the_inputs(
    tmp_path, pair, snapshot, assert_only_changed, assert_one_line_error, vo_eval
):
    before = snapshot(tmp_path)
    result = vo_eval("--gt", pair[0], "--pred", pair[1], "--json", pair[0])
    assert_one_line_error(result, "vo-eval", "would overwrite the input")
    assert_only_changed(before, tmp_path)


POSE_FILES = {
    "missing": (None, "no such pose file"),
    "text": ("one two three\n", "expected 12 numbers per KITTI row, got 3"),
    "nan": (" ".join(["nan"] * 12) + "\n", "non-finite value"),
    "letters": (" ".join(["x"] * 12) + "\n", "non-numeric value"),
    "not a rotation": (" ".join(["2"] * 12) + "\n", "rotation is not orthonormal"),
    "empty": ("", "empty pose file"),
    "binary": (b"\xff\xfe\x00", "cannot read pose file"),
}


@pytest.mark.parametrize("case", list(POSE_FILES))
def test_malformed_pose_files_are_one_line(
    tmp_path, pair, case, snapshot, assert_only_changed, assert_one_line_error, vo_eval
):
    content, fragment = POSE_FILES[case]
    bad = tmp_path / "bad.txt"
    if isinstance(content, bytes):
        bad.write_bytes(content)
    elif content is not None:
        bad.write_text(content)
    before = snapshot(tmp_path)
    assert_one_line_error(vo_eval("--gt", pair[0], "--pred", bad), "vo-eval", fragment)
    assert_only_changed(before, tmp_path)

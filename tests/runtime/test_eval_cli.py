"""vo-eval end to end: KITTI and TUM files in, table, JSON and PNG out, one-line errors for bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from deepvo.runtime.cli.eval import app
from deepvo.runtime.evaluation.metrics import evaluate
from deepvo.runtime.poses.formats import (
    format_kitti_row,
    read_kitti_poses,
    write_kitti_poses,
    write_tum_trajectory,
)
from deepvo.runtime.poses.se3 import relative_to_absolute


def drive(n_frames: int, *, yaw_rate: float, step_m: float) -> np.ndarray:
    motions = np.zeros((n_frames - 1, 6))
    motions[:, 0] = yaw_rate * np.cos(np.arange(n_frames - 1) / 50.0)
    motions[:, 5] = step_m
    return relative_to_absolute(motions)


@pytest.fixture()
def kitti_pair(tmp_path) -> tuple[Path, Path, np.ndarray, np.ndarray]:
    gt = drive(300, yaw_rate=0.01, step_m=0.97)
    pred = drive(300, yaw_rate=0.0105, step_m=0.87)
    gt_path, pred_path = tmp_path / "gt.txt", tmp_path / "pred.txt"
    write_kitti_poses(gt_path, gt)
    write_kitti_poses(pred_path, pred)
    return gt_path, pred_path, gt, pred


def run(*args: str | Path):
    return CliRunner().invoke(app, [str(a) for a in args])


def assert_one_line_error(result, *fragments: str) -> None:
    assert result.exit_code == 1, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1, result.output
    assert lines[0].startswith("vo-eval: error: ")
    assert "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in lines[0]


@pytest.mark.parametrize("align", ["none", "sim3"])
def test_kitti_files_give_table_json_and_plot(eval_json_keys, tmp_path, kitti_pair, align):
    pytest.importorskip("matplotlib", reason="needs the plot extra: pip install 'deepvo[plot]'")
    gt_path, pred_path, gt, pred = kitti_pair
    json_path, plot_path = tmp_path / "metrics.json", tmp_path / "eval.png"
    result = run(
        "--gt", gt_path, "--pred", pred_path, "--align", align, "--json", json_path, "--plot", plot_path
    )
    assert result.exit_code == 0, result.output
    report = json.loads(json_path.read_text())
    assert set(report) == eval_json_keys
    expected = evaluate(read_kitti_poses(gt_path), read_kitti_poses(pred_path), align=align)
    assert report["align"] == align and report["frames"] == 300 and report["segments"] == expected.segments
    for key in ("t_rel_pct", "r_rel_deg_per_100m", "ate_rmse_m", "rpe_trans_m", "rpe_rot_deg", "scale"):
        assert report[key] == pytest.approx(getattr(expected, key), rel=1e-12), key
    # The files carry 10 significant digits, so the in-memory trajectories score the same to ~1e-9.
    assert report["t_rel_pct"] == pytest.approx(evaluate(gt, pred, align=align).t_rel_pct, rel=1e-6)
    assert report["t_rel_pct"] > 1.0  # a 10 % short prediction is not scored as perfect
    assert f"{expected.t_rel_pct:9.3f} %" in result.output
    assert plot_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_short_sequence_prints_why_a_metric_is_null(tmp_path):
    gt_path, pred_path = tmp_path / "gt.txt", tmp_path / "pred.txt"
    write_kitti_poses(gt_path, drive(40, yaw_rate=0.01, step_m=1.0))
    write_kitti_poses(pred_path, drive(40, yaw_rate=0.01, step_m=1.1))
    json_path = tmp_path / "metrics.json"
    result = run("--gt", gt_path, "--pred", pred_path, "--json", json_path)
    assert result.exit_code == 0, result.output
    assert "null t_rel_pct: the ground-truth path is 39.0 m long" in result.output
    report = json.loads(json_path.read_text())
    assert report["t_rel_pct"] is None and report["r_rel_deg_per_100m"] is None and report["segments"] == 0
    assert report["ate_rmse_m"] > 0


def test_tum_files_are_associated_by_timestamp(tmp_path):
    gt = drive(250, yaw_rate=0.01, step_m=0.97)
    pred = drive(250, yaw_rate=0.012, step_m=1.02)
    gt_stamps = 100.0 + 0.1 * np.arange(250)
    jitter = np.random.default_rng(0).uniform(-0.01, 0.01, size=250)
    keep = np.ones(250, dtype=bool)
    keep[[3, 50, 51, 200]] = False  # frames the predictor dropped
    gt_path, pred_path = tmp_path / "gt.tum", tmp_path / "pred.tum"
    write_tum_trajectory(gt_path, gt_stamps, gt)
    write_tum_trajectory(pred_path, (gt_stamps + jitter)[keep], pred[keep])
    json_path = tmp_path / "metrics.json"
    result = run("--gt", gt_path, "--pred", pred_path, "--format", "tum", "--json", json_path)
    assert result.exit_code == 0, result.output
    assert "associated 246 of 246 predicted poses" in result.output
    report = json.loads(json_path.read_text())
    assert report["frames"] == 246
    expected = evaluate(gt[keep], pred[keep])
    assert report["ate_rmse_m"] == pytest.approx(expected.ate_rmse_m, rel=1e-6)
    assert report["t_rel_pct"] == pytest.approx(expected.t_rel_pct, rel=1e-6)
    # A tolerance below the jitter leaves too few pairs: an error, not metrics over a handful of frames.
    assert_one_line_error(
        run("--gt", gt_path, "--pred", pred_path, "--format", "tum", "--t-tol", "1e-6"), "within 1e-06 s"
    )


def kitti_rows(n: int) -> list[str]:
    return [format_kitti_row(T) for T in drive(n, yaw_rate=0.01, step_m=1.0)]


@pytest.mark.parametrize(
    ("pred_text", "fragments"),
    [
        ("", ["empty pose file"]),
        ("\n".join(kitti_rows(20)[:-1] + ["1 0 0 0 0 1 0 0 0 0 1"]) + "\n", [":20:", "expected 12 numbers"]),
        (
            "\n".join(kitti_rows(20)[:5] + ["1 0 0 nan 0 1 0 0 0 0 1 0"] + kitti_rows(20)[6:]),
            [":6:", "non-finite"],
        ),
        ("\n".join(kitti_rows(20)[:3] + ["1 0 0 x 0 1 0 0 0 0 1 0"]), [":4:", "non-numeric"]),
        ("\n".join(kitti_rows(19)) + "\n", ["got 19 in", "and 20 in", "--format tum"]),
        ("\n".join(kitti_rows(20)[:2] + ["2 0 0 0 0 1 0 0 0 0 1 0"]), [":3:", "not orthonormal"]),
    ],
    ids=["empty", "short-row", "nan", "non-numeric", "count-mismatch", "not-a-rotation"],
)
def test_malformed_input_is_a_one_line_error(tmp_path, pred_text, fragments):
    gt_path, pred_path = tmp_path / "gt.txt", tmp_path / "pred.txt"
    gt_path.write_text("\n".join(kitti_rows(20)) + "\n")
    pred_path.write_text(pred_text)
    assert_one_line_error(run("--gt", gt_path, "--pred", pred_path), *fragments)


def test_missing_file_and_unwritable_outputs_are_one_line_errors(tmp_path, kitti_pair):
    gt_path, pred_path, _, _ = kitti_pair
    assert_one_line_error(run("--gt", tmp_path / "nope.txt", "--pred", pred_path), "no such pose file")
    for option in ("--json", "--plot"):
        assert_one_line_error(
            run("--gt", gt_path, "--pred", pred_path, option, tmp_path / "no" / "out"),
            option,
            "existing folder",
        )
    (tmp_path / "taken.json").mkdir()  # the folder exists, but the file name is a directory
    assert_one_line_error(
        run("--gt", gt_path, "--pred", pred_path, "--json", tmp_path / "taken.json"), "got an existing folder"
    )


def test_plot_without_matplotlib_names_the_extra(tmp_path, kitti_pair, monkeypatch):
    for module in ("matplotlib", "matplotlib.figure", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, module, None)
    gt_path, pred_path, _, _ = kitti_pair
    result = run("--gt", gt_path, "--pred", pred_path, "--plot", tmp_path / "e.png")
    assert_one_line_error(result, "plotting needs matplotlib", "pip install 'deepvo[plot]'")


def test_console_script_reports_errors_without_traceback(tmp_path, kitti_pair):
    gt_path, _, _, _ = kitti_pair
    empty = tmp_path / "empty.txt"
    empty.write_text("")
    script = Path(sys.executable).with_name("vo-eval")
    completed = subprocess.run(
        [str(script), "--gt", str(gt_path), "--pred", str(empty)], capture_output=True, text=True, timeout=60
    )
    assert completed.returncode == 1
    assert (
        completed.stderr.strip()
        == f"vo-eval: error: {empty}: empty pose file, expected at least one KITTI row"
    )
    # A wide terminal keeps rich from wrapping the help's sentences across box-drawn lines.
    wide = {**os.environ, "COLUMNS": "400"}
    help_text = subprocess.run(
        [str(script), "--help"], capture_output=True, text=True, timeout=60, env=wide
    ).stdout
    assert "sim3" in help_text and "default is none" in " ".join(help_text.split())


def test_baselines_from_training_poses_are_printed_beside_the_model(tmp_path):
    # Ground truth drives straight at 1.5 m/frame; training drove at 1 m/frame; the model is 10% short.
    gt = relative_to_absolute(np.tile([0, 0, 0, 0, 0, 1.5], (120, 1)))
    pred = relative_to_absolute(np.tile([0, 0, 0, 0, 0, 1.35], (120, 1)))
    train = relative_to_absolute(np.tile([0, 0, 0, 0, 0, 1.0], (50, 1)))
    for name, poses in (("gt", gt), ("pred", pred), ("train", train)):
        write_kitti_poses(tmp_path / f"{name}.txt", poses)
    args = ["--gt", str(tmp_path / "gt.txt"), "--pred", str(tmp_path / "pred.txt")]
    result = CliRunner().invoke(app, [*args, "--baselines-from", str(tmp_path / "train.txt")])
    assert result.exit_code == 0, result.output
    rows = {
        line[:20].strip(): line[20:].split()
        for line in result.output.split("against baselines")[1].splitlines()[1:]
    }
    assert set(rows) == {"method", "model", "constant velocity", "zero motion"}
    t_rel = {name: float(values[0]) for name, values in rows.items() if name != "method"}
    # Straight lines: t_rel is the relative speed error, 10%, 33.3% and 100%, times the devkit's
    # (L + 1.5 m) / L, since a segment ends on the first frame beyond its length L.
    assert t_rel["model"] == pytest.approx(10.0, rel=0.015)
    assert t_rel["constant velocity"] == pytest.approx(100 / 3, rel=0.015)
    assert t_rel["zero motion"] == pytest.approx(100.0, rel=0.015)
    assert t_rel["model"] < t_rel["constant velocity"] < t_rel["zero motion"]


@pytest.mark.parametrize(
    ("extra", "fragment"),
    [((), "--map needs --origin"), (("--origin", "49,8", "--heading", "nan"), "--heading must be a finite")],
)
def test_a_map_without_a_usable_origin_is_one_line_and_writes_nothing(tmp_path, kitti_pair, extra, fragment):
    pytest.importorskip("folium", reason="needs the map extra: pip install 'deepvo[map]'")
    gt_path, pred_path, _, _ = kitti_pair
    page = tmp_path / "m.html"
    assert_one_line_error(run("--gt", gt_path, "--pred", pred_path, "--map", page, *extra), fragment)
    assert not page.exists()

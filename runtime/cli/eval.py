"""vo-eval: KITTI odometry errors, ATE and RPE of a predicted trajectory against its ground truth."""

from __future__ import annotations

import json
import math
from enum import Enum
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from ..core.errors import InputError
from ..core.io import atomic_write_text, check_output_paths
from ..core.poses_io import read_kitti_poses, read_tum_trajectory
from ..evaluation.baselines import constant_motion_trajectory, mean_motion, zero_motion_trajectory
from ..evaluation.metrics import (
    EvaluationResult,
    aligned_positions,
    associate_timestamps,
    evaluate,
    format_table,
)
from ..evaluation.plots import PLOT_FORMATS, plot_format, require_matplotlib, save_evaluation_plot
from .common import make_app, reports_errors

app = make_app("Score a predicted trajectory against its ground truth.")


class PoseFormat(str, Enum):
    kitti = "kitti"
    tum = "tum"


class Align(str, Enum):
    none = "none"
    scale = "scale"
    se3 = "se3"
    sim3 = "sim3"


COMMAND_HELP = (
    "Score a predicted trajectory against ground truth: KITTI t_rel (%) and r_rel (deg/100m) over 100-800 m "
    "segments as the KITTI devkit defines them (starts every 10 frames, errors pooled over all segments), "
    "ATE RMSE (m) and frame-to-frame RPE (m, deg). A metric that cannot be computed, e.g. t_rel on a "
    "sequence shorter than 100 m, is null and the reason is printed."
)
ALIGN_HELP = (
    "How to align the prediction to the ground truth (on positions, both starting at their first pose). "
    "none: the raw prediction, as the KITTI devkit scores it. scale: least-squares scale. se3: Umeyama "
    "rotation+translation (ATE only; relative errors cannot see it). sim3: Umeyama with scale (like "
    "evo_ape -as). The default is none because DeepVO regresses metric translations: its scale is part of "
    "what is being measured, and aligning it away would hide the scale drift learned monocular VO suffers "
    "from. For a scale-free monocular method, pass sim3 (or scale); the estimated scale then also applies to "
    "t_rel and RPE."
)


def _read_pair(gt: Path, pred: Path, pose_format: PoseFormat, t_tol: float) -> tuple[np.ndarray, np.ndarray]:
    if pose_format is PoseFormat.kitti:
        gt_poses, pred_poses = read_kitti_poses(gt), read_kitti_poses(pred)
        if len(gt_poses) != len(pred_poses):
            raise InputError(
                f"expected one predicted pose per ground-truth pose in KITTI files, got {len(pred_poses)} in "
                f"{pred} and {len(gt_poses)} in {gt} (use --format tum to associate by timestamp)"
            )
        return gt_poses, pred_poses
    gt_stamps, gt_poses = read_tum_trajectory(gt)
    pred_stamps, pred_poses = read_tum_trajectory(pred)
    gt_idx, pred_idx = associate_timestamps(gt_stamps, pred_stamps, tol_s=t_tol)
    if len(gt_idx) < 2:
        raise InputError(
            f"expected at least 2 predicted timestamps within {t_tol} s of a ground-truth one, got "
            f"{len(gt_idx)} of {len(pred_stamps)} ({pred} against {gt})"
        )
    typer.echo(f"associated {len(gt_idx)} of {len(pred_stamps)} predicted poses within {t_tol} s")
    return gt_poses[gt_idx], pred_poses[pred_idx]


def _check_tolerance(t_tol: float) -> None:
    if not (math.isfinite(t_tol) and t_tol >= 0):
        raise InputError(f"expected --t-tol to be a finite number of seconds >= 0, got {t_tol}")


def _fmt(value: float | None, spec: str) -> str:
    return "null" if value is None else format(value, spec)


def baseline_table(rows: dict[str, EvaluationResult]) -> str:
    """One line per method: the headline metrics side by side."""
    lines = [f"{'method':<20} {'t_rel_%':>9} {'r_rel_deg/100m':>15} {'ATE_m':>9} {'RPE_m':>9} {'RPE_deg':>9}"]
    for name, r in rows.items():
        lines.append(
            f"{name:<20} {_fmt(r.t_rel_pct, '9.2f'):>9} {_fmt(r.r_rel_deg_per_100m, '15.2f'):>15} "
            f"{_fmt(r.ate_rmse_m, '9.3f'):>9} {_fmt(r.rpe_trans_m, '9.4f'):>9} {_fmt(r.rpe_rot_deg, '9.4f'):>9}"
        )
    return "\n".join(lines)


@app.command(help=COMMAND_HELP)
@reports_errors("vo-eval")
def vo_eval(
    gt: Annotated[Path, typer.Option("--gt", help="Ground-truth trajectory file.")],
    pred: Annotated[Path, typer.Option("--pred", help="Predicted trajectory file.")],
    pose_format: Annotated[
        PoseFormat,
        typer.Option(
            "--format",
            help="kitti: 12 numbers per line, one line per frame, equal counts. "
            "tum: 't tx ty tz qx qy qz qw', associated by timestamp.",
        ),
    ] = PoseFormat.kitti,
    align: Annotated[Align, typer.Option("--align", help=ALIGN_HELP)] = Align.none,
    t_tol: Annotated[
        float, typer.Option("--t-tol", help="TUM only: largest timestamp difference (s) to associate.")
    ] = 0.02,
    plot: Annotated[
        Path | None,
        typer.Option(
            "--plot",
            help=f"Write the plot (top-down x-z view and errors per length) as {', '.join(PLOT_FORMATS)}, "
            "chosen by the file's extension.",
        ),
    ] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the metrics as JSON here.")] = None,
    baselines_from: Annotated[
        list[Path] | None,
        typer.Option(
            "--baselines-from",
            help="KITTI pose file of a training sequence (repeatable): also score zero motion and constant "
            "velocity (the mean per-frame motion of these files, the best a model blind to its images can "
            "learn) on the same ground truth, and print the three side by side.",
        ),
    ] = None,
) -> None:
    """Print the metrics table; optionally write the JSON report and the plot."""
    # Refuse unusable options and outputs before any work, so a bad one is the only line printed.
    _check_tolerance(t_tol)
    outputs = [
        (option, path) for option, path in (("--json", json_out), ("--plot", plot)) if path is not None
    ]
    for option, path in outputs:
        if not path.parent.is_dir():
            raise InputError(f"{option} {path}: expected an existing folder to write into, got {path.parent}")
        if path.is_dir():
            raise InputError(f"{option} {path}: expected a file name, got an existing folder")
    check_output_paths(outputs, protected_files=[gt, pred, *(baselines_from or [])])
    if plot is not None:
        plot_format(plot)
        require_matplotlib()
    gt_poses, pred_poses = _read_pair(gt, pred, pose_format, t_tol)
    result = evaluate(gt_poses, pred_poses, align=align.value)
    typer.echo(format_table(result))
    if baselines_from:
        velocity = mean_motion(read_kitti_poses(path) for path in baselines_from)
        rows = {
            "model": result,
            "constant velocity": evaluate(
                gt_poses, constant_motion_trajectory(velocity, len(gt_poses)), align=align.value
            ),
            "zero motion": evaluate(gt_poses, zero_motion_trajectory(len(gt_poses)), align=align.value),
        }
        typer.echo(f"\nagainst baselines (align {align.value}):\n{baseline_table(rows)}")
    if json_out is not None:
        # allow_nan=False: to_json_dict has already turned every non-finite value into null with a reason.
        atomic_write_text(json_out, json.dumps(result.to_json_dict(), indent=2, allow_nan=False) + "\n")
        typer.echo(f"wrote {json_out}")
    if plot is not None:
        # An alignment that failed (a static prediction) leaves nothing better than the raw positions to show.
        plot_align = align.value if result.scale is not None else "none"
        gt_xyz, pred_xyz = aligned_positions(gt_poses, pred_poses, align=plot_align)
        save_evaluation_plot(plot, gt_positions_xyz=gt_xyz, pred_positions_xyz=pred_xyz, result=result)
        typer.echo(f"wrote {plot}")


def main() -> None:
    """The ``vo-eval`` console script."""
    app()

"""vo-eval: KITTI odometry errors, ATE and RPE of a predicted trajectory against its ground truth."""

from __future__ import annotations

import json
import math
from enum import Enum
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from ..errors import InputError
from ..evaluation.alignment import ALIGNMENTS, aligned_positions
from ..evaluation.baselines import baseline_table, score_with_baselines
from ..evaluation.metrics import EvaluationResult, associate_timestamps, evaluate, format_metric, format_table
from ..files import atomic_write_text, check_output_paths
from ..outputs import maps
from ..outputs.plots import PLOT_FORMATS, plot_format, require_matplotlib, save_evaluation_plot
from ..poses.formats import read_kitti_poses, read_tum_trajectory
from ..poses.geodesy import CameraGeoreference, GeoOrigin, camera_to_enu, parse_origin
from .common import make_app, reports_errors

app = make_app("Score a predicted trajectory against its ground truth.")


class PoseFormat(str, Enum):
    kitti = "kitti"
    tum = "tum"


# The choices typer offers, made from the metrics' own list so the two cannot drift apart.
Align = Enum("Align", {name: name for name in ALIGNMENTS}, type=str)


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
FORMAT_HELP = (
    "kitti: 12 numbers per line, one line per frame, equal counts. "
    "tum: 't tx ty tz qx qy qz qw', associated by timestamp."
)
T_TOL_HELP = "TUM only: largest timestamp difference (s) to associate."
PLOT_HELP = (
    f"Write the plot (top-down x-z view and errors per length) as {', '.join(PLOT_FORMATS)}, "
    "chosen by the file's extension."
)
MAP_HELP = (
    "Write an offline HTML map (the map extra: pip install 'deepvo[map]'; needs --origin): the ground truth "
    "(blue) and the prediction as scored, after --align (red), start and end markers, ATE and t_rel."
)
ORIGIN_HELP = "LAT,LON (WGS84 decimal degrees) of the first pose, for --map."
HEADING_HELP = "Compass heading of the first pose's forward axis, degrees clockwise from north, for --map."
BASELINES_HELP = (
    "KITTI pose file of a training sequence (repeatable): also score zero motion and constant "
    "velocity (the mean per-frame motion of these files, the best a model blind to its images can "
    "learn) on the same ground truth, and print the three side by side."
)


def _lat_lon(positions_xyz: np.ndarray, origin: GeoOrigin) -> np.ndarray:
    """(N, 3) positions relative to the first pose -> (N, 2) WGS84 degrees."""
    plane = CameraGeoreference(origin=origin).plane
    lat, lon, _ = plane.to_geodetic(camera_to_enu(positions_xyz, heading_deg=origin.heading_deg))
    return np.stack([lat, lon], axis=1)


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


def _check_options(
    *, t_tol: float, outputs: dict[str, Path | None], inputs: list[Path], origin: str | None, heading: float
) -> GeoOrigin | None:
    """Refuse unusable options and outputs before any work, so a bad one is the only line printed.

    -> where --map puts the first pose, when there is a map to draw.
    """
    if not (math.isfinite(t_tol) and t_tol >= 0):
        raise InputError(f"expected --t-tol to be a finite number of seconds >= 0, got {t_tol}")
    geo = None
    if outputs["--map"] is not None:
        if origin is None:
            raise InputError("--map needs --origin LAT,LON: a map shows where the trajectory is on the globe")
        if not math.isfinite(heading):
            raise InputError(f"--heading must be a finite number of degrees, got {heading}")
        geo = GeoOrigin(*parse_origin(origin), heading_deg=heading)
        maps.require_folium()
    given = [(option, path) for option, path in outputs.items() if path is not None]
    for option, path in given:
        if not path.parent.is_dir():
            raise InputError(f"{option} {path}: expected an existing folder to write into, got {path.parent}")
        if path.is_dir():
            raise InputError(f"{option} {path}: expected a file name, got an existing folder")
    check_output_paths(given, protected_files=inputs)
    if outputs["--plot"] is not None:
        plot_format(outputs["--plot"])
        require_matplotlib()
    return geo


def _map_lines(result: EvaluationResult, shown_align: str) -> tuple[str, ...]:
    """The map's caption: ATE and t_rel as scored, why either is missing, and the alignment shown."""
    ate, t_rel = result.ate_rmse_m, result.t_rel_pct
    return (
        f"ATE {format_metric(ate, '.3f', null='n/a')}" + (" m" if ate is not None else ""),
        f"t_rel {format_metric(t_rel, '.2f', null='n/a')}" + (" %" if t_rel is not None else ""),
        *(result.reasons[key] for key in ("ate_rmse_m", "t_rel_pct") if key in result.reasons),
        f"{result.frames} poses, align {shown_align}",
    )


@app.command(help=COMMAND_HELP)
@reports_errors("vo-eval")
def vo_eval(
    gt: Annotated[Path, typer.Option("--gt", help="Ground-truth trajectory file.")],
    pred: Annotated[Path, typer.Option("--pred", help="Predicted trajectory file.")],
    pose_format: Annotated[PoseFormat, typer.Option("--format", help=FORMAT_HELP)] = PoseFormat.kitti,
    align: Annotated[Align, typer.Option("--align", help=ALIGN_HELP)] = Align["none"],
    t_tol: Annotated[float, typer.Option("--t-tol", help=T_TOL_HELP)] = 0.02,
    plot: Annotated[Path | None, typer.Option("--plot", help=PLOT_HELP)] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the metrics as JSON here.")] = None,
    map_path: Annotated[Path | None, typer.Option("--map", help=MAP_HELP, show_default=False)] = None,
    origin: Annotated[str | None, typer.Option("--origin", help=ORIGIN_HELP, show_default=False)] = None,
    heading: Annotated[float, typer.Option("--heading", help=HEADING_HELP)] = 0.0,
    baselines_from: Annotated[
        list[Path] | None, typer.Option("--baselines-from", help=BASELINES_HELP)
    ] = None,
) -> None:
    """Print the metrics table; optionally write the JSON report and the plot."""
    outputs = {"--json": json_out, "--plot": plot, "--map": map_path}
    inputs = [gt, pred, *(baselines_from or [])]
    geo = _check_options(t_tol=t_tol, outputs=outputs, inputs=inputs, origin=origin, heading=heading)
    gt_poses, pred_poses = _read_pair(gt, pred, pose_format, t_tol)
    result = evaluate(gt_poses, pred_poses, align=align.value)
    typer.echo(format_table(result))
    if baselines_from:
        rows = score_with_baselines(
            gt_poses,
            result,
            training_trajectories_world_cam=(read_kitti_poses(path) for path in baselines_from),
            align=align.value,
        )
        typer.echo(f"\nagainst baselines (align {align.value}):\n{baseline_table(rows)}")
    if json_out is not None:
        # allow_nan=False: to_json_dict has already turned every non-finite value into null with a reason.
        atomic_write_text(json_out, json.dumps(result.to_json_dict(), indent=2, allow_nan=False) + "\n")
        typer.echo(f"wrote {json_out}")
    if plot is not None or map_path is not None:
        # An alignment that failed (a static prediction) leaves nothing better than the raw positions to show.
        shown_align = align.value if result.scale is not None else "none"
        gt_xyz, pred_xyz = aligned_positions(gt_poses, pred_poses, align=shown_align)
    if plot is not None:
        save_evaluation_plot(plot, gt_positions_xyz=gt_xyz, pred_positions_xyz=pred_xyz, result=result)
        typer.echo(f"wrote {plot}")
    if map_path is not None:
        maps.save_eval_map(
            map_path,
            gt_lat_lon=_lat_lon(gt_xyz, geo),
            pred_lat_lon=_lat_lon(pred_xyz, geo),
            title=f"deepvo: {pred.name} against {gt.name}",
            lines=_map_lines(result, shown_align),
        )
        typer.echo(f"wrote {map_path}")


def main() -> None:
    """The ``vo-eval`` console script."""
    app()

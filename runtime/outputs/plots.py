"""Trajectory plots: one run on its own (vo-run --plot), and a run against its ground truth (vo-eval --plot).

Both are written as PNG, PDF or SVG, as the file's extension says.

matplotlib is an optional extra (``deepvo[plot]``), imported only when a plot is drawn. The figure
renders through the Agg canvas directly, so drawing never switches the caller's pyplot backend.
"""

from __future__ import annotations

import io
import textwrap
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError, OutputError
from ..evaluation.metrics import EvaluationResult
from ..files import atomic_write_bytes
from ..poses.geodesy import camera_to_enu

if TYPE_CHECKING:
    from matplotlib.figure import Figure

PLOT_FORMATS = ("png", "pdf", "svg")
GT_COLOUR = "#222222"
PRED_COLOUR = "#d62728"
START_COLOUR = "#2ca02c"
END_COLOUR = "#111111"
SPEED_CMAP = "viridis"
# Markers of the frames whose pose was not measured, by the CSV's motion value.
MARK_STYLES = {"held": ("x", "#ff7f0e"), "skipped": ("+", "#e377c2")}


def plot_format(path: str | Path) -> str:
    """The format a plot file's extension asks for; an extension other than PLOT_FORMATS is an InputError."""
    suffix = Path(path).suffix.lower().lstrip(".")
    if suffix not in PLOT_FORMATS:
        raise InputError(
            f"--plot {path}: expected a file ending in {', '.join('.' + f for f in PLOT_FORMATS)}, got "
            f"{'.' + suffix if suffix else 'no extension'}"
        )
    return suffix


def require_matplotlib():
    """matplotlib's (Figure, FigureCanvasAgg), or an InputError naming the extra to install."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise InputError(
            "plotting needs matplotlib, which is not installed: pip install 'deepvo[plot]'"
        ) from None
    return Figure, FigureCanvasAgg


def _draw_top_down(ax, gt_positions_xyz: np.ndarray, pred_positions_xyz: np.ndarray, result) -> None:
    # KITTI cameras look along z with x to the right, so x-z is the bird's-eye view of the road.
    ax.plot(gt_positions_xyz[:, 0], gt_positions_xyz[:, 2], color=GT_COLOUR, lw=2, label="ground truth")
    scale = ", failed: unaligned" if result.scale is None else f", scale {result.scale:.3f}"
    ax.plot(
        pred_positions_xyz[:, 0],
        pred_positions_xyz[:, 2],
        color=PRED_COLOUR,
        lw=1.5,
        label=f"prediction (align {result.align}{scale})",
    )
    ax.plot(*gt_positions_xyz[0, [0, 2]], "o", color="#2ca02c", ms=9, label="start")
    ax.plot(*gt_positions_xyz[-1, [0, 2]], "s", color=GT_COLOUR, ms=8, label="end (ground truth)")
    ax.plot(*pred_positions_xyz[-1, [0, 2]], "s", color=PRED_COLOUR, ms=8, label="end (prediction)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m] (right)")
    ax.set_ylabel("z [m] (forward)")
    ate = "n/a" if result.ate_rmse_m is None else f"{result.ate_rmse_m:.2f} m"
    ax.set_title(f"top-down view: {result.frames} frames, {result.gt_length_m:.0f} m, ATE {ate}")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=9)


def _draw_per_length(ax, result: EvaluationResult, attribute: str, name: str, unit: str) -> None:
    entries = [e for e in result.per_length if getattr(e, attribute) is not None]
    ax.set_xlabel("segment length [m]")
    ax.set_ylabel(f"{name} [{unit}]")
    pooled = getattr(result, attribute)
    if not entries or pooled is None:
        ax.set_title(f"{name}: not computed")
        ax.set_xticks([])
        ax.set_yticks([])
        reason = textwrap.fill(result.reasons.get(attribute, "not computed"), width=45)
        ax.text(0.5, 0.5, reason, ha="center", va="center", transform=ax.transAxes)
        return
    lengths = [e.length_m for e in entries]
    ax.plot(lengths, [getattr(e, attribute) for e in entries], "o-", color=PRED_COLOUR)
    ax.set_xticks(lengths)
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.set_title(f"{name}: {pooled:.3f} {unit} over {result.segments} segments")


def save_evaluation_plot(
    path: str | Path,
    *,
    gt_positions_xyz: np.ndarray,
    pred_positions_xyz: np.ndarray,
    result: EvaluationResult,
) -> Path:
    """Write the plot in the format its extension names: the x-z trajectories left, errors per length right."""
    file_format = plot_format(path)
    Figure, FigureCanvasAgg = require_matplotlib()
    fig = Figure(figsize=(13, 6.5), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, 2, width_ratios=(1.3, 1.0))
    _draw_top_down(fig.add_subplot(grid[:, 0]), gt_positions_xyz, pred_positions_xyz, result)
    _draw_per_length(fig.add_subplot(grid[0, 1]), result, "t_rel_pct", "translational error", "%")
    _draw_per_length(
        fig.add_subplot(grid[1, 1]), result, "r_rel_deg_per_100m", "rotational error", "deg/100m"
    )
    return _write_figure(fig, Path(path), file_format)


def _write_figure(fig, path: Path, file_format: str) -> Path:
    buffer = io.BytesIO()
    # metadata without dates, so one plot of one result is the same bytes every time
    fig.savefig(buffer, format=file_format, metadata=_STABLE_METADATA.get(file_format))
    try:
        atomic_write_bytes(path, buffer.getvalue())
    except OutputError as exc:
        raise InputError(f"{path}: cannot write the plot ({exc})") from None
    return path


_STABLE_METADATA = {"pdf": {"CreationDate": None}, "svg": {"Date": None}}


def segment_speeds(times_s: np.ndarray, distance_m: np.ndarray) -> np.ndarray:
    """(N,) times and cumulative distances -> (N-1,) mean speed of each step in m/s (NaN where time stands still)."""
    dt = np.diff(np.asarray(times_s, dtype=np.float64))
    dd = np.diff(np.asarray(distance_m, dtype=np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(dt > 0, dd / dt, np.nan)


def run_figure(
    *,
    positions_xyz: np.ndarray,
    times_s: np.ndarray,
    distance_m: np.ndarray,
    frames: int | None = None,
    heading_deg: float | None = None,
    marks: dict[str, np.ndarray] | None = None,
    title: str = "",
) -> Figure:
    """The matplotlib Figure of one run seen from above, no ground truth needed.

    ``positions_xyz`` (N, 3) are camera positions in the frame-0 camera frame with their times
    and cumulative distance. The track is coloured by speed, starts at a green dot and ends at a
    black square, on a grid in metres; the title gives the frame count (``frames``, default N),
    the distance and the duration. Without ``heading_deg`` the view is the frame-0 camera's x-z
    plane; with it (the compass heading of the frame-0 forward axis) it is east-north, north up,
    with a north arrow. ``marks`` maps a name (``held``, ``skipped``) to (M, 3) positions of
    frames to mark.
    """
    Figure, FigureCanvasAgg = require_matplotlib()
    import matplotlib
    from matplotlib.collections import LineCollection

    positions = np.asarray(positions_xyz, dtype=np.float64)
    n = len(positions)
    if n == 0 or positions.shape != (n, 3) or len(times_s) != n or len(distance_m) != n:
        raise InputError(
            f"a run plot needs (N, 3) positions with one time and distance each, N >= 1; got positions "
            f"{positions.shape}, {len(times_s)} times and {len(distance_m)} distances"
        )

    def view(xyz: np.ndarray) -> np.ndarray:
        # KITTI cameras look along z with x to the right, so x-z is the bird's-eye view of the road.
        if heading_deg is None:
            return np.asarray(xyz, dtype=np.float64).reshape(-1, 3)[:, [0, 2]]
        return camera_to_enu(np.asarray(xyz, dtype=np.float64).reshape(-1, 3), heading_deg=heading_deg)[:, :2]

    xy = view(positions)
    fig = Figure(figsize=(8, 7), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    speeds = segment_speeds(times_s, distance_m)
    if n > 1:
        cmap = matplotlib.colormaps[SPEED_CMAP].with_extremes(bad="#bbbbbb")
        line = LineCollection(np.stack([xy[:-1], xy[1:]], axis=1), cmap=cmap, linewidths=2.5, zorder=2)
        line.set_array(speeds)  # (N-1,) one colour per step
        if np.any(np.isfinite(speeds)):
            line.set_clim(0.0, max(float(np.nanmax(speeds)), 1e-3))
            fig.colorbar(line, ax=ax, label="speed [m/s]", shrink=0.8)
        ax.add_collection(line)
    ax.plot(*xy[0], "o", color=START_COLOUR, ms=10, label="start", zorder=4)
    ax.plot(*xy[-1], "s", color=END_COLOUR, ms=9, label="end", zorder=4)
    for name, marked_xyz in (marks or {}).items():
        marked = view(marked_xyz)
        if len(marked):
            symbol, colour = MARK_STYLES.get(name, ("x", "#7f7f7f"))
            ax.plot(*marked.T, symbol, color=colour, ms=8, mew=2, label=f"{name} ({len(marked)})", zorder=3)
    # A metre grid with the same spacing on both axes: equal aspect, the view grown to fit the track.
    ax.update_datalim(xy)
    ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.35)
    if heading_deg is None:
        ax.set_xlabel("x [m] (right of the frame-0 camera)")
        ax.set_ylabel("z [m] (forward of the frame-0 camera)")
    else:
        ax.set_xlabel("east [m]")
        ax.set_ylabel("north [m]")
        ax.annotate(
            "N",
            xy=(0.06, 0.97),
            xytext=(0.06, 0.85),
            xycoords="axes fraction",
            ha="center",
            va="center",
            fontsize=14,
            fontweight="bold",
            arrowprops={"arrowstyle": "-|>", "color": "black", "lw": 2},
        )
    duration_s = float(times_s[-1] - times_s[0])
    summary = (
        f"{frames if frames is not None else n} frames, {float(distance_m[-1]):.1f} m in {duration_s:.1f} s"
    )
    ax.set_title(f"{title}: {summary}" if title else summary)
    ax.legend(loc="best", fontsize=9)
    return fig


def save_run_plot(path: str | Path, **run) -> Path:
    """Write :func:`run_figure` as PNG, PDF or SVG, as ``path``'s extension says."""
    file_format = plot_format(path)
    return _write_figure(run_figure(**run), Path(path), file_format)

"""Evaluation plots: a top-down trajectory view and the KITTI errors per segment length (PNG, PDF or SVG).

matplotlib is an optional extra (``deepvo[plot]``), imported only when a plot is drawn. The figure
renders through the Agg canvas directly, so drawing never switches the caller's pyplot backend.
"""

from __future__ import annotations

import io
import textwrap
from pathlib import Path

import numpy as np

from ..core.errors import InputError, OutputError
from ..core.io import atomic_write_bytes
from .metrics import EvaluationResult

PLOT_FORMATS = ("png", "pdf", "svg")
GT_COLOUR = "#222222"
PRED_COLOUR = "#d62728"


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
    path = Path(path)
    buffer = io.BytesIO()
    # metadata without dates, so one plot of one result is the same bytes every time
    fig.savefig(buffer, format=file_format, metadata=_STABLE_METADATA.get(file_format))
    try:
        atomic_write_bytes(path, buffer.getvalue())
    except OutputError as exc:
        raise InputError(f"{path}: cannot write the plot ({exc})") from None
    return path


_STABLE_METADATA = {"pdf": {"CreationDate": None}, "svg": {"Date": None}}

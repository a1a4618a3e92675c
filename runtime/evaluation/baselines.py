"""Trajectories a model must beat: zero motion, and constant velocity learned from training poses."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ..errors import InputError
from ..poses.se3 import absolute_to_relative, relative_to_absolute
from .metrics import EvaluationResult, evaluate, format_metric


def mean_motion(trajectories_world_cam: Iterable[np.ndarray]) -> np.ndarray:
    """(6,) mean per-frame motion [yaw, pitch, roll, tx, ty, tz] over (N_i, 4, 4) training trajectories.

    This is what a model that ignores its images can learn at best under an MSE loss: a car
    cruising at the training set's mean speed and turn rate.
    """
    motions = [absolute_to_relative(poses) for poses in trajectories_world_cam if len(poses) > 1]
    if not motions:
        raise InputError("expected at least one training trajectory of two or more poses for a baseline")
    return np.concatenate(motions).mean(axis=0)


def constant_motion_trajectory(motion_6: np.ndarray, frames: int) -> np.ndarray:
    """(frames, 4, 4) poses from the identity, repeating one (6,) motion every frame."""
    return relative_to_absolute(np.tile(np.asarray(motion_6, dtype=np.float64), (frames - 1, 1)))


def zero_motion_trajectory(frames: int) -> np.ndarray:
    """(frames, 4, 4) identity poses: a camera that never moves."""
    return np.repeat(np.eye(4)[None], frames, axis=0)


def score_with_baselines(
    gt_poses_world_cam: np.ndarray,
    model: EvaluationResult,
    *,
    training_trajectories_world_cam: Iterable[np.ndarray],
    align: str,
) -> dict[str, EvaluationResult]:
    """The model's scores beside constant velocity (the training poses' mean motion) and zero motion."""
    velocity = mean_motion(training_trajectories_world_cam)
    frames = len(gt_poses_world_cam)
    return {
        "model": model,
        "constant velocity": evaluate(
            gt_poses_world_cam, constant_motion_trajectory(velocity, frames), align=align
        ),
        "zero motion": evaluate(gt_poses_world_cam, zero_motion_trajectory(frames), align=align),
    }


def baseline_table(rows: dict[str, EvaluationResult]) -> str:
    """One line per method: the headline metrics side by side."""
    lines = [f"{'method':<20} {'t_rel_%':>9} {'r_rel_deg/100m':>15} {'ATE_m':>9} {'RPE_m':>9} {'RPE_deg':>9}"]
    for name, r in rows.items():
        lines.append(
            f"{name:<20} {format_metric(r.t_rel_pct, '9.2f'):>9} {format_metric(r.r_rel_deg_per_100m, '15.2f'):>15} "
            f"{format_metric(r.ate_rmse_m, '9.3f'):>9} {format_metric(r.rpe_trans_m, '9.4f'):>9} {format_metric(r.rpe_rot_deg, '9.4f'):>9}"
        )
    return "\n".join(lines)

"""Trajectories a model must beat: zero motion, and constant velocity learned from training poses."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ..errors import InputError
from ..poses.se3 import absolute_to_relative, relative_to_absolute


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

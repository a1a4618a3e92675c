"""Baseline trajectories: the mean training motion and a camera that never moves."""

from __future__ import annotations

import numpy as np
import pytest

from deepvo.runtime.errors import InputError
from deepvo.runtime.evaluation.baselines import (
    constant_motion_trajectory,
    mean_motion,
    zero_motion_trajectory,
)
from deepvo.runtime.poses.se3 import absolute_to_relative, relative_to_absolute


def test_mean_motion_pools_every_step_of_every_trajectory():
    slow = relative_to_absolute(np.tile([0, 0, 0, 0, 0, 1.0], (3, 1)))  # 3 steps of 1 m
    fast = relative_to_absolute(np.tile([0.1, 0, 0, 0, 0, 3.0], (1, 1)))  # 1 step of 3 m, turning
    np.testing.assert_allclose(mean_motion([slow, fast]), [0.025, 0, 0, 0, 0, 1.5], atol=1e-12)


def test_constant_motion_repeats_the_motion_from_the_identity():
    motion = np.array([0.02, 0.0, 0.0, 0.0, 0.0, 1.2])
    poses = constant_motion_trajectory(motion, 11)
    assert poses.shape == (11, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4))
    np.testing.assert_allclose(absolute_to_relative(poses), np.tile(motion, (10, 1)), atol=1e-12)


def test_zero_motion_stays_at_the_identity():
    poses = zero_motion_trajectory(4)
    np.testing.assert_array_equal(poses, np.repeat(np.eye(4)[None], 4, axis=0))


def test_no_usable_training_trajectory():
    with pytest.raises(InputError, match="at least one training trajectory"):
        mean_motion([np.eye(4)[None]])

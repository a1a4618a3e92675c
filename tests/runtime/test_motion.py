"""MotionEstimator: the per-pair choice between the head's motion, geometry and standstill."""

from __future__ import annotations

import numpy as np
import pytest

from deepvo.runtime.camera.intrinsics import KITTI_INTRINSICS, IntrinsicsSpec
from deepvo.runtime.errors import InputError
from deepvo.runtime.motion.estimator import MotionEstimator
from deepvo.runtime.poses.se3 import euler_to_matrix, matrix_to_euler

HEAD = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.9])
K = KITTI_INTRINSICS
SPEC = IntrinsicsSpec("test", fx_fy_cx_cy=(K.fx, K.fy, K.cx, K.cy))


def estimator(**options) -> MotionEstimator:
    motion = MotionEstimator(intrinsics=SPEC, width=192, height=64, **options)
    motion.set_source_size(width=K.width, height=K.height)
    return motion


def frame(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (3, 64, 192)).astype(np.float32)


def head() -> np.ndarray:
    return HEAD


def test_deepvo_mode_is_the_head_exactly():
    motion = estimator(mode="deepvo")
    motion.prime(frame())
    out, label, scale = motion.estimate(frame(1), np.zeros((1, 2, 64, 192), np.float32), head)
    assert (label, scale) == ("head", "head") and out is HEAD


def test_standstill_is_zero_motion_and_noise_falls_back_to_the_head():
    motion = estimator()
    motion.prime(frame())
    out, label, scale = motion.estimate(frame(1), np.zeros((1, 2, 64, 192), np.float32), head)
    assert (label, scale) == ("static", "none") and not out.any()
    noise = np.random.default_rng(2).normal(0, 5, (1, 2, 64, 192)).astype(np.float32)
    out, label, scale = motion.estimate(frame(2), noise, head)  # no camera motion explains random flow
    assert (label, scale) == ("head", "head")
    np.testing.assert_array_equal(out, HEAD)


def test_too_little_parallax_keeps_the_rotation_and_does_not_move():
    # A car that only turns (or stands and turns): the flow is that of a rotation, for every depth.
    motion = estimator()
    camera = K.scaled(width=192, height=64)
    R_prev_curr = euler_to_matrix(np.array([0.02, -0.004, 0.001]))
    v, u = np.mgrid[0:64, 0:192].astype(np.float64)
    rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], axis=-1)
    turned = rays @ R_prev_curr  # X_curr = R_prev_curr^T X_prev, row vectors
    flow = np.stack(
        [
            camera.fx * turned[..., 0] / turned[..., 2] + camera.cx - u,
            camera.fy * turned[..., 1] / turned[..., 2] + camera.cy - v,
        ]
    )[None].astype(np.float32)
    motion.prime(frame())
    out, label, scale = motion.estimate(frame(1), flow, head)
    assert (label, scale) == ("rotation", "none")
    np.testing.assert_allclose(out[:3], matrix_to_euler(R_prev_curr), atol=1e-4)
    assert not out[3:].any()


def test_options_are_checked():
    with pytest.raises(InputError, match="motion mode"):
        estimator(mode="magic")
    with pytest.raises(InputError, match="scale source"):
        estimator(scale="gps")
    with pytest.raises(InputError, match="camera height"):
        estimator(camera_height_m=0.0)


def test_a_turn_about_the_road_normal_is_kept_and_pitch_and_roll_to_it_are_dropped():
    import cv2

    from deepvo.runtime.motion.estimator import turn_about

    normal = np.array([0.02, 0.996, 0.08])
    normal /= np.linalg.norm(normal)
    yaw = cv2.Rodrigues(0.03 * normal)[0]
    np.testing.assert_allclose(turn_about(yaw, normal), yaw, atol=1e-12)
    across = np.cross(normal, [0.0, 0.0, 1.0])
    across /= np.linalg.norm(across)
    np.testing.assert_allclose(turn_about(cv2.Rodrigues(0.01 * across)[0], normal), np.eye(3), atol=1e-12)
    both = cv2.Rodrigues(0.03 * normal + 0.002 * across)[0]
    assert np.degrees(np.arccos((np.trace(turn_about(both, normal).T @ yaw) - 1) / 2)) < 0.01

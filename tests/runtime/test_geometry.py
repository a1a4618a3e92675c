"""Pose geometry: conventions, exact round trips on real KITTI ground truth, long-stream stability."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deepvo.runtime.errors import InputError
from deepvo.runtime.poses import se3 as g
from deepvo.runtime.poses.formats import read_kitti_poses


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    motions = np.concatenate([rng.normal(0, 0.05, (n - 1, 3)), rng.normal(0, 1.0, (n - 1, 3))], axis=1)
    return g.relative_to_absolute(motions)


def test_yaw_is_rotation_about_camera_y_axis():
    # Positive yaw about the y (down) axis turns the forward axis z towards +x (right).
    R = g.euler_to_matrix(np.array([np.pi / 2, 0.0, 0.0]))
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    # Pitch is about x, roll about z.
    np.testing.assert_allclose(
        g.euler_to_matrix(np.array([0, np.pi / 2, 0])) @ [0, 1, 0], [0, 0, 1], atol=1e-12
    )
    np.testing.assert_allclose(
        g.euler_to_matrix(np.array([0, 0, np.pi / 2])) @ [1, 0, 0], [0, 1, 0], atol=1e-12
    )


def test_intrinsic_yxz_order():
    yaw, pitch, roll = 0.3, -0.2, 0.1
    R = g.euler_to_matrix(np.array([yaw, pitch, roll]))
    Ry = g.euler_to_matrix(np.array([yaw, 0, 0]))
    Rx = g.euler_to_matrix(np.array([0, pitch, 0]))
    Rz = g.euler_to_matrix(np.array([0, 0, roll]))
    np.testing.assert_allclose(R, Ry @ Rx @ Rz, atol=1e-12)
    np.testing.assert_allclose(g.matrix_to_euler(R), [yaw, pitch, roll], atol=1e-12)


def test_matrix_to_euler_matches_scipy_and_survives_gimbal_lock():
    # The closed form must be scipy's intrinsic 'YXZ' exactly, so old trajectories still read the same.
    R = Rotation.random(500, random_state=4).as_matrix()
    np.testing.assert_allclose(g.matrix_to_euler(R), Rotation.from_matrix(R).as_euler("YXZ"), atol=1e-12)
    assert g.matrix_to_euler(R).shape == (500, 3)
    for pitch in (np.pi / 2, -np.pi / 2):  # only yaw +- roll is defined there; the angles must rebuild R
        locked = g.euler_to_matrix(np.array([0.3, pitch, 0.2]))
        angles = g.matrix_to_euler(locked)
        assert angles[2] == 0.0
        np.testing.assert_allclose(g.euler_to_matrix(angles), locked, atol=1e-12)


def test_relative_motion_is_in_previous_camera_frame():
    # Camera turned 90 degrees right (yaw +90) then drives 1 m forward: in the world that is +x.
    T_world_prev = g.vec6_to_pose(np.array([np.pi / 2, 0, 0, 0, 0, 0]))
    T_prev_curr = g.vec6_to_pose(np.array([0, 0, 0, 0, 0, 1.0]))
    T_world_curr = T_world_prev @ T_prev_curr
    np.testing.assert_allclose(T_world_curr[:3, 3], [1, 0, 0], atol=1e-12)
    motions = g.absolute_to_relative(np.stack([T_world_prev, T_world_curr]))
    np.testing.assert_allclose(motions[0], [0, 0, 0, 0, 0, 1], atol=1e-12)


def test_invert_and_homogeneous():
    poses = random_poses(20)
    np.testing.assert_allclose(g.invert(poses) @ poses, np.broadcast_to(np.eye(4), poses.shape), atol=1e-12)
    np.testing.assert_array_equal(g.to_homogeneous(poses[:, :3, :].reshape(-1, 12)), poses)
    with pytest.raises(ValueError, match="expected poses of shape"):
        g.to_homogeneous(np.zeros((2, 5)))


def test_relative_absolute_round_trip_random():
    poses = random_poses(200)
    back = g.relative_to_absolute(g.absolute_to_relative(poses))
    np.testing.assert_allclose(back, poses, atol=1e-9)


def test_integrator_keeps_rotations_orthonormal_over_long_streams():
    rng = np.random.default_rng(1)
    integrator = g.PoseIntegrator()
    for _ in range(20000):
        T = integrator.step(np.concatenate([rng.normal(0, 0.02, 3), [0, 0, 1.0]]))
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


def test_orthonormalize_projects_to_nearest_rotation():
    R = g.euler_to_matrix(np.array([0.4, 0.1, -0.2]))
    noisy = R + 1e-4 * np.random.default_rng(2).normal(size=(3, 3))
    fixed = g.orthonormalize(noisy)
    np.testing.assert_allclose(fixed.T @ fixed, np.eye(3), atol=1e-12)
    assert np.abs(fixed - R).max() < 1e-3


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_orthonormalize_refuses_non_finite_matrices_with_a_clear_error(bad):
    stack = np.stack([np.eye(3)] * 4)
    stack[2, 1, 0] = bad
    with pytest.raises(InputError, match="1 non-finite entries .* shape \\(4, 3, 3\\)"):
        g.orthonormalize(stack)
    motions = np.zeros((5, 6))
    motions[3, 0] = bad  # a diverged model's angle reaches the integrator as a clear error too
    with pytest.raises(InputError, match="non-finite"):
        g.relative_to_absolute(motions)


def test_rotation_angle_exact_near_zero_and_pi():
    for angle in (1e-10, 1e-6, 0.5, np.pi - 1e-6):
        R = g.euler_to_matrix(np.array([angle, 0, 0]))
        assert g.rotation_angle(R) == pytest.approx(angle, rel=1e-6, abs=1e-15)
    assert g.rotation_angle(np.eye(3)) == 0.0


def test_quaternion_round_trip_and_sign():
    poses = random_poses(50, seed=3)
    q = g.matrix_to_quaternion_wxyz(poses[:, :3, :3])
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(g.quaternion_wxyz_to_matrix(q), poses[:, :3, :3], atol=1e-12)


def test_change_camera_frame_keeps_relative_motion_consistent():
    poses0 = random_poses(30, seed=4)
    T_cam0_cam1 = np.eye(4)
    T_cam0_cam1[0, 3] = 0.54
    poses1 = g.change_camera_frame(poses0, T_cam0_cam1)
    np.testing.assert_allclose(poses1[0], np.eye(4), atol=1e-12)
    # A rig moving rigidly: camera 1's world position is camera 0's pose applied to the offset.
    world1 = poses0 @ T_cam0_cam1
    np.testing.assert_allclose(T_cam0_cam1 @ poses1, world1, atol=1e-12)


def test_path_length():
    positions = np.array([[0, 0, 0], [3, 4, 0], [3, 4, 2.0]])
    np.testing.assert_allclose(g.path_length(positions), [0, 5, 7])


def test_kitti_ground_truth_round_trips_exactly(shared_data):
    files = sorted((shared_data / "kitti_gt_poses").glob("[0-9][0-9].txt"))
    assert len(files) == 11
    for path in files:
        poses = read_kitti_poses(path)
        back = g.relative_to_absolute(g.absolute_to_relative(poses))
        position_err = np.abs(back[:, :3, 3] - poses[:, :3, 3]).max()
        rotation_err = g.rotation_angle(np.swapaxes(back[:, :3, :3], 1, 2) @ poses[:, :3, :3]).max()
        assert position_err < 1e-6, f"{path.name}: position error {position_err} m"
        assert rotation_err < 1e-9, f"{path.name}: rotation error {rotation_err} rad"

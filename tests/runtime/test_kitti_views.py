"""Real KITTI frames as a narrower lens and a turned camera: the derived truth fits the derived images."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from deepvo.runtime.camera.calibration import read_calibration
from deepvo.runtime.errors import InputError
from deepvo.runtime.poses.formats import read_kitti_poses
from deepvo.runtime.synth.kitti_views import derive_kitti_view


def epipolar_px(K: np.ndarray, T_i_j: np.ndarray, pts_i: np.ndarray, pts_j: np.ndarray) -> np.ndarray:
    """Distance in pixels of each pts_j from the epipolar line of its pts_i, for camera j at T_i_j in camera i."""
    T_j_i = np.linalg.inv(T_i_j)
    R, t = T_j_i[:3, :3], T_j_i[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(K).T @ tx @ R @ np.linalg.inv(K)
    lines = np.c_[pts_i, np.ones(len(pts_i))] @ F.T
    return np.abs(np.sum(lines * np.c_[pts_j, np.ones(len(pts_j))], axis=1)) / np.hypot(
        lines[:, 0], lines[:, 1]
    )


def tracks(image_i: np.ndarray, image_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    corners = cv2.goodFeaturesToTrack(image_i, 400, 0.01, 8)
    moved, status, _ = cv2.calcOpticalFlowPyrLK(image_i, image_j, corners, None, winSize=(21, 21), maxLevel=4)
    ok = status.ravel() == 1
    return corners.reshape(-1, 2)[ok], moved.reshape(-1, 2)[ok]


def read(view, index: int) -> np.ndarray:
    return cv2.imread(str(view.sequence_dir / "image_0" / f"{index:06d}.png"), cv2.IMREAD_GRAYSCALE)


def test_centred_crop_is_a_narrower_lens(shared_data, tmp_path):
    source = shared_data / "kitti_clip"
    view = derive_kitti_view(source, tmp_path, width=640, height=300)
    full = cv2.imread(str(source / "sequences" / "06" / "image_0" / "000007.png"), cv2.IMREAD_GRAYSCALE)
    x0, y0 = (full.shape[1] - 640) // 2, (full.shape[0] - 300) // 2
    assert np.array_equal(read(view, 7), full[y0 : y0 + 300, x0 : x0 + 640])
    k = read_calibration(view.sequence_dir / "calib.txt", camera=0).resolve(width=640, height=300)
    assert k.fx == pytest.approx(707.0912) and k.cx == pytest.approx(601.8873 - x0)
    assert k.hfov_deg == pytest.approx(math.degrees(2 * math.atan(320 / 707.0912)))
    # A crop leaves the camera where it was: the poses are the source's.
    assert np.allclose(
        read_kitti_poses(view.root / "poses" / "06.txt"), read_kitti_poses(source / "poses" / "06.txt")
    )


def median_epipolar_px(view, poses: np.ndarray, i: int, j: int) -> float:
    pts_i, pts_j = tracks(read(view, i), read(view, j))
    assert len(pts_i) > 100
    return float(np.median(epipolar_px(view.intrinsics.K, np.linalg.inv(poses[i]) @ poses[j], pts_i, pts_j)))


def test_turned_camera_fits_its_rotated_truth(shared_data, tmp_path):
    source = shared_data / "kitti_clip"
    crop = {"width": 900, "height": 200}
    level = derive_kitti_view(source, tmp_path / "level", **crop)
    view = derive_kitti_view(source, tmp_path / "turned", **crop, pitch_down_deg=5.0, roll_deg=2.0)
    poses = read_kitti_poses(view.root / "poses" / "06.txt")
    assert np.allclose(poses[0], np.eye(4))
    # The wrong convention, R where R^T belongs, for comparison.
    original = read_kitti_poses(source / "poses" / "06.txt")
    W = np.eye(4)
    W[:3, :3] = view.R_cam_new.T
    wrong = np.linalg.inv(original[0] @ W) @ original @ W
    # KITTI's own poses leave about a pixel here (frames 10 and 14, 4.5 m apart): the turned view
    # must fit its derived truth as well as the level crop fits the recorded one.
    baseline = median_epipolar_px(level, original, 10, 14)
    right = median_epipolar_px(view, poses, 10, 14)
    assert right < 1.3 * baseline + 0.2, (right, baseline)
    assert median_epipolar_px(view, wrong, 10, 14) > 3 * right
    # The road ahead was level: turned down, the old optical axis is pitch_down above the new one.
    forward_old = view.R_cam_new.T @ [0.0, 0.0, 1.0]
    assert math.degrees(math.atan2(-forward_old[1], forward_old[2])) == pytest.approx(5.0, abs=0.2)


def test_a_crop_past_the_turned_view_is_refused(shared_data, tmp_path):
    with pytest.raises(InputError, match="reaches past the source frame"):
        derive_kitti_view(shared_data / "kitti_clip", tmp_path, pitch_down_deg=5.0)

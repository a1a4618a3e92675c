"""KITTI and TUM pose files: round trips and every malformed-row case."""

from __future__ import annotations

import numpy as np
import pytest

from deepvo.runtime.errors import InputError
from deepvo.runtime.poses.formats import (
    read_kitti_poses,
    read_tum_trajectory,
    write_kitti_poses,
    write_tum_trajectory,
)
from deepvo.runtime.poses.se3 import relative_to_absolute


@pytest.fixture
def poses():
    rng = np.random.default_rng(0)
    motions = np.concatenate([rng.normal(0, 0.05, (24, 3)), rng.normal(0, 1.0, (24, 3))], axis=1)
    return relative_to_absolute(motions)


def test_kitti_round_trip(tmp_path, poses):
    path = tmp_path / "poses.txt"
    write_kitti_poses(path, poses)
    lines = path.read_text().splitlines()
    assert len(lines) == len(poses) and all(len(line.split()) == 12 for line in lines)
    np.testing.assert_allclose(read_kitti_poses(path), poses, atol=1e-8)


def test_tum_round_trip(tmp_path, poses):
    path = tmp_path / "traj.tum"
    times = np.arange(len(poses)) * 0.1 + 1000.0
    write_tum_trajectory(path, times, poses)
    times_back, poses_back = read_tum_trajectory(path)
    np.testing.assert_allclose(times_back, times, atol=1e-9)
    np.testing.assert_allclose(poses_back, poses, atol=1e-8)


def test_tum_needs_one_timestamp_per_pose(tmp_path, poses):
    with pytest.raises(ValueError, match="one timestamp per pose"):
        write_tum_trajectory(tmp_path / "t.txt", np.zeros(3), poses)


def test_real_kitti_file_reads(shared_data):
    poses = read_kitti_poses(shared_data / "kitti_gt_poses" / "04.txt")
    assert poses.shape == (271, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)


IDENTITY_ROW = "1 0 0 0 0 1 0 0 0 0 1 0"


@pytest.mark.parametrize(
    ("second_row", "message"),
    [
        ("1 0 0 0 0 1 0 0 0 0 1", "expected 12 numbers per KITTI row, got 11"),
        ("1 0 0 0 0 1 0 0 0 0 1 x", "non-numeric"),
        ("1 0 0 0 0 1 0 0 0 0 1 nan", "non-finite"),
        ("1 0 0 0 0 1 0 0 0 0 1 inf", "non-finite"),
        ("2 0 0 0 0 1 0 0 0 0 1 0", "not orthonormal"),
        ("-1 0 0 0 0 1 0 0 0 0 1 0", "not orthonormal"),
    ],
)
def test_malformed_kitti_rows_name_file_and_line(tmp_path, second_row, message):
    path = tmp_path / "bad.txt"
    path.write_text(f"{IDENTITY_ROW}\n{second_row}\n")
    with pytest.raises(InputError, match=message) as info:
        read_kitti_poses(path)
    assert f"{path}:2:" in str(info.value)


def test_comments_and_blank_lines_keep_line_numbers(tmp_path):
    path = tmp_path / "bad.txt"
    path.write_text(f"# header\n\n{IDENTITY_ROW}\n1 2 3\n")
    with pytest.raises(InputError, match=r"bad.txt:4: expected 12"):
        read_kitti_poses(path)


def test_empty_and_missing_files(tmp_path):
    empty = tmp_path / "empty.txt"
    empty.write_text("\n")
    with pytest.raises(InputError, match="empty pose file"):
        read_kitti_poses(empty)
    with pytest.raises(InputError, match="no such pose file"):
        read_kitti_poses(tmp_path / "missing.txt")


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ("0.0 1 2 3 0 0 0", "expected 8 numbers per TUM row, got 7"),
        ("0.0 1 2 3 0 0 0 two", "non-numeric"),
        ("0.0 1 2 nan 0 0 0 1", "non-finite"),
        ("0.0 1 2 3 0 0 0 2", "not unit length"),
    ],
)
def test_malformed_tum_rows(tmp_path, row, message):
    path = tmp_path / "bad.tum"
    path.write_text(f"0.0 0 0 0 0 0 0 1\n{row}\n")
    with pytest.raises(InputError, match=message) as info:
        read_tum_trajectory(path)
    assert f"{path}:2:" in str(info.value)

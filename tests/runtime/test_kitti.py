"""The KITTI layout reader on the real clip and on hand-made broken layouts."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from deepvo.runtime.camera.calibration import read_kitti_calib
from deepvo.runtime.errors import InputError
from deepvo.runtime.poses.formats import write_kitti_poses
from deepvo.runtime.sources.kitti import camera_offset, is_sequence_dir, open_sequence

FX = 700.0


def write_layout(root, n_frames=3, n_poses=None, calib=True, times=True):
    seq = root / "sequences" / "00"
    (seq / "image_0").mkdir(parents=True)
    for i in range(n_frames):
        (seq / "image_0" / f"{i:06d}.png").write_bytes(b"")
    if calib:
        P0 = f"{FX} 0 600 0 0 {FX} 180 0 0 0 1 0"
        P1 = f"{FX} 0 600 {-FX * 0.5} 0 {FX} 180 0 0 0 1 0"
        (seq / "calib.txt").write_text(f"P0: {P0}\nP1: {P1}\n")
    if times:
        (seq / "times.txt").write_text("".join(f"{0.1 * i}\n" for i in range(n_frames)))
    (root / "poses").mkdir()
    poses = np.repeat(np.eye(4)[None], n_frames if n_poses is None else n_poses, axis=0)
    poses[:, 2, 3] = np.arange(len(poses))
    write_kitti_poses(root / "poses" / "00.txt", poses)
    return seq


def test_real_clip(shared_data):
    seq = open_sequence(shared_data / "kitti_clip", "06", camera=0)
    assert len(seq) == 51 and seq.poses_world_cam.shape == (51, 4, 4)
    assert seq.times_s[0] == 0.0 and np.all(np.diff(seq.times_s) > 0)
    assert seq.image_paths[0].name == "000000.png"
    assert is_sequence_dir(shared_data / "kitti_clip" / "sequences" / "06")


def test_real_calib_baseline(shared_data):
    calib = read_kitti_calib(shared_data / "kitti_clip" / "sequences" / "06" / "calib.txt")
    T = camera_offset(calib, 1)
    # KITTI's stereo baseline is 0.54 m with camera 1 to the right of camera 0.
    assert T[0, 3] == pytest.approx(0.537, abs=0.005)
    np.testing.assert_allclose(T[1:3, 3], 0.0, atol=1e-9)


def test_poses_are_converted_into_the_chosen_camera(tmp_path):
    write_layout(tmp_path)
    (tmp_path / "sequences" / "00" / "image_1").mkdir()
    for i in range(3):
        (tmp_path / "sequences" / "00" / "image_1" / f"{i:06d}.png").write_bytes(b"")
    cam0 = open_sequence(tmp_path, "00", camera=0)
    cam1 = open_sequence(tmp_path, "00", camera=1)
    np.testing.assert_allclose(cam1.T_cam0_cam[:3, 3], [0.5, 0, 0])
    # Pure forward motion is the same for both cameras of a rigid rig; each starts at identity.
    np.testing.assert_allclose(cam1.poses_world_cam, cam0.poses_world_cam, atol=1e-12)


def test_rotation_moves_the_offset_camera_differently(tmp_path):
    seq = write_layout(tmp_path, n_frames=2)
    yaw90 = np.eye(4)
    yaw90[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
    write_kitti_poses(tmp_path / "poses" / "00.txt", np.stack([np.eye(4), yaw90]))
    (seq / "image_1").mkdir()
    for i in range(2):
        (seq / "image_1" / f"{i:06d}.png").write_bytes(b"")
    cam1 = open_sequence(tmp_path, "00", camera=1)
    # Camera 1 sits 0.5 m right of camera 0. Turning the rig 90 degrees right about camera 0 swings
    # camera 1 to 0.5 m behind camera 0, i.e. 0.5 m left of and 0.5 m behind where camera 1 started.
    np.testing.assert_allclose(cam1.poses_world_cam[1][:3, 3], [-0.5, 0, -0.5], atol=1e-12)


def test_bad_layouts_name_the_path(tmp_path):
    with pytest.raises(InputError, match="data folder does not exist"):
        open_sequence(tmp_path / "nope", "00")
    write_layout(tmp_path / "a")
    with pytest.raises(InputError, match="missing sequence folder"):
        open_sequence(tmp_path / "a", "01")
    with pytest.raises(InputError, match="image_2: missing image folder"):
        open_sequence(tmp_path / "a", "00", camera=2)
    write_layout(tmp_path / "b", n_frames=3, n_poses=4)
    with pytest.raises(InputError, match="4 poses for 3 images"):
        open_sequence(tmp_path / "b", "00")
    write_layout(tmp_path / "c", calib=False)
    with pytest.raises(InputError, match="calib.txt: missing calibration file"):
        open_sequence(tmp_path / "c", "00")
    root = tmp_path / "d"
    write_layout(root)
    (root / "poses" / "00.txt").unlink()
    with pytest.raises(InputError, match="missing ground-truth poses"):
        open_sequence(root, "00")
    assert open_sequence(root, "00", require_poses=False).poses_world_cam is None


def test_camera_without_projection_matrix(tmp_path):
    seq = write_layout(tmp_path)
    shutil.copytree(seq / "image_0", seq / "image_3")
    with pytest.raises(InputError, match="no P3 for camera 3"):
        open_sequence(tmp_path, "00", camera=3)


def test_malformed_calib(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text("P0: 1 2 3\n")
    with pytest.raises(InputError, match="expected 12 numbers for P0, got 3"):
        read_kitti_calib(path)

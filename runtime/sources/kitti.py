"""The KITTI odometry folder layout: calibration, timestamps, image lists and camera-k poses.

Layout::

    DATA/sequences/XX/image_{0,1,2,3}/NNNNNN.png
    DATA/sequences/XX/calib.txt      # P0..P3 (3x4 projection matrices, rectified)
    DATA/sequences/XX/times.txt      # one timestamp in seconds per frame (optional: 10 Hz without it)
    DATA/poses/XX.txt                # camera-0 poses, KITTI pose format (optional: test sequences)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera.calibration import read_kitti_calib
from ..errors import InputError
from ..poses.formats import read_kitti_poses
from ..poses.se3 import change_camera_frame

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def camera_offset(calib: dict[str, np.ndarray], camera: int) -> np.ndarray:
    """``T_cam0_camk``: camera k's pose in camera 0's frame, from the rectified projection matrices.

    Rectified KITTI cameras share camera 0's rotation, and ``P_k = K [I | t_k]`` with
    ``t_k = K^-1 P_k[:, 3]`` mapping camera-0 points to camera-k points (``x_k = x_0 + t_k``), so
    camera k sits at ``-t_k`` in camera 0's frame.
    """
    key = f"P{camera}"
    if key not in calib:
        raise InputError(f"calibration has no {key} for camera {camera}; it has {', '.join(sorted(calib))}")
    P = calib[key]
    t_k = np.linalg.solve(P[:, :3], P[:, 3])
    T = np.eye(4)
    T[:3, 3] = -t_k
    return T


def list_images(folder: str | Path) -> list[Path]:
    """Image files in a folder, sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: missing image folder")
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


KITTI_RATE_HZ = 10.0  # the rate KITTI records at, and what a sequence without times.txt is taken to have


def read_times(path: str | Path) -> np.ndarray:
    """Read ``times.txt`` (one timestamp in seconds per line), refusing non-finite or decreasing ones.

    A recorded clock that is NaN or runs backwards is corrupt data, not jitter: it is refused with
    the line to fix rather than silently repaired (a video's decoder clock, by contrast, is repaired).
    """
    path = Path(path)
    try:
        times = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: unreadable timestamps ({exc})") from None
    if times.ndim != 1:
        raise InputError(f"{path}: expected one timestamp per line, got {times.shape[1]} columns")
    bad = np.flatnonzero(~np.isfinite(times))
    if bad.size:
        raise InputError(f"{path}:{bad[0] + 1}: timestamp {times[bad[0]]} is not finite")
    back = np.flatnonzero(np.diff(times) < 0)
    if back.size:
        k = back[0] + 1
        raise InputError(
            f"{path}:{k + 1}: timestamp {times[k]:g} s goes back from {times[k - 1]:g} s; expected non-decreasing times"
        )
    return times


def sequence_times(seq_dir: Path, frames: int) -> np.ndarray:
    """``times.txt`` of a sequence, one per image; without the file, frames at :data:`KITTI_RATE_HZ`."""
    times_path = seq_dir / "times.txt"
    if not times_path.is_file():
        return np.arange(frames) / KITTI_RATE_HZ
    times = read_times(times_path)
    if len(times) != frames:
        raise InputError(f"{times_path}: {len(times)} timestamps for {frames} images")
    return times


@dataclass(frozen=True)
class KittiSequence:
    """One sequence of a KITTI odometry folder, seen through one camera."""

    root: Path
    sequence: str
    camera: int
    image_paths: tuple[Path, ...]
    times_s: np.ndarray
    T_cam0_cam: np.ndarray
    poses_world_cam: np.ndarray | None  # (N, 4, 4) in this camera's frame, or None without ground truth

    def __len__(self) -> int:
        return len(self.image_paths)


def sequence_dir(root: str | Path, sequence: str) -> Path:
    return Path(root) / "sequences" / sequence


def is_sequence_dir(path: str | Path) -> bool:
    """Whether ``path`` looks like ``DATA/sequences/XX``: an ``image_N`` folder and ``calib.txt`` (times.txt is optional)."""
    path = Path(path)
    return (path / "calib.txt").is_file() and any((path / f"image_{k}").is_dir() for k in range(4))


def open_sequence(
    root: str | Path, sequence: str, *, camera: int = 0, require_poses: bool = True
) -> KittiSequence:
    """Open ``root/sequences/<sequence>`` for ``camera``; poses are converted into that camera's frame."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: data folder does not exist")
    seq_dir = sequence_dir(root, sequence)
    if not seq_dir.is_dir():
        raise InputError(f"{seq_dir}: missing sequence folder")
    image_paths = list_images(seq_dir / f"image_{camera}")
    if not image_paths:
        raise InputError(f"{seq_dir / f'image_{camera}'}: no images")
    T_cam0_cam = camera_offset(read_kitti_calib(seq_dir / "calib.txt"), camera)
    times = sequence_times(seq_dir, len(image_paths))
    poses_path = root / "poses" / f"{sequence}.txt"
    poses = None
    if poses_path.is_file():
        poses = read_kitti_poses(poses_path)
        if len(poses) != len(image_paths):
            raise InputError(f"{poses_path}: {len(poses)} poses for {len(image_paths)} images in {seq_dir}")
        poses = change_camera_frame(poses, T_cam0_cam)
    elif require_poses:
        raise InputError(f"{poses_path}: missing ground-truth poses for sequence {sequence}")
    return KittiSequence(root, sequence, camera, tuple(image_paths), times, T_cam0_cam, poses)

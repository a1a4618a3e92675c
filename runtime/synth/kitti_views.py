"""Real KITTI frames as other cameras: a narrower lens (a centred crop) and a pitched, rolled mounting.

A camera turned by ``R`` about its own centre (``R = R_cam_new``: the new camera's axes in the
old one's frame) sees a point at old camera coordinates ``X`` at ``X_new = R^T X``, so pixel ``p``
moves to ``K R^T K^-1 p``: a homography, exact for every depth because the centre does not move.
Its pose is ``T_world_new = T_world_cam [R | 0]``. Re-based onto its own first frame, as KITTI's
poses are, that is ``T_new0_newi = [R | 0]^-1 T_cam0_cami [R | 0]``.

A centred crop keeps the focal length and moves the principal point: ``cx' = cx - x0``,
``cy' = cy - y0`` at the crop's size, a narrower field of view.
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..camera.calibration import read_kitti_calib
from ..camera.intrinsics import CameraIntrinsics
from ..errors import InputError
from ..files import atomic_write_text
from ..poses.formats import read_kitti_poses, write_kitti_poses
from ..poses.se3 import euler_to_matrix, invert
from ..sources.kitti import list_images


def mounting_rotation(*, pitch_down_deg: float, roll_deg: float) -> np.ndarray:
    """``R_cam_new`` = Rx(-pitch_down) Rz(roll), as :class:`~.dashcam.DashcamConfig` mounts its camera."""
    return euler_to_matrix(np.array([0.0, -math.radians(pitch_down_deg), math.radians(roll_deg)]))


@dataclass(frozen=True)
class KittiView:
    """A derived KITTI sequence: where it lies, its camera, and the truth it was made with."""

    root: Path  # KITTI layout: root/sequences/XX, root/poses/XX.txt
    sequence: str
    intrinsics: CameraIntrinsics
    R_cam_new: np.ndarray  # the new camera's axes in the source camera's frame
    poses_world_cam: np.ndarray = field(repr=False)  # re-based: the first is the identity

    @property
    def sequence_dir(self) -> Path:
        return self.root / "sequences" / self.sequence


def derive_kitti_view(
    source: Path,
    out: Path,
    *,
    sequence: str = "06",
    width: int | None = None,
    height: int | None = None,
    pitch_down_deg: float = 0.0,
    roll_deg: float = 0.0,
) -> KittiView:
    """Camera 0 of ``source``'s sequence, turned by the mounting and then cropped, as a KITTI sequence in ``out``.

    ``width``/``height``: the centred crop (default: the full frame). The crop must lie where the
    turned view still has source pixels; otherwise an :class:`InputError` says how far it reaches.
    """
    src_dir = Path(source) / "sequences" / sequence
    images = list_images(src_dir / "image_0")
    P0 = read_kitti_calib(src_dir / "calib.txt")["P0"]
    if np.any(np.abs(P0[:, 3]) > 1e-9):
        raise InputError(f"{src_dir / 'calib.txt'}: expected P0 = [K | 0] for camera 0, got {P0.tolist()}")
    first = cv2.imread(str(images[0]), cv2.IMREAD_UNCHANGED)
    src_h, src_w = first.shape[:2]
    K = P0[:, :3]
    width, height = width or src_w, height or src_h
    if not (16 <= width <= src_w and 16 <= height <= src_h):
        raise InputError(f"crop {width}x{height} must fit the {src_w}x{src_h} frames")
    x0, y0 = (src_w - width) // 2, (src_h - height) // 2

    R = mounting_rotation(pitch_down_deg=pitch_down_deg, roll_deg=roll_deg)
    H = K @ R.T @ np.linalg.inv(K)  # source pixel -> turned pixel, same K and size
    valid = cv2.warpPerspective(np.ones((src_h, src_w), np.uint8), H, (src_w, src_h), flags=cv2.INTER_NEAREST)
    if not valid[y0 : y0 + height, x0 : x0 + width].all():
        raise InputError(
            f"a {width}x{height} crop of the view turned by pitch {pitch_down_deg} and roll {roll_deg} deg "
            "reaches past the source frame; crop smaller or turn less"
        )
    intrinsics = CameraIntrinsics(K[0, 0], K[1, 1], K[0, 2] - x0, K[1, 2] - y0, width, height)

    seq_dir = Path(out) / "sequences" / sequence
    (seq_dir / "image_0").mkdir(parents=True, exist_ok=True)
    (Path(out) / "poses").mkdir(parents=True, exist_ok=True)
    for path in images:
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if pitch_down_deg or roll_deg:
            image = cv2.warpPerspective(image, H, (src_w, src_h), flags=cv2.INTER_LINEAR)
        if not cv2.imwrite(str(seq_dir / "image_0" / path.name), image[y0 : y0 + height, x0 : x0 + width]):
            raise InputError(f"{seq_dir / 'image_0' / path.name}: cannot write")
    P = np.hstack([intrinsics.K, np.zeros((3, 1))])
    atomic_write_text(seq_dir / "calib.txt", "P0: " + " ".join(f"{v:.12e}" for v in P.reshape(-1)) + "\n")
    if (src_dir / "times.txt").is_file():
        shutil.copyfile(src_dir / "times.txt", seq_dir / "times.txt")

    T_cam_new = np.eye(4)
    T_cam_new[:3, :3] = R
    poses = read_kitti_poses(Path(source) / "poses" / f"{sequence}.txt") @ T_cam_new
    poses = invert(poses[0]) @ poses
    write_kitti_poses(Path(out) / "poses" / f"{sequence}.txt", poses, digits=17)
    truth = {
        "source": str(src_dir),
        "poses": "T_world_cam of the turned, cropped camera 0 (KITTI convention); world = its first frame",
        "R_cam_new": R.tolist(),
        "pitch_down_deg": pitch_down_deg,
        "roll_deg": roll_deg,
        "crop_xywh": [x0, y0, width, height],
        "intrinsics": intrinsics.to_dict(),
        "hfov_deg": intrinsics.hfov_deg,
    }
    atomic_write_text(seq_dir / "truth.json", json.dumps(truth, indent=2) + "\n")
    return KittiView(
        root=Path(out), sequence=sequence, intrinsics=intrinsics, R_cam_new=R, poses_world_cam=poses
    )

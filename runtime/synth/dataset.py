"""Synthetic sequences written in the KITTI odometry layout.

Layout written by :func:`generate_dataset`::

    OUT/sequences/XX/image_0/NNNNNN.png   # camera 0, gray
    OUT/sequences/XX/image_2/NNNNNN.png   # camera 2, colour (BGR PNG), rendered from its own centre
    OUT/sequences/XX/calib.txt            # P0..P3, KITTI format, intrinsics scaled to the image size
    OUT/sequences/XX/times.txt            # 10 Hz timestamps
    OUT/poses/XX.txt                      # camera-0 poses T_world_cam (world = first camera-0 frame)
    OUT/sequences/XX/flow_0/NNNNNN.npy    # --flow: (2, H, W) float32 [dx, dy] camera-0 flow from
                                          #   frame N to N+1, NaN where no valid flow (sky, leaves
                                          #   the image, occluded in frame N+1)
    OUT/videos/XX.mp4                     # --video: camera 2 at 10 fps, 'mp4v'; width and height
                                          #   rounded down to even numbers, as the codec needs
"""

from __future__ import annotations

import re
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ..core.camera import KITTI_INTRINSICS, CameraIntrinsics
from ..core.errors import DeepVOError, InputError
from ..core.geometry import invert
from ..core.poses_io import write_kitti_poses
from .city import make_sequence
from .flow import flow_from_depth
from .render import Renderer
from .route import FRAME_RATE_HZ

# The fourth columns of KITTI odometry sequence 00's rectified P1..P3 and the K they were made with:
# they give each camera's centre in camera 0's frame (a 0.54 m stereo baseline, colour cameras
# about 6 cm left of their gray twins).
_KITTI_00_K = np.array([[718.856, 0.0, 607.1928], [0.0, 718.856, 185.2157], [0.0, 0.0, 1.0]])
_KITTI_00_P_COLUMN4 = {
    0: (0.0, 0.0, 0.0),
    1: (-386.1448, 0.0, 0.0),
    2: (45.38225, -0.1130887, 0.003779761),
    3: (-337.2877, 2.369057, 0.004915215),
}


def camera_offset_cam0(camera: int) -> np.ndarray:
    """``T_cam0_camk``: where KITTI camera ``camera`` sits in camera 0's frame (same rotation)."""
    T = np.eye(4)
    T[:3, 3] = -np.linalg.solve(_KITTI_00_K, np.asarray(_KITTI_00_P_COLUMN4[camera]))
    return T


def projection_matrices(intrinsics: CameraIntrinsics) -> dict[str, np.ndarray]:
    """Rectified (3, 4) projection matrices P0..P3 ``K [I | -c_k]`` for this image size."""
    out = {}
    for camera in range(4):
        P = np.zeros((3, 4))
        P[:, :3] = intrinsics.K
        P[:, 3] = intrinsics.K @ -camera_offset_cam0(camera)[:3, 3]
        out[f"P{camera}"] = P
    return out


def format_calib(intrinsics: CameraIntrinsics) -> str:
    """``calib.txt`` text in KITTI's format: one ``Pk: 12 numbers`` line per camera."""
    rows = projection_matrices(intrinsics)
    return "".join(
        f"{name}: " + " ".join(f"{v:.12e}" for v in P.reshape(-1)) + "\n" for name, P in rows.items()
    )


_SEQUENCE_NAME = re.compile(r"^[A-Za-z0-9_]{1,32}$")
MIN_SIZE = (32, 16)
MAX_SIZE = (4096, 4096)


def check_request(*, sequences: Sequence[str], frames: int, seed: int, width: int, height: int) -> None:
    """Reject a request ``generate_dataset`` cannot honour, with the reason."""
    if seed < 0:
        raise InputError(f"--seed must be 0 or more, got {seed}")
    if not sequences:
        raise InputError("no sequences requested; expected names like 00,01")
    for name in sequences:
        if not _SEQUENCE_NAME.match(name):
            raise InputError(f"bad sequence name {name!r}; expected 1-32 letters, digits or '_', like 00")
    if len(set(sequences)) != len(sequences):
        raise InputError(f"sequence names repeat: {','.join(sequences)}")
    if frames < 2:
        raise InputError(f"--frames must be at least 2 (a sequence needs a frame pair), got {frames}")
    if not (MIN_SIZE[0] <= width <= MAX_SIZE[0] and MIN_SIZE[1] <= height <= MAX_SIZE[1]):
        raise InputError(
            f"image size {width}x{height} out of range; expected width {MIN_SIZE[0]}..{MAX_SIZE[0]} "
            f"and height {MIN_SIZE[1]}..{MAX_SIZE[1]}"
        )


def _make_dir(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{path}: cannot create output folder ({exc.strerror or exc})") from None


def _write(path: Path, write, *args) -> None:
    """Call ``write(*args)``, turning a failure to write ``path`` into an InputError."""
    try:
        ok = write(*args)
    except (OSError, cv2.error) as exc:
        raise InputError(f"{path}: cannot write ({exc})") from None
    if ok is False:
        raise InputError(f"{path}: cannot write")


def _check_video(path: Path, frames: int, size: tuple[int, int]) -> None:
    """Read a written video back: every frame, at the size written."""
    capture = cv2.VideoCapture(str(path))
    count, shape = 0, None
    while capture.isOpened():
        ok, frame = capture.read()
        if not ok:
            break
        count, shape = count + 1, frame.shape[1::-1]
    capture.release()
    if count != frames or shape != size:
        raise DeepVOError(
            f"{path}: reads back as {count} frames of {shape}, expected {frames} of {size} "
            "(is OpenCV's 'mp4v' codec available?)"
        )


def generate_dataset(
    out: Path,
    *,
    sequences: Sequence[str],
    frames: int,
    seed: int,
    width: int = 1241,
    height: int = 376,
    video: bool = False,
    flow: bool = False,
    progress: bool = False,
) -> list[Path]:
    """Write synthetic sequences in the KITTI odometry layout (see module doc); return their folders."""
    sequences = list(sequences)
    check_request(sequences=sequences, frames=frames, seed=seed, width=width, height=height)
    out = Path(out)
    _make_dir(out / "poses")
    intrinsics = KITTI_INTRINSICS.scaled(width=width, height=height)
    T_cam0_cam2 = camera_offset_cam0(2)
    written = []
    for name in sequences:
        seq = make_sequence(seed=seed, sequence=name, frames=frames)
        seq_dir = out / "sequences" / name
        for sub in ("image_0", "image_2", "flow_0"):
            # Frames of an earlier, longer run would outnumber this run's poses and timestamps.
            for stale in sorted((seq_dir / sub).glob("[0-9][0-9][0-9][0-9][0-9][0-9].*")):
                _write(stale, stale.unlink)
        for sub in ("image_0", "image_2") + (("flow_0",) if flow else ()):
            _make_dir(seq_dir / sub)
        calib_path, times_path = seq_dir / "calib.txt", seq_dir / "times.txt"
        _write(calib_path, calib_path.write_text, format_calib(intrinsics))
        times = "".join(f"{t:.6e}\n" for t in seq.times_s)
        _write(times_path, times_path.write_text, times)
        poses_path = out / "poses" / f"{name}.txt"
        _write(poses_path, write_kitti_poses, poses_path, seq.poses_world_cam)

        renderer = Renderer(scene=seq.scene, intrinsics=intrinsics)
        writer = None
        if video:
            _make_dir(out / "videos")
            video_path = out / "videos" / f"{name}.mp4"
            even = (width - width % 2, height - height % 2)
            writer = cv2.VideoWriter(str(video_path), cv2.VideoWriter.fourcc(*"mp4v"), FRAME_RATE_HZ, even)
            if not writer.isOpened():
                raise DeepVOError(f"{video_path}: OpenCV cannot open an 'mp4v' video writer")
        previous = None
        started = time.perf_counter()
        try:
            for index, T_world_cam0 in enumerate(seq.poses_world_cam):
                bgr0, depth0 = renderer.render(T_world_cam0)
                bgr2, _ = renderer.render(T_world_cam0 @ T_cam0_cam2)
                gray_path = seq_dir / "image_0" / f"{index:06d}.png"
                colour_path = seq_dir / "image_2" / f"{index:06d}.png"
                _write(gray_path, cv2.imwrite, str(gray_path), cv2.cvtColor(bgr0, cv2.COLOR_BGR2GRAY))
                _write(colour_path, cv2.imwrite, str(colour_path), bgr2)
                if writer is not None:
                    writer.write(np.ascontiguousarray(bgr2[: even[1], : even[0]]))
                if flow and previous is not None:
                    prev_depth, prev_T = previous
                    flow_path = seq_dir / "flow_0" / f"{index - 1:06d}.npy"
                    pair = flow_from_depth(
                        prev_depth, invert(T_world_cam0) @ prev_T, intrinsics, depth_next=depth0
                    )
                    _write(flow_path, np.save, flow_path, pair)
                previous = (depth0, T_world_cam0)
                if progress and (index % 10 == 9 or index == frames - 1):
                    rate = (index + 1) / (time.perf_counter() - started)
                    print(
                        f"\rvo-synth: sequence {name}: frame {index + 1}/{frames} ({rate:.1f} frames/s)",
                        end="\n" if index == frames - 1 else "",
                        file=sys.stderr,
                        flush=True,
                    )
        finally:
            if writer is not None:
                writer.release()
        if writer is not None:
            _check_video(video_path, frames, even)
        written.append(seq_dir)
    return written

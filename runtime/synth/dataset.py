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

import functools
import re
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ..camera.intrinsics import KITTI_INTRINSICS, CameraIntrinsics
from ..errors import DeepVOError, InputError
from ..poses.formats import read_kitti_poses, write_kitti_poses
from ..poses.se3 import invert
from .city import make_sequence
from .corridor import make_path_sequence
from .flow import flow_from_depth
from .look import NEUTRAL, Look, jpeg
from .render import Renderer
from .route import FRAME_RATE_HZ, sequence_rngs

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


def load_path(path: Path, *, start: int = 0, frames: int | None = None) -> np.ndarray:
    """Camera-0 poses ``T_world_cam`` from a KITTI pose file, frames ``start .. start + frames - 1``.

    The world frame is re-based onto frame ``start`` (KITTI's convention: the first pose of a
    sequence is the identity), unless that pose already is the identity to 1e-6, as KITTI's
    frame 0 is: then the poses are used exactly as read.
    """
    poses = read_kitti_poses(path)
    if start < 0 or start >= len(poses):
        raise InputError(f"--start {start} out of range; {path} has {len(poses)} poses (0..{len(poses) - 1})")
    available = len(poses) - start
    if frames is not None and not 2 <= frames <= available:
        raise InputError(f"--frames must be 2..{available} from --start {start} of {path}, got {frames}")
    poses = poses[start : start + (available if frames is None else frames)]
    if len(poses) < 2:
        raise InputError(f"{path}: from --start {start} only {len(poses)} pose remains; a sequence needs 2")
    if not np.allclose(poses[0], np.eye(4), rtol=0.0, atol=1e-6):
        poses = invert(poses[0]) @ poses
    return poses


def _exposure_flow(
    depth: np.ndarray, poses: np.ndarray, index: int, offset: np.ndarray, intrinsics: CameraIntrinsics
) -> np.ndarray:
    """(2, H, W) image motion of each pixel over one frame interval, towards the previous frame."""
    other = index - 1 if index > 0 else index + 1
    T_other_cur = invert(poses[other] @ offset) @ poses[index] @ offset
    return flow_from_depth(depth, T_other_cur, intrinsics)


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
    randomize: bool = False,
    path_poses: np.ndarray | None = None,
    progress: bool = False,
) -> list[Path]:
    """Write synthetic sequences in the KITTI odometry layout (see module doc); return their folders.

    ``path_poses`` (N, 4, 4): drive every sequence along these camera-0 poses (``frames`` is then
    N), each in its own world built around them (:mod:`.corridor`). ``randomize``: each
    sequence's camera gets its own :class:`~.look.Look` (exposure, gamma, noise, blur, ...).
    """
    sequences = list(sequences)
    if path_poses is not None:
        frames = len(path_poses)
    check_request(sequences=sequences, frames=frames, seed=seed, width=width, height=height)
    out = Path(out)
    _make_dir(out / "poses")
    intrinsics = KITTI_INTRINSICS.scaled(width=width, height=height)
    offsets = {0: np.eye(4), 2: camera_offset_cam0(2)}
    written = []
    for name in sequences:
        if path_poses is None:
            seq = make_sequence(seed=seed, sequence=name, frames=frames)
        else:
            seq = make_path_sequence(seed=seed, sequence=name, poses_world_cam=path_poses)
        look = Look.draw(sequence_rngs(seed, name)[3]) if randomize else NEUTRAL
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
        # All 17 digits, so the file holds the poses rendered exactly (a given path to < 1e-9).
        _write(poses_path, functools.partial(write_kitti_poses, digits=17), poses_path, seq.poses_world_cam)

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
        poses = seq.poses_world_cam
        try:
            for index, T_world_cam0 in enumerate(poses):
                images, depth0 = {}, None
                for camera, offset in offsets.items():
                    bgr, depth = renderer.render(T_world_cam0 @ offset)
                    if camera == 0:
                        depth0 = depth
                    if not look.is_neutral:
                        motion = None
                        if look.blur_fraction > 0:
                            motion = _exposure_flow(depth, poses, index, offset, intrinsics)
                        frame_rng = np.random.default_rng([seed, *name.encode(), index, camera])
                        bgr = look.apply(bgr, rng=frame_rng, flow_exposure=motion)
                    images[camera] = bgr
                gray_path = seq_dir / "image_0" / f"{index:06d}.png"
                colour_path = seq_dir / "image_2" / f"{index:06d}.png"
                _write(gray_path, cv2.imwrite, str(gray_path), cv2.cvtColor(images[0], cv2.COLOR_BGR2GRAY))
                _write(colour_path, cv2.imwrite, str(colour_path), images[2])
                if writer is not None:
                    frame = images[2]
                    if not look.is_neutral and not look.compress_frames:
                        frame = jpeg(frame, look.jpeg_quality)  # the video path's compression artefacts
                    writer.write(np.ascontiguousarray(frame[: even[1], : even[0]]))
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

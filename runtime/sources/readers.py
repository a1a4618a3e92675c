"""Frame sources: a video file, a camera, a network stream, an image folder, a glob or a KITTI sequence.

Every source yields :class:`Frame` objects in order. A frame that cannot be decoded still comes
out, with ``image=None`` and the reason, so the consumer counts and reports it instead of the
stream silently ending or shrinking. Images come out exactly as decoded (gray, BGR or BGRA,
8 or 16 bits): converting them is ``preprocess_frame``'s job, done once per frame downstream.

Timestamps (``time_s``, seconds):

* video files: the decoder's clock (``CAP_PROP_POS_MSEC``); a stamp that is missing, not finite
  or not after the previous one is REPAIRED to the previous one plus a frame period, and counted
  (``repaired_times``) so vo-run warns about it: decoders do this with broken containers, and the
  frames are still good;
* KITTI sequences: ``times.txt``, which must be finite and non-decreasing: a corrupt recorded clock
  is REFUSED with the line to fix. Without ``times.txt``, frames are 0.1 s apart (KITTI's 10 Hz);
* cameras: seconds since the first frame arrived (monotonic clock);
* network streams (``rtsp://``, ``http://`` ...): the stream's own clock (presentation times) from
  its first frame, or arrival times where the stream has none;
* image folders and globs: the frame index, i.e. ``index / fps`` with ``fps = 1``;
* with ``fps`` given: ``index / fps`` for every source, overriding its own clock.

File sources (video files, folders, globs, KITTI sequences) are decoded on a reader thread, up to
``READ_AHEAD_FRAMES`` frames ahead of the frame being processed, so decoding overlaps the model.

Live sources (cameras, streams) are read as fast as they deliver. By default every frame is
processed, so a model slower than the camera falls behind (DeepVO's steps are learned at the
training frame rate, and skipping frames changes what a step sees). With ``realtime``, a reader
thread keeps only the newest frame and the frames the pipeline had no time for are dropped and
counted (``dropped``); the rows keep the source's frame numbers, with gaps where frames were dropped.
"""

from __future__ import annotations

import errno
import glob
import math
import os
import re
import stat
from collections.abc import Generator, Iterable, Iterator, Sized
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..files import read_image
from ..model.preprocess import UnusableFrame, check_source_image
from .frames import MAX_FPS, MIN_FPS, Frame, FrameSource, ReadAheadSource
from .kitti import IMAGE_SUFFIXES, is_sequence_dir, list_images, sequence_times
from .live import CameraSource, StreamSource
from .video import VideoSource

SOURCE_KINDS = ("camera", "stream", "video", "images", "kitti", "glob")
COLOUR_ORDERS = ("bgr", "rgb")
SOURCE_HELP = (
    "a video file (anything OpenCV decodes), a camera index (0) or device (/dev/video0), a network stream URL "
    "(rtsp://, http://, ... read with FFmpeg), a folder of images, a glob ('frames/*.png') or a KITTI sequence "
    "folder (DATA/sequences/XX: image_N/ and calib.txt; times.txt optional, else 10 Hz)"
)
# Linux's video4linux devices (/dev/videoN) have this major number; other character devices are no camera.
V4L_MAJOR = 81
STREAM_SCHEMES = ("rtsp", "rtsps", "rtmp", "http", "https", "udp", "tcp", "srt")
# OpenCV takes a camera index as a C int.
MAX_CAMERA_INDEX = 2**31 - 1


def check_fps(fps: float | None, *, what: str = "fps") -> None:
    """Refuse a frame rate that is not a finite number within MIN_FPS..MAX_FPS frames per second."""
    if fps is not None and not (math.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS):
        raise InputError(
            f"{what} must be a frame rate from 1/3600 to {MAX_FPS:g} frames per second, got {fps:g}"
        )


_GLOB_MAGIC = re.compile(r"[*?[]")


@dataclass(frozen=True)
class SourceSpec:
    """What a SOURCE argument names, checked to exist but not opened yet."""

    kind: str
    text: str
    path: Path | None = None
    camera_index: int | None = None

    def inputs(self) -> tuple[list[Path], list[Path]]:
        """(files, folders) that this source reads, which no output may overwrite or be written into."""
        if self.kind in ("video", "camera") and self.path is not None:
            return [self.path], []
        if self.kind in ("images", "kitti"):
            return [], [self.path]
        if self.kind == "glob":
            return [Path(p) for p in glob.glob(self.text)], []
        return [], []

    def default_prefix(self) -> Path:
        """Where outputs go when no --out is given: the current folder, named after the source."""
        if self.kind == "stream":
            host = re.sub(r"[^A-Za-z0-9.-]+", "-", self.text.split("://", 1)[1].split("/", 1)[0]).strip("-")
            return Path(f"stream-{host or 'url'}")
        if self.kind == "camera":
            if self.camera_index is not None:
                return Path(f"camera{self.camera_index}")
            number = re.fullmatch(r"video(\d+)", self.path.name)
            return Path(f"camera{number.group(1)}" if number else f"camera-{self.path.name}")
        if self.kind == "video":
            return Path(self.path.stem)
        return Path(self.path.resolve().name)


def parse_source(text: str) -> SourceSpec:
    """Classify SOURCE (camera, stream, video, images, kitti or glob); a missing one is an :class:`InputError`."""
    if text.isdigit():
        index = int(text)
        if index > MAX_CAMERA_INDEX:
            raise InputError(f"camera index {text} is out of range; expected 0 to {MAX_CAMERA_INDEX}")
        return SourceSpec("camera", text, camera_index=index)
    scheme = text.split("://", 1)[0].lower() if "://" in text and not Path(text).exists() else ""
    if scheme:
        if scheme not in STREAM_SCHEMES:
            raise InputError(
                f"unsupported stream URL {text!r}; expected one of {', '.join(STREAM_SCHEMES)}://"
            )
        return SourceSpec("stream", text)
    path = Path(text)
    try:
        info = path.stat()  # follows links: a link to a camera or a video is one
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise InputError(f"source {text} is a symlink loop; expected {SOURCE_HELP}") from None
        if exc.errno not in (errno.ENOENT, errno.ENOTDIR):
            raise InputError(f"source {text} cannot be read ({exc.strerror or exc})") from None
        info = None
    if info is None:
        if text.startswith("/dev/"):
            raise InputError(f"camera {text} cannot be opened: no such device")
        if _GLOB_MAGIC.search(text):
            base = Path(text)
            while _GLOB_MAGIC.search(str(base)):
                base = base.parent
            if not glob.glob(text):
                raise InputError(f"glob {text!r} matches no files")
            return SourceSpec("glob", text, path=base)
        raise InputError(f"source {text} does not exist; expected {SOURCE_HELP}")
    if stat.S_ISCHR(info.st_mode):
        # /dev/stdin, a terminal or /dev/null would "open" as a camera and give arrival-time garbage.
        if os.major(info.st_rdev) != V4L_MAJOR:
            raise InputError(
                f"source {text} is a character device but not a video4linux camera (/dev/videoN); "
                f"expected {SOURCE_HELP}"
            )
        return SourceSpec("camera", text, path=path)
    if stat.S_ISDIR(info.st_mode):
        return SourceSpec("kitti" if is_sequence_dir(path) else "images", text, path=path)
    if stat.S_ISREG(info.st_mode):
        return SourceSpec("video", text, path=path)
    # A pipe cannot be probed for its format or read twice (its first frame is read to check it).
    kinds = {stat.S_ISFIFO: "a FIFO (named pipe)", stat.S_ISSOCK: "a socket", stat.S_ISBLK: "a block device"}
    what = next((name for test, name in kinds.items() if test(info.st_mode)), "no file, folder or camera")
    raise InputError(f"source {text} is {what}; expected {SOURCE_HELP}")


class ImageSequenceSource(ReadAheadSource):
    """Image files in a given order, with optional per-frame timestamps (KITTI's times.txt)."""

    def __init__(
        self,
        *,
        paths: list[Path],
        kind: str,
        description: str,
        times_s: np.ndarray | None = None,
        fps: float | None = None,
    ) -> None:
        if times_s is not None and len(times_s) != len(paths):
            raise InputError(f"{description}: {len(times_s)} timestamps for {len(paths)} images")
        self.paths = paths
        self.times_s = times_s
        self.fps = fps
        self.kind = kind
        self.frame_count = len(paths)
        self.description = f"{description}: {len(paths)} images"

    def _frames(self) -> Generator[Frame, None, None]:
        for index, path in enumerate(self.paths):
            if self.fps:
                time_s = index / self.fps
            else:
                time_s = float(self.times_s[index]) if self.times_s is not None else float(index)
            image, problem = read_image(path), f"{path.name}: cannot decode the image"
            if image is not None:
                try:
                    image, problem = check_source_image(image), ""
                except InputError as exc:  # a stray file among the frames costs its row, not the run
                    image, problem = None, f"{path.name}: {exc}"
            yield Frame(index, time_s, image, problem)


class ArraySource(FrameSource):
    """Frames the caller already holds: numpy images from any iterable, pulled one at a time.

    Images are taken as OpenCV's channel order (gray, BGR, BGRA) unless ``colour="rgb"`` says they
    are RGB(A), as from PIL or imageio. Timestamps are ``index / fps``, or the index without fps.
    Closing the source closes the iterable too when it can be closed (a generator), so whatever
    the caller's generator holds is released with it.
    """

    kind = "arrays"

    def __init__(
        self, *, frames: Iterable[np.ndarray], fps: float | None = None, colour: str = "bgr"
    ) -> None:
        if colour not in COLOUR_ORDERS:
            raise InputError(f"colour must be one of {', '.join(COLOUR_ORDERS)}, got {colour!r}")
        check_fps(fps)
        self.frames = frames
        self.fps = fps
        self.colour = colour
        self.frame_count = len(frames) if isinstance(frames, Sized) else None
        count_text = f"{self.frame_count} frames" if self.frame_count is not None else "unknown length"
        self.description = f"in-memory frames ({colour.upper()}): {count_text}"

    def __iter__(self) -> Iterator[Frame]:
        for index, image in enumerate(self.frames):
            time_s = index / self.fps if self.fps else float(index)
            try:
                image = check_source_image(image)
            except UnusableFrame as exc:
                yield Frame(index, time_s, None, f"frame {index}: {exc}")
                continue
            except InputError as exc:  # the caller's frames are not what the API takes: say which one
                raise InputError(f"frame {index}: {exc}") from None
            if self.colour == "rgb" and image.ndim == 3:
                image = image[:, :, [2, 1, 0, 3][: image.shape[2]]]  # RGB(A) -> BGR(A), a copy
            yield Frame(index, time_s, image)

    def close(self) -> None:
        close = getattr(self.frames, "close", None)
        if callable(close):
            close()


def open_source(
    spec: SourceSpec, *, camera: int = 0, fps: float | None = None, realtime: bool = False
) -> FrameSource:
    """Open what ``spec`` names; ``camera`` picks KITTI's ``image_{camera}`` (the model's camera).

    ``realtime`` (live sources only) drops the frames the consumer has no time for.
    """
    check_fps(fps, what="--fps")
    if realtime and spec.kind not in ("camera", "stream"):
        raise InputError(
            f"--realtime applies to live sources (a camera or a stream URL), not to a {spec.kind}"
        )
    if spec.kind == "camera":
        device = spec.camera_index if spec.camera_index is not None else spec.path
        return CameraSource(device=device, fps=fps, realtime=realtime)
    if spec.kind == "stream":
        return StreamSource(url=spec.text, fps=fps, realtime=realtime)
    if spec.kind == "video":
        return VideoSource(path=spec.path, fps=fps)
    if spec.kind == "kitti":
        folder = spec.path / f"image_{camera}"
        if not folder.is_dir():
            have = sorted(p.name for p in spec.path.glob("image_*") if p.is_dir())
            raise InputError(
                f"{spec.path}: the model was trained on camera {camera} and expects {folder.name}/, "
                f"got only {', '.join(have)}"
            )
        paths = list_images(folder)
        if not paths:
            raise InputError(f"{folder}: no images")
        return ImageSequenceSource(
            paths=paths,
            kind="kitti",
            description=f"KITTI sequence {spec.path.name} camera {camera}",
            times_s=sequence_times(spec.path, len(paths)),
            fps=fps,
        )
    if spec.kind == "images":
        paths = list_images(spec.path)
        if not paths:
            raise InputError(f"{spec.path}: no images (expected {', '.join(IMAGE_SUFFIXES)} files)")
        return ImageSequenceSource(paths=paths, kind="images", description=f"folder {spec.path}", fps=fps)
    if spec.kind == "glob":
        paths = sorted(Path(p) for p in glob.glob(spec.text) if Path(p).is_file())
        if not paths:
            raise InputError(f"glob {spec.text!r} matches no files")
        return ImageSequenceSource(paths=paths, kind="glob", description=f"glob {spec.text!r}", fps=fps)
    raise InputError(f"unknown source kind {spec.kind!r}; expected one of {', '.join(SOURCE_KINDS)}")

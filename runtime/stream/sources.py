"""Frame sources: a video file, a camera, an image folder, a glob or a KITTI sequence, as one stream.

Every source yields :class:`Frame` objects in order. A frame that cannot be decoded still comes
out, with ``image=None`` and the reason, so the consumer counts and reports it instead of the
stream silently ending or shrinking. Images come out exactly as decoded (gray, BGR or BGRA,
8 or 16 bits): converting them is ``preprocess_frame``'s job, done once per frame downstream.

Timestamps (``time_s``, seconds):

* video files: the decoder's clock (``CAP_PROP_POS_MSEC``), forced strictly increasing;
* KITTI sequences: ``times.txt``;
* cameras: seconds since the first frame arrived (monotonic clock);
* image folders and globs: the frame index, i.e. ``index / fps`` with ``fps = 1``;
* with ``fps`` given: ``index / fps`` for every source, overriding its own clock.
"""

from __future__ import annotations

import glob
import math
import re
import time
from collections.abc import Iterable, Iterator, Sized
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..core.errors import InputError
from ..core.kitti import IMAGE_SUFFIXES, is_sequence_dir, list_images, read_times

SOURCE_KINDS = ("camera", "video", "images", "kitti", "glob")
COLOUR_ORDERS = ("bgr", "rgb")
SOURCE_HELP = (
    "a video file (anything OpenCV decodes), a camera index (0) or device (/dev/video0), a folder of images, "
    "a glob ('frames/*.png') or a KITTI sequence folder (DATA/sequences/XX)"
)
# A container's frame count is an estimate; reads may fail for a while before it and still recover.
MAX_VIDEO_READ_FAILURES = 100
# A camera that fails this many reads in a row is taken as unplugged.
MAX_CAMERA_READ_FAILURES = 50
_GLOB_MAGIC = re.compile(r"[*?[]")


@dataclass(frozen=True)
class Frame:
    """One frame of a stream: its position in the source, its time, and its pixels (None if undecodable)."""

    index: int
    time_s: float
    image: np.ndarray | None
    problem: str = ""


@dataclass(frozen=True)
class SourceSpec:
    """What a SOURCE argument names, checked to exist but not opened yet."""

    kind: str
    text: str
    path: Path | None = None
    camera_index: int | None = None

    def default_prefix(self) -> Path:
        """Where outputs go when no --out is given: beside the source, named after it."""
        if self.kind == "camera":
            if self.camera_index is not None:
                return Path(f"camera{self.camera_index}")
            number = re.fullmatch(r"video(\d+)", self.path.name)
            return Path(f"camera{number.group(1)}" if number else f"camera-{self.path.name}")
        if self.kind == "video":
            return self.path.with_suffix("")
        folder = self.path.resolve()
        return folder.parent / folder.name


def parse_source(text: str) -> SourceSpec:
    """Classify SOURCE (camera, video, images, kitti or glob); a missing one is an :class:`InputError`."""
    if text.isdigit():
        return SourceSpec("camera", text, camera_index=int(text))
    path = Path(text)
    if text.startswith("/dev/"):
        if not path.exists():
            raise InputError(f"camera {text} cannot be opened: no such device")
        return SourceSpec("camera", text, path=path)
    if path.is_dir():
        return SourceSpec("kitti" if is_sequence_dir(path) else "images", text, path=path)
    if path.is_file():
        return SourceSpec("video", text, path=path)
    if _GLOB_MAGIC.search(text):
        base = Path(text)
        while _GLOB_MAGIC.search(str(base)):
            base = base.parent
        if not glob.glob(text):
            raise InputError(f"glob {text!r} matches no files")
        return SourceSpec("glob", text, path=base)
    raise InputError(f"source {text} does not exist; expected {SOURCE_HELP}")


class FrameSource:
    """A stream of :class:`Frame`; ``frame_count`` is None when the length is unknown (cameras)."""

    kind: str = ""
    frame_count: int | None = None
    description: str = ""

    def __iter__(self) -> Iterator[Frame]:
        raise TypeError(f"{type(self).__name__} is not iterable")

    def close(self) -> None:
        """Release the device or file; iterating afterwards is an error."""

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_image(path: Path) -> np.ndarray | None:
    """Decode an image file as stored (gray and 16-bit survive); None if it cannot be decoded."""
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def _skipped_frames(position: int, failures: int, problem: str) -> Iterator[Frame]:
    """The frames that failed just before ``position``, reported once a later frame proves the stream goes on."""
    for index in range(position - failures, position):
        yield Frame(index, math.nan, None, problem.format(index))


class ImageSequenceSource(FrameSource):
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

    def __iter__(self) -> Iterator[Frame]:
        for index, path in enumerate(self.paths):
            if self.fps:
                time_s = index / self.fps
            else:
                time_s = float(self.times_s[index]) if self.times_s is not None else float(index)
            image = read_image(path)
            yield Frame(
                index, time_s, image, "" if image is not None else f"{path.name}: cannot decode the image"
            )


class VideoSource(FrameSource):
    """A video file decoded by OpenCV (FFmpeg); audio tracks are ignored."""

    kind = "video"

    def __init__(self, *, path: Path, fps: float | None = None) -> None:
        self.path = path
        self.capture = cv2.VideoCapture(str(path))
        if not self.capture.isOpened():
            raise InputError(f"{path}: not a video OpenCV can decode (or not a video at all)")
        count = self.capture.get(cv2.CAP_PROP_FRAME_COUNT)
        # Containers without an index report 0, -1 or garbage here; treat those as unknown.
        self.frame_count = int(count) if 0 < count < 1e9 else None
        # A corrupt first frame must not pass for an empty video: look on while the count allows.
        self._first_position = 0
        ok, self._first = self.capture.read()
        while not ok and self._first_position + 1 < min(self.frame_count or 0, MAX_VIDEO_READ_FAILURES):
            self._first_position += 1
            ok, self._first = self.capture.read()
        if not ok:
            self.capture.release()
            raise InputError(
                f"{path}: the video has no frames to decode (frame count {self.frame_count or 0})"
            )
        self.video_fps = self.capture.get(cv2.CAP_PROP_FPS) or 0.0
        self.fps = fps
        self.missing_at_end = 0
        h, w = self._first.shape[:2]
        rate = f", {self.video_fps:g} fps" if self.video_fps > 0 else ""
        count_text = f"{self.frame_count} frames" if self.frame_count else "unknown length"
        self.description = f"video {path.name}: {count_text}, {w}x{h}{rate}"

    def _time_s(self, index: int, last_time_s: float) -> float:
        if self.fps:
            return index / self.fps
        time_s = self.capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
        # Some streams report no clock (0) or repeat stamps; keep time strictly increasing.
        step = 1.0 / self.video_fps if self.video_fps > 0 else 1.0
        return time_s if time_s > last_time_s else last_time_s + step

    def __iter__(self) -> Iterator[Frame]:
        # position: the frame the last read returned; the frames before the first good one failed.
        position = failures = self._first_position
        last_time_s = -math.inf
        image, ok = self._first, True
        while True:
            if ok:
                yield from _skipped_frames(position, failures, "video frame {} cannot be decoded")
                failures = 0
                last_time_s = self._time_s(position, last_time_s)
                yield Frame(position, last_time_s, image)
            else:
                # Past the announced length a failed read is the end; before it, a corrupt frame
                # fails its read and the decoder carries on with the next one.
                if (
                    self.frame_count is None
                    or position >= self.frame_count
                    or failures >= MAX_VIDEO_READ_FAILURES
                ):
                    break
                failures += 1
            position += 1
            ok, image = self.capture.read()
        self.missing_at_end = failures

    def close(self) -> None:
        self.capture.release()


class CameraSource(FrameSource):
    """A live camera (index or device path); timestamps are seconds since its first frame."""

    kind = "camera"

    def __init__(self, *, device: int | Path, fps: float | None = None) -> None:
        self.device = device
        self.capture = cv2.VideoCapture(device if isinstance(device, int) else str(device))
        if not self.capture.isOpened():
            raise InputError(f"camera {device} cannot be opened (no such camera, busy, or no permission)")
        self.fps = fps
        self.stopped = False
        self.description = f"camera {device}"

    def __iter__(self) -> Iterator[Frame]:
        position, failures, start = 0, 0, None
        while True:
            ok, image = self.capture.read()
            if not ok:
                failures += 1
                if failures >= MAX_CAMERA_READ_FAILURES:
                    self.stopped = True
                    return
            else:
                yield from _skipped_frames(position, failures, "camera frame {} could not be read")
                failures = 0
                now = time.monotonic()
                start = now if start is None else start
                yield Frame(position, position / self.fps if self.fps else now - start, image)
            position += 1

    def close(self) -> None:
        self.capture.release()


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
        if fps is not None and not (math.isfinite(fps) and fps > 0):
            raise InputError(f"fps must be a positive number of frames per second, got {fps}")
        self.frames = frames
        self.fps = fps
        self.colour = colour
        self.frame_count = len(frames) if isinstance(frames, Sized) else None
        count_text = f"{self.frame_count} frames" if self.frame_count is not None else "unknown length"
        self.description = f"in-memory frames ({colour.upper()}): {count_text}"

    def __iter__(self) -> Iterator[Frame]:
        for index, image in enumerate(self.frames):
            if not isinstance(image, np.ndarray):
                raise InputError(f"frame {index}: expected a numpy array image, got {type(image).__name__}")
            if self.colour == "rgb" and image.ndim == 3 and image.shape[2] in (3, 4):
                image = image[:, :, [2, 1, 0, 3][: image.shape[2]]]  # RGB(A) -> BGR(A), a copy
            yield Frame(index, index / self.fps if self.fps else float(index), image)

    def close(self) -> None:
        close = getattr(self.frames, "close", None)
        if callable(close):
            close()


def open_source(spec: SourceSpec, *, camera: int = 0, fps: float | None = None) -> FrameSource:
    """Open what ``spec`` names; ``camera`` picks KITTI's ``image_{camera}`` (the model's camera)."""
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise InputError(f"--fps must be a positive number of frames per second, got {fps}")
    if spec.kind == "camera":
        return CameraSource(device=spec.camera_index if spec.camera_index is not None else spec.path, fps=fps)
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
            times_s=read_times(spec.path / "times.txt"),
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

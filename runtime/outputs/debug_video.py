"""vo-run --debug-video: every source frame, at source size, with what the geometry saw of its pair.

Drawn on each frame: the road tracks the ground scale was fitted to (from their place in the
previous frame to where they went; inliers of the road-plane fit green, outliers red), the
estimated horizon (cyan, across the frame), and a line of text: frame, motion, scale source,
speed and distance so far. The tracks and horizon come from the estimator's ``last_pair`` (a
:class:`~deepvo.runtime.poses.records.PairDiagnostics`, or None: then only the text is drawn).

The video is written by OpenCV as the run goes, one frame at a time, so memory stays constant. It
goes to a temporary name beside the target (with the target's extension, which picks OpenCV's
container) and is renamed over the target when the run ends, so a reader never sees half a file
under the final name.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError, OutputError
from ..poses.records import PairDiagnostics, PoseRecord
from ..sources.frames import Frame
from .flow_preview import as_bgr

INLIER_BGR = (60, 200, 60)
OUTLIER_BGR = (40, 40, 230)
HORIZON_BGR = (230, 200, 0)
FONT = cv2.FONT_HERSHEY_SIMPLEX
DEFAULT_FPS = 10.0  # KITTI's rate, for a source with no clock of its own
# The codec OpenCV writes for each container it picks by the file's extension.
FOURCC = {".mp4": "mp4v", ".avi": "MJPG"}


def draw_pair(image: np.ndarray, pair: PairDiagnostics | None) -> None:
    """Draw ``pair``'s road tracks and horizon on the BGR ``image`` in place (nothing for None)."""
    if pair is None:
        return
    thickness = max(1, round(image.shape[1] / 640))
    for prev, curr, inlier in zip(
        np.asarray(pair.road_prev_px),
        np.asarray(pair.road_curr_px),
        np.asarray(pair.road_inlier),
        strict=True,
    ):
        if not (np.all(np.isfinite(prev)) and np.all(np.isfinite(curr))):
            continue
        colour = INLIER_BGR if inlier else OUTLIER_BGR
        a, b = tuple(np.round(prev).astype(int)), tuple(np.round(curr).astype(int))
        cv2.line(image, a, b, colour, thickness, cv2.LINE_AA)
        cv2.circle(image, b, thickness + 1, colour, -1, cv2.LINE_AA)
    if pair.horizon_px is not None:
        ends = _across(image.shape[1], *pair.horizon_px)
        if ends is not None:
            cv2.line(image, *ends, HORIZON_BGR, thickness + 1, cv2.LINE_AA)


def _across(width: int, p: tuple[float, float], q: tuple[float, float]):
    """The line through ``p`` and ``q`` from the left edge to the right (None if it is vertical or not finite)."""
    (x0, y0), (x1, y1) = p, q
    if not np.all(np.isfinite([x0, y0, x1, y1])) or abs(x1 - x0) < 1e-9:
        return None
    slope = (y1 - y0) / (x1 - x0)
    left, right = y0 - slope * x0, y0 + slope * (width - 1 - x0)
    if max(abs(left), abs(right)) > 1e6:  # nearly vertical: OpenCV's integer points would overflow
        return None
    return (0, round(left)), (width - 1, round(right))


def status_text(record: PoseRecord, speed_mps: float) -> str:
    """The text line of one row."""
    scale = getattr(record, "scale", "none")
    return f"frame {record.frame}  {record.motion}  scale {scale}  {speed_mps:.1f} m/s  {record.distance_m:.1f} m"


def draw_text(image: np.ndarray, text: str) -> None:
    """``text`` on a dark band along the top of ``image``, scaled to its width."""
    scale = max(0.4, image.shape[1] / 1600)
    (_, text_h), baseline = cv2.getTextSize(text, FONT, scale, 1)
    band = text_h + baseline + 12
    image[:band] = (image[:band] * 0.4).astype(np.uint8)
    thickness = max(1, round(scale * 1.5))
    cv2.putText(image, text, (8, 6 + text_h), FONT, scale, (255, 255, 255), thickness, cv2.LINE_AA)


class DebugVideo:
    """An observer of the stream writing each row's annotated source frame to a video file."""

    def __init__(self, *, path: str | Path, estimator=None, fps: float | None = None) -> None:
        self.path = Path(path)
        check_video_path(self.path)
        self.estimator = estimator  # its last_pair is read after each pair
        self.fps = fps if fps is not None and np.isfinite(fps) and fps > 0 else DEFAULT_FPS
        self.fourcc = FOURCC[self.path.suffix.lower()]
        self.temporary = self.path.with_name(f".{self.path.stem}.{os.getpid()}.partial{self.path.suffix}")
        self.frames = 0
        self._writer: cv2.VideoWriter | None = None
        self._size: tuple[int, int] | None = None
        self._pending = 0  # rows before the first decoded frame: drawn black once the size is known
        self._last: tuple[float, float] | None = None  # (time_s, distance_m) of the previous row

    def __call__(self, frame: Frame, record: PoseRecord, flow: np.ndarray | None) -> None:
        speed = 0.0
        if self._last is not None and record.time_s > self._last[0]:
            speed = (record.distance_m - self._last[1]) / (record.time_s - self._last[0])
        self._last = (record.time_s, record.distance_m)
        if frame.image is None:
            if self._size is None:
                self._pending += 1
                return
            image = np.zeros((self._size[1], self._size[0], 3), np.uint8)
        else:
            image = as_bgr(frame.image).copy()
            if self._size is None:
                self._open(image.shape[1], image.shape[0])
            elif image.shape[1::-1] != self._size:
                image = cv2.resize(image, self._size, interpolation=cv2.INTER_AREA)
            # The estimator's last pair is this row's only when this row had a pair (flow).
            if flow is not None:
                draw_pair(image, getattr(self.estimator, "last_pair", None))
        draw_text(image, status_text(record, speed))
        self._writer.write(image)
        self.frames += 1

    def _open(self, width: int, height: int) -> None:
        self._size = (width, height)
        writer = cv2.VideoWriter(
            str(self.temporary), cv2.VideoWriter_fourcc(*self.fourcc), self.fps, self._size
        )
        if not writer.isOpened():
            raise OutputError(f"--debug-video {self.path}: OpenCV cannot write {self.fourcc} video here")
        self._writer = writer
        black = np.zeros((height, width, 3), np.uint8)
        for _ in range(self._pending):
            writer.write(black)
            self.frames += 1
        self._pending = 0

    def close(self) -> Path | None:
        """Finish the file and move it to its name; None if no frame was ever decoded (nothing written)."""
        if self._writer is None:
            return None
        self._writer.release()
        self._writer = None
        try:
            os.replace(self.temporary, self.path)
        except OSError as exc:
            raise OutputError(f"--debug-video {self.path}: {exc.strerror or exc}") from None
        return self.path

    def discard(self) -> None:
        """Drop the partial file, if any (the run failed before it could be finished)."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
            self.temporary.unlink(missing_ok=True)

    def __enter__(self) -> DebugVideo:
        return self

    def __exit__(self, *exc) -> None:
        self.discard()  # after close(), nothing is left to drop


def check_video_path(path: Path) -> None:
    """Refuse, before any work, a target OpenCV picks no container for."""
    if path.suffix.lower() not in FOURCC:
        raise InputError(
            f"--debug-video {path}: expected a {' or '.join(FOURCC)} file name, got {path.name!r}"
        )

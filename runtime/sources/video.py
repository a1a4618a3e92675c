"""A video file decoded by OpenCV (FFmpeg), with the container's clock repaired and its lost frames counted.

A stamp that is missing, not finite or not after the previous one is repaired to the previous one
plus a frame period and counted (``repaired_times``); frames the decoder drops without a failed read
keep their rows, found from the clock at the container's nominal rate; a file shorter than its
announced length reports the frames it lacks (``missing_at_end``).
"""

from __future__ import annotations

import math
from collections.abc import Generator
from pathlib import Path

import cv2

from ..errors import InputError
from ..model.preprocess import check_source_image
from .frames import MAX_FPS, MIN_FPS, Frame, ReadAheadSource, skipped_frames

# A container's frame count is an estimate; reads may fail for a while before it and still recover.
MAX_VIDEO_READ_FAILURES = 100


class VideoSource(ReadAheadSource):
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
        # The container's nominal rate, where it is one a camera could have (None: missing or garbage).
        self.rate = self.video_fps if MIN_FPS <= self.video_fps <= MAX_FPS else None
        self.fps = fps
        self.missing_at_end = 0
        self.repaired_times = 0
        try:
            self._first = check_source_image(self._first)
        except InputError as exc:
            self.capture.release()
            raise InputError(f"{path}: {exc}") from None
        h, w = self._first.shape[:2]
        rate = f", {self.video_fps:g} fps" if self.rate else ""
        count_text = f"{self.frame_count} frames" if self.frame_count else "unknown length"
        self.description = f"video {path.name}: {count_text}, {w}x{h}{rate}"

    def _clock_s(self, index: int, last_clock_s: float) -> float:
        """The container's time of the frame just read; a missing or non-increasing one, repaired."""
        clock_s = self.capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
        if math.isfinite(clock_s) and clock_s > last_clock_s:
            return clock_s
        if not math.isfinite(last_clock_s):  # the first frame
            return clock_s if math.isfinite(clock_s) and clock_s >= 0 else 0.0
        if self.rate is None and not self.fps:
            raise InputError(
                f"{self.path}: frame {index} has no usable timestamp ({clock_s:g} s after {last_clock_s:g} s) "
                f"and the container's frame rate ({self.video_fps:g} fps) is unusable; pass --fps"
            )
        # No clock (0 after the first frame), a repeated or a backward stamp: one frame period on.
        self.repaired_times += 1
        return last_clock_s + 1.0 / (self.rate or self.fps)

    def _frames(self) -> Generator[Frame, None, None]:
        # position: the frame the last read returned; the frames before the first good one failed.
        position = failures = self._first_position
        last_clock_s = last_time_s = -math.inf
        image, ok = self._first, True
        while True:
            if ok:
                clock_s = self._clock_s(position, last_clock_s)
                if self.rate is not None and math.isfinite(last_clock_s):
                    # The decoder drops a damaged stretch without a failed read: the clock says how
                    # many frame periods passed, so those frames keep their rows (and the later
                    # frames their numbers). Never beyond the announced length: a clock jump is no loss.
                    between = round((clock_s - last_clock_s) * self.rate) - 1
                    lost = between - failures
                    if lost > 0 and self.frame_count is not None and position + lost < self.frame_count:
                        position += lost
                        failures += lost
                time_s = position / self.fps if self.fps else clock_s
                if not math.isfinite(last_time_s) and failures:
                    # Frames lost before the first good one: their own period back from it, not its time.
                    period = 1.0 / self.fps if self.fps else 1.0 / self.rate if self.rate else 0.0
                    period = min(period, max(0.0, time_s) / failures)  # never before 0 s
                    last_time_s = time_s - period * (failures + 1)
                yield from skipped_frames(
                    position, failures, "video frame {} was lost or cannot be decoded", last_time_s, time_s
                )
                failures = 0
                last_clock_s, last_time_s = clock_s, time_s
                last_good = position
                yield Frame(position, time_s, image)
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
        # The frames the announced length promised after the last one decoded (a truncated file).
        self.missing_at_end = max(failures, (self.frame_count or 0) - (last_good + 1))

    def close(self) -> None:
        super().close()  # the reader thread is done with the capture before it is released
        self.capture.release()

    def notes(self) -> list[str]:
        notes = []
        if self.missing_at_end:
            notes.append(
                f"the video ended {self.missing_at_end} frames before its announced {self.frame_count}"
            )
        if self.repaired_times:
            notes.append(
                f"{self.repaired_times} video timestamps were missing or not increasing; each was set one "
                "frame period after the previous"
            )
        return notes

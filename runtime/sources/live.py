"""Live sources: a camera and a network stream, read as fast as they deliver (optionally newest-only).

By default every frame is processed, so a model slower than the camera falls behind. With
``realtime``, a reader thread keeps only the newest frame, and the frames the pipeline had no time
for are dropped and counted (``dropped``); rows keep the source's frame numbers, with gaps.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import cv2

from ..errors import InputError
from .frames import Frame, FrameSource, skipped_frames

# A camera that fails this many reads in a row is taken as unplugged.
MAX_CAMERA_READ_FAILURES = 50
# FFmpeg waits this long to connect, and for each read, before a stream counts as gone.
STREAM_OPEN_TIMEOUT_MS = 10000
STREAM_READ_TIMEOUT_MS = 5000


class LiveSource(FrameSource):
    """A camera or network stream: unknown length, arrival-time clock, optionally dropping frames to keep up."""

    def __init__(
        self,
        *,
        capture: cv2.VideoCapture,
        description: str,
        fps: float | None,
        realtime: bool,
        max_failures: int,
    ) -> None:
        self.capture = capture
        self.description = description + (", realtime (drops frames to keep up)" if realtime else "")
        self.fps = fps
        self.realtime = realtime
        self.max_failures = max_failures
        self.stopped = False  # ended by failed reads rather than by the consumer
        self.dropped = 0
        self.frames_read = 0
        self._start: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _time_s(self, position: int, now: float) -> float:
        self._start = now if self._start is None else self._start
        return position / self.fps if self.fps else now - self._start

    def _reads(self) -> Iterator[Frame]:
        """Every frame slot as read: good frames, and the failed ones once a later read succeeds."""
        position, failures, last_time_s = 0, 0, -math.inf
        while not self._stop.is_set():
            ok, image = self.capture.read()
            if not ok:
                failures += 1
                if failures >= self.max_failures:
                    self.stopped = True
                    return
            else:
                time_s = self._time_s(position, time.monotonic())
                yield from skipped_frames(
                    position, failures, f"{self.kind} frame {{}} could not be read", last_time_s, time_s
                )
                failures, last_time_s = 0, time_s
                self.frames_read += 1
                yield Frame(position, time_s, image)
            position += 1

    def __iter__(self) -> Iterator[Frame]:
        if not self.realtime:
            yield from self._reads()
            return
        # A reader thread keeps the newest frame; whatever it overwrites unseen is dropped.
        latest: list[Frame] = []
        ready = threading.Condition()
        finished = False

        def reader() -> None:
            nonlocal finished
            try:
                for frame in self._reads():
                    with ready:
                        if latest and latest[0].image is not None:
                            self.dropped += 1
                        latest[:] = [frame]
                        ready.notify()
            finally:
                with ready:
                    finished = True
                    ready.notify()

        self._thread = threading.Thread(target=reader, name="deepvo-live-reader", daemon=True)
        self._thread.start()
        while True:
            with ready:
                while not latest and not finished:
                    ready.wait()
                if not latest:
                    return
                frame = latest.pop()
            yield frame

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=STREAM_READ_TIMEOUT_MS / 1000 + 1)
        self.capture.release()

    def notes(self) -> list[str]:
        return [f"--realtime dropped {self.dropped} frames to keep up"] if self.dropped else []


class CameraSource(LiveSource):
    """A live camera (index or device path); timestamps are seconds since its first frame."""

    kind = "camera"

    def __init__(self, *, device: int | Path, fps: float | None = None, realtime: bool = False) -> None:
        self.device = device
        # With an explicit API the index is taken as is (the one-argument form reads index // 100 as
        # a backend choice, so camera 200 would silently open camera 0 through V4L).
        if isinstance(device, int):
            capture = cv2.VideoCapture(device, cv2.CAP_ANY)
        else:
            capture = cv2.VideoCapture(str(device))
        if not capture.isOpened():
            raise InputError(f"camera {device} cannot be opened (no such camera, busy, or no permission)")
        super().__init__(
            capture=capture,
            description=f"camera {device}",
            fps=fps,
            realtime=realtime,
            max_failures=MAX_CAMERA_READ_FAILURES,
        )

    def notes(self) -> list[str]:
        stopped = f"{self.description} stopped delivering frames ({MAX_CAMERA_READ_FAILURES} failed reads)"
        return ([stopped] if self.stopped else []) + super().notes()


class StreamSource(LiveSource):
    """A network stream (``rtsp://``, ``http://`` ...) read through OpenCV's FFmpeg backend.

    A failed read means the stream ended or the connection dropped (FFmpeg has already waited
    ``STREAM_READ_TIMEOUT_MS`` for data): the source ends there and the run finishes normally.
    """

    kind = "stream"

    def __init__(self, *, url: str, fps: float | None = None, realtime: bool = False) -> None:
        self.url = url
        self._first_pts_s: float | None = None
        params = [
            cv2.CAP_PROP_OPEN_TIMEOUT_MSEC,
            STREAM_OPEN_TIMEOUT_MS,
            cv2.CAP_PROP_READ_TIMEOUT_MSEC,
            STREAM_READ_TIMEOUT_MS,
        ]
        capture = cv2.VideoCapture(url, cv2.CAP_FFMPEG, params)
        if not capture.isOpened():
            raise InputError(
                f"stream {url} cannot be opened (unreachable, refused, not a video stream, or no FFmpeg in OpenCV)"
            )
        super().__init__(
            capture=capture, description=f"stream {url}", fps=fps, realtime=realtime, max_failures=1
        )

    def notes(self) -> list[str]:
        stopped = f"stream {self.url} ended or dropped the connection after {self.frames_read} frames"
        return ([stopped] if self.stopped else []) + super().notes()

    def _time_s(self, position: int, now: float) -> float:
        # Frames arrive in bursts (network buffering), so the stream's presentation time is the better clock.
        pts_s = self.capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
        if self.fps or not (math.isfinite(pts_s) and pts_s >= 0):
            return super()._time_s(position, now)
        self._first_pts_s = pts_s if self._first_pts_s is None else self._first_pts_s
        return pts_s - self._first_pts_s

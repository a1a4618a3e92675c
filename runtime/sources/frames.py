"""What every frame source yields: :class:`Frame`, the :class:`FrameSource` base, and the frames a failure skipped."""

from __future__ import annotations

import math
import queue
import threading
from collections.abc import Generator, Iterator
from dataclasses import dataclass

import numpy as np

# Frames a file source decodes ahead of the one being processed. Decoding releases the GIL, so it
# overlaps the previous frame's flow, head and geometry: vo-run's fps on the KITTI 06 clip's PNGs
# at 640x192 (int8 head, 2-core EPYC) rose 1.12x, the median of 10 alternating pairs. Two frames
# bound the memory at any resolution.
READ_AHEAD_FRAMES = 2
# Frame rates a source or --fps may have: a frame an hour to a high-speed camera. Outside, a rate is
# garbage from a broken container (1e-320, 1e308), and times written to the microsecond would collapse.
MIN_FPS, MAX_FPS = 1.0 / 3600.0, 100_000.0


@dataclass(frozen=True)
class Frame:
    """One frame of a stream: its position in the source, its time, and its pixels (None if undecodable)."""

    index: int
    time_s: float
    image: np.ndarray | None
    problem: str = ""


class FrameSource:
    """A stream of :class:`Frame`; ``frame_count`` is None when the length is unknown (cameras)."""

    kind: str = ""
    frame_count: int | None = None
    description: str = ""
    missing_at_end: int = 0  # frames the source announced and never delivered (a truncated video)

    def __iter__(self) -> Iterator[Frame]:
        raise TypeError(f"{type(self).__name__} is not iterable")

    def close(self) -> None:
        """Release the device or file; iterating afterwards is an error."""

    def notes(self) -> list[str]:
        """What the source repaired, dropped or lost so far, a sentence each, for the end-of-run report."""
        return []

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def skipped_frames(
    position: int, failures: int, problem: str, last_time_s: float, time_s: float
) -> Iterator[Frame]:
    """The frames that failed just before ``position``, reported once a later frame proves the stream goes on.

    Their times are spread evenly between the last good frame's (``last_time_s``) and this one's.
    """
    first = last_time_s if math.isfinite(last_time_s) else time_s
    for k, index in enumerate(range(position - failures, position), start=1):
        yield Frame(index, first + (time_s - first) * k / (failures + 1), None, problem.format(index))


_END = object()


class ReadAhead:
    """A frame generator run on its own thread, at most ``depth`` frames ahead of its consumer.

    Iterating yields the generator's frames in order, and an exception it raises comes out where
    it happened, after the frames before it. ``stop()`` (also run when the consumer stops
    iterating) ends the thread and closes the generator before it returns, so the caller may then
    release what the generator reads from.
    """

    def __init__(
        self, frames: Generator[Frame, None, None], *, depth: int = READ_AHEAD_FRAMES, name: str
    ) -> None:
        if depth < 1:
            raise ValueError(f"depth must be at least 1 frame, got {depth}")
        self._frames = frames
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._produce, name=name, daemon=True)

    def _produce(self) -> None:
        try:
            for frame in self._frames:
                self._queue.put(frame)
                if self._stop.is_set():
                    return
            self._queue.put(_END)
        except BaseException as exc:  # queued after the frames before it; the consumer raises it
            self._queue.put(exc)
        finally:
            self._frames.close()

    def __iter__(self) -> Iterator[Frame]:
        self._thread.start()  # a second iteration raises here: a thread starts once
        try:
            while (item := self._queue.get()) is not _END:
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            self.stop()

    def stop(self) -> None:
        """End the producer thread and close its generator; a no-op once done."""
        self._stop.set()
        if not self._thread.is_alive():  # not started, or done
            return
        # A producer blocked on a full queue: one free slot lets its put return and it sees the stop.
        try:
            while True:
                self._queue.get_nowait()
        except queue.Empty:
            pass
        self._thread.join()


class ReadAheadSource(FrameSource):
    """A file source whose frames (``_frames()``) are decoded on a thread, ahead of the consumer."""

    _ahead: ReadAhead | None = None

    def _frames(self) -> Generator[Frame, None, None]:
        """The frames in order, decoded on the reader thread; each file source defines its own."""
        raise TypeError(f"{type(self).__name__} defines no frames to read")

    def __iter__(self) -> Iterator[Frame]:
        if self._ahead is not None:
            self._ahead.stop()
        self._ahead = ReadAhead(self._frames(), name=f"deepvo-{self.kind}-reader")
        return iter(self._ahead)

    def close(self) -> None:
        """Stop decoding ahead; subclasses then release their file."""
        if self._ahead is not None:
            self._ahead.stop()

"""What every frame source yields: :class:`Frame`, the :class:`FrameSource` base, and the frames a failure skipped."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np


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

    def __iter__(self) -> Iterator[Frame]:
        raise TypeError(f"{type(self).__name__} is not iterable")

    def close(self) -> None:
        """Release the device or file; iterating afterwards is an error."""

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

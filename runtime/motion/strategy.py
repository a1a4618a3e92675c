"""What the stream asks of a motion mode: each usable frame's step from the one before, and what it assumed.

A :class:`MotionStrategy` owns everything of one stream that a step depends on: the previous
frame's flow input, the head's LSTM state (run lazily, :class:`~.lazy_head.LazyHead`) and whatever
its mode keeps (the hybrid's previous frame's texture and tracking image, scale filter and learnt road). The flow of a
pair is computed once, here, and handed to the mode's rule (:meth:`MotionStrategy.pair_motion`)
with the head's motion of the same pair on demand. Two strategies over one
:class:`~deepvo.runtime.model.session.VisualOdometer` share its sessions and nothing else.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..model.session import NonFiniteOutput, VisualOdometer
from ..poses.records import PairDiagnostics
from .lazy_head import LazyHead

# The head's motion of the pair being judged, computed only if called: (6,) [yaw, pitch, roll, tx, ty, tz].
HeadCall = Callable[[], np.ndarray]
# What a mode's rule says of a pair: (motion_6, the CSV's motion label, its scale label).
PairMotion = tuple[np.ndarray, str, str]


@dataclass(frozen=True)
class MotionStep:
    """One pair's step: ``motion_6`` T_prev_curr as [yaw, pitch, roll (rad), tx, ty, tz (m)], or None when held."""

    motion_6: np.ndarray | None
    motion: str  # the CSV's motion column (records.MOTIONS)
    scale: str  # the CSV's scale column (records.SCALES)
    flow: np.ndarray  # (1, 2, H, W) model-resolution flow of the pair
    problem: str = ""  # why the pose is held (motion "held")


class MotionStrategy(ABC):
    """Preprocessed frames in order -> each pair's :class:`MotionStep`, by the rule of one motion mode.

    ``step`` is the stream's call. A caller with its own flow and head motions (benchmarks replaying
    a recorded run) drives the mode's rule alone: :meth:`start` with the first frame, then
    :meth:`pair_motion` for each pair; ``odometer`` may then be None.
    """

    def __init__(self, *, odometer: VisualOdometer | None) -> None:
        self.odometer = odometer
        self.reset()

    def reset(self) -> None:
        """A new stream: forget the previous frame and the head's state."""
        self._flow_input = None  # the previous usable frame's, from odometer.flow_input
        if self.odometer is not None:
            state = self.odometer.new_head_state()
            self._head = LazyHead(
                step=lambda flow: self.odometer.head_step(flow, state),
                reset=state.clear,
                period=self.odometer.reset_period,
            )
        self.last_pair: PairDiagnostics | None = None  # what the geometry saw of the latest pair
        self.last_step_s = {"flow": 0.0, "head": 0.0, "geometry": 0.0}  # the latest pair's seconds

    def step(self, frame_chw: np.ndarray, source_image: np.ndarray | None = None) -> MotionStep | None:
        """The step from the previous usable frame to this preprocessed (3, H, W) one; None for the first.

        ``source_image`` is the decoded frame ``frame_chw`` was made from. A non-finite head output
        is a held step: the head's state is reset and this frame becomes the previous one.
        """
        start = time.perf_counter()
        curr = self.odometer.flow_input(frame_chw)
        prev, self._flow_input = self._flow_input, curr
        if prev is None:
            self.start(frame_chw, source_image)
            return None
        flow = self.odometer.flow(prev, curr)
        flow_done = time.perf_counter()
        head, head_before = self._head.new_pair(flow), self._head.seconds
        try:
            motion_6, motion, scale = self.pair_motion(frame_chw, flow, head, source_image)
            step = MotionStep(motion_6, motion, scale, flow)
        except NonFiniteOutput as exc:
            self.start(frame_chw, source_image)  # what the mode keeps moves on to this frame too
            step = MotionStep(None, "held", "none", flow, str(exc))
        head_s = self._head.seconds - head_before
        self.last_step_s = {
            "flow": flow_done - start,
            "head": head_s,
            "geometry": time.perf_counter() - flow_done - head_s,
        }
        return step

    @abstractmethod
    def start(self, frame_chw: np.ndarray, source_image: np.ndarray | None = None) -> None:
        """Take this frame as the previous one: a stream's first, or the last of a held pair."""

    @abstractmethod
    def pair_motion(
        self, frame_chw: np.ndarray, flow: np.ndarray, head: HeadCall, source_image: np.ndarray | None = None
    ) -> PairMotion:
        """The pair's ``(motion_6, motion label, scale label)`` given its flow; ``head()`` is its head motion.

        ``head()`` runs the head only when called, so a mode calls it only where that motion is used.
        """

    def assumptions(self) -> list[str]:
        """Warnings, before the run, about what the motion rests on that nobody said."""
        return []

    def scale_warning(self, road_share: float | None) -> str | None:
        """The end-of-run warning about the share of moving rows the road scaled, or None."""
        return None

    def report(self) -> list[str]:
        """The end-of-run summary of what the mode learnt, one line each."""
        return []

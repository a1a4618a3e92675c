"""The streaming loop as a generator: frames in, one pose per source frame out, in constant memory.

Per frame: decode (the source), ``preprocess_frame`` once, then the motion strategy's step from the
previous usable frame (:class:`~deepvo.runtime.motion.strategy.MotionStrategy`: the pair's flow,
the head's or the geometry's motion, the head's LSTM state and its trained reset period, all of
them its own), then ``T_world_curr = T_world_prev @ T_prev_curr`` (``PoseIntegrator``). The first
decoded frame is the identity pose. Only running totals are kept (distance, counts, stage
seconds), so memory does not grow with the stream; the GeoJSON writer bounds its own vertices.

Every source frame gets one row, so the outputs line up with the source's frame numbering; the
CSV's ``motion`` column says how each pose came about (records.MOTIONS). Failures never end the
trajectory silently:

* an undecodable frame is skipped and counted; its row holds the previous pose (``skipped``), and
  the next good frame pairs with the last good one. That pair spans a longer interval, and its flow
  shows the longer motion, so the step still covers the gap; starting over from the new frame
  instead would drop the gap's motion;
* a non-finite head output is never written: the strategy has already reset the head's state, the
  pose is held (``held``: that frame's row repeats the previous pose) and a warning names the frame;
* a timestamp that is not finite or goes backwards (a source's clock, not ``times.txt``, which the
  source refuses) is repaired to the previous row's time, counted and reported, so the TUM file's
  stamps never decrease.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from itertools import islice

import numpy as np

from ..errors import InputError
from ..model.preprocess import preprocess_frame
from ..motion.strategy import MotionStep, MotionStrategy
from ..poses.geodesy import CameraGeoreference
from ..poses.records import SCALES, PoseRecord
from ..poses.se3 import PoseIntegrator
from ..sources.frames import Frame

STAGES = ("decode", "preprocess", "flow", "head", "geometry", "write")
# Past this many warnings of one kind, only the final count is reported.
WARNINGS_PER_KIND = 10


@dataclass
class RunStats:
    """Running totals of one stream; nothing per frame is kept."""

    frames: int = 0  # rows written: one per source frame
    decoded: int = 0  # frames that were usable
    steps: int = 0  # head steps taken (usable frames after the first)
    skipped: int = 0  # frames the source or the preprocessor could not use
    held: int = 0  # frames whose head output was non-finite: pose held
    repaired_times: int = 0  # timestamps that were not finite or went backwards
    motions: dict[str, int] = field(default_factory=dict)  # rows per CSV motion value
    scales: dict[str, int] = field(default_factory=dict)  # rows per CSV scale value
    distance_m: float = 0.0
    elapsed_s: float = 0.0
    interrupted: bool = False
    first_problem: str = ""
    stage_s: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))

    @property
    def road_scaled_share(self) -> float | None:
        """Share of the moving rows whose length the road measured or carried (None: no row moved)."""
        moving = sum(self.scales.get(k, 0) for k in ("ground", "carried", "head"))
        return (self.scales.get("ground", 0) + self.scales.get("carried", 0)) / moving if moving else None

    @property
    def fps(self) -> float:
        return self.frames / self.elapsed_s if self.elapsed_s > 0 else 0.0

    def stage_ms(self) -> dict[str, float]:
        """Mean milliseconds per frame of each stage (flow and head per step)."""
        counts = {"flow": self.steps, "head": self.steps, "geometry": self.steps}
        return {s: 1000.0 * t / max(1, counts.get(s, self.frames)) for s, t in self.stage_s.items()}

    def summary(self) -> list[str]:
        """The end-of-run report, one line each."""
        lines = [
            f"{self.frames} frames in {self.elapsed_s:.1f} s ({self.fps:.1f} fps), distance {self.distance_m:.2f} m"
            + (", interrupted" if self.interrupted else "")
        ]
        if self.motions:
            lines.append("rows by motion: " + ", ".join(f"{k} {n}" for k, n in self.motions.items()))
        if self.scales:
            lines.append("rows by scale: " + ", ".join(f"{k} {self.scales.get(k, 0)}" for k in SCALES))
        if self.skipped or self.held:
            lines.append(
                f"{self.skipped} frames skipped (unusable; pose held, row kept), "
                f"{self.held} held (non-finite head output)"
                + (f"; the first skipped: {self.first_problem}" if self.first_problem else "")
            )
        if self.repaired_times:
            lines.append(
                f"{self.repaired_times} timestamps were not finite or went backwards: set to the previous row's"
            )
        lines.append(
            "latency per frame: " + ", ".join(f"{s} {ms:.2f} ms" for s, ms in self.stage_ms().items())
        )
        return lines


class _Warnings:
    """Reports the first few warnings of each kind, then only counts them."""

    def __init__(self, emit: Callable[[str], None]) -> None:
        self.emit = emit
        self.counts: dict[str, int] = {}

    def __call__(self, kind: str, message: str) -> None:
        n = self.counts[kind] = self.counts.get(kind, 0) + 1
        if n <= WARNINGS_PER_KIND:
            self.emit(
                message + (f" (further {kind} warnings are only counted)" if n == WARNINGS_PER_KIND else "")
            )


class _Trajectory:
    """The poses integrated so far and the counts, and each row made from them: time, distance, place on the map."""

    def __init__(self, *, stats: RunStats, georef: CameraGeoreference | None, warnings: _Warnings) -> None:
        self.stats, self.georef, self.warnings = stats, georef, warnings
        self.integrator = PoseIntegrator()
        self.position = np.zeros(3)
        self.last_time_s = -math.inf

    def skip(self, frame: Frame) -> tuple[str, str]:
        """Count an unusable frame -> its row's motion and scale labels (its pose is held)."""
        stats = self.stats
        stats.skipped += 1
        stats.first_problem = stats.first_problem or frame.problem
        self.warnings("skip", f"skipped {frame.problem}")
        return "skipped", "none"

    def take(self, frame: Frame, step: MotionStep | None, seconds: dict[str, float]) -> tuple[str, str]:
        """Count a usable frame and integrate its step (None: the first; held: the pose is held) -> its labels."""
        stats = self.stats
        stats.decoded += 1
        if step is None:
            return "start", "none"
        stats.steps += 1
        for name, value in seconds.items():  # the step's flow, head and geometry seconds
            stats.stage_s[name] += value
        if step.motion_6 is None:
            stats.held += 1
            self.warnings("non-finite", f"frame {frame.index}: {step.problem}; LSTM state reset, pose held")
        else:
            self.integrator.step(step.motion_6)
        return step.motion, step.scale

    def row(self, frame: Frame, motion: str, scale: str) -> PoseRecord:
        stats, time_s = self.stats, frame.time_s
        if not time_s >= self.last_time_s:  # NaN, infinity or a step back
            stats.repaired_times += 1
            self.warnings(
                "time",
                f"frame {frame.index}: timestamp {time_s} is not finite or goes back; using the previous",
            )
            time_s = self.last_time_s if math.isfinite(self.last_time_s) else 0.0
        self.last_time_s = time_s
        T_world_cam = self.integrator.T_world_cam.copy()
        stats.distance_m += float(np.linalg.norm(T_world_cam[:3, 3] - self.position))
        self.position = T_world_cam[:3, 3].copy()
        lat_lon = self.georef.lat_lon(self.position) if self.georef is not None else None
        stats.frames += 1
        stats.motions[motion] = stats.motions.get(motion, 0) + 1
        stats.scales[scale] = stats.scales.get(scale, 0) + 1
        return PoseRecord(
            frame=frame.index,
            time_s=time_s,
            T_world_cam=T_world_cam,
            distance_m=stats.distance_m,
            motion=motion,
            scale=scale,
            lat_lon=lat_lon,
        )


def _preprocessed(frame: Frame, *, width: int, height: int) -> tuple[Frame, np.ndarray | None]:
    """The frame and its (3, H, W) model input; an unusable one comes back without an image, saying why."""
    if frame.image is None:
        return frame, None
    try:
        return frame, preprocess_frame(frame.image, width=width, height=height)
    except InputError as exc:
        return Frame(frame.index, frame.time_s, None, f"frame {frame.index}: {exc}"), None


def stream_poses(
    *,
    frames: Iterable[Frame],
    estimator: MotionStrategy,
    stats: RunStats,
    georef: CameraGeoreference | None = None,
    max_frames: int | None = None,
    warn: Callable[[str], None] = lambda message: None,
    observer: Callable[[Frame, PoseRecord, np.ndarray | None], None] | None = None,
) -> Iterator[PoseRecord]:
    """Yield the pose row of each source frame of ``frames`` (at most ``max_frames`` of them), as it comes.

    ``estimator`` gives each pair's step (it is reset first, so it may be reused stream after
    stream). ``stats`` is updated before each row is yielded, so a consumer may read it between
    rows; the time the consumer keeps the generator waiting (vo-run: writing the files) is the
    ``write`` stage. A consumer that stops early (``close()``), or a KeyboardInterrupt while a frame
    is being worked on, leaves ``stats.interrupted`` set; the interrupt propagates. A stream that
    ends without one usable frame is an :class:`InputError`. ``observer`` sees each row before it
    is yielded, with its source frame and the pair's (1, 2, H, W) model-resolution flow (None on a
    row without a pair); its time counts as the ``write`` stage.
    """
    trajectory = _Trajectory(stats=stats, georef=georef, warnings=_Warnings(warn))
    estimator.reset()
    size = {"width": estimator.odometer.width, "height": estimator.odometer.height}
    stage = stats.stage_s
    start = tick = time.perf_counter()
    try:
        # islice takes a C ssize_t: a larger limit is no limit on any stream.
        limit = max_frames if max_frames is None or max_frames <= sys.maxsize else None
        for frame in islice(frames, limit):
            now = time.perf_counter()
            stage["decode"] += now - tick
            frame, chw = _preprocessed(frame, **size)
            tick = time.perf_counter()
            stage["preprocess"] += tick - now
            if chw is None:
                step, (motion, scale) = None, trajectory.skip(frame)
            else:
                step = estimator.step(chw, frame.image)
                motion, scale = trajectory.take(frame, step, estimator.last_step_s)
            now = time.perf_counter()
            record = trajectory.row(frame, motion, scale)
            stats.elapsed_s = now - start
            if observer is not None:
                observer(frame, record, None if step is None else step.flow)
            yield record
            tick = time.perf_counter()
            stage["write"] += tick - now
    except (GeneratorExit, KeyboardInterrupt):
        stats.interrupted = True
        raise
    finally:
        stats.elapsed_s = time.perf_counter() - start
    if stats.decoded == 0:
        detail = f": {stats.skipped} skipped, the first was {stats.first_problem}" if stats.skipped else ""
        raise InputError(f"no usable frame in the source{detail}")

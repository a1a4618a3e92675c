"""The streaming loop as a generator: frames in, one pose per source frame out, in constant memory.

Per frame: decode (the source), ``preprocess_frame`` once, flow of (previous, current) and one
head step with the rolling LSTM state (``VisualOdometer``, which also applies the trained state
reset period), the pair's motion (``MotionEstimator``: the head's, or two-view geometry with a
metric scale), then ``T_world_curr = T_world_prev @ T_prev_curr`` (``PoseIntegrator``). The first
decoded frame is the identity pose. Only running totals are kept (distance, counts, stage
seconds), so memory does not grow with the stream; the GeoJSON writer bounds its own vertices.

Every source frame gets one row, so the outputs line up with the source's frame numbering; the
CSV's ``motion`` column says how each pose came about (writers.MOTIONS). Failures never end the
trajectory silently:

* an undecodable frame is skipped and counted; its row holds the previous pose (``skipped``), and
  the next good frame pairs with the last good one. That pair spans a longer interval, and its flow
  shows the longer motion, so the step still covers the gap; starting over from the new frame
  instead would drop the gap's motion;
* a non-finite head output is never written: the odometer has already reset its state, the pose
  is held (``held``: that frame's row repeats the previous pose) and a warning names the frame;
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
from ..model.session import NonFiniteOutput, VisualOdometer
from ..motion.estimator import LazyHead, MotionEstimator
from ..poses.geodesy import CameraGeoreference
from ..poses.records import SCALES, PoseRecord
from ..poses.se3 import PoseIntegrator
from ..sources.readers import Frame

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


def stream_poses(
    *,
    frames: Iterable[Frame],
    odometer: VisualOdometer,
    stats: RunStats,
    estimator: MotionEstimator | None = None,
    georef: CameraGeoreference | None = None,
    max_frames: int | None = None,
    warn: Callable[[str], None] = lambda message: None,
    observer: Callable[[Frame, PoseRecord, np.ndarray | None], None] | None = None,
) -> Iterator[PoseRecord]:
    """Yield the pose row of each source frame of ``frames`` (at most ``max_frames`` of them), as it comes.

    ``stats`` is updated before each row is yielded, so a consumer may read it between rows; the
    time the consumer keeps the generator waiting (vo-run: writing the files) is the ``write``
    stage. A consumer that stops early (``close()``), or a KeyboardInterrupt while a frame is being
    worked on, leaves ``stats.interrupted`` set; the interrupt propagates. A stream that ends
    without one usable frame is an :class:`InputError`. ``estimator`` picks each pair's motion from
    the head's and the flow (None: the head's, as ``MotionEstimator(mode="deepvo")`` would).
    ``observer`` sees each row before it is yielded, with its source frame and the pair's (1, 2, H, W)
    model-resolution flow (None on a row without a pair); its time counts as the ``write`` stage.
    """
    warnings = _Warnings(warn)
    integrator = PoseIntegrator()
    odometer.reset()
    if estimator is not None:
        estimator.reset()
    position = np.zeros(3)
    last_time_s = -math.inf
    width, height = odometer.width, odometer.height
    stage = stats.stage_s
    head = LazyHead(step=odometer.head_step, reset=odometer.reset_state, period=odometer.reset_period)

    def row(frame: Frame, motion: str, scale: str) -> PoseRecord:
        nonlocal position, last_time_s
        time_s = frame.time_s
        if not time_s >= last_time_s:  # NaN, infinity or a step back
            stats.repaired_times += 1
            warnings(
                "time",
                f"frame {frame.index}: timestamp {time_s} is not finite or goes back; using the previous",
            )
            time_s = last_time_s if math.isfinite(last_time_s) else 0.0
        last_time_s = time_s
        T_world_cam = integrator.T_world_cam.copy()
        stats.distance_m += float(np.linalg.norm(T_world_cam[:3, 3] - position))
        position = T_world_cam[:3, 3].copy()
        lat_lon = georef.lat_lon(position) if georef is not None else None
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

    start = tick = time.perf_counter()
    try:
        # islice takes a C ssize_t: a larger limit is no limit on any stream.
        limit = max_frames if max_frames is None or max_frames <= sys.maxsize else None
        for frame in islice(frames, limit):
            now = time.perf_counter()
            stage["decode"] += now - tick
            chw = flow = None
            if frame.image is not None:
                try:
                    chw = preprocess_frame(frame.image, width=width, height=height)
                except InputError as exc:
                    frame = Frame(frame.index, frame.time_s, None, f"frame {frame.index}: {exc}")
            if chw is None:
                stats.skipped += 1
                stats.first_problem = stats.first_problem or frame.problem
                warnings("skip", f"skipped {frame.problem}")
                tick = time.perf_counter()
                stage["preprocess"] += tick - now
                now = tick
                record = row(frame, "skipped", "none")
            else:
                tick = time.perf_counter()
                stage["preprocess"] += tick - now
                if estimator is not None:
                    estimator.set_source_size(width=frame.image.shape[1], height=frame.image.shape[0])
                if stats.decoded == 0:
                    odometer.prime(chw)
                    if estimator is not None:
                        estimator.prime(chw, frame.image)
                    motion, scale = "start", "none"
                else:
                    stats.steps += 1
                    motion, scale = "head", "head"
                    head_s = head.seconds
                    try:
                        flow = odometer.flow_step(chw)
                        stage["flow"] += odometer.last_step_s["flow"]
                        run_head = head.new_pair(flow)
                        geometry_start = time.perf_counter()
                        if estimator is not None:
                            step, motion, scale = estimator.estimate(chw, flow, run_head, frame.image)
                        else:
                            step = run_head()
                        stage["geometry"] += time.perf_counter() - geometry_start - (head.seconds - head_s)
                        integrator.step(step)
                    except NonFiniteOutput as exc:
                        stats.held += 1
                        motion, scale = "held", "none"
                        if estimator is not None:
                            estimator.prime(chw, frame.image)  # the odometer moved on to this frame too
                        warnings("non-finite", f"frame {frame.index}: {exc}; LSTM state reset, pose held")
                    stage["head"] += head.seconds - head_s
                stats.decoded += 1
                now = time.perf_counter()
                record = row(frame, motion, scale)
            stats.elapsed_s = now - start
            if observer is not None:
                observer(frame, record, flow)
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

"""The Python API: the poses of a video, camera, folder or in-memory frames, streamed as a generator.

    from deepvo import track

    for pose in track("drive.mp4", model="models/default", origin=(49.05, 8.40), heading=350):
        print(pose.frame, pose.time_s, pose.position_xyz, pose.lat, pose.lon)

``track`` opens what vo-run opens (the same sources, model sessions and motion strategy, streamed by
:func:`~deepvo.runtime.stream.pipeline.stream_poses`) from the same :class:`~.options.TrackOptions`,
and vo-run is a loop over it that writes each pose to the files. ``track_frames`` does the same for
numpy images the caller already holds.
Both return a :class:`Track`: a generator of :class:`~deepvo.runtime.poses.records.PoseRecord`,
one per source frame (``motion`` says how its pose came about: one of ``records.MOTIONS``),
computed only when pulled, in constant memory. ``motion="hybrid"`` (the default, as in vo-run)
takes each pair's rotation and direction from the essential matrix of the flow and its length from
the ground plane (or the head); ``motion="deepvo"`` composes the head's motions alone.
"""

from __future__ import annotations

import inspect
import logging
import os
from collections.abc import Callable, Generator, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from ..camera.calibration import read_calibration
from ..camera.intrinsics import IntrinsicsSpec, default_intrinsics
from ..errors import InputError
from ..model.locate import ModelChoice, find_model
from ..model.session import VisualOdometer, default_threads
from ..motion.modes import motion_strategy
from ..motion.scale import DEFAULT_CAMERA_HEIGHT_M, KITTI_CAMERA_HEIGHT_M
from ..motion.strategy import MotionStrategy
from ..poses.geodesy import GeoOrigin
from ..poses.records import PoseRecord
from ..sources.frames import Frame, FrameSource
from ..sources.readers import ArraySource, SourceSpec, open_source, parse_source
from .options import TrackOptions, option_keywords
from .pipeline import RunStats, stream_poses
from .selfcal_pass import FILE_KINDS, calibrate_focal

logger = logging.getLogger("deepvo")


class Track(Generator[PoseRecord, None, None]):
    """The poses of one opened source, one per source frame, computed as they are pulled.

    A generator (iterate it, ``next()``, ``close()``) and a context manager. It owns the source and
    the model's sessions; ``stats`` holds the running totals (frames, distance, skipped and held
    frames, per-stage seconds), read at any time; ``options`` are the run's and ``model`` says which
    model folder it loaded and why. The source is released when the stream ends, fails or is closed
    early, and on leaving a ``with`` block.
    """

    def __init__(
        self,
        *,
        source: FrameSource,
        odometer: VisualOdometer,
        estimator: MotionStrategy,
        options: TrackOptions | None = None,
        model: ModelChoice | None = None,
        spec: SourceSpec | None = None,
        on_warning: Callable[[str], None] | None = None,
        observer: Callable[[Frame, PoseRecord, np.ndarray | None], None] | None = None,
    ) -> None:
        self.source = source
        self.odometer = odometer
        self.estimator = estimator
        self.options = options if options is not None else TrackOptions()
        self.model = model
        self.spec = spec
        self.georef = self.options.georeference()
        self.stats = RunStats()
        self._poses = self._stream(self.options.max_frames, on_warning or logger.warning, observer)

    def _stream(self, max_frames: int | None, warn: Callable[[str], None], observer):
        try:
            for note in self.estimator.assumptions():
                warn(note)
            yield from stream_poses(
                frames=self.source,
                stats=self.stats,
                estimator=self.estimator,
                georef=self.georef,
                max_frames=max_frames,
                warn=warn,
                observer=observer,
            )
            note = self.estimator.scale_warning(self.stats.road_scaled_share)
            if note:
                warn(note)
        finally:
            self.source.close()

    @property
    def complete(self) -> bool:
        """Whether the stream reached its end (or the frame limit) and lost none of the frames its source announced."""
        return not self.stats.interrupted and not self.source.missing_at_end

    @property
    def origin(self) -> GeoOrigin | None:
        return self.georef.origin if self.georef is not None else None

    def describe(self) -> str:
        """vo-run's first line: the model (where from, flow, size, precision, providers), the source, the motion."""
        odometer, estimator = self.odometer, self.estimator
        config, precision = odometer.manifest.model, precision_text(odometer)
        where = f"{self.model.path} ({self.model.origin}; " if self.model is not None else "("
        line = (
            f"model {where}{config.flow.backend} {config.width}x{config.height}, {precision}, "
            f"{', '.join(odometer.providers)}); {self.source.description}; motion {self.options.motion}"
        )
        if self.options.motion == "hybrid":
            line += f" ({self.options.scale} scale, camera {estimator.intrinsics.origin})"
        return line

    def send(self, value: None) -> PoseRecord:
        return self._poses.send(value)

    def throw(self, typ, val=None, tb=None):
        return self._poses.throw(typ if val is None else val)

    def close(self) -> None:
        """Stop the stream (``stats.interrupted`` if it had not ended) and release the source."""
        try:
            self._poses.close()
        finally:
            self.source.close()

    def __enter__(self) -> Track:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def track(
    source: str | os.PathLike | int,
    options: TrackOptions | None = None,
    /,
    *,
    on_warning: Callable[[str], None] | None = None,
    observer: Callable[[Frame, PoseRecord, np.ndarray | None], None] | None = None,
    odometer: VisualOdometer | None = None,
    **keywords: Any,
) -> Track:
    """Open ``source`` with an exported model and return the generator of its poses.

    ``source`` is what vo-run takes: a video file, a camera index or device, a stream URL, an
    image folder, a glob or a KITTI sequence folder. The run's options are a :class:`TrackOptions`,
    ``options`` or the defaults, with any of its fields given as keywords over it (vo-run's flags):

    ``model`` is an exported model folder (default: vo-run's search: ``$DEEPVO_MODEL``, the
    checkout's ``models/default``, the shipped model). With ``origin=(lat, lon)``, the WGS84
    degrees of the frame-0 camera, and ``heading`` (degrees clockwise from north of its forward
    axis), each pose also carries ``lat`` and ``lon``. ``fps`` overrides the source's clock;
    ``max_frames`` stops after that many source frames; ``threads`` defaults to vo-run's (the
    physical cores, at most ``MAX_DEFAULT_THREADS``); ``realtime`` (cameras and stream URLs) drops
    the frames that arrive while the model is busy. ``precision`` is the head graph to run where
    the model ships more than one (``"auto"``, ``"fp32"`` or ``"int8"``;
    ``Track.odometer.precision_reason`` says why auto chose).

    ``motion``, ``scale`` and ``camera_height_m`` are vo-run's ``--motion``, ``--scale`` and
    ``--camera-height`` (None: KITTI's 1.65 m for a KITTI sequence folder, else a dashcam's
    ``DEFAULT_CAMERA_HEIGHT_M``, with a warning). The source camera's intrinsics, in source pixels,
    come from at most one of ``calib`` (a KITTI calib.txt, a 3x3 K file or an OpenCV / ROS
    camera_info YAML), ``intrinsics`` ("FX,FY,CX,CY") and ``hfov_deg``; a KITTI sequence folder
    reads its own calib.txt. With none of these, a hybrid run on a file source (``self_calibrate``)
    first estimates the focal from a sample of its frame pairs (docs/self_calibration.md); where
    that is not confident, or for a live source, the camera gets ``camera.DEFAULT_HFOV_DEG``,
    centred, with a warning (``Track.estimator.intrinsics_defaulted`` is then True).

    The options are checked before the model loads: a bad one, a missing source and a model that
    breaks the contract raise :class:`~deepvo.runtime.errors.InputError` or ``ContractError`` here,
    before any frame is read. Warnings (no intrinsics given, skipped frames, held poses) go to
    ``on_warning``, by default the ``deepvo`` logger. ``observer(frame, pose, flow)`` sees each pose
    with its source frame and the pair's model-resolution flow (stream_poses). ``odometer``:
    sessions already loaded from the model, reused (a caller running many sources loads the model
    once; each stream resets their state); ``provider``, ``threads`` and ``precision`` were then its own.
    """
    options = TrackOptions.from_keywords(options, keywords, caller="track")
    spec = parse_source(str(source))
    model = find_model(options.model)
    if odometer is None:
        odometer = _odometer(model.path, options)
    camera = source_intrinsics(spec, options, camera=odometer.manifest.camera)
    camera, defaulted = _self_calibrated(
        spec,
        camera,
        enabled=options.self_calibrate and options.motion == "hybrid",
        model_camera=odometer.manifest.camera,
        fps=options.fps,
    )
    estimator = _estimator(
        odometer, camera, options, height=camera_height(options.camera_height_m, spec), defaulted=defaulted
    )
    frames = open_source(spec, camera=odometer.manifest.camera, fps=options.fps, realtime=options.realtime)
    return Track(
        source=frames,
        odometer=odometer,
        estimator=estimator,
        options=options,
        model=model,
        spec=spec,
        on_warning=on_warning,
        observer=observer,
    )


def track_frames(
    frames: Iterable[np.ndarray],
    options: TrackOptions | None = None,
    /,
    *,
    colour: str = "bgr",
    on_warning: Callable[[str], None] | None = None,
    observer: Callable[[Frame, PoseRecord, np.ndarray | None], None] | None = None,
    **keywords: Any,
) -> Track:
    """:func:`track` for images already in memory: any iterable of numpy arrays, pulled one at a time.

    Images may be gray (H, W) or (H, W, 1), BGR (H, W, 3) or BGRA (H, W, 4); uint8, uint16, or
    float32/float64 in [0, 1]; at least ``MIN_FRAME_SIDE_PX`` a side and at most
    ``MAX_FRAME_ASPECT``:1 (model.preprocess). Anything else raises an ``InputError`` naming the frame,
    what came and what was expected, when that frame is pulled; a frame with NaN or infinite pixels
    is a ``skipped`` row, its reason in the warnings. ``colour="rgb"`` takes three- and
    four-channel images as RGB(A) instead. A generator
    passed as ``frames`` is closed when the track is. Timestamps are ``index / fps`` (the index
    without ``fps``). The options are :func:`track`'s (``realtime`` is for live sources only).
    """
    options = TrackOptions.from_keywords(options, keywords, caller="track_frames")
    if options.realtime:
        raise InputError(
            "realtime applies to live sources (a camera or a stream URL), not to frames in memory"
        )
    model = find_model(options.model)
    odometer = _odometer(model.path, options)
    camera = source_intrinsics(None, options, camera=odometer.manifest.camera)
    estimator = _estimator(odometer, camera, options, height=camera_height(options.camera_height_m, None))
    source = ArraySource(frames=frames, fps=options.fps, colour=colour)
    return Track(
        source=source,
        odometer=odometer,
        estimator=estimator,
        options=options,
        model=model,
        on_warning=on_warning,
        observer=observer,
    )


track.__signature__ = option_keywords(inspect.signature(track))
track_frames.__signature__ = option_keywords(inspect.signature(track_frames))


def precision_text(odometer: VisualOdometer) -> str:
    """Each graph's precision, the head's with why it runs, e.g. 'flow fp32, head int8 (auto: this CPU has avx2)'."""
    manifest = odometer.manifest
    flows = [f"{role} {manifest.precision_of(role)}" for role in manifest.graphs if role != "head"]
    return ", ".join([*flows, f"head {odometer.head_precision} ({odometer.precision_reason})"])


def _odometer(model_dir: Path, options: TrackOptions) -> VisualOdometer:
    threads = options.threads or default_threads()
    return VisualOdometer(
        model_dir=model_dir, provider=options.provider, threads=threads, precision=options.precision
    )


def source_intrinsics(
    spec: SourceSpec | None, options: TrackOptions, *, camera: int = 0
) -> IntrinsicsSpec | None:
    """The source camera's K as the options give it or as a KITTI folder's calib.txt says.

    None: nothing is known, and the caller falls back to the training camera's field of view.
    ``camera`` is the calib.txt line (``P<camera>``) to read: the model's camera.
    """
    if options.calib is not None:
        return read_calibration(options.calib, camera=camera)
    if options.camera is not None:
        return options.camera
    if spec is not None and spec.kind == "kitti" and (spec.path / "calib.txt").is_file():
        return read_calibration(spec.path / "calib.txt", camera=camera)
    return None


def camera_height(given_m: float | None, spec: SourceSpec | None) -> tuple[float, str]:
    """The camera's height over the road in metres and where it came from."""
    if given_m is not None:
        return given_m, "--camera-height"
    if spec is not None and spec.kind == "kitti":
        return KITTI_CAMERA_HEIGHT_M, "KITTI's camera"
    return DEFAULT_CAMERA_HEIGHT_M, "assumed"


def _self_calibrated(
    spec: SourceSpec, camera: IntrinsicsSpec | None, *, enabled: bool, model_camera: int, fps: float | None
) -> tuple[IntrinsicsSpec | None, bool]:
    """The intrinsics and whether they are a default: a file source nobody described gets its focal from its frames.

    Live sources cannot be read twice; a focal the frames do not pin down falls back to the default, with why.
    """
    if camera is not None or not enabled or spec.kind not in FILE_KINDS:
        return camera, camera is None
    calibration = calibrate_focal(spec, camera=model_camera, fps=fps)
    return calibration.intrinsics, calibration.defaulted


def _estimator(
    odometer: VisualOdometer,
    camera: IntrinsicsSpec | None,
    options: TrackOptions,
    *,
    height: tuple[float, str],
    defaulted: bool | None = None,
) -> MotionStrategy:
    """The per-pair motion of the options' mode; an unknown camera gets a typical dashcam's field of view."""
    return motion_strategy(
        options.motion,
        odometer=odometer,
        intrinsics=camera if camera is not None else default_intrinsics(),
        intrinsics_defaulted=camera is None if defaulted is None else defaulted,
        scale=options.scale,
        camera_height_m=height[0],
        camera_height_origin=height[1],
    )

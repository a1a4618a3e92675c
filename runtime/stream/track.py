"""The Python API: the poses of a video, camera, folder or in-memory frames, streamed as a generator.

    from deepvo import track

    for pose in track("drive.mp4", model="models/default", origin=(49.05, 8.40), heading=350):
        print(pose.frame, pose.time_s, pose.position_xyz, pose.lat, pose.lon)

``track`` opens what vo-run opens (the same source classes, ``VisualOdometer`` and integrator, in
:func:`~deepvo.runtime.stream.pipeline.stream_poses`), and vo-run is a loop over it that writes each
pose to the files. ``track_frames`` does the same for numpy images the caller already holds.
Both return a :class:`Track`: a generator of :class:`~deepvo.runtime.poses.records.PoseRecord`,
one per source frame (``motion`` says how its pose came about: one of ``records.MOTIONS``),
computed only when pulled, in constant memory. ``motion="hybrid"`` (the default, as in vo-run)
takes each pair's rotation and direction from the essential matrix of the flow and its length from
the ground plane (or the head); ``motion="deepvo"`` composes the head's motions alone.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Generator, Iterable
from pathlib import Path

import numpy as np

from ..camera.calibration import read_calibration
from ..camera.intrinsics import IntrinsicsSpec, default_intrinsics, parse_intrinsics
from ..errors import InputError
from ..model.locate import find_model
from ..model.session import HEAD_PRECISIONS, VisualOdometer, default_threads, resolve_providers
from ..motion.modes import motion_strategy
from ..motion.scale import DEFAULT_CAMERA_HEIGHT_M, KITTI_CAMERA_HEIGHT_M
from ..motion.strategy import MotionStrategy
from ..poses.geodesy import CameraGeoreference, GeoOrigin
from ..poses.records import PoseRecord
from ..sources.frames import Frame, FrameSource
from ..sources.readers import ArraySource, SourceSpec, open_source, parse_source
from .pipeline import RunStats, stream_poses
from .selfcal_pass import FILE_KINDS, calibrate_focal

logger = logging.getLogger("deepvo")


class Track(Generator[PoseRecord, None, None]):
    """The poses of one opened source, one per source frame, computed as they are pulled.

    A generator (iterate it, ``next()``, ``close()``) and a context manager. It owns the source and
    the model's sessions; ``stats`` holds the running totals (frames, distance, skipped and held
    frames, per-stage seconds), read at any time. The source is released when the stream ends,
    fails or is closed early, and on leaving a ``with`` block.
    """

    def __init__(
        self,
        *,
        source: FrameSource,
        odometer: VisualOdometer,
        estimator: MotionStrategy,
        georef: CameraGeoreference | None = None,
        max_frames: int | None = None,
        on_warning: Callable[[str], None] | None = None,
        spec: SourceSpec | None = None,
        observer: Callable[[Frame, PoseRecord, np.ndarray | None], None] | None = None,
    ) -> None:
        self.source = source
        self.odometer = odometer
        self.estimator = estimator
        self.georef = georef
        self.spec = spec
        self.stats = RunStats()
        self._poses = self._stream(max_frames, on_warning or logger.warning, observer)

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
    def origin(self) -> GeoOrigin | None:
        return self.georef.origin if self.georef is not None else None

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
    *,
    model: str | os.PathLike | None = None,
    origin: tuple[float, float] | None = None,
    heading: float = 0.0,
    fps: float | None = None,
    max_frames: int | None = None,
    realtime: bool = False,
    provider: str = "auto",
    threads: int | None = None,
    precision: str = "auto",
    on_warning: Callable[[str], None] | None = None,
    motion: str = "hybrid",
    scale: str = "ground",
    camera_height_m: float | None = None,
    calib: str | os.PathLike | None = None,
    intrinsics: str | None = None,
    hfov_deg: float | None = None,
    observer: Callable[[Frame, PoseRecord, np.ndarray | None], None] | None = None,
    odometer: VisualOdometer | None = None,
    self_calibrate: bool = True,
) -> Track:
    """Open ``source`` with an exported model and return the generator of its poses.

    ``source`` is what vo-run takes: a video file, a camera index or device, a stream URL, an
    image folder, a glob or a KITTI sequence folder. ``model`` is an exported model folder (default:
    vo-run's search: ``$DEEPVO_MODEL``, the checkout's ``models/default``, the shipped model). With ``origin=(lat, lon)``, the
    WGS84 degrees of the frame-0 camera, and ``heading`` (degrees clockwise from north of its
    forward axis), each pose also carries ``lat`` and ``lon``. ``fps`` overrides the source's
    clock; ``max_frames`` stops after that many source frames; ``threads`` defaults to vo-run's
    (the physical cores, at most ``MAX_DEFAULT_THREADS``); ``realtime`` (cameras and stream
    URLs) drops the frames that arrive while the model is busy. Warnings (no intrinsics given,
    skipped frames, held poses) go to ``on_warning``, by default the ``deepvo`` logger. Bad
    arguments, a missing source and a model that breaks the contract raise
    :class:`~deepvo.runtime.errors.InputError` or ``ContractError`` here, before any frame is read.

    ``motion``, ``scale`` and ``camera_height_m`` are vo-run's ``--motion``, ``--scale`` and
    ``--camera-height`` (None: KITTI's 1.65 m for a KITTI sequence folder, else a dashcam's
    ``DEFAULT_CAMERA_HEIGHT_M``, with a warning). The source camera's intrinsics, in source pixels, come from at most one of
    ``calib`` (a KITTI calib.txt, a 3x3 K file or an OpenCV / ROS camera_info YAML), ``intrinsics``
    ("FX,FY,CX,CY") and ``hfov_deg``;
    a KITTI sequence folder reads its own calib.txt. With none of these, a hybrid run on a file source
    (``self_calibrate``) first estimates the focal from a sample of its frame pairs
    (docs/self_calibration.md); where that is not confident, or for a live source, the camera gets
    ``camera.DEFAULT_HFOV_DEG``, centred, with a warning (``Track.estimator.intrinsics_defaulted`` is then True).
    ``observer(frame, pose, flow)`` sees each pose with its source frame and the pair's
    model-resolution flow (stream_poses).
    ``odometer``: sessions already loaded from ``model``, reused (a caller running many sources loads
    the model once; each stream resets their state); ``provider``, ``threads`` and ``precision`` were then its own.
    ``precision`` is vo-run's ``--precision``: the head graph to run where the model ships more than one
    (``"auto"``, ``"fp32"`` or ``"int8"``; ``Track.odometer.precision_reason`` says why auto chose).
    """
    georef, model_dir = _check_common(origin=origin, heading=heading, model=model, provider=provider)
    _check_count("max_frames", max_frames)
    _check_count("threads", threads)
    _check_precision(precision)
    spec = parse_source(str(source))
    if odometer is None:
        odometer = VisualOdometer(
            model_dir=model_dir, provider=provider, threads=threads or default_threads(), precision=precision
        )
    camera = source_intrinsics(
        spec, calib=calib, intrinsics=intrinsics, hfov_deg=hfov_deg, camera=odometer.manifest.camera
    )
    camera, defaulted = _self_calibrated(
        spec,
        camera,
        enabled=self_calibrate and motion == "hybrid",
        model_camera=odometer.manifest.camera,
        fps=fps,
    )
    estimator = _estimator(
        odometer,
        camera,
        motion=motion,
        scale=scale,
        height=camera_height(camera_height_m, spec),
        defaulted=defaulted,
    )
    frames = open_source(spec, camera=odometer.manifest.camera, fps=fps, realtime=realtime)
    return Track(
        source=frames,
        odometer=odometer,
        estimator=estimator,
        georef=georef,
        max_frames=max_frames,
        on_warning=on_warning,
        spec=spec,
        observer=observer,
    )


def track_frames(
    frames: Iterable[np.ndarray],
    *,
    model: str | os.PathLike | None = None,
    fps: float | None = None,
    colour: str = "bgr",
    origin: tuple[float, float] | None = None,
    heading: float = 0.0,
    max_frames: int | None = None,
    provider: str = "auto",
    threads: int | None = None,
    precision: str = "auto",
    on_warning: Callable[[str], None] | None = None,
    motion: str = "hybrid",
    scale: str = "ground",
    camera_height_m: float | None = None,
    calib: str | os.PathLike | None = None,
    intrinsics: str | None = None,
    hfov_deg: float | None = None,
    observer: Callable[[Frame, PoseRecord, np.ndarray | None], None] | None = None,
) -> Track:
    """:func:`track` for images already in memory: any iterable of numpy arrays, pulled one at a time.

    Images may be gray (H, W) or (H, W, 1), BGR (H, W, 3) or BGRA (H, W, 4); uint8, uint16, or
    float32/float64 in [0, 1]; at least ``MIN_FRAME_SIDE_PX`` a side and at most
    ``MAX_FRAME_ASPECT``:1 (model.preprocess). Anything else raises an ``InputError`` naming the frame,
    what came and what was expected, when that frame is pulled; a frame with NaN or infinite pixels
    is a ``skipped`` row, its reason in the warnings. ``colour="rgb"`` takes three- and
    four-channel images as RGB(A) instead. A generator
    passed as ``frames`` is closed when the track is. Timestamps are ``index / fps`` (the index
    without ``fps``). The motion and camera arguments are :func:`track`'s.
    """
    georef, model_dir = _check_common(origin=origin, heading=heading, model=model, provider=provider)
    _check_count("max_frames", max_frames)
    _check_count("threads", threads)
    _check_precision(precision)
    odometer = VisualOdometer(
        model_dir=model_dir, provider=provider, threads=threads or default_threads(), precision=precision
    )
    camera = source_intrinsics(
        None, calib=calib, intrinsics=intrinsics, hfov_deg=hfov_deg, camera=odometer.manifest.camera
    )
    estimator = _estimator(
        odometer, camera, motion=motion, scale=scale, height=camera_height(camera_height_m, None)
    )
    source = ArraySource(frames=frames, fps=fps, colour=colour)
    return Track(
        source=source,
        odometer=odometer,
        estimator=estimator,
        georef=georef,
        max_frames=max_frames,
        on_warning=on_warning,
        observer=observer,
    )


def source_intrinsics(
    spec: SourceSpec | None,
    *,
    calib: str | os.PathLike | None = None,
    intrinsics: str | None = None,
    hfov_deg: float | None = None,
    camera: int = 0,
) -> IntrinsicsSpec | None:
    """The source camera's K as given (at most one of the three) or as a KITTI folder's calib.txt says.

    None: nothing is known, and the caller falls back to the training camera's field of view.
    ``camera`` is the calib.txt line (``P<camera>``) to read: the model's camera.
    """
    given = [
        name
        for name, value in (("calib", calib), ("intrinsics", intrinsics), ("hfov", hfov_deg))
        if value is not None
    ]
    if len(given) > 1:
        raise InputError(f"give at most one of --calib, --intrinsics and --hfov, got {' and '.join(given)}")
    if calib is not None:
        return read_calibration(Path(calib), camera=camera)
    if intrinsics is not None:
        return parse_intrinsics(intrinsics)
    if hfov_deg is not None:
        return IntrinsicsSpec("--hfov", hfov_deg=hfov_deg)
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
    *,
    motion: str,
    scale: str,
    height: tuple[float, str],
    defaulted: bool | None = None,
) -> MotionStrategy:
    """The per-pair motion of ``motion`` mode; an unknown camera gets a typical dashcam's field of view."""
    return motion_strategy(
        motion,
        odometer=odometer,
        intrinsics=camera if camera is not None else default_intrinsics(),
        intrinsics_defaulted=camera is None if defaulted is None else defaulted,
        scale=scale,
        camera_height_m=height[0],
        camera_height_origin=height[1],
    )


def resolve_model_dir(model: str | os.PathLike | None) -> Path:
    """The model folder to load: ``model`` if given, else vo-run's search (model.locate.find_model)."""
    return find_model(Path(model) if model is not None else None).path


def _check_common(*, origin, heading: float, model, provider: str) -> tuple[CameraGeoreference | None, Path]:
    georef = None
    if origin is not None:
        try:
            lat, lon = (float(v) for v in origin)
        except (TypeError, ValueError):
            raise InputError(f"origin must be (latitude, longitude) in degrees, got {origin!r}") from None
        georef = CameraGeoreference(origin=GeoOrigin(lat, lon, heading_deg=float(heading)))
    elif not math.isfinite(heading):
        raise InputError(f"heading must be a finite number of degrees, got {heading}")
    resolve_providers(provider)
    return georef, resolve_model_dir(model)


def _check_precision(precision: str) -> None:
    if precision not in HEAD_PRECISIONS:
        raise InputError(f"precision must be one of {', '.join(HEAD_PRECISIONS)}, got {precision!r}")


def _check_count(name: str, value: int | None) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise InputError(f"{name} must be a positive whole number, got {value!r}")

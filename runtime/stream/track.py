"""The Python API: the poses of a video, camera, folder or in-memory frames, streamed as a generator.

    from deepvo import track

    for pose in track("drive.mp4", model="models/default", origin=(49.05, 8.40), heading=350):
        print(pose.frame, pose.time_s, pose.position_xyz, pose.lat, pose.lon)

``track`` opens what vo-run opens (the same source classes, ``VisualOdometer`` and integrator, in
:func:`~deepvo.runtime.stream.pipeline.stream_poses`), and vo-run is a loop over it that writes each
pose to the files. ``track_frames`` does the same for numpy images the caller already holds.
Both return a :class:`Track`: a generator of :class:`~deepvo.runtime.stream.writers.PoseRecord`,
one per source frame (``motion`` says how its pose came about: start, head, held or skipped),
computed only when pulled, in constant memory.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Generator, Iterable
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..core.geodesy import CameraGeoreference, GeoOrigin
from ..core.paths import MODEL_ENV, default_model_dir
from .pipeline import RunStats, stream_poses
from .session import VisualOdometer, default_threads, resolve_providers
from .sources import ArraySource, FrameSource, SourceSpec, open_source, parse_source
from .writers import PoseRecord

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
        georef: CameraGeoreference | None = None,
        max_frames: int | None = None,
        on_warning: Callable[[str], None] | None = None,
        spec: SourceSpec | None = None,
    ) -> None:
        self.source = source
        self.odometer = odometer
        self.georef = georef
        self.spec = spec
        self.stats = RunStats()
        self._poses = self._stream(max_frames, on_warning or logger.warning)

    def _stream(self, max_frames: int | None, warn: Callable[[str], None]):
        try:
            yield from stream_poses(
                frames=self.source,
                odometer=self.odometer,
                stats=self.stats,
                georef=self.georef,
                max_frames=max_frames,
                warn=warn,
            )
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
    on_warning: Callable[[str], None] | None = None,
) -> Track:
    """Open ``source`` with an exported model and return the generator of its poses.

    ``source`` is what vo-run takes: a video file, a camera index or device, a stream URL, an
    image folder, a glob or a KITTI sequence folder. ``model`` is an exported model folder (default:
    ``$DEEPVO_MODEL``, else the checkout's ``models/default``). With ``origin=(lat, lon)``, the
    WGS84 degrees of the frame-0 camera, and ``heading`` (degrees clockwise from north of its
    forward axis), each pose also carries ``lat`` and ``lon``. ``fps`` overrides the source's
    clock; ``max_frames`` stops after that many source frames; ``threads`` defaults to vo-run's
    (the physical cores, at most ``MAX_DEFAULT_THREADS``); ``realtime`` (cameras and stream
    URLs) drops the frames that arrive while the model is busy. Warnings (skipped frames, held
    poses) go to ``on_warning``, by default the ``deepvo`` logger. Bad arguments, a missing source
    and a model that breaks the contract raise :class:`~deepvo.runtime.core.errors.InputError` or
    ``ContractError`` here, before any frame is read.
    """
    georef, model_dir = _check_common(origin=origin, heading=heading, model=model, provider=provider)
    _check_count("max_frames", max_frames)
    _check_count("threads", threads)
    spec = parse_source(str(source))
    odometer = VisualOdometer(model_dir=model_dir, provider=provider, threads=threads or default_threads())
    frames = open_source(spec, camera=odometer.manifest.camera, fps=fps, realtime=realtime)
    return Track(
        source=frames,
        odometer=odometer,
        georef=georef,
        max_frames=max_frames,
        on_warning=on_warning,
        spec=spec,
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
    on_warning: Callable[[str], None] | None = None,
) -> Track:
    """:func:`track` for images already in memory: any iterable of numpy arrays, pulled one at a time.

    Images may be gray (H, W), BGR (H, W, 3) or BGRA, uint8, uint16 or float in [0, 1], of any
    size; ``colour="rgb"`` takes three- and four-channel images as RGB(A) instead. A generator
    passed as ``frames`` is closed when the track is. Timestamps are ``index / fps`` (the index
    without ``fps``).
    """
    georef, model_dir = _check_common(origin=origin, heading=heading, model=model, provider=provider)
    _check_count("max_frames", max_frames)
    _check_count("threads", threads)
    source = ArraySource(frames=frames, fps=fps, colour=colour)
    odometer = VisualOdometer(model_dir=model_dir, provider=provider, threads=threads or default_threads())
    return Track(
        source=source, odometer=odometer, georef=georef, max_frames=max_frames, on_warning=on_warning
    )


def resolve_model_dir(model: str | os.PathLike | None) -> Path:
    """The model folder to load: ``model`` if given, else the default one, which must exist."""
    if model is not None:
        return Path(model)
    path = default_model_dir()
    if not path.is_dir():
        raise InputError(
            f"no model given and the default model folder {path} does not exist; give one (vo-run --model DIR, "
            f"track(..., model=DIR)) or set {MODEL_ENV} (export one with `vo-export RUN --out DIR`)"
        )
    return path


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


def _check_count(name: str, value: int | None) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise InputError(f"{name} must be a positive whole number, got {value!r}")

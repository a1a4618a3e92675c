"""A run's model, camera and motion options: one frozen object, checked once, before any model loads.

vo-run and vo-batch make it from their flags (:meth:`TrackOptions.from_flags`), ``track`` and
``track_frames`` from their keywords (:meth:`TrackOptions.from_keywords`); each field's metadata
holds its flag and help, from which the commands build their options (cli.options).
"""

from __future__ import annotations

import inspect
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import InitVar, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from ..camera.intrinsics import IntrinsicsSpec, parse_intrinsics
from ..errors import InputError
from ..model.locate import MODEL_ENV, checkout_model_dir
from ..model.session import HEAD_PRECISIONS, MAX_DEFAULT_THREADS, PROVIDERS, resolve_providers
from ..motion.hybrid import SCALE_SOURCES
from ..motion.modes import MOTION_MODES
from ..motion.scale import DEFAULT_CAMERA_HEIGHT_M, KITTI_CAMERA_HEIGHT_M
from ..outputs.geojson import MAX_GEOJSON_VERTICES
from ..poses.geodesy import CameraGeoreference, GeoOrigin, parse_origin
from ..sources.readers import check_fps

# onnxruntime spends its time in thread start-up and contention far below this.
MAX_THREADS_PER_CPU = 4

MODEL_HELP = (
    f"Exported model folder (manifest.json + graphs; checked before the first frame). Default: ${MODEL_ENV} if "
    f"set, else models/default in the checkout ({checkout_model_dir()}) if it exists, else the shipped "
    "pretrained model (models/pretrained/NAME). vo-run's first line says which it loaded."
)
ORIGIN_HELP = (
    "LAT,LON (WGS84 decimal degrees) of the camera at frame 0: adds lat,lon to the CSV and places the GeoJSON "
    "there (without it the GeoJSON starts at 0,0, Null Island, and says georeferenced: false). Exact ellipsoidal "
    "conversion, no flat-earth approximation. The GeoJSON LineString "
    f"holds \\[longitude, latitude] (no altitude) for up to {MAX_GEOJSON_VERTICES} frames, then every 2nd, 4th, ... "
    "frame."
)
HEADING_HELP = (
    "Compass heading of the camera's forward axis at frame 0, degrees clockwise from north: turns the GeoJSON "
    "(and, with --origin, the map and the plot) to the compass."
)
PROVIDER_HELP = f"onnxruntime provider: {'|'.join(PROVIDERS)} (auto: CUDA if present)."
THREADS_HELP = (
    "onnxruntime intra-op threads. Default: the physical cores this process may use, at most "
    f"{MAX_DEFAULT_THREADS}. 1 leaves a core to other work; it is not faster, even on a busy machine "
    "(docs/speed.md, Threads)."
)
PRECISION_HELP = (
    f"Head graph: {'|'.join(HEAD_PRECISIONS)}. auto: int8 where the model ships one and the CPU has int8 dot "
    "products (AVX2, VNNI, AMX), else fp32 (docs/speed.md). The first line says which ran and why. fp32 is the "
    "exported model exactly (with --motion deepvo, the trained DeepVO bit for bit)."
)
FPS_HELP = (
    "Timestamps become frame_index / FPS, overriding the source's clock (video timestamps, KITTI times.txt, "
    "camera arrival times). Image folders and globs without it use the frame index."
)
REALTIME_HELP = (
    "Live sources (camera, stream URL): drop the frames that arrive while the model is busy, counted, so the "
    "trajectory keeps up with the present. Off by default: every frame is processed (the model's steps are "
    "learned at the training frame rate, so dropping frames costs accuracy), and a slow model falls behind."
)
MOTION_HELP = (
    "deepvo: the DeepVO head's motion, composed (the model alone). hybrid: rotation and translation direction "
    "from the essential matrix of the same optical flow (RANSAC), with a metric scale from --scale; a standstill "
    "is zero motion, and a pair without usable geometry takes the head's motion."
)
SCALE_HELP = (
    "hybrid's translation length: ground (camera height / distance to the road plane triangulated below the "
    "horizon, filtered over frames) or head (the DeepVO head's translation norm)."
)
HEIGHT_HELP = (
    "Camera height over the road in metres, for --scale ground: the road's distances scale with it. Default: "
    f"{KITTI_CAMERA_HEIGHT_M} for a KITTI sequence folder (KITTI's camera), else {DEFAULT_CAMERA_HEIGHT_M}, a car "
    "dashcam's (1.2-1.5 m), with a warning."
)
CALIB_HELP = (
    "Camera intrinsics file, in source pixels: a KITTI calib.txt (the P line of the model's camera), a plain "
    "3x3 K, or an OpenCV or ROS camera_info YAML (K, distortion, image size; a video of another size with the "
    "same aspect gets K scaled). Default: a KITTI sequence's own calib.txt; other sources get the training "
    "camera's field of view, centred, with a warning. Used by --motion hybrid."
)
INTRINSICS_HELP = "FX,FY,CX,CY in source pixels (instead of --calib)."
HFOV_HELP = "Horizontal field of view in degrees, principal point centred (when nothing better is known)."


def _option(default: Any, help: str, *, flag: str, parse: Callable[[str], Any] | None = None) -> Any:
    """A field that is also a command-line option: ``--flag`` with ``help`` (``parse`` reads its text)."""
    return field(default=default, metadata={"flag": flag, "help": help, "parse": parse})


@dataclass(frozen=True)
class TrackOptions:
    """How a run loads its model, sees its camera and measures its motion; checked when made.

    ``flags=True`` names the options by their command-line flags in errors (``--max-frames``),
    else by their keywords (``max_frames``). ``camera`` is what ``intrinsics`` or ``hfov_deg`` say,
    parsed here; a ``calib`` file is read once the model says which camera's line to take.
    """

    model: Path | None = _option(None, MODEL_HELP, flag="model")
    origin: tuple[float, float] | None = _option(None, ORIGIN_HELP, flag="origin", parse=parse_origin)
    heading: float = _option(0.0, HEADING_HELP, flag="heading")
    provider: str = _option("auto", PROVIDER_HELP, flag="provider")
    threads: int | None = _option(None, THREADS_HELP, flag="threads")
    precision: str = _option("auto", PRECISION_HELP, flag="precision")
    max_frames: int | None = _option(None, "Stop after N source frames.", flag="max-frames")
    fps: float | None = _option(None, FPS_HELP, flag="fps")
    realtime: bool = _option(False, REALTIME_HELP, flag="realtime")
    motion: str = _option("hybrid", MOTION_HELP, flag="motion")
    scale: str = _option("ground", SCALE_HELP, flag="scale")
    camera_height_m: float | None = _option(None, HEIGHT_HELP, flag="camera-height")
    calib: Path | None = _option(None, CALIB_HELP, flag="calib")
    intrinsics: str | None = _option(None, INTRINSICS_HELP, flag="intrinsics")
    hfov_deg: float | None = _option(None, HFOV_HELP, flag="hfov")
    # A hybrid run on a file source nobody described first estimates its focal from its frames.
    self_calibrate: bool = True
    camera: IntrinsicsSpec | None = field(default=None, init=False, compare=False, repr=False)
    flags: InitVar[bool] = False

    def __post_init__(self, flags: bool) -> None:
        def name(key: str) -> str:
            return "--" + OPTION_FLAGS[key] if flags else key

        if self.model is not None:
            object.__setattr__(self, "model", Path(self.model))
        if self.calib is not None:
            object.__setattr__(self, "calib", Path(self.calib))
        try:
            object.__setattr__(self, "heading", float(self.heading))
        except (TypeError, ValueError):
            raise InputError(
                f"{name('heading')} must be a finite number of degrees, got {self.heading!r}"
            ) from None
        if not math.isfinite(self.heading):
            raise InputError(f"{name('heading')} must be a finite number of degrees, got {self.heading}")
        if self.origin is not None:
            try:
                lat, lon = (float(v) for v in self.origin)
            except (TypeError, ValueError):
                raise InputError(
                    f"origin must be (latitude, longitude) in degrees, got {self.origin!r}"
                ) from None
            object.__setattr__(self, "origin", (lat, lon))
            GeoOrigin(lat, lon, heading_deg=self.heading)  # on the globe
        resolve_providers(self.provider)
        limit = (os.cpu_count() or 1) * MAX_THREADS_PER_CPU
        if self.threads is not None and (not _is_whole(self.threads)):
            raise InputError(f"{name('threads')} must be a positive whole number, got {self.threads!r}")
        if self.threads is not None and not 1 <= self.threads <= limit:
            raise InputError(
                f"{name('threads')} must be between 1 and {limit} ({MAX_THREADS_PER_CPU} per CPU), "
                f"got {self.threads}"
            )
        _check_choice(name("precision"), self.precision, HEAD_PRECISIONS)
        _check_count(name("max_frames"), self.max_frames)
        check_fps(self.fps, what=name("fps"))
        _check_choice(name("motion"), self.motion, MOTION_MODES)
        _check_choice(name("scale"), self.scale, SCALE_SOURCES)
        height = self.camera_height_m
        if height is not None and not (_is_number(height) and math.isfinite(height) and height > 0):
            raise InputError(f"{name('camera_height_m')} must be a positive finite number, got {height}")
        given = [name(key) for key in ("calib", "intrinsics", "hfov_deg") if getattr(self, key) is not None]
        if len(given) > 1:
            raise InputError(
                f"give at most one of --calib, --intrinsics and --hfov, got {' and '.join(given)}"
            )
        if self.calib is not None and not self.calib.is_file():
            raise InputError(f"{name('calib')} {self.calib}: no such file")
        if self.intrinsics is not None:
            object.__setattr__(self, "camera", parse_intrinsics(self.intrinsics))
        if self.hfov_deg is not None:
            object.__setattr__(self, "camera", IntrinsicsSpec("--hfov", hfov_deg=self.hfov_deg))

    @classmethod
    def from_flags(cls, values: Mapping[str, Any]) -> TrackOptions:
        """The options of a command line (field name -> value), named by their flags in errors."""
        return cls(**values, flags=True)

    @classmethod
    def from_keywords(
        cls, options: TrackOptions | None, keywords: Mapping[str, Any], *, caller: str
    ) -> TrackOptions:
        """``options`` (or the defaults) with the API's keywords over it; an unknown keyword is a TypeError."""
        unknown = sorted(set(keywords) - set(KEYWORDS))
        if unknown:
            raise TypeError(f"{caller}() got an unexpected keyword argument {unknown[0]!r}")
        if options is None:
            return cls(**keywords)
        return replace(options, **keywords) if keywords else options

    def georeference(self) -> CameraGeoreference | None:
        if self.origin is None:
            return None
        return CameraGeoreference(origin=GeoOrigin(*self.origin, heading_deg=float(self.heading)))


FIELDS = {f.name: f for f in fields(TrackOptions)}
# The fields a caller sets, by keyword or flag (camera is derived).
KEYWORDS = tuple(f.name for f in fields(TrackOptions) if f.init)
OPTION_FLAGS = {f.name: f.metadata["flag"] for f in fields(TrackOptions) if "flag" in f.metadata}


def option_keywords(signature: inspect.Signature) -> inspect.Signature:
    """``signature`` with ``**keywords`` spelled out as TrackOptions' fields, for help() and editors."""
    own = [p for p in signature.parameters.values() if p.kind is not inspect.Parameter.VAR_KEYWORD]
    added = [
        inspect.Parameter(key, inspect.Parameter.KEYWORD_ONLY, default=FIELDS[key].default)
        for key in KEYWORDS
        if key not in signature.parameters
    ]
    return signature.replace(parameters=[*own, *added])


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _is_whole(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _check_count(name: str, value: Any) -> None:
    if value is not None and (not _is_whole(value) or value < 1):
        raise InputError(f"{name} must be a positive whole number, got {value!r}")


def _check_choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise InputError(f"{name} must be one of {', '.join(choices)}, got {value!r}")

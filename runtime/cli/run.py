"""vo-run: camera trajectories from a video, camera, image folder or KITTI sequence, with onnxruntime only."""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path
from typing import Annotated, TextIO

import cv2
import typer

from ..core.errors import InputError
from ..core.geodesy import CameraGeoreference, GeoOrigin, parse_origin
from ..core.paths import MODEL_ENV, checkout_model_dir, find_default_model, shipped_model_dir
from ..stream.pipeline import RunStats, run_stream
from ..stream.session import PROVIDERS, VisualOdometer, resolve_providers
from ..stream.sources import (
    MAX_CAMERA_READ_FAILURES,
    SOURCE_HELP,
    CameraSource,
    Frame,
    VideoSource,
    open_source,
    parse_source,
)
from ..stream.writers import MAX_GEOJSON_VERTICES, OutputPaths, TrajectoryWriters
from .common import make_app, reports_errors

PROG = "vo-run"
EXIT_INTERRUPTED = 130  # the shell's code for a run ended by Ctrl-C

COMMAND_HELP = (
    "Estimate the camera trajectory of SOURCE with an exported DeepVO model and write it as CSV, GeoJSON, KITTI "
    "and TUM files while it runs. Poses are T_world_cam in the frame-0 camera frame (x right, y down, z forward, "
    "metres); frame 0 is the identity. CSV columns: frame,time_s,x,y,z,qw,qx,qy,qz,yaw,pitch,roll (+ lat,lon with "
    "--origin); yaw, pitch and roll are intrinsic YXZ Euler angles of T_world_cam in DEGREES. Rows are flushed "
    "every frame and the GeoJSON is replaced atomically, so a killed run leaves readable files. Undecodable "
    "frames are skipped and counted; a non-finite model output holds the pose. Ctrl-C or SIGTERM stops after the "
    "current frame, files closed (exit 130); a second one stops at once."
)
MODEL_HELP = (
    f"Exported model folder (manifest.json + graphs; checked before the first frame). Default: ${MODEL_ENV} if "
    f"set, else models/default in the checkout ({checkout_model_dir()}) if it exists, else the shipped "
    f"pretrained model ({shipped_model_dir()})."
)
OUT_HELP = (
    "Output prefix: writes PREFIX.csv, PREFIX.geojson, PREFIX.kitti.txt and PREFIX.tum.txt. Default: beside "
    "the source, named after it (video.mp4 -> video.csv ...; FOLDER -> FOLDER/../FOLDERNAME.csv ...; camera N "
    "-> ./cameraN.csv ...)."
)
ORIGIN_HELP = (
    "LAT,LON (WGS84 decimal degrees) of the camera at frame 0: adds lat,lon to the CSV and writes the GeoJSON "
    "(skipped without it). Exact ellipsoidal conversion, no flat-earth approximation. The GeoJSON LineString "
    f"holds \\[longitude, latitude] (no altitude) for up to {MAX_GEOJSON_VERTICES} frames, then every 2nd, 4th, ... "
    "frame."
)
HEADING_HELP = (
    "Compass heading of the camera's forward axis at frame 0, degrees clockwise from north (with --origin)."
)
FPS_HELP = (
    "Timestamps become frame_index / FPS, overriding the source's clock (video timestamps, KITTI times.txt, "
    "camera arrival times). Image folders and globs without it use the frame index."
)


class ProgressLine:
    """A one-line progress bar (known length) or live status (cameras) on a terminal, redrawn in place."""

    def __init__(self, *, stream: TextIO, total: int | None, enabled: bool, interval_s: float = 0.2) -> None:
        self.stream, self.total, self.enabled, self.interval_s = stream, total, enabled, interval_s
        self._last_draw = -float("inf")
        self._width = 0

    def render(self, stats: RunStats, frame: Frame) -> str:
        status = f"{stats.fps:5.1f} fps  {stats.distance_m:8.1f} m"
        if stats.skipped or stats.held:
            status += f"  skipped {stats.skipped}  held {stats.held}"
        if self.total:
            done = min(frame.index + 1, self.total)
            filled = round(30 * done / self.total)
            return f"[{'#' * filled}{'.' * (30 - filled)}] {done}/{self.total}  {status}"
        return f"frame {frame.index}  {status}"

    def update(self, stats: RunStats, frame: Frame) -> None:
        now = time.monotonic()
        if not self.enabled or now - self._last_draw < self.interval_s:
            return
        self._last_draw = now
        line = self.render(stats, frame)
        self.stream.write("\r" + line.ljust(self._width))
        self.stream.flush()
        self._width = len(line)

    def clear(self) -> None:
        """Blank the line so that ordinary messages start on a clean one."""
        if self.enabled and self._width:
            self.stream.write("\r" + " " * self._width + "\r")
            self.stream.flush()
            self._width = 0


class StopSignals:
    """SIGINT/SIGTERM ask the stream to stop after the current frame; a second signal stops it at once."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, object] = {}

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self) -> StopSignals:
        for sig in self.SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _say(message: str) -> None:
    print(f"{PROG}: {message}", file=sys.stderr, flush=True)


def _check_positive(option: str, value: float | None) -> None:
    if value is not None and not value > 0:
        raise InputError(f"{option} must be a positive number, got {value}")


def _model_dir(model: Path | None) -> tuple[Path, str]:
    """The model folder and how it was chosen: --model, $DEEPVO_MODEL, models/default or shipped."""
    if model is not None:
        return model, "--model"
    path, why = find_default_model()
    if not path.is_dir():
        raise InputError(
            f"no --model given and the default model folder {path} ({why}) does not exist; pass --model DIR or "
            f"set {MODEL_ENV} (export one with `vo-export RUN --out DIR`)"
        )
    return path, why


app = make_app("Estimate a camera trajectory with an exported DeepVO model (onnxruntime only).")


@app.command(help=COMMAND_HELP)
@reports_errors(PROG)
def vo_run(
    source: Annotated[str, typer.Argument(help=f"What to run on: {SOURCE_HELP}.", show_default=False)],
    model: Annotated[Path | None, typer.Option("--model", help=MODEL_HELP, show_default=False)] = None,
    out: Annotated[Path | None, typer.Option("--out", help=OUT_HELP, show_default=False)] = None,
    csv: Annotated[Path | None, typer.Option("--csv", help="CSV path (overrides the prefix's).")] = None,
    geojson: Annotated[
        Path | None, typer.Option("--geojson", help="GeoJSON path (overrides the prefix's).")
    ] = None,
    kitti: Annotated[
        Path | None, typer.Option("--kitti", help="KITTI pose file path (overrides the prefix's).")
    ] = None,
    tum: Annotated[
        Path | None, typer.Option("--tum", help="TUM trajectory path (overrides the prefix's).")
    ] = None,
    origin: Annotated[str | None, typer.Option("--origin", help=ORIGIN_HELP, show_default=False)] = None,
    heading: Annotated[float, typer.Option("--heading", help=HEADING_HELP)] = 0.0,
    provider: Annotated[
        str,
        typer.Option(
            "--provider", help=f"onnxruntime provider: {'|'.join(PROVIDERS)} (auto: CUDA if present)."
        ),
    ] = "auto",
    threads: Annotated[int | None, typer.Option("--threads", help="onnxruntime intra-op threads.")] = None,
    max_frames: Annotated[
        int | None, typer.Option("--max-frames", help="Stop after N source frames.")
    ] = None,
    fps: Annotated[float | None, typer.Option("--fps", help=FPS_HELP, show_default=False)] = None,
) -> None:
    """Stream SOURCE through the model into the trajectory files and report speed and latency."""
    # Cheap checks first, so a typo costs nothing and is the only line printed.
    geo_origin = GeoOrigin(*parse_origin(origin), heading_deg=heading) if origin is not None else None
    resolve_providers(provider)
    _check_positive("--threads", threads)
    _check_positive("--max-frames", max_frames)
    _check_positive("--fps", fps)
    spec = parse_source(source)
    model_dir, model_choice = _model_dir(model)

    odometer = VisualOdometer(model_dir=model_dir, provider=provider, threads=threads)
    config = odometer.manifest.model
    with open_source(spec, camera=odometer.manifest.camera, fps=fps) as frames:
        paths = OutputPaths.from_prefix(
            out or spec.default_prefix(), csv=csv, geojson=geojson, kitti=kitti, tum=tum
        )
        geo_properties = None
        if geo_origin is None:
            paths = OutputPaths(csv=paths.csv, kitti=paths.kitti, tum=paths.tum)
        else:
            geo_properties = {
                "source": source,
                "model": str(model_dir),
                "origin": {"lat": geo_origin.lat_deg, "lon": geo_origin.lon_deg},
                "heading": geo_origin.heading_deg,
            }
        _say(
            f"model {model_dir} [{model_choice}] ({config.flow.backend} {config.width}x{config.height}, "
            f"{', '.join(odometer.providers)}); {frames.description}"
        )
        if geo_origin is None:
            _say("GeoJSON skipped: no --origin LAT,LON given (lat,lon are left out of the CSV too)")
        total = frames.frame_count
        if total is not None and max_frames is not None:
            total = min(total, max_frames)
        progress = ProgressLine(stream=sys.stderr, total=total, enabled=sys.stderr.isatty())

        def warn(message: str) -> None:
            progress.clear()
            _say(f"warning: {message}")

        with StopSignals() as stop, TrajectoryWriters(paths=paths, geo_properties=geo_properties) as writers:
            stats = run_stream(
                frames=frames,
                odometer=odometer,
                writers=writers,
                georef=CameraGeoreference(origin=geo_origin) if geo_origin is not None else None,
                max_frames=max_frames,
                on_frame=progress.update,
                warn=warn,
                stop_requested=lambda: stop.requested,
            )
        progress.clear()
    if isinstance(frames, VideoSource) and frames.missing_at_end:
        _say(
            f"warning: the video ended {frames.missing_at_end} frames before its announced {frames.frame_count}"
        )
    if isinstance(frames, CameraSource) and frames.stopped:
        _say(
            f"warning: {frames.description} stopped delivering frames ({MAX_CAMERA_READ_FAILURES} failed reads)"
        )
    for line in stats.summary():
        _say(line)
    _say("wrote " + ", ".join(str(p) for p in writers.paths))
    if stats.interrupted:
        raise typer.Exit(EXIT_INTERRUPTED)


def main() -> None:
    # FFmpeg and OpenCV would print their own multi-line noise for every bad file or missing camera;
    # vo-run reports each problem itself, in one line.
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    app()

"""vo-run: camera trajectories from a video, camera, image folder or KITTI sequence, with onnxruntime only."""

from __future__ import annotations

import math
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
from ..stream.session import (
    MAX_DEFAULT_THREADS,
    PROVIDERS,
    VisualOdometer,
    default_threads,
    resolve_providers,
)
from ..stream.sources import (
    MAX_CAMERA_READ_FAILURES,
    SOURCE_HELP,
    CameraSource,
    Frame,
    LiveSource,
    SourceSpec,
    StreamSource,
    VideoSource,
    open_source,
    parse_source,
)
from ..stream.writers import MAX_GEOJSON_VERTICES, OutputPaths, TrajectoryWriters, check_outputs
from .common import make_app, reports_errors

PROG = "vo-run"
EXIT_INTERRUPTED = 130  # the shell's code for a run ended by Ctrl-C

COMMAND_HELP = (
    "Estimate the camera trajectory of SOURCE with an exported DeepVO model and write it as CSV, GeoJSON, KITTI "
    "and TUM files while it runs. Poses are T_world_cam in the frame-0 camera frame (x right, y down, z forward, "
    "metres); frame 0 is the identity. CSV columns: frame,time_s,x,y,z,qw,qx,qy,qz,yaw,pitch,roll,motion (+ "
    "lat,lon with --origin); yaw, pitch and roll are intrinsic YXZ Euler angles of T_world_cam in DEGREES. Every "
    "source frame gets a row: an undecodable one holds the pose (motion 'skipped'), as does a non-finite model "
    "output ('held'). Rows are written whole every frame and the GeoJSON is replaced atomically, so a killed run "
    "leaves readable files; a full disk stops the run with every file cut back to its last complete row. A second "
    "run writing the same files is refused while the first runs. Ctrl-C or SIGTERM stops after the current frame, "
    "files closed (exit 130); a second one stops at once."
)
REALTIME_HELP = (
    "Live sources (camera, stream URL): drop the frames that arrive while the model is busy, counted, so the "
    "trajectory keeps up with the present. Off by default: every frame is processed (the model's steps are "
    "learned at the training frame rate, so dropping frames costs accuracy), and a slow model falls behind."
)
# onnxruntime spends its time in thread start-up and contention far below this.
MAX_THREADS_PER_CPU = 4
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
    if value is not None and not (math.isfinite(value) and value > 0):
        raise InputError(f"{option} must be a positive finite number, got {value}")


def _check_threads(threads: int | None) -> None:
    limit = (os.cpu_count() or 1) * MAX_THREADS_PER_CPU
    if threads is not None and not 1 <= threads <= limit:
        raise InputError(
            f"--threads must be between 1 and {limit} ({MAX_THREADS_PER_CPU} per CPU), got {threads}"
        )


def _check_heading(heading: float) -> None:
    if not math.isfinite(heading):
        raise InputError(f"--heading must be a finite number of degrees, got {heading}")


def _check_outputs(paths: OutputPaths, spec: SourceSpec, model_dir: Path) -> None:
    """Outputs must be files, distinct, and clear of the source and the model (before any work)."""
    files, folders = spec.inputs()
    check_outputs(paths, protected_files=files, protected_dirs=[*folders, model_dir])


def _source_warnings(frames) -> list[str]:
    """What the source repaired, dropped or lost, for the end-of-run report."""
    notes = []
    if isinstance(frames, VideoSource) and frames.missing_at_end:
        notes.append(
            f"the video ended {frames.missing_at_end} frames before its announced {frames.frame_count}"
        )
    if isinstance(frames, VideoSource) and frames.repaired_times:
        notes.append(
            f"{frames.repaired_times} video timestamps were missing or not increasing; each was set one frame "
            "period after the previous"
        )
    if isinstance(frames, CameraSource) and frames.stopped:
        notes.append(
            f"{frames.description} stopped delivering frames ({MAX_CAMERA_READ_FAILURES} failed reads)"
        )
    if isinstance(frames, StreamSource) and frames.stopped:
        notes.append(f"stream {frames.url} ended or dropped the connection after {frames.frames_read} frames")
    if isinstance(frames, LiveSource) and frames.dropped:
        notes.append(f"--realtime dropped {frames.dropped} frames to keep up")
    return notes


def precision_text(odometer: VisualOdometer) -> str:
    """'fp32' when every graph is, else each graph's, e.g. 'flow fp32, head int8'."""
    manifest = odometer.manifest
    precisions = {role: manifest.precision_of(role) for role in manifest.graphs}
    if set(precisions.values()) == {"fp32"}:
        return "fp32"
    return ", ".join(f"{role} {value}" for role, value in precisions.items())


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
    threads: Annotated[
        int | None,
        typer.Option(
            "--threads",
            help=f"onnxruntime intra-op threads. Default: the physical cores this process may use, at most "
            f"{MAX_DEFAULT_THREADS}. On a machine busy with other work, 1 can be faster (README, Speed).",
            show_default=False,
        ),
    ] = None,
    max_frames: Annotated[
        int | None, typer.Option("--max-frames", help="Stop after N source frames.")
    ] = None,
    fps: Annotated[float | None, typer.Option("--fps", help=FPS_HELP, show_default=False)] = None,
    realtime: Annotated[bool, typer.Option("--realtime/--no-realtime", help=REALTIME_HELP)] = False,
) -> None:
    """Stream SOURCE through the model into the trajectory files and report speed and latency."""
    # Cheap checks first, so a typo costs nothing and is the only line printed.
    _check_heading(heading)
    geo_origin = GeoOrigin(*parse_origin(origin), heading_deg=heading) if origin is not None else None
    resolve_providers(provider)
    _check_threads(threads)
    _check_positive("--max-frames", max_frames)
    _check_positive("--fps", fps)
    spec = parse_source(source)
    model_dir, model_choice = _model_dir(model)
    paths = OutputPaths.from_prefix(
        out or spec.default_prefix(), csv=csv, geojson=geojson, kitti=kitti, tum=tum
    )
    if geo_origin is None:
        paths = OutputPaths(csv=paths.csv, kitti=paths.kitti, tum=paths.tum)
    _check_outputs(paths, spec, model_dir)

    odometer = VisualOdometer(model_dir=model_dir, provider=provider, threads=threads or default_threads())
    config = odometer.manifest.model
    with open_source(spec, camera=odometer.manifest.camera, fps=fps, realtime=realtime) as frames:
        geo_properties = None
        if geo_origin is not None:
            geo_properties = {
                "source": source,
                "model": str(model_dir),
                "origin": {"lat": geo_origin.lat_deg, "lon": geo_origin.lon_deg},
                "heading": geo_origin.heading_deg,
            }
        total = frames.frame_count
        if total is not None and max_frames is not None:
            total = min(total, max_frames)
        progress = ProgressLine(stream=sys.stderr, total=total, enabled=sys.stderr.isatty())

        def warn(message: str) -> None:
            progress.clear()
            _say(f"warning: {message}")

        # The outputs are opened (and locked) before anything is printed: a refused run is one line.
        with StopSignals() as stop, TrajectoryWriters(paths=paths, geo_properties=geo_properties) as writers:
            _say(
                f"model {model_dir} [{model_choice}] ({config.flow.backend} {config.width}x{config.height}, "
                f"{precision_text(odometer)}, {', '.join(odometer.providers)}); {frames.description}"
            )
            if geo_origin is None:
                _say("GeoJSON skipped: no --origin LAT,LON given (lat,lon are left out of the CSV too)")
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
            # The GeoJSON says complete only for a stream that reached its end (or --max-frames).
            writers.close(complete=not stats.interrupted)
    for note in _source_warnings(frames):
        _say(f"warning: {note}")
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

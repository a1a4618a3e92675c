"""vo-run: camera trajectories from a video, camera, image folder or KITTI sequence, with onnxruntime only."""

from __future__ import annotations

import contextlib
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Annotated, TextIO

import cv2
import typer

from ..camera.intrinsics import IntrinsicsSpec, parse_intrinsics
from ..errors import InputError
from ..files import check_output_paths
from ..model.locate import MODEL_ENV, checkout_model_dir, find_model
from ..model.session import (
    HEAD_PRECISIONS,
    MAX_DEFAULT_THREADS,
    PROVIDERS,
    VisualOdometer,
    resolve_providers,
)
from ..motion.hybrid import SCALE_SOURCES
from ..motion.modes import MOTION_MODES
from ..motion.scale import DEFAULT_CAMERA_HEIGHT_M, KITTI_CAMERA_HEIGHT_M
from ..outputs import debug_video, flow_preview, maps, plots
from ..outputs.geojson import MAX_GEOJSON_VERTICES, run_properties
from ..outputs.recorder import RecordedTrack, TrackRecorder
from ..outputs.writers import OutputPaths, TrajectoryWriters
from ..poses.geodesy import parse_origin
from ..sources.live import MAX_CAMERA_READ_FAILURES, CameraSource, LiveSource, StreamSource
from ..sources.readers import SOURCE_HELP, SourceSpec, VideoSource, parse_source
from ..stream.pipeline import RunStats
from ..stream.track import Track, track
from .common import make_app, reports_errors

PROG = "vo-run"
EXIT_INTERRUPTED = 130  # the shell's code for a run ended by Ctrl-C

COMMAND_HELP = (
    "Estimate the camera trajectory of SOURCE with an exported DeepVO model and write it as CSV, GeoJSON, KITTI "
    "and TUM files while it runs. Poses are T_world_cam in the frame-0 camera frame (x right, y down, z forward, "
    "metres); frame 0 is the identity. CSV columns: frame,time_s,x,y,z,qw,qx,qy,qz,yaw,pitch,roll,motion (+ "
    "lat,lon with --origin); yaw, pitch and roll are intrinsic YXZ Euler angles of T_world_cam in DEGREES; motion "
    "says how each pose was obtained (start, head, essential, rotation, static, held, skipped). Every source frame gets a "
    "row: an undecodable one holds the pose (motion 'skipped'), as does a non-finite model output ('held'). Rows "
    "are written whole every frame to NAME.part files, renamed over the names when the run ends: a refused, "
    "failed or killed run leaves the previous files as they were (a full disk keeps the parts, cut back to their "
    "last complete row). A second run writing the same files is refused while the first runs. Ctrl-C or SIGTERM stops after the current frame, files closed (exit "
    "130); a second one stops at once."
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
    "pretrained model (models/pretrained/NAME). vo-run's first line says which it loaded."
)
OUT_HELP = (
    "Output prefix: writes PREFIX.csv, PREFIX.geojson, PREFIX.kitti.txt and PREFIX.tum.txt (and the map, "
    "PREFIX.html, with --origin and folium installed). Default: beside "
    "the source, named after it (video.mp4 -> video.csv ...; FOLDER -> FOLDER/../FOLDERNAME.csv ...; camera N "
    "-> ./cameraN.csv ...). A folder (., .., or a path ending in /) gets those names inside it (--out runs/ -> "
    "runs/video.csv ...); an empty --out is refused."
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
MAP_HELP = (
    "HTML map of the track (needs --origin and the map extra: pip install 'deepvo[map]'), written at the end: "
    "the polyline on OpenStreetMap, start and end markers, a popup every --map-every frames. It opens offline "
    "(Leaflet is inline; tiles load when online). Default with --origin: PREFIX.html if folium is installed."
)
MAP_EVERY_HELP = "Frames between the map's popups (frame, time, distance). Default: 10, 20, 50, ... for ~25."
PLOT_HELP = (
    "Top-down plot of the run, no ground truth needed (.png, .pdf or .svg; the plot extra), written at the "
    "end: coloured by speed, start, end and held or skipped frames marked, a metre grid; north-up with a north "
    "arrow with --origin."
)
FPS_HELP = (
    "Timestamps become frame_index / FPS, overriding the source's clock (video timestamps, KITTI times.txt, "
    "camera arrival times). Image folders and globs without it use the frame index."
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
CALIB_HELP = (
    "Camera intrinsics file, in source pixels: a KITTI calib.txt (the P line of the model's camera), a plain "
    "3x3 K, or an OpenCV or ROS camera_info YAML (K, distortion, image size; a video of another size with the "
    "same aspect gets K scaled). Default: a KITTI sequence's own calib.txt; other sources get the training "
    "camera's field of view, centred, with a warning. Used by --motion hybrid."
)
INTRINSICS_HELP = "FX,FY,CX,CY in source pixels (instead of --calib)."
HFOV_HELP = "Horizontal field of view in degrees, principal point centred (when nothing better is known)."
FLOW_PREVIEW_HELP = (
    "PNG grid written at the end: a few evenly spaced source frames beside their optical flow (hue: "
    "direction, saturation: magnitude; the scale in the legend), kept in bounded memory while streaming."
)
DEBUG_VIDEO_HELP = (
    "Video (.mp4 or .avi) of every source frame at source size, written as the run goes: the road tracks of the "
    "ground scale (inliers green, outliers red), the horizon, and frame, motion, scale source, speed, distance."
)
HEIGHT_HELP = (
    "Camera height over the road in metres, for --scale ground: the road's distances scale with it. Default: "
    f"{KITTI_CAMERA_HEIGHT_M} for a KITTI sequence folder (KITTI's camera), else {DEFAULT_CAMERA_HEIGHT_M}, a car "
    "dashcam's (1.2-1.5 m), with a warning."
)


class ProgressLine:
    """A one-line progress bar (known length) or live status (cameras) on a terminal, redrawn in place."""

    def __init__(self, *, stream: TextIO, total: int | None, enabled: bool, interval_s: float = 0.2) -> None:
        self.stream, self.total, self.enabled, self.interval_s = stream, total, enabled, interval_s
        self._last_draw = -float("inf")
        self._width = 0

    def render(self, stats: RunStats, frame_index: int) -> str:
        status = f"{stats.fps:5.1f} fps  {stats.distance_m:8.1f} m"
        if stats.skipped or stats.held:
            status += f"  skipped {stats.skipped}  held {stats.held}"
        if self.total:
            done = min(frame_index + 1, self.total)
            filled = round(30 * done / self.total)
            return f"[{'#' * filled}{'.' * (30 - filled)}] {done}/{self.total}  {status}"
        return f"frame {frame_index}  {status}"

    def update(self, stats: RunStats, frame_index: int) -> None:
        now = time.monotonic()
        if not self.enabled or now - self._last_draw < self.interval_s:
            return
        self._last_draw = now
        line = self.render(stats, frame_index)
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


def _output_prefix(out: str | None, spec: SourceSpec) -> Path:
    """--out as a prefix; a folder (., .., or ending in /) holds the source's default names."""
    if out is None:
        return spec.default_prefix()
    if not out.strip():
        # Path("") is ".", whose prefix writes hidden files named ..csv, ..geojson ...
        raise InputError(
            "--out is empty; expected a prefix (runs/drive -> runs/drive.csv ...) or a folder (runs/)"
        )
    if out.endswith(("/", os.sep)) or os.path.basename(out) in (".", ".."):
        return Path(out) / spec.default_prefix().name
    return Path(out)


def _check_outputs(
    paths: OutputPaths, views: dict[str, Path | None], spec: SourceSpec, model_dir: Path
) -> None:
    """Outputs (the map and plot too) must be files, distinct, and clear of the source and the model (before any work)."""
    files, folders = spec.inputs()
    outputs = [(f"--{key}", path) for key, path in paths.items()]
    outputs += [(option, path) for option, path in views.items() if path is not None]
    check_output_paths(outputs, protected_files=files, protected_dirs=[*folders, model_dir])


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
    """Each graph's precision, the head's with why it runs, e.g. 'flow fp32, head int8 (auto: this CPU has avx2)'."""
    manifest = odometer.manifest
    flows = [f"{role} {manifest.precision_of(role)}" for role in manifest.graphs if role != "head"]
    return ", ".join([*flows, f"head {odometer.head_precision} ({odometer.precision_reason})"])


app = make_app("Estimate a camera trajectory with an exported DeepVO model (onnxruntime only).")


@app.command(help=COMMAND_HELP)
@reports_errors(PROG)
def vo_run(
    source: Annotated[str, typer.Argument(help=f"What to run on: {SOURCE_HELP}.", show_default=False)],
    model: Annotated[Path | None, typer.Option("--model", help=MODEL_HELP, show_default=False)] = None,
    out: Annotated[str | None, typer.Option("--out", help=OUT_HELP, show_default=False)] = None,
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
    precision: Annotated[
        str,
        typer.Option(
            "--precision",
            help=f"Head graph: {'|'.join(HEAD_PRECISIONS)}. auto: int8 where the model ships one and the CPU "
            "has int8 dot products (AVX2, VNNI, AMX), else fp32 (README, Speed). The first line says which ran and why. "
            "fp32 is the exported model exactly (with --motion deepvo, the trained DeepVO bit for bit).",
        ),
    ] = "auto",
    max_frames: Annotated[
        int | None, typer.Option("--max-frames", help="Stop after N source frames.")
    ] = None,
    fps: Annotated[float | None, typer.Option("--fps", help=FPS_HELP, show_default=False)] = None,
    realtime: Annotated[bool, typer.Option("--realtime/--no-realtime", help=REALTIME_HELP)] = False,
    map_path: Annotated[Path | None, typer.Option("--map", help=MAP_HELP, show_default=False)] = None,
    map_every: Annotated[
        int | None, typer.Option("--map-every", help=MAP_EVERY_HELP, show_default=False)
    ] = None,
    plot: Annotated[Path | None, typer.Option("--plot", help=PLOT_HELP, show_default=False)] = None,
    motion: Annotated[str, typer.Option("--motion", help=MOTION_HELP)] = "hybrid",
    scale: Annotated[str, typer.Option("--scale", help=SCALE_HELP)] = "ground",
    camera_height: Annotated[
        float | None, typer.Option("--camera-height", help=HEIGHT_HELP, show_default=False)
    ] = None,
    calib: Annotated[Path | None, typer.Option("--calib", help=CALIB_HELP, show_default=False)] = None,
    intrinsics: Annotated[
        str | None, typer.Option("--intrinsics", help=INTRINSICS_HELP, show_default=False)
    ] = None,
    hfov: Annotated[float | None, typer.Option("--hfov", help=HFOV_HELP, show_default=False)] = None,
    preview_path: Annotated[
        Path | None, typer.Option("--flow-preview", help=FLOW_PREVIEW_HELP, show_default=False)
    ] = None,
    video_path: Annotated[
        Path | None, typer.Option("--debug-video", help=DEBUG_VIDEO_HELP, show_default=False)
    ] = None,
) -> None:
    """Stream SOURCE through the model (deepvo.track, the Python API) into the files; report speed and latency."""
    # Cheap checks first, so a typo costs nothing and is the only line printed.
    _check_heading(heading)
    lat_lon = parse_origin(origin) if origin is not None else None
    resolve_providers(provider)
    _check_threads(threads)
    if precision not in HEAD_PRECISIONS:
        raise InputError(f"--precision must be one of {', '.join(HEAD_PRECISIONS)}, got {precision!r}")
    _check_positive("--max-frames", max_frames)
    _check_positive("--fps", fps)
    _check_positive("--map-every", map_every)
    _check_positive("--camera-height", camera_height)
    if motion not in MOTION_MODES:
        raise InputError(f"--motion must be one of {', '.join(MOTION_MODES)}, got {motion!r}")
    if scale not in SCALE_SOURCES:
        raise InputError(f"--scale must be one of {', '.join(SCALE_SOURCES)}, got {scale!r}")
    given = [
        name
        for name, value in (("--calib", calib), ("--intrinsics", intrinsics), ("--hfov", hfov))
        if value is not None
    ]
    if len(given) > 1:
        raise InputError(f"give at most one of --calib, --intrinsics and --hfov, got {' and '.join(given)}")
    if intrinsics is not None:
        parse_intrinsics(intrinsics)
    if hfov is not None:
        IntrinsicsSpec("--hfov", hfov_deg=hfov)
    if map_path is not None and lat_lon is None:
        raise InputError("--map needs --origin LAT,LON: a map shows where the track is on the globe")
    if map_path is not None:
        maps.require_folium()
    if plot is not None:
        plots.plot_format(plot)
        plots.require_matplotlib()
    if video_path is not None:
        debug_video.check_video_path(video_path)
    spec = parse_source(source)
    choice = find_model(model)
    model_dir = choice.path
    prefix = _output_prefix(out, spec)
    paths = OutputPaths.from_prefix(prefix, csv=csv, geojson=geojson, kitti=kitti, tum=tum)
    map_note = None
    if lat_lon is not None and map_path is None:
        try:
            maps.require_folium()
            map_path = Path(f"{prefix}.html")
        except InputError as exc:
            map_note = f"map skipped: {exc}"
    views = {"--map": map_path, "--plot": plot, "--flow-preview": preview_path, "--debug-video": video_path}
    _check_outputs(paths, views, spec, model_dir)

    def warn(message: str) -> None:
        progress.clear()
        _say(f"warning: {message}")

    progress = ProgressLine(stream=sys.stderr, total=None, enabled=False)
    observers: list = []  # the flow preview and the debug video, made once the source is open
    wanted = preview_path is not None or video_path is not None
    with track(
        source,
        model=model_dir,
        origin=lat_lon,
        heading=heading,
        fps=fps,
        max_frames=max_frames,
        realtime=realtime,
        provider=provider,
        threads=threads,
        precision=precision,
        on_warning=warn,
        motion=motion,
        scale=scale,
        camera_height_m=camera_height,
        calib=calib,
        intrinsics=intrinsics,
        hfov_deg=hfov,
        observer=(lambda *row: [view(*row) for view in observers]) if wanted else None,
    ) as poses:
        frames, odometer, estimator = poses.source, poses.odometer, poses.estimator
        config = odometer.manifest.model
        geo_properties, placement = run_properties(
            source=source, model_dir=model_dir, lat_lon=lat_lon, heading=heading
        )
        total = frames.frame_count
        if total is not None and max_frames is not None:
            total = min(total, max_frames)
        progress = ProgressLine(stream=sys.stderr, total=total, enabled=sys.stderr.isatty())
        recorder = TrackRecorder() if map_path is not None or plot is not None else None
        sampler = flow_preview.FlowSampler() if preview_path is not None else None
        video = None
        if video_path is not None:
            rate = fps or getattr(frames, "video_fps", None)
            video = debug_video.DebugVideo(path=video_path, estimator=estimator, fps=rate)
        observers += [view for view in (sampler, video) if view is not None]

        # The outputs are opened (and locked) before anything is printed: a refused run is one line.
        with (
            StopSignals() as stop,
            TrajectoryWriters(paths=paths, geo_properties=geo_properties, placement=placement) as writers,
            video or contextlib.nullcontext(),
        ):
            _say(
                f"model {model_dir} ({choice.origin}; {config.flow.backend} {config.width}x{config.height}, "
                f"{precision_text(odometer)}, {', '.join(odometer.providers)}); {frames.description}; motion {motion}"
                + (f" ({scale} scale, camera {estimator.intrinsics.origin})" if motion == "hybrid" else "")
            )
            if lat_lon is None:
                _say(
                    "no --origin LAT,LON given: the GeoJSON starts at 0,0 (Null Island) and says georeferenced: "
                    "false; the CSV has no lat,lon and there is no map"
                )
            if map_note is not None:
                _say(map_note)
            try:
                for pose in poses:
                    writers.write(pose)
                    if recorder is not None:
                        recorder.write(pose)
                    progress.update(poses.stats, pose.frame)
                    if stop.requested:
                        poses.close()  # marks the run interrupted
                        break
            except KeyboardInterrupt:
                pass  # the second signal: the stream says interrupted, the files close below
            stats = poses.stats
            progress.clear()
            # The GeoJSON says complete only for a stream that reached its end (or --max-frames) and
            # lost none of the frames its container announced.
            writers.close(complete=not stats.interrupted and not getattr(frames, "missing_at_end", 0))
            video_written = video.close() if video is not None else None
    for note in _source_warnings(frames):
        _say(f"warning: {note}")
    for line in stats.summary() + poses.estimator.report():
        _say(line)
    written = list(writers.paths) + ([video_written] if video_written is not None else [])
    if sampler is not None and sampler.kept:
        title = f"deepvo: {Path(source).name or source}"
        written.append(flow_preview.save_flow_preview(preview_path, sampler, title=title))
    elif sampler is not None:
        _say("warning: no flow preview: the stream had fewer than two usable frames")
    if recorder is not None and recorder.poses:
        written += _draw(
            recorder.track(), poses, source=source, map_path=map_path, map_every=map_every, plot=plot
        )
    _say("wrote " + ", ".join(str(p) for p in written))
    if stats.interrupted:
        raise typer.Exit(EXIT_INTERRUPTED)


def _draw(
    recorded: RecordedTrack,
    poses: Track,
    *,
    source: str,
    map_path: Path | None,
    map_every: int | None,
    plot: Path | None,
) -> list[Path]:
    """The end-of-run views: the map and the plot, from the poses kept while streaming."""
    stats, origin = poses.stats, poses.origin
    name = Path(source).name or source
    note = f"{stats.frames} frames, {stats.distance_m:.1f} m" + (", interrupted" if stats.interrupted else "")
    written = []
    if map_path is not None and recorded.lat_lon is not None:
        written.append(
            maps.save_run_map(
                map_path,
                lat_lon=recorded.lat_lon,
                frames=recorded.frames,
                times_s=recorded.times_s,
                distance_m=recorded.distance_m,
                popup_every=map_every,
                title=f"deepvo: {name}",
                note=note,
            )
        )
    if plot is not None:
        written.append(
            plots.save_run_plot(
                plot,
                positions_xyz=recorded.positions_xyz,
                times_s=recorded.times_s,
                distance_m=recorded.distance_m,
                frames=stats.frames,
                heading_deg=origin.heading_deg if origin is not None else None,
                marks=recorded.marks,
                title=name,
            )
        )
    return written


def main() -> None:
    # FFmpeg and OpenCV would print their own multi-line noise for every bad file or missing camera;
    # vo-run reports each problem itself, in one line.
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    app()

"""vo-run: camera trajectories from a video, camera, image folder or KITTI sequence, with onnxruntime only."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
from pathlib import Path
from typing import Annotated, Any

import cv2
import typer

from ..model.locate import find_model
from ..outputs.geojson import run_properties
from ..outputs.naming import check_run_outputs, output_prefix
from ..outputs.views import RunViews
from ..outputs.writers import OutputPaths, TrajectoryWriters
from ..sources.readers import SOURCE_HELP, parse_source
from ..stream.options import TrackOptions
from ..stream.track import Track, track
from .common import make_app, reports_errors
from .options import dataclass_flags, flag_values, with_flags
from .progress import ProgressLine, run_status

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

OUT_HELP = (
    "Output prefix: writes PREFIX.csv, PREFIX.geojson, PREFIX.kitti.txt and PREFIX.tum.txt (and the map, "
    "PREFIX.html, with --origin and folium installed). Default: in the current folder, named after the source "
    "(video.mp4 -> ./video.csv ...; a folder or KITTI sequence .../06 -> ./06.csv ...; camera N -> "
    "./cameraN.csv ...), never into the source's folder. A folder (., .., or a path ending in /) gets those "
    "names inside it (--out runs/ -> runs/video.csv ...); an empty --out is refused."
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

FLOW_PREVIEW_HELP = (
    "PNG grid written at the end: a few evenly spaced source frames beside their optical flow (hue: "
    "direction, saturation: magnitude; the scale in the legend), kept in bounded memory while streaming."
)

DEBUG_VIDEO_HELP = (
    "Video (.mp4 or .avi) of every source frame at source size, written as the run goes: the road tracks of the "
    "ground scale (inliers green, outliers red), the horizon, and frame, motion, scale source, speed, distance."
)

# Every model, camera and motion option is a field of TrackOptions, declared there once.
TRACK_FLAGS = dataclass_flags(TrackOptions)
NO_ORIGIN_NOTE = (
    "no --origin LAT,LON given: the GeoJSON starts at 0,0 (Null Island) and says georeferenced: false; the CSV "
    "has no lat,lon and there is no map"
)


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


app = make_app("Estimate a camera trajectory with an exported DeepVO model (onnxruntime only).")


def _option(kind: type, flag: str, help: str) -> Any:
    """An optional ``flag`` of ``kind``, no default shown."""
    return Annotated[kind | None, typer.Option(flag, help=help, show_default=False)]


Source = Annotated[str, typer.Argument(help=f"What to run on: {SOURCE_HELP}.", show_default=False)]
Out = _option(str, "--out", OUT_HELP)
CsvPath = _option(Path, "--csv", "CSV path (overrides the prefix's).")
GeojsonPath = _option(Path, "--geojson", "GeoJSON path (overrides the prefix's).")
KittiPath = _option(Path, "--kitti", "KITTI pose file path (overrides the prefix's).")
TumPath = _option(Path, "--tum", "TUM trajectory path (overrides the prefix's).")
MapPath = _option(Path, "--map", MAP_HELP)
MapEvery = _option(int, "--map-every", MAP_EVERY_HELP)
PlotPath = _option(Path, "--plot", PLOT_HELP)
PreviewPath = _option(Path, "--flow-preview", FLOW_PREVIEW_HELP)
VideoPath = _option(Path, "--debug-video", DEBUG_VIDEO_HELP)


def vo_run(
    source: Source,
    out: Out = None,
    csv: CsvPath = None,
    geojson: GeojsonPath = None,
    kitti: KittiPath = None,
    tum: TumPath = None,
    map_path: MapPath = None,
    map_every: MapEvery = None,
    plot: PlotPath = None,
    preview_path: PreviewPath = None,
    video_path: VideoPath = None,
    **flags: Any,
) -> None:
    """Stream SOURCE through the model (deepvo.track, the Python API) into the files; report speed and latency."""
    # Every check that needs no file comes first, so that a typo costs nothing and is the only line printed.
    options = TrackOptions.from_flags(flag_values(TRACK_FLAGS, flags))
    views = RunViews(
        map_path=map_path,
        map_every=map_every,
        plot=plot,
        preview_path=preview_path,
        video_path=video_path,
        georeferenced=options.origin is not None,
    )
    spec = parse_source(source)
    model_dir = find_model(options.model).path
    prefix = output_prefix(out, spec)
    paths = OutputPaths.from_prefix(prefix, csv=csv, geojson=geojson, kitti=kitti, tum=tum)
    views.default_map(prefix)
    check_run_outputs(paths, views.paths(), spec, model_dir)
    progress = ProgressLine(stream=sys.stderr, enabled=sys.stderr.isatty())

    def warn(message: str) -> None:
        progress.clear()
        _say(f"warning: {message}")

    with track(source, options, on_warning=warn, observer=views.observer()) as poses:
        written = _write_run(poses, paths, views, progress)
    stats = poses.stats
    for line in [f"warning: {note}" for note in poses.source.notes()] + stats.summary():
        _say(line)
    for line in poses.estimator.report():
        _say(line)
    heading = poses.origin.heading_deg if poses.origin is not None else None
    written += views.finish(stats, name=Path(source).name or source, heading_deg=heading, warn=warn)
    _say("wrote " + ", ".join(str(p) for p in written))
    if stats.interrupted:
        raise typer.Exit(EXIT_INTERRUPTED)


def _write_run(poses: Track, paths: OutputPaths, views: RunViews, progress: ProgressLine) -> list[Path]:
    """Open the files and views, say what runs, and stream every pose into them; returns the files written."""
    options = poses.options
    properties, placement = run_properties(
        source=poses.spec.text, model_dir=poses.model.path, lat_lon=options.origin, heading=options.heading
    )
    video = views.start(
        estimator=poses.estimator, fps=options.fps or getattr(poses.source, "video_fps", None)
    )
    # The outputs are opened (and locked) before anything is printed: a refused run is one line.
    with (
        StopSignals() as stop,
        TrajectoryWriters(paths=paths, geo_properties=properties, placement=placement) as writers,
        video or contextlib.nullcontext(),
    ):
        _say(poses.describe())
        if options.origin is None:
            _say(NO_ORIGIN_NOTE)
        if views.note is not None:
            _say(views.note)
        _write_poses(poses, writers, views, progress, stop, max_frames=options.max_frames)
        written = list(writers.paths)
        if video is not None and (path := video.close()) is not None:
            written.append(path)
    return written


def _write_poses(
    poses: Track, writers: TrajectoryWriters, views: RunViews, progress, stop, *, max_frames
) -> None:
    """vo-run's loop: each pose into the files and views until the stream ends or a signal stops it."""
    total = poses.source.frame_count
    if total is not None and max_frames is not None:
        total = min(total, max_frames)
    try:
        for pose in poses:
            writers.write(pose)
            views.write(pose)
            progress.update(lambda: run_status(poses.stats, pose.frame, total=total))  # noqa: B023
            if stop.requested:
                poses.close()  # marks the run interrupted
                break
    except KeyboardInterrupt:
        pass  # the second signal: the stream says interrupted, the files close below
    progress.clear()
    writers.close(complete=poses.complete)


command = app.command(help=COMMAND_HELP)(reports_errors(PROG)(with_flags(vo_run, TRACK_FLAGS, after="tum")))


def main() -> None:
    # FFmpeg and OpenCV would print their own multi-line noise for every bad file or missing camera;
    # vo-run reports each problem itself, in one line.
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    app()

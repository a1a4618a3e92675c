"""vo-batch: vo-run's files for every video of a folder (or a list, or globs), on a Dask cluster."""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path
from typing import Annotated

import cv2
import typer

from ..batch.jobs import (
    CALIB_SIDECAR_SUFFIXES,
    MARKER_SUFFIX,
    VIDEO_SUFFIXES,
    RunOptions,
    VideoResult,
    completed,
    find_videos,
    plan_jobs,
    write_all_geojson,
    write_summary,
)
from ..camera.intrinsics import IntrinsicsSpec, parse_intrinsics
from ..errors import InputError
from ..model.folder import load_manifest
from ..model.locate import find_model
from ..model.session import PROVIDERS, physical_cores
from ..motion.hybrid import SCALE_SOURCES
from ..motion.modes import MOTION_MODES
from ..poses.geodesy import parse_origin
from .common import make_app, reports_errors
from .run import (
    CALIB_HELP,
    EXIT_INTERRUPTED,
    FPS_HELP,
    HEADING_HELP,
    HEIGHT_HELP,
    HFOV_HELP,
    INTRINSICS_HELP,
    MODEL_HELP,
    MOTION_HELP,
    ORIGIN_HELP,
    SCALE_HELP,
)

PROG = "vo-batch"
SUMMARY_FILE, ALL_GEOJSON_FILE = "summary.csv", "all.geojson"

COMMAND_HELP = (
    "Run vo-run on every video of SOURCES (video files, folders searched recursively for "
    f"{', '.join(VIDEO_SUFFIXES)} files, or globs) and write each one's four files under DIR, exactly as vo-run "
    "writes them, at DIR/<its folder relative to the videos' common folder>/<stem>. A calibration sidecar next "
    f"to a video ({' or '.join('clip' + s for s in CALIB_SIDECAR_SUFFIXES)} for clip.mp4) is its camera and "
    "replaces --calib/--intrinsics/--hfov for it. The videos run in parallel on a local Dask cluster of "
    "--workers processes (or on a running one, --address), each loading the model once. A video that fails is "
    "a row in DIR/summary.csv with its reason and the batch goes on; a rerun skips the videos whose files are "
    f"complete and whose source is unchanged (PREFIX{MARKER_SUFFIX}, written last). Exit 0 when the batch ran, "
    "whatever failed in it; 130 on Ctrl-C."
)
WORKERS_HELP = (
    "Worker processes of the local cluster (each runs one video at a time). Default: the physical cores."
)
THREADS_HELP = (
    "onnxruntime and OpenCV threads per worker. Default: the physical cores divided among the local workers "
    "(at least 1); 1 with --address."
)
ADDRESS_HELP = (
    "A running Dask scheduler (tcp://HOST:8786) to submit the batch to instead of a local cluster. Its "
    "workers need deepvo[batch] and must see the videos, the model and DIR at the same paths (docs/batch.md)."
)
FORCE_HELP = "Run every video again, also those a previous batch completed."
ALL_GEOJSON_HELP = (
    f"Also write DIR/{ALL_GEOJSON_FILE}: every georeferenced run (needs --origin) as one feature."
)


def _say(message: str) -> None:
    print(f"{PROG}: {message}", file=sys.stderr, flush=True)


def _check_positive(option: str, value: float | None) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise InputError(f"{option} must be a positive finite number, got {value}")


def _engine():
    try:
        from ..batch import dask_engine
    except ImportError as exc:
        raise InputError(
            f"vo-batch runs on Dask, which is not installed ({exc}); pip install 'deepvo[batch]'"
        ) from None
    return dask_engine


class BatchProgress:
    """The batch's one-line bar on a terminal; finished videos are printed above it, one line each."""

    def __init__(self, *, total: int, enabled: bool) -> None:
        self.total, self.enabled = total, enabled
        self.counts = dict.fromkeys(("done", "skipped", "failed"), 0)
        self.started = time.monotonic()
        self._width = 0
        self._warned: set[str] = set()

    def add(self, result: VideoResult, root: Path) -> None:
        self.counts[result.status] += 1
        name = os.path.relpath(result.source, root)
        # One video's warning each time, one that every video shares (no calibration) only once.
        for warning in result.warnings:
            if warning not in self._warned:
                self._warned.add(warning)
                self.say(f"warning: {name}: {warning}")
        if result.status == "done":
            self.say(
                f"done {name}: {result.frames} frames, {result.distance_m:.1f} m in {result.wall_s:.1f} s"
            )
        elif result.status == "failed":
            self.say(f"failed {name}: {result.reason}")
        self.draw()

    def line(self) -> str:
        finished = sum(self.counts.values())
        filled = round(30 * finished / self.total) if self.total else 30
        counts = ", ".join(f"{n} {status}" for status, n in self.counts.items())
        elapsed = time.monotonic() - self.started
        return (
            f"[{'#' * filled}{'.' * (30 - filled)}] {finished}/{self.total} videos  {counts}  {elapsed:.0f} s"
        )

    def draw(self) -> None:
        if self.enabled:
            line = self.line()
            sys.stderr.write("\r" + line.ljust(self._width))
            sys.stderr.flush()
            self._width = len(line)

    def say(self, message: str) -> None:
        if self.enabled and self._width:
            sys.stderr.write("\r" + " " * self._width + "\r")
            self._width = 0
        _say(message)


app = make_app("Run vo-run on a folder of videos in parallel on Dask (the batch extra).")


@app.command(help=COMMAND_HELP)
@reports_errors(PROG)
def vo_batch(
    sources: Annotated[
        list[str], typer.Argument(help="Video files, folders of videos, or globs.", show_default=False)
    ],
    out: Annotated[
        Path, typer.Option("--out", help="Output folder (created if missing).", show_default=False)
    ],
    model: Annotated[Path | None, typer.Option("--model", help=MODEL_HELP, show_default=False)] = None,
    workers: Annotated[int | None, typer.Option("--workers", help=WORKERS_HELP, show_default=False)] = None,
    threads: Annotated[int | None, typer.Option("--threads", help=THREADS_HELP, show_default=False)] = None,
    address: Annotated[str | None, typer.Option("--address", help=ADDRESS_HELP, show_default=False)] = None,
    force: Annotated[bool, typer.Option("--force", help=FORCE_HELP)] = False,
    all_geojson: Annotated[bool, typer.Option("--all-geojson", help=ALL_GEOJSON_HELP)] = False,
    origin: Annotated[str | None, typer.Option("--origin", help=ORIGIN_HELP, show_default=False)] = None,
    heading: Annotated[float, typer.Option("--heading", help=HEADING_HELP)] = 0.0,
    provider: Annotated[
        str, typer.Option("--provider", help=f"onnxruntime provider: {'|'.join(PROVIDERS)}.")
    ] = "auto",
    max_frames: Annotated[
        int | None, typer.Option("--max-frames", help="Stop each video after N frames.")
    ] = None,
    fps: Annotated[float | None, typer.Option("--fps", help=FPS_HELP, show_default=False)] = None,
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
) -> None:
    """Plan the batch, skip what is done, run the rest on Dask, and write the summary."""
    # Every mistake that would fail each video the same way is one line before any work.
    if not math.isfinite(heading):
        raise InputError(f"--heading must be a finite number of degrees, got {heading}")
    lat_lon = parse_origin(origin) if origin is not None else None
    if provider not in PROVIDERS:
        raise InputError(f"unknown provider {provider!r}; expected one of {', '.join(PROVIDERS)}")
    for option, value in (
        ("--workers", workers),
        ("--threads", threads),
        ("--max-frames", max_frames),
        ("--fps", fps),
        ("--camera-height", camera_height),
    ):
        _check_positive(option, value)
    if address is not None and workers is not None:
        raise InputError("--workers sizes the local cluster; with --address the cluster's own workers run")
    if motion not in MOTION_MODES:
        raise InputError(f"--motion must be one of {', '.join(MOTION_MODES)}, got {motion!r}")
    if scale not in SCALE_SOURCES:
        raise InputError(f"--scale must be one of {', '.join(SCALE_SOURCES)}, got {scale!r}")
    given = [
        n for n, v in (("--calib", calib), ("--intrinsics", intrinsics), ("--hfov", hfov)) if v is not None
    ]
    if len(given) > 1:
        raise InputError(f"give at most one of --calib, --intrinsics and --hfov, got {' and '.join(given)}")
    if intrinsics is not None:
        parse_intrinsics(intrinsics)
    if hfov is not None:
        IntrinsicsSpec("--hfov", hfov_deg=hfov)
    if calib is not None and not calib.is_file():
        raise InputError(f"--calib {calib}: no such file")
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: expected a folder, got a file")
    model_dir = Path(os.path.abspath(find_model(model).path))
    load_manifest(model_dir)  # a broken model is one line here, not a failed row per video
    options = RunOptions(
        model_dir=model_dir,
        provider=provider,
        fps=fps,
        max_frames=max_frames,
        motion=motion,
        scale=scale,
        camera_height_m=camera_height,
        calib=Path(os.path.abspath(calib)) if calib is not None else None,
        intrinsics=intrinsics,
        hfov_deg=hfov,
        origin=lat_lon,
        heading=heading,
    )
    jobs = plan_jobs(find_videos(sources), Path(os.path.abspath(out)))
    root = Path(os.path.commonpath([job.source.parent for job in jobs]))
    out.mkdir(parents=True, exist_ok=True)
    fingerprint = options.fingerprint()

    progress = BatchProgress(total=len(jobs), enabled=sys.stderr.isatty())
    results: dict[Path, VideoResult] = {}
    to_run = []
    for job in jobs:
        done = None if force else completed(job, fingerprint)
        if done is None:
            to_run.append(job)
        else:
            results[job.source] = done
            progress.counts["skipped"] += 1
    if results:
        progress.say(f"{len(results)} of {len(jobs)} videos already done, skipped (--force runs them again)")

    def summary() -> Path:
        return write_summary(out / SUMMARY_FILE, [results[j.source] for j in jobs if j.source in results])

    interrupted = False
    if to_run:
        local_workers = min(workers or physical_cores(), len(to_run))
        per_worker = threads or (1 if address else max(1, physical_cores() // local_workers))
        where = (
            f"the Dask cluster at {address}"
            if address
            else f"{local_workers} local Dask worker{'s' if local_workers > 1 else ''}"
        )
        progress.say(
            f"{len(to_run)} videos on {where} ({per_worker} thread{'s' if per_worker > 1 else ''} each); model {model_dir}; motion {motion}"
        )
        # The biggest first, so that no long video starts last and leaves the other workers idle.
        to_run.sort(key=lambda job: job.source.stat().st_size if job.source.is_file() else 0, reverse=True)
        progress.draw()
        batch = _engine().run_batch(
            to_run,
            options,
            fingerprint=fingerprint,
            workers=local_workers,
            threads=per_worker,
            address=address,
        )
        try:
            for result in batch:
                results[Path(result.source)] = result
                progress.add(result, root)
                summary()
        except KeyboardInterrupt:
            interrupted = True
        finally:
            batch.close()
    written = [summary()]
    if all_geojson:
        features = write_all_geojson(
            out / ALL_GEOJSON_FILE, [results[j.source] for j in jobs if j.source in results]
        )
        written.append(out / ALL_GEOJSON_FILE)
        if features == 0:
            progress.say(f"{ALL_GEOJSON_FILE} has no features: no run was georeferenced (give --origin)")
    counts = progress.counts
    progress.say(
        f"{counts['done']} done, {counts['skipped']} skipped, {counts['failed']} failed of {len(jobs)} videos "
        f"in {time.monotonic() - progress.started:.1f} s"
        + (f", interrupted ({len(jobs) - len(results)} not run)" if interrupted else "")
        + "; wrote "
        + ", ".join(str(p) for p in written)
    )
    if interrupted:
        raise typer.Exit(EXIT_INTERRUPTED)


def main() -> None:
    # As vo-run: OpenCV's own noise about a bad file stays out; the batch reports each problem itself.
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    app()

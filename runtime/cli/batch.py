"""vo-batch: vo-run's files for every video of a folder (or a list, or globs), on a Dask cluster."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import cv2
import typer

from ..batch.jobs import (
    CALIB_SIDECAR_SUFFIXES,
    MARKER_SUFFIX,
    VIDEO_SUFFIXES,
    Job,
    RunOptions,
    VideoResult,
    completed,
    find_videos,
    plan_jobs,
    write_all_geojson,
    write_summary,
)
from ..errors import InputError
from ..model.folder import load_manifest
from ..model.locate import find_model
from ..model.session import physical_cores
from ..stream.options import TrackOptions
from .common import make_app, reports_errors
from .options import dataclass_flags, flag_values, with_flags
from .progress import ProgressLine, bar
from .run import EXIT_INTERRUPTED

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
# vo-run's options, less those a batch sets otherwise: --threads is per worker (its own option here),
# the workers load the model's default head (--precision auto), and videos are no live source (--realtime).
TRACK_FLAGS = dataclass_flags(TrackOptions, exclude=("threads", "precision", "realtime"))


def _say(message: str) -> None:
    print(f"{PROG}: {message}", file=sys.stderr, flush=True)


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
        self.total = total
        self.counts = dict.fromkeys(("done", "skipped", "failed"), 0)
        self.bar = ProgressLine(stream=sys.stderr, enabled=enabled)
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
        counts = ", ".join(f"{n} {status}" for status, n in self.counts.items())
        return f"{bar(finished, self.total)} {finished}/{self.total} videos  {counts}  {self.bar.elapsed_s:.0f} s"

    def draw(self) -> None:
        self.bar.update(self.line, force=True)

    def say(self, message: str) -> None:
        self.bar.clear()
        _say(message)

    def report(self, written: list[Path], *, not_run: int | None) -> None:
        """The batch's last line: the counts, the time, what an interrupt left undone and the files written."""
        counts = self.counts
        self.say(
            f"{counts['done']} done, {counts['skipped']} skipped, {counts['failed']} failed of {self.total} "
            f"videos in {self.bar.elapsed_s:.1f} s"
            + (f", interrupted ({not_run} not run)" if not_run is not None else "")
            + "; wrote "
            + ", ".join(str(p) for p in written)
        )


app = make_app("Run vo-run on a folder of videos in parallel on Dask (the batch extra).")


Sources = Annotated[
    list[str], typer.Argument(help="Video files, folders of videos, or globs.", show_default=False)
]
OutDir = Annotated[
    Path, typer.Option("--out", help="Output folder (created if missing).", show_default=False)
]
Workers = Annotated[int | None, typer.Option("--workers", help=WORKERS_HELP, show_default=False)]
Threads = Annotated[int | None, typer.Option("--threads", help=THREADS_HELP, show_default=False)]
Address = Annotated[str | None, typer.Option("--address", help=ADDRESS_HELP, show_default=False)]
Force = Annotated[bool, typer.Option("--force", help=FORCE_HELP)]
AllGeojson = Annotated[bool, typer.Option("--all-geojson", help=ALL_GEOJSON_HELP)]


def vo_batch(
    sources: Sources,
    out: OutDir,
    workers: Workers = None,
    threads: Threads = None,
    address: Address = None,
    force: Force = False,
    all_geojson: AllGeojson = False,
    **flags: Any,
) -> None:
    """Plan the batch, skip what is done, run the rest on Dask, and write the summary."""
    options = _checked_options(flags, out=out, workers=workers, threads=threads, address=address)
    jobs = plan_jobs(find_videos(sources), Path(os.path.abspath(out)))
    out.mkdir(parents=True, exist_ok=True)
    fingerprint = options.fingerprint()
    progress = BatchProgress(total=len(jobs), enabled=sys.stderr.isatty())
    results = {job.source: done for job in jobs if not force and (done := completed(job, fingerprint))}
    progress.counts["skipped"] = len(results)
    if results:
        progress.say(f"{len(results)} of {len(jobs)} videos already done, skipped (--force runs them again)")
    to_run = [job for job in jobs if job.source not in results]
    root = Path(os.path.commonpath([job.source.parent for job in jobs]))

    def summary() -> Path:
        return write_summary(out / SUMMARY_FILE, [results[j.source] for j in jobs if j.source in results])

    def finished(result: VideoResult) -> None:
        results[Path(result.source)] = result
        progress.add(result, root)
        summary()

    interrupted = bool(to_run) and _run(
        to_run, options, fingerprint, progress, finished, workers=workers, threads=threads, address=address
    )
    written = [summary()]
    if all_geojson:
        written.append(out / ALL_GEOJSON_FILE)
        done = [results[j.source] for j in jobs if j.source in results]
        if write_all_geojson(out / ALL_GEOJSON_FILE, done) == 0:
            progress.say(f"{ALL_GEOJSON_FILE} has no features: no run was georeferenced (give --origin)")
    progress.report(written, not_run=len(jobs) - len(results) if interrupted else None)
    if interrupted:
        raise typer.Exit(EXIT_INTERRUPTED)


def _checked_options(
    flags: dict[str, Any], *, out: Path, workers: int | None, threads: int | None, address: str | None
) -> RunOptions:
    """The batch's options, every mistake that would fail each video the same way one line before any work."""
    values = flag_values(TRACK_FLAGS, flags)
    if values["calib"] is not None:
        values["calib"] = Path(os.path.abspath(values["calib"]))  # the workers may run elsewhere
    track_options = TrackOptions.from_flags(values)
    for option, value in (("--workers", workers), ("--threads", threads)):
        if value is not None and value < 1:
            raise InputError(f"{option} must be a positive whole number, got {value}")
    if address is not None and workers is not None:
        raise InputError("--workers sizes the local cluster; with --address the cluster's own workers run")
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: expected a folder, got a file")
    model_dir = Path(os.path.abspath(find_model(track_options.model).path))
    load_manifest(model_dir)  # a broken model is one line here, not a failed row per video
    return RunOptions(model_dir=model_dir, track=track_options)


def _run(
    to_run: list[Job],
    options: RunOptions,
    fingerprint: dict[str, Any],
    progress: BatchProgress,
    finished: Callable[[VideoResult], None],
    *,
    workers: int | None,
    threads: int | None,
    address: str | None,
) -> bool:
    """Run the jobs on Dask, each result to ``finished`` as it comes; True if Ctrl-C stopped the batch."""
    local_workers = min(workers or physical_cores(), len(to_run))
    per_worker = threads or (1 if address else max(1, physical_cores() // local_workers))
    where = (
        f"the Dask cluster at {address}"
        if address
        else f"{local_workers} local Dask worker{'s' if local_workers > 1 else ''}"
    )
    progress.say(
        f"{len(to_run)} videos on {where} ({per_worker} thread{'s' if per_worker > 1 else ''} each); "
        f"model {options.model_dir}; motion {options.track.motion}"
    )
    # The biggest first, so that no long video starts last and leaves the other workers idle.
    to_run.sort(key=lambda job: job.source.stat().st_size if job.source.is_file() else 0, reverse=True)
    progress.draw()
    batch = _engine().run_batch(
        to_run, options, fingerprint=fingerprint, workers=local_workers, threads=per_worker, address=address
    )
    try:
        for result in batch:
            finished(result)
    except KeyboardInterrupt:
        return True
    finally:
        batch.close()
    return False


command = app.command(help=COMMAND_HELP)(reports_errors(PROG)(with_flags(vo_batch, TRACK_FLAGS, after="out")))


def main() -> None:
    # As vo-run: OpenCV's own noise about a bad file stays out; the batch reports each problem itself.
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    app()

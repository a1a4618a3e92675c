"""The engine-free half of vo-batch: which videos, where their files go, one video's run, resume and summary.

Outputs. Every video gets vo-run's four files under the output folder, at ``DIR/<folder>/<stem>``:
``<folder>`` is the video's folder relative to the deepest folder that holds every video of the
batch, so ``fleet/car1/clip.mp4`` and ``fleet/car2/clip.mp4`` become ``DIR/car1/clip.*`` and
``DIR/car2/clip.*``; two videos of one folder with the same stem (``clip.mp4``, ``clip.avi``) keep
their whole names (``DIR/clip.mp4.*``, ``DIR/clip.avi.*``).

Resume. ``PREFIX.done.json`` is written (atomically) after the four files are complete and synced,
and removed before a video's files are touched again. It records the source's (and its calibration
sidecar's) size and mtime, the options and model that change the outputs, each output's size, and
the summary figures. A video is done exactly when its marker exists and all of that still matches;
a run that was killed at any point left no marker, so the video runs again.
"""

from __future__ import annotations

import csv
import glob
import hashlib
import io
import json
import os
import re
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from ..errors import DeepVOError, InputError
from ..files import atomic_write_bytes, check_output_paths
from ..model.contract import MANIFEST_FILE
from ..model.session import VisualOdometer
from ..outputs.geojson import run_properties
from ..outputs.writers import OutputPaths, TrajectoryWriters
from ..poses.records import PoseRecord
from ..stream.options import TrackOptions
from ..stream.track import track

VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".avi", ".mkv", ".webm", ".mpg", ".mpeg", ".ts", ".mts", ".wmv")
# Next to clip.mp4: clip.calib.yaml, clip.calib.yml or clip.calib.txt (read by camera.calibration.read_calibration).
CALIB_SIDECAR_SUFFIXES = (".calib.yaml", ".calib.yml", ".calib.txt")
MARKER_SUFFIX = ".done.json"
MARKER_VERSION = 1
STATUSES = ("done", "skipped", "failed")
SUMMARY_COLUMNS = (
    "source",
    "status",
    "reason",
    "frames",
    "duration_s",
    "distance_m",
    "mean_speed_mps",
    "max_speed_mps",
    "road_scale_share",
    "wall_s",
    "outputs",
)
# The CSV column (and its value) that says a row's translation length was measured on the road.
SCALE_COLUMN, ROAD_SCALE = "scale", "ground"
_GLOB_MAGIC = re.compile(r"[*?[]")


def is_video_name(path: Path) -> bool:
    return path.suffix.lower() in VIDEO_SUFFIXES


def find_videos(sources: Sequence[str]) -> list[Path]:
    """Video files as named, the videos in folders (recursively) and among glob matches, by extension.

    A file named outright is taken whatever its extension (a bad one becomes a failed row); a
    source that names nothing is an :class:`InputError`. A video named twice runs once.
    """
    found: list[Path] = []
    for text in sources:
        path = Path(text)
        if path.is_dir():
            matches = sorted(p for p in path.rglob("*") if p.is_file() and is_video_name(p))
            if not matches:
                raise InputError(f"{text}: no videos in the folder (expected {', '.join(VIDEO_SUFFIXES)})")
        elif path.is_file():
            matches = [path]
        elif _GLOB_MAGIC.search(text):
            matches = sorted(
                Path(p)
                for p in glob.glob(text, recursive=True)
                if Path(p).is_file() and is_video_name(Path(p))
            )
            if not matches:
                raise InputError(f"glob {text!r} matches no videos")
        else:
            raise InputError(f"{text} does not exist; expected a video file, a folder of videos or a glob")
        found += matches
    unique: dict[str, Path] = {}
    for path in found:
        unique.setdefault(os.path.realpath(path), Path(os.path.abspath(path)))
    return list(unique.values())


@dataclass(frozen=True)
class Job:
    """One video: its absolute path, its output prefix, its calibration sidecar, or why it cannot run."""

    source: Path
    prefix: Path
    calib: Path | None = None
    problem: str = ""

    @property
    def paths(self) -> OutputPaths:
        return OutputPaths.from_prefix(self.prefix)

    @property
    def marker(self) -> Path:
        return Path(f"{self.prefix}{MARKER_SUFFIX}")


def calibration_sidecar(video: Path) -> tuple[Path | None, str]:
    """The video's calibration sidecar (``clip.mp4`` -> ``clip.calib.yaml|yml|txt``), or why it is ambiguous."""
    found = [video.with_name(video.stem + suffix) for suffix in CALIB_SIDECAR_SUFFIXES]
    found = [path for path in found if path.is_file()]
    if len(found) > 1:
        return None, f"two calibration sidecars, {' and '.join(p.name for p in found)}; keep one"
    return (found[0] if found else None), ""


def plan_jobs(videos: Sequence[Path], out_dir: Path) -> list[Job]:
    """Each video's job, with output prefixes under ``out_dir`` that never collide (module docstring)."""
    videos = [Path(os.path.abspath(v)) for v in videos]
    if not videos:
        return []
    root = Path(os.path.commonpath([v.parent for v in videos]))
    stems = Counter((v.parent, v.stem) for v in videos)
    jobs = []
    for video in videos:
        name = video.stem if stems[(video.parent, video.stem)] == 1 else video.name
        calib, problem = calibration_sidecar(video)
        jobs.append(
            Job(
                source=video,
                prefix=out_dir / video.parent.relative_to(root) / name,
                calib=calib,
                problem=problem,
            )
        )
    return jobs


# The options that change a video's files, as the resume markers record them.
FINGERPRINT_OPTIONS = (
    "provider",
    "fps",
    "max_frames",
    "motion",
    "scale",
    "camera_height_m",
    "calib",
    "intrinsics",
    "hfov_deg",
    "origin",
    "heading",
)


@dataclass(frozen=True)
class RunOptions:
    """What every video of a batch runs with: the model folder and vo-run's options (a sidecar is a video's camera)."""

    model_dir: Path
    track: TrackOptions = TrackOptions()

    def fingerprint(self) -> dict[str, Any]:
        """What changes a video's files: these options and the model's manifest (which hashes its graphs)."""
        options = {"model_dir": self.model_dir} | {
            key: getattr(self.track, key) for key in FINGERPRINT_OPTIONS
        }
        options = {k: (str(v) if isinstance(v, Path) else v) for k, v in options.items()}
        options["origin"] = list(self.track.origin) if self.track.origin is not None else None
        manifest = (self.model_dir / MANIFEST_FILE).read_bytes()
        return options | {"manifest_sha256": hashlib.sha256(manifest).hexdigest()}


@dataclass(frozen=True)
class VideoResult:
    """One summary row: how a video ended and its figures (None where they do not apply)."""

    source: str
    status: str
    reason: str = ""
    frames: int | None = None
    duration_s: float | None = None
    distance_m: float | None = None
    mean_speed_mps: float | None = None
    max_speed_mps: float | None = None
    road_scale_share: float | None = None
    wall_s: float | None = None
    outputs: str = ""
    warnings: tuple[str, ...] = ()  # what vo-run would have printed as warnings; not a summary column

    @classmethod
    def failed(cls, job: Job, reason: str, wall_s: float | None = None) -> VideoResult:
        return cls(source=str(job.source), status="failed", reason=one_line(reason), wall_s=wall_s)

    def row(self) -> dict[str, str]:
        """The summary.csv row: numbers at fixed precision, missing ones empty."""
        formats = {"frames": "{:d}", "wall_s": "{:.2f}", "road_scale_share": "{:.4f}"}
        values = {key: value for key, value in asdict(self).items() if key in SUMMARY_COLUMNS}
        return {
            key: ("" if value is None else formats.get(key, "{:.3f}").format(value))
            if key not in ("source", "status", "reason", "outputs")
            else value
            for key, value in values.items()
        }


def one_line(text: str) -> str:
    return " ".join(str(text).split())


class Figures:
    """Frames, duration, distance and speeds of a run, accumulated from its pose rows."""

    def __init__(self) -> None:
        self.frames = 0
        self.first_time_s = self.last_time_s = 0.0
        self.distance_m = 0.0
        self.max_speed_mps: float | None = None

    def add(self, pose: PoseRecord) -> None:
        if self.frames == 0:
            self.first_time_s = pose.time_s
        else:
            dt = pose.time_s - self.last_time_s
            if dt > 0:
                speed = (pose.distance_m - self.distance_m) / dt
                self.max_speed_mps = speed if self.max_speed_mps is None else max(self.max_speed_mps, speed)
        self.frames += 1
        self.last_time_s, self.distance_m = pose.time_s, pose.distance_m

    @property
    def duration_s(self) -> float:
        return self.last_time_s - self.first_time_s

    @property
    def mean_speed_mps(self) -> float | None:
        return self.distance_m / self.duration_s if self.duration_s > 0 else None


def road_scale_share(csv_path: Path) -> float | None:
    """The share of the CSV's rows whose scale came from the road, None where the CSV has no scale column."""
    with open(csv_path, newline="") as handle:
        rows = csv.DictReader(handle)
        if SCALE_COLUMN not in (rows.fieldnames or ()):
            return None
        scales = [row[SCALE_COLUMN] for row in rows]
    return sum(s == ROAD_SCALE for s in scales) / len(scales) if scales else None


def file_identity(path: Path) -> dict[str, int]:
    st = path.stat()
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _inputs_identity(job: Job) -> dict[str, Any]:
    return {
        "source": file_identity(job.source),
        "calib": {"path": str(job.calib), **file_identity(job.calib)} if job.calib is not None else None,
    }


def completed(job: Job, fingerprint: dict[str, Any]) -> VideoResult | None:
    """The job's recorded result if its marker says its outputs are complete and still match, else None."""
    try:
        marker = json.loads(job.marker.read_text())
        if (
            marker.get("version") != MARKER_VERSION
            or marker.get("inputs") != _inputs_identity(job)
            or marker.get("options") != fingerprint
        ):
            return None
        for key, path in job.paths.items():
            if marker["outputs"].get(key) != file_identity(path)["size"]:
                return None
        return replace(VideoResult(**marker["result"]), status="skipped", warnings=())
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None  # no marker, an unreadable one, or a file it names is gone: not done


def run_video(
    job: Job,
    options: RunOptions,
    odometer: VisualOdometer,
    *,
    fingerprint: dict[str, Any],
) -> VideoResult:
    """Write vo-run's four files of one video with sessions already loaded; a known failure is a failed row."""
    started = time.perf_counter()
    if job.problem:
        return VideoResult.failed(job, job.problem, 0.0)
    warnings: list[str] = []
    try:
        # Nothing may say done while the files change; the marker comes back only once they are complete.
        job.marker.unlink(missing_ok=True)
        inputs = _inputs_identity(job)
        figures = _write_outputs(job, options, odometer, warnings.append)
        result = VideoResult(
            source=str(job.source),
            status="done",
            frames=figures.frames,
            duration_s=figures.duration_s,
            distance_m=figures.distance_m,
            mean_speed_mps=figures.mean_speed_mps,
            max_speed_mps=figures.max_speed_mps,
            road_scale_share=road_scale_share(job.paths.csv),
            wall_s=time.perf_counter() - started,
            outputs=str(job.prefix),
            warnings=tuple(warnings),
        )
        marker = {
            "version": MARKER_VERSION,
            "inputs": inputs,
            "options": fingerprint,
            "outputs": {key: file_identity(path)["size"] for key, path in job.paths.items()},
            "result": asdict(result),
        }
        atomic_write_bytes(job.marker, (json.dumps(marker, indent=1) + "\n").encode())
    except (DeepVOError, OSError) as exc:
        reason = str(exc) if isinstance(exc, DeepVOError) else f"{exc.strerror or exc}: {exc.filename}"
        return replace(
            VideoResult.failed(job, reason, time.perf_counter() - started), warnings=tuple(warnings)
        )
    return result


def _write_outputs(
    job: Job, options: RunOptions, odometer: VisualOdometer, on_warning: Callable[[str], None]
) -> Figures:
    """vo-run's loop: every pose into the four files (complete as vo-run says it), its end-of-run warnings, and the figures."""
    paths = job.paths
    check_output_paths([(f"--{key}", path) for key, path in paths.items()], protected_files=[job.source])
    # A sidecar is this video's own camera: it replaces the batch's --calib, --intrinsics or --hfov.
    camera = {"calib": job.calib, "intrinsics": None, "hfov_deg": None} if job.calib is not None else {}
    track_options = options.track
    properties, placement = run_properties(
        source=str(job.source),
        model_dir=options.model_dir,
        lat_lon=track_options.origin,
        heading=track_options.heading,
    )
    figures = Figures()
    with track(
        str(job.source),
        track_options,
        model=options.model_dir,
        odometer=odometer,
        on_warning=on_warning,
        **camera,
    ) as poses:
        with TrajectoryWriters(paths=paths, geo_properties=properties, placement=placement) as writers:
            for pose in poses:
                writers.write(pose)
                figures.add(pose)
            writers.close(complete=poses.complete)
        for note in poses.source.notes():  # what vo-run warns of at the end of the same video
            on_warning(note)
    return figures


def write_summary(path: Path, results: Sequence[VideoResult]) -> Path:
    """DIR/summary.csv, one row per video, replaced atomically."""
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=SUMMARY_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for result in results:
        writer.writerow(result.row())
    return atomic_write_bytes(path, text.getvalue().encode())


def write_all_geojson(path: Path, results: Sequence[VideoResult]) -> int:
    """DIR/all.geojson: every georeferenced run's trajectory as one feature; returns how many."""
    features = []
    for result in results:
        if result.status == "failed":
            continue
        data = json.loads(Path(f"{result.outputs}.geojson").read_text())
        features += [f for f in data["features"] if f["properties"].get("georeferenced")]
    collection = {"type": "FeatureCollection", "features": features}
    atomic_write_bytes(path, (json.dumps(collection) + "\n").encode())
    return len(features)

"""Trajectory files written while the stream runs: CSV, KITTI, TUM and GeoJSON.

Crash safety: the CSV, KITTI and TUM files get one whole line per frame, written at once (one
``write`` system call, so a ``kill -9`` leaves whole lines only) and ``fsync``-ed every
``fsync_every`` frames against power loss (regular files only: pipes, ``/dev/null`` and
``/dev/stdout`` are written and never synced). The GeoJSON file cannot be appended to, so it is
rewritten to a temporary file with a name unique to this run, in the target's folder, and renamed
over the old one (atomic) every ``geojson_every`` frames and at the end: at any moment it is the
last complete version. Its ``properties.complete`` is true only once the stream really ended.

A run's set of files is all or nothing: each regular output is written as ``NAME.part`` beside it
(beside a link's target), and only a run that ends (its stream's end, ``--max-frames``, or a stop
asked for by Ctrl-C/SIGTERM, whose GeoJSON says ``complete: false``) renames the parts over the
names, the GeoJSON last. Until then the previous set stays whole; a refused or failed run removes
its parts, except a write failure (a full disk, an I/O error), which keeps them, every line file cut
back to the end of the same frame, and says so. A killed run leaves its parts (whole rows, never a
finished name), and the next run on the prefix takes them over, but only a part that reads as one
(a regular file holding our header or rows): any other file at ``NAME.part`` is refused. Each part is locked (``flock``)
while it is written, so a second run writing the same files is refused instead of interleaving.
Pipes and devices (``/dev/stdout``, ``/dev/null``, a FIFO) have no part: they are written into.

CSV columns: ``frame,time_s,x,y,z,qw,qx,qy,qz,yaw,pitch,roll,motion,scale`` and, with a known origin,
``lat,lon``. ``frame`` is the source's frame index: there is one row per source frame, so the CSV,
KITTI and TUM files line up with the source's numbering (and a KITTI ground truth) even where a
frame could not be used. ``time_s`` is seconds, ``x y z`` the camera position in metres in the
frame-0 camera frame (x right, y down, z forward), ``qw..qz`` the rotation of T_world_cam as a
unit quaternion, ``yaw pitch roll`` the same rotation as intrinsic YXZ Euler angles in
**degrees** (the project's convention, radians inside), ``motion`` how the row's pose was
obtained (:data:`MOTIONS`), ``scale`` where its step's length came from (``records.SCALES``: ground,
carried, head, none) and ``lat lon`` WGS84 degrees.

The GeoJSON writer and its bounded polyline live in :mod:`.geojson`.
"""

from __future__ import annotations

import fcntl
import json
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, OutputError
from ..files import default_file_mode, is_regular_fd, output_error, sync_fd, write_all
from ..poses.formats import format_kitti_row, format_tum_row
from ..poses.geodesy import CameraGeoreference
from ..poses.records import PoseRecord
from ..poses.se3 import matrix_to_euler, matrix_to_quaternion_wxyz
from .geojson import MAX_GEOJSON_VERTICES, GeoJsonWriter

CSV_COLUMNS = (
    "frame", "time_s", "x", "y", "z", "qw", "qx", "qy", "qz", "yaw", "pitch", "roll", "motion", "scale"
)  # fmt: skip
CSV_GEO_COLUMNS = ("lat", "lon")
OUTPUT_SUFFIXES = {"csv": ".csv", "geojson": ".geojson", "kitti": ".kitti.txt", "tum": ".tum.txt"}
# A run's files are written as NAME.part and renamed to NAME when the run ends.
PART_SUFFIX = ".part"
# A line file's part is judged by its first rows; a GeoJSON part is one whole document, read if no larger.
PART_HEAD_BYTES = 1 << 16
MAX_GEOJSON_PART_BYTES = 1 << 26
PART_FIELDS = {"kitti": 12, "tum": 8}


def part_path(path: Path) -> Path | None:
    """Where a run writes ``path`` until it ends: ``NAME.part`` beside the real file; None for a pipe or device."""
    path = Path(path)
    if path.exists() and not path.is_file():  # is_file follows links: a link to a file is a file
        return None
    real = Path(os.path.realpath(path))
    return real.with_name(real.name + PART_SUFFIX)


def _reads_as_our_part(key: str, data: bytes) -> bool:
    """Whether ``data`` (a part's start, or the whole GeoJSON) is what a run of ours writes as ``key``."""
    if not data:
        return True  # a run killed before its first row
    try:
        text = data.decode("utf-8")
        if key == "geojson":
            properties = json.loads(text)["features"][0]["properties"]
            return {"complete", "frames", "distance_m"} <= properties.keys()
    except (UnicodeDecodeError, ValueError, KeyError, IndexError, TypeError):
        return False
    lines = text.split("\n")[:-1]  # whole lines only: the last may be cut by the read
    if not lines:
        return False
    if key == "csv":
        return lines[0] in (",".join(CSV_COLUMNS), ",".join(CSV_COLUMNS + CSV_GEO_COLUMNS))
    try:
        return all(len([float(v) for v in line.split()]) == PART_FIELDS[key] for line in lines)
    except ValueError:
        return False


def check_part(key: str, part: Path) -> None:
    """Refuse to take over ``part`` unless it is a regular file that a (killed) run of ours wrote as ``key``."""
    try:
        info = os.lstat(part)
    except (FileNotFoundError, NotADirectoryError):
        return  # nothing to take over (opening it says why the folder is unusable)
    except OSError as exc:
        raise InputError(f"cannot check {part} ({exc.strerror or exc})") from None
    if stat.S_ISLNK(info.st_mode):
        what = "a symbolic link"
    elif not stat.S_ISREG(info.st_mode):
        what = "not a regular file"
    elif info.st_nlink != 1:  # our parts have one name; a second one is someone's file
        what = f"a file with {info.st_nlink} hard links"
    else:
        whole = key == "geojson" and info.st_size <= MAX_GEOJSON_PART_BYTES
        try:
            with open(part, "rb") as file:
                data = file.read() if whole else file.read(PART_HEAD_BYTES)
        except OSError as exc:
            raise InputError(f"cannot check {part} ({exc.strerror or exc})") from None
        if _reads_as_our_part(key, data):
            return
        what = f"not a {key} part that vo-run wrote"
    raise InputError(
        f"{part} exists and is {what}; a run takes over only the parts a killed run left, never a file it "
        "did not write: move it away or choose another --out"
    )


# The CSV ``motion`` values: how each row's pose came about.
@dataclass(frozen=True)
class OutputPaths:
    """The four trajectory files; None skips one."""

    csv: Path | None = None
    geojson: Path | None = None
    kitti: Path | None = None
    tum: Path | None = None

    @classmethod
    def from_prefix(cls, prefix: Path, **overrides: Path | None) -> OutputPaths:
        """PREFIX.csv, PREFIX.geojson, PREFIX.kitti.txt, PREFIX.tum.txt, each replaced by an override given."""
        paths = {k: Path(f"{prefix}{suffix}") for k, suffix in OUTPUT_SUFFIXES.items()}
        paths.update({k: Path(v) for k, v in overrides.items() if v is not None})
        return cls(**paths)

    def items(self) -> list[tuple[str, Path]]:
        return [(k, p) for k in OUTPUT_SUFFIXES if (p := getattr(self, k)) is not None]


class LineWriter:
    """A text file written one whole line per frame, locked against a second writer, truncatable to a row."""

    def __init__(self, *, path: Path, fsync_every: int = 0) -> None:
        """Open and lock ``path``; nothing in it changes until :meth:`start` (or the first row)."""
        self.path = Path(path)
        self.fsync_every = fsync_every
        self.rows = 0
        self.size = 0  # bytes of complete rows on disk
        self.started = False
        self._fd: int | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.created = not self.path.exists()
            # No O_TRUNC: the lock must be ours before an earlier run's rows are cleared.
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_CLOEXEC, default_file_mode())
        except OSError as exc:
            raise InputError(f"cannot write {self.path} ({exc.strerror or exc})") from None
        self.regular = is_regular_fd(fd)
        if self.regular:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise OutputError(
                    f"{self.path} is being written by another run; refusing to write it at the same time"
                ) from None
        self._fd = fd

    def header(self) -> str | None:
        """The file's first line, if it has one."""
        return None

    def start(self) -> None:
        """Clear an earlier run's rows (the lock is ours now) and write the header."""
        self.started = True
        if self.regular:
            try:
                os.ftruncate(self._fd, 0)
            except OSError as exc:
                raise output_error(self.path, exc, "truncating") from None
        header = self.header()
        if header is not None:
            self._write_line(header)

    def _write_line(self, line: str) -> None:
        data = (line + "\n").encode("utf-8")
        try:
            write_all(self._fd, data)
        except OSError as exc:
            self.truncate(self.size)
            raise output_error(self.path, exc, "writing") from None
        self.size += len(data)

    def truncate(self, size: int) -> None:
        """Cut the file back to ``size`` bytes (the end of a complete row); pipes cannot be, and are not."""
        if self.regular and self._fd is not None:
            os.ftruncate(self._fd, size)
            os.lseek(self._fd, size, os.SEEK_SET)  # a later row goes right after, not past a hole
            self.size = size

    def write(self, record: PoseRecord) -> None:
        if not self.started:
            self.start()
        self._write_line(self.format(record))
        self.rows += 1
        if self.fsync_every and self.rows % self.fsync_every == 0:
            self.sync()

    def sync(self) -> None:
        try:
            sync_fd(self._fd)
        except OSError as exc:
            raise output_error(self.path, exc, "syncing") from None

    def format(self, record: PoseRecord) -> str:
        raise TypeError(f"{type(self).__name__} does not format rows")

    def close(self, *, complete: bool = True) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        if not self.started:
            # Opened (and locked) but never begun: a file this run created goes again, untouched ones stay.
            if self.created:
                self.path.unlink(missing_ok=True)
            os.close(fd)
            return
        try:
            sync_fd(fd)
        except OSError as exc:
            raise output_error(self.path, exc, "syncing") from None
        finally:
            os.close(fd)


class CsvWriter(LineWriter):
    """The human-readable trajectory: position, quaternion, YXZ angles in degrees, motion and lat/lon."""

    def __init__(self, *, path: Path, with_geo: bool, fsync_every: int = 0) -> None:
        super().__init__(path=path, fsync_every=fsync_every)
        self.with_geo = with_geo

    def header(self) -> str:
        return ",".join(CSV_COLUMNS + (CSV_GEO_COLUMNS if self.with_geo else ()))

    def format(self, record: PoseRecord) -> str:
        T = record.T_world_cam
        x, y, z = T[:3, 3]
        qw, qx, qy, qz = matrix_to_quaternion_wxyz(T[:3, :3])
        yaw, pitch, roll = np.degrees(matrix_to_euler(T[:3, :3]))
        fields = [str(record.frame), f"{record.time_s:.6f}"]
        fields += [f"{v:.6f}" for v in (x, y, z)] + [f"{v:.9f}" for v in (qw, qx, qy, qz)]
        fields += [f"{v:.6f}" for v in (yaw, pitch, roll)] + [record.motion, record.scale]
        if self.with_geo:
            if record.lat_lon is None:
                raise ValueError("a CSV with lat,lon columns needs lat_lon in every record")
            fields += [f"{v:.9f}" for v in record.lat_lon]
        return ",".join(fields)


class KittiWriter(LineWriter):
    """KITTI pose file: 12 floats (T_world_cam's top 3x4, row-major) per line, one line per frame."""

    def format(self, record: PoseRecord) -> str:
        return format_kitti_row(record.T_world_cam)


class TumWriter(LineWriter):
    """TUM trajectory: ``t tx ty tz qx qy qz qw`` per line."""

    def format(self, record: PoseRecord) -> str:
        return format_tum_row(record.time_s, record.T_world_cam)


class TrajectoryWriters:
    """All requested outputs, written together per frame (all or nothing) and closed together.

    ``geo_properties`` None writes no GeoJSON. A ``placement`` is for records without lat_lon (no
    origin is known): it places the GeoJSON, and the CSV has no lat,lon columns.
    """

    def __init__(
        self,
        *,
        paths: OutputPaths,
        geo_properties: dict[str, Any] | None,
        fsync_every: int = 100,
        geojson_every: int = 25,
        max_vertices: int = MAX_GEOJSON_VERTICES,
        placement: CameraGeoreference | None = None,
    ) -> None:
        self.writers: list[LineWriter | GeoJsonWriter] = []
        self.rows = 0
        self._closed = False
        # Per writer, in order: (the real file its part is renamed over, or None for a pipe; the name given).
        self._finals: list[tuple[Path | None, Path]] = []
        named = dict(paths.items())
        # A leftover part is checked before any file is opened, so a refusal changes nothing.
        for key, path in named.items():
            if (part := part_path(path)) is not None and (key != "geojson" or geo_properties is not None):
                check_part(key, part)

        def open_part(key: str, make) -> None:
            part = part_path(named[key])
            self.writers.append(make(part if part is not None else named[key]))
            self._finals.append(
                (Path(os.path.realpath(named[key])) if part is not None else None, named[key])
            )

        try:
            if paths.csv is not None:
                with_geo = geo_properties is not None and placement is None
                open_part("csv", lambda p: CsvWriter(path=p, with_geo=with_geo, fsync_every=fsync_every))
            if paths.kitti is not None:
                open_part("kitti", lambda p: KittiWriter(path=p, fsync_every=fsync_every))
            if paths.tum is not None:
                open_part("tum", lambda p: TumWriter(path=p, fsync_every=fsync_every))
            if paths.geojson is not None and geo_properties is not None:
                open_part(
                    "geojson",
                    lambda p: GeoJsonWriter(
                        path=p,
                        properties=geo_properties,
                        every=geojson_every,
                        max_vertices=max_vertices,
                        placement=placement,
                    ),
                )
            # Every lock is held: only now are earlier runs' files cleared, so a refused run changes nothing.
            for writer in self.writers:
                if isinstance(writer, LineWriter):
                    writer.start()
        except BaseException:
            self.discard()
            raise
        self.paths = [named for _, named in self._finals]  # as the caller named them
        self.parts = [w.path for w in self.writers]  # where the rows are until the run ends

    def write(self, record: PoseRecord) -> None:
        """One row in every file, or (on a failed write or an interrupt part way) in none of them."""
        sizes = [w.size if isinstance(w, LineWriter) else 0 for w in self.writers]
        try:
            for writer in self.writers:
                writer.write(record)
        except BaseException as exc:
            for writer, size in zip(self.writers, sizes):
                if isinstance(writer, LineWriter):
                    try:
                        writer.truncate(size)
                    except OSError:
                        pass  # the error being raised already says this file is unusable
                else:
                    # Its last version on disk matches the rows kept (or is older, saying complete: false).
                    writer.abandon()
            if isinstance(exc, OutputError):
                kept = [str(w.path) for w, (final, _) in zip(self.writers, self._finals) if final is not None]
                raise OutputError(
                    f"{exc}; the first {self.rows} rows, all complete, are kept in {', '.join(kept) or 'none'}"
                    "; the previous outputs are unchanged"
                ) from None
            raise
        self.rows += 1

    def close(self, *, complete: bool = True) -> None:
        """End the run: close every part and rename it over its name (the GeoJSON, saying ``complete``, last).

        If a part cannot be closed, none is renamed: the parts stay and the first failure is raised.
        """
        if self._closed:
            return
        self._closed = True
        error: OutputError | None = None
        for writer in self.writers:
            try:
                writer.close(complete=complete)
            except OutputError as exc:
                error = error or exc
        if error is not None:
            raise error
        for writer, (final, _) in zip(self.writers, self._finals):
            if final is not None and writer.path.exists():  # a GeoJSON with no frame wrote nothing
                try:
                    os.replace(writer.path, final)
                except OSError as exc:
                    raise output_error(final, exc, "renaming the finished part over") from None

    def discard(self, *, keep_parts: bool = False) -> None:
        """End a refused or failed run: the names keep the previous set; the parts go (or stay, ``keep_parts``)."""
        if self._closed:
            return
        self._closed = True
        for writer, (final, _) in zip(self.writers, self._finals):
            try:
                if isinstance(writer, GeoJsonWriter) and not keep_parts:
                    writer.abandon()
                else:
                    writer.close(complete=False)
            except OutputError:
                pass  # the failure being raised is the news; the part goes or stays as it is
            if final is not None and not keep_parts:
                writer.path.unlink(missing_ok=True)  # ours: it was locked by this run

    def __enter__(self) -> TrajectoryWriters:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close(complete=True)
            return
        # Leaving by an exception: the run failed, and that exception is the news. A write failure
        # keeps the rows already whole in the parts; anything else leaves no trace.
        self.discard(keep_parts=issubclass(exc_type, OutputError) and self.rows > 0)

"""Trajectory files written while the stream runs: CSV, KITTI, TUM and GeoJSON.

Crash safety: the CSV, KITTI and TUM files get one whole line per frame, written at once (one
``write`` system call, so a ``kill -9`` leaves whole lines only) and ``fsync``-ed every
``fsync_every`` frames against power loss (regular files only: pipes, ``/dev/null`` and
``/dev/stdout`` are written and never synced). The GeoJSON file cannot be appended to, so it is
rewritten to a temporary file with a name unique to this run, in the target's folder, and renamed
over the old one (atomic) every ``geojson_every`` frames and at the end: at any moment it is the
last complete version. Its ``properties.complete`` is true only once the stream really ended.

One frame is all or nothing across the files: if a write fails part way (a full disk, an I/O
error) or a second Ctrl-C lands between two files, every line file is truncated back to the end of
the previous frame, the GeoJSON keeps its last complete version, no temporary file is left, and
the failure is one :class:`OutputError`. Each regular output is locked (``flock``) while it is
written, so a second run writing the same file is refused instead of interleaving with the first.

CSV columns: ``frame,time_s,x,y,z,qw,qx,qy,qz,yaw,pitch,roll,motion`` and, with an origin,
``lat,lon``. ``frame`` is the source's frame index: there is one row per source frame, so the CSV,
KITTI and TUM files line up with the source's numbering (and a KITTI ground truth) even where a
frame could not be used. ``time_s`` is seconds, ``x y z`` the camera position in metres in the
frame-0 camera frame (x right, y down, z forward), ``qw..qz`` the rotation of T_world_cam as a
unit quaternion, ``yaw pitch roll`` the same rotation as intrinsic YXZ Euler angles in
**degrees** (the project's convention, radians inside), ``motion`` how the row's pose was
obtained (:data:`MOTIONS`) and ``lat lon`` WGS84 degrees.

GeoJSON (RFC 7946): a FeatureCollection with one Feature, the trajectory as a LineString of
``[longitude, latitude]`` positions (altitude is left out: it enters the geodetic conversion but a
monocular camera's height is too uncertain to map), split into a MultiLineString where it crosses
the antimeridian (RFC 7946 section 3.1.9). Memory stays bounded on any stream: the vertices are
kept at full rate up to ``max_vertices``, then every 2nd, 4th, ... frame (the latest position is
always the last vertex); ``properties.decimation`` says which.
"""

from __future__ import annotations

import fcntl
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import InputError, OutputError
from ..core.geometry import matrix_to_euler, matrix_to_quaternion_wxyz
from ..core.io import check_output_paths, default_file_mode, is_regular_fd, sync_fd, write_all
from ..core.poses_io import format_kitti_row, format_tum_row

CSV_COLUMNS = ("frame", "time_s", "x", "y", "z", "qw", "qx", "qy", "qz", "yaw", "pitch", "roll", "motion")
CSV_GEO_COLUMNS = ("lat", "lon")
OUTPUT_SUFFIXES = {"csv": ".csv", "geojson": ".geojson", "kitti": ".kitti.txt", "tum": ".tum.txt"}
MAX_GEOJSON_VERTICES = 65536  # 1 MiB of float64 lon/lat pairs

# The CSV ``motion`` values: how each row's pose came about.
MOTIONS = {
    "start": "the first usable frame: the identity pose",
    "head": "the DeepVO head's motion composed onto the previous pose",
    "held": "the head's output was not finite: the previous pose is held",
    "skipped": "the frame could not be decoded or used: the previous pose is held (identity before the start)",
}


@dataclass(frozen=True)
class PoseRecord:
    """One frame's row: where the camera is (T_world_cam), when, how far it went, how, and where on the map."""

    frame: int
    time_s: float
    T_world_cam: np.ndarray
    distance_m: float
    motion: str
    lat_lon: tuple[float, float] | None = None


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


def check_outputs(
    paths: OutputPaths, *, protected_files: list[Path] = (), protected_dirs: list[Path] = ()
) -> None:
    """Refuse, before any work, outputs that are directories, name one file twice, or name an input."""
    check_output_paths(
        [(f"--{key}", path) for key, path in paths.items()],
        protected_files=protected_files,
        protected_dirs=protected_dirs,
    )


def _fail(path: Path, exc: OSError, doing: str) -> OutputError:
    return OutputError(f"{doing} {path} failed ({exc.strerror or exc})")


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
                raise _fail(self.path, exc, "truncating") from None
        header = self.header()
        if header is not None:
            self._write_line(header)

    def _write_line(self, line: str) -> None:
        data = (line + "\n").encode("utf-8")
        try:
            write_all(self._fd, data)
        except OSError as exc:
            self.truncate(self.size)
            raise _fail(self.path, exc, "writing") from None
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
            raise _fail(self.path, exc, "syncing") from None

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
            raise _fail(self.path, exc, "syncing") from None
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
        fields += [f"{v:.6f}" for v in (yaw, pitch, roll)] + [record.motion]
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


class DecimatedPath:
    """A growing polyline in bounded memory: every ``stride``-th point (stride doubles when full) plus the latest."""

    def __init__(self, *, max_vertices: int = MAX_GEOJSON_VERTICES) -> None:
        if max_vertices < 2:
            raise ValueError(f"max_vertices must be >= 2, got {max_vertices}")
        self.max_vertices = max_vertices
        self.stride = 1
        self.points_seen = 0
        self._kept = np.empty((max_vertices, 2), np.float64)  # (max_vertices, 2) lon, lat
        self._n_kept = 0
        self._latest: tuple[float, float] | None = None

    def append(self, lon: float, lat: float) -> None:
        if self.points_seen % self.stride == 0:
            if self._n_kept == self.max_vertices:
                # Keep every other vertex (indices that stay multiples of the doubled stride).
                half = self._kept[: self._n_kept : 2].copy()
                self._n_kept = len(half)
                self._kept[: self._n_kept] = half
                self.stride *= 2
            if self.points_seen % self.stride == 0:
                self._kept[self._n_kept] = (lon, lat)
                self._n_kept += 1
        self.points_seen += 1
        self._latest = (lon, lat)

    def vertices(self) -> np.ndarray:
        """(N, 2) lon/lat vertices, ending at the latest point."""
        kept = self._kept[: self._n_kept]
        if self._latest is None or (self.points_seen - 1) % self.stride == 0:
            return kept.copy()
        return np.vstack([kept, self._latest])


def split_at_antimeridian(vertices_lon_lat: np.ndarray) -> list[np.ndarray]:
    """(N, 2) lon/lat -> pieces that never cross 180 degrees, each ending (starting) on it at the crossing.

    A step whose longitude jumps by more than 180 degrees is taken as the short way round, across
    the antimeridian; its crossing latitude is interpolated on the unwrapped longitude.
    """
    pieces, current = [], [vertices_lon_lat[0]]
    for prev, curr in zip(vertices_lon_lat[:-1], vertices_lon_lat[1:]):
        step = curr[0] - prev[0]
        if abs(step) > 180.0:
            east = step < 0  # e.g. 179.9 -> -179.9 goes east across +180
            edge = 180.0 if east else -180.0
            unwrapped = curr[0] + (360.0 if east else -360.0)
            fraction = (edge - prev[0]) / (unwrapped - prev[0])
            lat = prev[1] + fraction * (curr[1] - prev[1])
            current.append(np.array([edge, lat]))
            pieces.append(np.array(current))
            current = [np.array([-edge, lat])]
        current.append(curr)
    pieces.append(np.array(current))
    return pieces


def geojson_document(
    vertices_lon_lat: np.ndarray, *, properties: dict[str, Any], complete: bool
) -> dict[str, Any]:
    """The RFC 7946 FeatureCollection holding the trajectory (a MultiLineString if it crosses 180 degrees)."""
    lines = []
    for piece in split_at_antimeridian(np.asarray(vertices_lon_lat, dtype=np.float64)):
        coordinates = [[round(lon, 9), round(lat, 9)] for lon, lat in piece.tolist()]
        if len(coordinates) == 1:
            coordinates *= 2  # a LineString needs two positions; a single frame is a zero-length line
        lines.append(coordinates)
    if len(lines) == 1:
        geometry = {"type": "LineString", "coordinates": lines[0]}
    else:
        geometry = {"type": "MultiLineString", "coordinates": lines}
    return {
        "type": "FeatureCollection",
        "features": [
            {
                "type": "Feature",
                "geometry": geometry,
                "properties": {**properties, "complete": complete},
            }
        ],
    }


class GeoJsonWriter:
    """The trajectory on the map, rewritten atomically every ``every`` frames and at the end.

    The file on disk is always a whole document: each version goes to a temporary file unique to
    this writer (``mkstemp`` in the target's folder) and is renamed over the last. The writer keeps
    an ``flock`` on the current version, so a second run writing the same path is refused. A target
    that is not a regular file (a pipe, ``/dev/null``) cannot be renamed over: it gets the final
    document once, at the end.
    """

    def __init__(
        self,
        *,
        path: Path,
        properties: dict[str, Any],
        every: int = 25,
        max_vertices: int = MAX_GEOJSON_VERTICES,
    ) -> None:
        self.path = Path(path)
        # A pipe or device (/dev/stdout) is written into; a link to a file is written through, like the
        # line files: its target is replaced, never the link itself.
        self.regular = not (self.path.exists() and not self.path.is_file())
        self._target = Path(os.path.realpath(self.path)) if self.regular else self.path
        self.properties = dict(properties)
        self.every = max(1, every)
        self.path_lon_lat = DecimatedPath(max_vertices=max_vertices)
        self.frames = 0
        self.distance_m = 0.0
        self._closed = False
        self._lock_fd: int | None = None
        try:
            self._target.parent.mkdir(parents=True, exist_ok=True)
            if self._target.is_file():
                self._lock_fd = os.open(self._target, os.O_RDONLY | os.O_CLOEXEC)
            else:
                # Fail on an unwritable folder now, not at the first frame.
                fd, tmp = tempfile.mkstemp(
                    dir=self._target.parent, prefix=f".{self._target.name}.", suffix=".tmp"
                )
                os.close(fd)
                os.unlink(tmp)
        except OSError as exc:
            raise InputError(f"cannot write {self.path} ({exc.strerror or exc})") from None
        if self._lock_fd is not None:
            try:
                fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(self._lock_fd)
                self._lock_fd = None
                raise OutputError(
                    f"{self.path} is being written by another run; refusing to write it at the same time"
                ) from None

    def write(self, record: PoseRecord) -> None:
        if record.lat_lon is None:
            raise ValueError("GeoJSON needs lat_lon in every record")
        lat, lon = record.lat_lon
        self.path_lon_lat.append(lon, lat)
        self.frames += 1
        self.distance_m = record.distance_m
        # The first frame writes at once, so the file exists from the start of the run.
        if self.regular and (self.frames - 1) % self.every == 0:
            self.rewrite(complete=False)

    def document(self, *, complete: bool) -> str:
        vertices = self.path_lon_lat.vertices()
        properties = {
            **self.properties,
            "frames": self.frames,
            "distance_m": round(self.distance_m, 3),
            "vertices": len(vertices),
            "decimation": self.path_lon_lat.stride,
        }
        return json.dumps(geojson_document(vertices, properties=properties, complete=complete)) + "\n"

    def rewrite(self, *, complete: bool) -> None:
        payload = self.document(complete=complete).encode("utf-8")
        if not self.regular:
            try:
                fd = os.open(self.path, os.O_WRONLY | os.O_CLOEXEC)
                try:
                    write_all(fd, payload)
                finally:
                    os.close(fd)
            except OSError as exc:
                raise _fail(self.path, exc, "writing") from None
            return
        tmp = None
        try:
            fd, tmp = tempfile.mkstemp(
                dir=self._target.parent, prefix=f".{self._target.name}.", suffix=".tmp"
            )
            try:
                os.fchmod(fd, default_file_mode())
                write_all(fd, payload)
                os.fsync(fd)
                # Lock the new version before it replaces the old, so the path is never unlocked.
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                os.replace(tmp, self._target)
            except BaseException:
                os.close(fd)
                raise
        except OSError as exc:
            if tmp is not None:
                Path(tmp).unlink(missing_ok=True)
            raise _fail(self.path, exc, "writing") from None
        except BaseException:
            if tmp is not None:
                Path(tmp).unlink(missing_ok=True)
            raise
        if self._lock_fd is not None:
            os.close(self._lock_fd)
        self._lock_fd = fd

    def close(self, *, complete: bool = True) -> None:
        """Write the final version; ``complete`` says whether the stream really reached its end."""
        if self._closed:
            return
        try:
            if self.frames:
                self.rewrite(complete=complete)
        finally:
            self.abandon()

    def abandon(self) -> None:
        """Close without another version: the one on disk (written before a failure) stays as it is."""
        self._closed = True
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None


class TrajectoryWriters:
    """All requested outputs, written together per frame (all or nothing) and closed together."""

    def __init__(
        self,
        *,
        paths: OutputPaths,
        geo_properties: dict[str, Any] | None,
        fsync_every: int = 100,
        geojson_every: int = 25,
        max_vertices: int = MAX_GEOJSON_VERTICES,
    ) -> None:
        self.writers: list[LineWriter | GeoJsonWriter] = []
        self.rows = 0
        self._closed = False
        try:
            if paths.csv is not None:
                self.writers.append(
                    CsvWriter(path=paths.csv, with_geo=geo_properties is not None, fsync_every=fsync_every)
                )
            if paths.kitti is not None:
                self.writers.append(KittiWriter(path=paths.kitti, fsync_every=fsync_every))
            if paths.tum is not None:
                self.writers.append(TumWriter(path=paths.tum, fsync_every=fsync_every))
            if paths.geojson is not None and geo_properties is not None:
                self.writers.append(
                    GeoJsonWriter(
                        path=paths.geojson,
                        properties=geo_properties,
                        every=geojson_every,
                        max_vertices=max_vertices,
                    )
                )
            # Every lock is held: only now are earlier runs' files cleared, so a refused run changes nothing.
            for writer in self.writers:
                if isinstance(writer, LineWriter):
                    writer.start()
        except BaseException:
            self.close(complete=False)
            raise
        self.paths = [w.path for w in self.writers]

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
                raise OutputError(
                    f"{exc}; the outputs hold the first {self.rows} rows, all complete"
                ) from None
            raise
        self.rows += 1

    def close(self, *, complete: bool = True) -> None:
        """Close every file (even if one fails); the first failure is raised after."""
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

    def __enter__(self) -> TrajectoryWriters:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close(complete=True)
            return
        # Leaving by an exception: the stream did not reach its end, and that exception is the news.
        try:
            self.close(complete=False)
        except OutputError:
            pass

"""Trajectory files written while the stream runs: CSV, KITTI, TUM and GeoJSON.

Crash safety: the CSV, KITTI and TUM files get one whole line per frame, flushed at once (one
``write`` system call, so a ``kill -9`` leaves whole lines only) and ``fsync``-ed every
``fsync_every`` frames against power loss. The GeoJSON file cannot be appended to, so it is
rewritten to a temporary file and renamed over the old one (``os.replace``, atomic) every
``geojson_every`` frames and at the end: at any moment it is the last complete version.

CSV columns: ``frame,time_s,x,y,z,qw,qx,qy,qz,yaw,pitch,roll`` and, with an origin, ``lat,lon``.
``frame`` is the source's frame index (undecodable frames leave gaps), ``time_s`` seconds, ``x y z``
the camera position in metres in the frame-0 camera frame (x right, y down, z forward),
``qw..qz`` the rotation of T_world_cam as a unit quaternion, ``yaw pitch roll`` the same rotation
as intrinsic YXZ Euler angles in **degrees** (the project's convention, radians inside), and
``lat lon`` WGS84 degrees.

GeoJSON (RFC 7946): a FeatureCollection with one Feature, the trajectory as a LineString of
``[longitude, latitude]`` positions (altitude is left out: it enters the geodetic conversion but a
monocular camera's height is too uncertain to map). Memory stays bounded on any stream: the
vertices are kept at full rate up to ``max_vertices``, then every 2nd, 4th, ... frame (the
latest position is always the last vertex); ``properties.decimation`` says which.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from ..core.errors import InputError
from ..core.geometry import matrix_to_euler, matrix_to_quaternion_wxyz
from ..core.poses_io import format_kitti_row, format_tum_row

CSV_COLUMNS = ("frame", "time_s", "x", "y", "z", "qw", "qx", "qy", "qz", "yaw", "pitch", "roll")
CSV_GEO_COLUMNS = ("lat", "lon")
OUTPUT_SUFFIXES = {"csv": ".csv", "geojson": ".geojson", "kitti": ".kitti.txt", "tum": ".tum.txt"}
MAX_GEOJSON_VERTICES = 65536  # 1 MiB of float64 lon/lat pairs


@dataclass(frozen=True)
class PoseRecord:
    """One frame's row: where the camera is (T_world_cam), when, how far it went, and where on the map."""

    frame: int
    time_s: float
    T_world_cam: np.ndarray
    distance_m: float
    lat_lon: tuple[float, float] | None = None
    motion: str = "head"  # how the pose came about: start (frame 0), head, or held (non-finite output)

    @property
    def position_xyz(self) -> np.ndarray:
        """(3,) camera position in metres in the frame-0 camera frame (x right, y down, z forward)."""
        return self.T_world_cam[:3, 3]

    @property
    def lat(self) -> float | None:
        """WGS84 latitude in degrees (None without an origin)."""
        return self.lat_lon[0] if self.lat_lon is not None else None

    @property
    def lon(self) -> float | None:
        """WGS84 longitude in degrees (None without an origin)."""
        return self.lat_lon[1] if self.lat_lon is not None else None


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


def _open_for_writing(path: Path) -> TextIO:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return open(path, "w", encoding="utf-8", newline="\n")
    except OSError as exc:
        raise InputError(f"cannot write {path} ({exc.strerror or exc})") from None


class LineWriter:
    """A text file written one flushed line per frame."""

    def __init__(self, *, path: Path, fsync_every: int = 0) -> None:
        self.path = Path(path)
        self.fsync_every = fsync_every
        self.rows = 0
        self._file = _open_for_writing(self.path)

    def _write_line(self, line: str) -> None:
        self._file.write(line + "\n")
        self._file.flush()

    def write(self, record: PoseRecord) -> None:
        self._write_line(self.format(record))
        self.rows += 1
        if self.fsync_every and self.rows % self.fsync_every == 0:
            os.fsync(self._file.fileno())

    def format(self, record: PoseRecord) -> str:
        raise TypeError(f"{type(self).__name__} does not format rows")

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()


class CsvWriter(LineWriter):
    """The human-readable trajectory: position, quaternion, YXZ angles in degrees, and lat/lon."""

    def __init__(self, *, path: Path, with_geo: bool, fsync_every: int = 0) -> None:
        super().__init__(path=path, fsync_every=fsync_every)
        self.with_geo = with_geo
        self._write_line(",".join(CSV_COLUMNS + (CSV_GEO_COLUMNS if with_geo else ())))

    def format(self, record: PoseRecord) -> str:
        T = record.T_world_cam
        x, y, z = T[:3, 3]
        qw, qx, qy, qz = matrix_to_quaternion_wxyz(T[:3, :3])
        yaw, pitch, roll = np.degrees(matrix_to_euler(T[:3, :3]))
        fields = [str(record.frame), f"{record.time_s:.6f}"]
        fields += [f"{v:.6f}" for v in (x, y, z)] + [f"{v:.9f}" for v in (qw, qx, qy, qz)]
        fields += [f"{v:.6f}" for v in (yaw, pitch, roll)]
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
    """A growing polyline in bounded memory: every ``stride``-th point (stride doubles when full) plus the latest.

    A point is ``columns`` floats: lon, lat for the GeoJSON; the end-of-run map and plot keep more.
    """

    def __init__(self, *, max_vertices: int = MAX_GEOJSON_VERTICES, columns: int = 2) -> None:
        if max_vertices < 2:
            raise ValueError(f"max_vertices must be >= 2, got {max_vertices}")
        self.max_vertices = max_vertices
        self.stride = 1
        self.points_seen = 0
        self._kept = np.empty((max_vertices, columns), np.float64)  # (max_vertices, columns)
        self._n_kept = 0
        self._latest: tuple[float, ...] | None = None

    def append(self, *point: float) -> None:
        if self.points_seen % self.stride == 0:
            if self._n_kept == self.max_vertices:
                # Keep every other vertex (indices that stay multiples of the doubled stride).
                half = self._kept[: self._n_kept : 2].copy()
                self._n_kept = len(half)
                self._kept[: self._n_kept] = half
                self.stride *= 2
            if self.points_seen % self.stride == 0:
                self._kept[self._n_kept] = point
                self._n_kept += 1
        self.points_seen += 1
        self._latest = point

    def vertices(self) -> np.ndarray:
        """(N, columns) vertices (lon/lat for the GeoJSON), ending at the latest point."""
        kept = self._kept[: self._n_kept]
        if self._latest is None or (self.points_seen - 1) % self.stride == 0:
            return kept.copy()
        return np.vstack([kept, self._latest])


def geojson_document(
    vertices_lon_lat: np.ndarray, *, properties: dict[str, Any], complete: bool
) -> dict[str, Any]:
    """The RFC 7946 FeatureCollection holding the trajectory LineString."""
    coordinates = [[round(lon, 9), round(lat, 9)] for lon, lat in vertices_lon_lat.tolist()]
    if len(coordinates) == 1:
        coordinates *= 2  # a LineString needs two positions; a single frame is a zero-length line
    return {
        "type": "FeatureCollection",
        "features": [
            {
                "type": "Feature",
                "geometry": {"type": "LineString", "coordinates": coordinates},
                "properties": {**properties, "complete": complete},
            }
        ],
    }


class GeoJsonWriter:
    """The trajectory on the map, rewritten atomically every ``every`` frames and at the end."""

    def __init__(
        self,
        *,
        path: Path,
        properties: dict[str, Any],
        every: int = 25,
        max_vertices: int = MAX_GEOJSON_VERTICES,
    ) -> None:
        self.path = Path(path)
        self.properties = dict(properties)
        self.every = max(1, every)
        self.path_lon_lat = DecimatedPath(max_vertices=max_vertices)
        self.frames = 0
        self.distance_m = 0.0
        self._tmp = self.path.with_name(f".{self.path.name}.tmp")
        self._closed = False
        # Fail on an unwritable folder now, not at the first frame.
        _open_for_writing(self._tmp).close()
        self._tmp.unlink()

    def write(self, record: PoseRecord) -> None:
        if record.lat_lon is None:
            raise ValueError("GeoJSON needs lat_lon in every record")
        lat, lon = record.lat_lon
        self.path_lon_lat.append(lon, lat)
        self.frames += 1
        self.distance_m = record.distance_m
        # The first frame writes at once, so the file exists from the start of the run.
        if (self.frames - 1) % self.every == 0:
            self.rewrite(complete=False)

    def rewrite(self, *, complete: bool) -> None:
        vertices = self.path_lon_lat.vertices()
        properties = {
            **self.properties,
            "frames": self.frames,
            "distance_m": round(self.distance_m, 3),
            "vertices": len(vertices),
            "decimation": self.path_lon_lat.stride,
        }
        text = json.dumps(geojson_document(vertices, properties=properties, complete=complete))
        with open(self._tmp, "w", encoding="utf-8") as f:
            f.write(text + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(self._tmp, self.path)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.frames:
            self.rewrite(complete=True)


class TrajectoryWriters:
    """All requested outputs, written together per frame and closed together."""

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
        except BaseException:
            self.close()
            raise
        self.paths = [w.path for w in self.writers]

    def write(self, record: PoseRecord) -> None:
        for writer in self.writers:
            writer.write(record)

    def close(self) -> None:
        for writer in self.writers:
            writer.close()

    def __enter__(self) -> TrajectoryWriters:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

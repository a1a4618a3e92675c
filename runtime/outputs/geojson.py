"""The GeoJSON trajectory: a bounded polyline, split at the antimeridian, rewritten atomically.

GeoJSON (RFC 7946): a FeatureCollection with one Feature, the trajectory as a LineString of
``[longitude, latitude]`` positions (altitude is left out: it enters the geodetic conversion but a
monocular camera's height is too uncertain to map), split into a MultiLineString where it crosses
the antimeridian (RFC 7946 section 3.1.9). Memory stays bounded on any stream: the vertices are
kept at full rate up to ``max_vertices``, then every 2nd, 4th, ... frame (the latest position is
always the last vertex); ``properties.decimation`` says which. A run with no known origin is drawn
from Null Island (:data:`~deepvo.runtime.poses.geodesy.NULL_ISLAND_LAT_LON`) by a ``placement``, and
its properties say ``georeferenced: false``.
"""

from __future__ import annotations

import fcntl
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, OutputError
from ..files import default_file_mode, output_error, write_all
from ..poses.geodesy import NULL_ISLAND_LAT_LON, CameraGeoreference, GeoOrigin
from ..poses.records import SCALES, PoseRecord

MAX_GEOJSON_VERTICES = 65536  # 1 MiB of float64 lon/lat pairs


def run_properties(
    *, source: str, model_dir: Path, lat_lon: tuple[float, float] | None, heading: float
) -> tuple[dict[str, Any], CameraGeoreference | None]:
    """A run's GeoJSON properties, and the Null Island placement of a run without an origin (else None)."""
    properties = {
        "source": source,
        "model": str(model_dir),
        "georeferenced": lat_lon is not None,
        "origin": {"lat": lat_lon[0], "lon": lat_lon[1]} if lat_lon is not None else None,
        "heading": heading,
    }
    if lat_lon is not None:
        return properties, None
    # RFC 7946 has no local frame, so the track is drawn true to shape and size from the one
    # point that map tools already read as "no location", and the file says so.
    properties["placement"] = "no --origin: frame 0 is drawn at 0,0 (Null Island); pass --origin LAT,LON"
    return properties, CameraGeoreference(origin=GeoOrigin(*NULL_ISLAND_LAT_LON, heading_deg=heading))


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
        placement: CameraGeoreference | None = None,
    ) -> None:
        """``placement`` places the records that carry no ``lat_lon`` (a run with no origin)."""
        self.path = Path(path)
        self.placement = placement
        # A pipe or device (/dev/stdout) is written into; a link to a file is written through, like the
        # line files: its target is replaced, never the link itself.
        self.regular = not (self.path.exists() and not self.path.is_file())
        self._target = Path(os.path.realpath(self.path)) if self.regular else self.path
        self.properties = dict(properties)
        self.scale_rows: dict[str, int] = {}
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
        lat_lon = record.lat_lon
        if lat_lon is None:
            if self.placement is None:
                raise ValueError("GeoJSON needs lat_lon in every record, or a placement for records without")
            lat_lon = self.placement.lat_lon(record.T_world_cam[:3, 3])
        lat, lon = lat_lon
        self.path_lon_lat.append(lon, lat)
        self.frames += 1
        self.scale_rows[record.scale] = self.scale_rows.get(record.scale, 0) + 1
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
            # Rows by where their step's length came from (the CSV's scale column).
            "scale_rows": {name: self.scale_rows.get(name, 0) for name in SCALES},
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
                raise output_error(self.path, exc, "writing") from None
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
            raise output_error(self.path, exc, "writing") from None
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

"""What the end-of-run map and plot are drawn from, kept in bounded memory while the stream runs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..poses.records import PoseRecord
from .geojson import MAX_GEOJSON_VERTICES, DecimatedPath

# frame, time_s, x, y, z, distance_m, lat, lon
_COLUMNS = 8
# Poses that were not measured, marked on the plot; each kind is thinned like the track past MAX_MARKS.
MARKED_MOTIONS = ("held", "skipped")
MAX_MARKS = 4096


@dataclass(frozen=True)
class RecordedTrack:
    """A run as arrays: every ``stride``-th pose and the last one (all of them for up to ``max_rows`` poses)."""

    frames: np.ndarray  # (N,) source frame index
    times_s: np.ndarray  # (N,)
    positions_xyz: np.ndarray  # (N, 3) metres, frame-0 camera frame
    distance_m: np.ndarray  # (N,) cumulative
    lat_lon: np.ndarray | None  # (N, 2) WGS84 degrees, with an origin
    poses: int  # poses recorded, before decimation
    stride: int
    marks: dict[str, np.ndarray]  # motion value (held, skipped) -> (M, 3) positions of those frames


class TrackRecorder:
    """Keeps the poses of a stream for drawing at the end, thinned like the GeoJSON past ``max_rows``."""

    def __init__(self, *, max_rows: int = MAX_GEOJSON_VERTICES) -> None:
        self._rows = DecimatedPath(max_vertices=max_rows, columns=_COLUMNS)
        self._marks = {m: DecimatedPath(max_vertices=MAX_MARKS, columns=3) for m in MARKED_MOTIONS}
        self._with_geo: bool | None = None

    def write(self, record: PoseRecord) -> None:
        lat, lon = record.lat_lon if record.lat_lon is not None else (np.nan, np.nan)
        self._with_geo = record.lat_lon is not None if self._with_geo is None else self._with_geo
        self._rows.append(record.frame, record.time_s, *record.position_xyz, record.distance_m, lat, lon)
        if record.motion in self._marks:
            self._marks[record.motion].append(*record.position_xyz)

    @property
    def poses(self) -> int:
        return self._rows.points_seen

    def track(self) -> RecordedTrack:
        rows = self._rows.vertices()  # (N, 8)
        return RecordedTrack(
            frames=rows[:, 0].astype(np.int64),
            times_s=rows[:, 1],
            positions_xyz=rows[:, 2:5],
            distance_m=rows[:, 5],
            lat_lon=rows[:, 6:8] if self._with_geo else None,
            poses=self._rows.points_seen,
            stride=self._rows.stride,
            marks={m: path.vertices() for m, path in self._marks.items() if path.points_seen},
        )

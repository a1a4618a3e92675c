"""One pose row per source frame (:class:`PoseRecord`), what every consumer of the stream receives.

``motion`` says how the row's pose was obtained: one of :data:`MOTIONS` (the CSV's column).
:class:`PairDiagnostics` is what the geometry saw of one pair, for the debug video.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MOTIONS = {
    "start": "the first usable frame: the identity pose",
    "head": "the DeepVO head's motion composed onto the previous pose",
    "essential": "rotation and direction from the essential matrix of the flow, with the metric scale "
    "(--motion hybrid)",
    "rotation": "too little parallax for a direction (a car at walking pace or standing, or only turning): "
    "the rotation fit alone, no translation (--motion hybrid)",
    "static": "a standstill (the flow is tiny everywhere): zero motion (--motion hybrid)",
    "held": "the head's output was not finite: the previous pose is held",
    "skipped": "the frame could not be decoded or used: the previous pose is held (identity before the start)",
}


SCALES = {
    "ground": "the road measured this pair's distance (--scale ground)",
    "carried": "no road reading this pair: the scale filter carried a recent one forward (at most "
    "motion.hybrid.CARRY_FRAMES pairs)",
    "head": "the DeepVO head's translation norm stood in",
    "none": "the row does not move (start, static, rotation, held, skipped, or a stop's hold)",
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
    scale: str = "none"  # where the step's length came from: one of SCALES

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
class PairDiagnostics:
    """What the road-scale fit of one (previous, current) pair saw, in source-frame pixels."""

    road_prev_px: np.ndarray  # (N, 2) float: the road tracks in the previous frame
    road_curr_px: np.ndarray  # (N, 2) float: where they went in the current frame
    road_inlier: np.ndarray  # (N,) bool: inliers of the road-plane fit
    horizon_px: tuple[tuple[float, float], tuple[float, float]] | None = None  # two points on the horizon

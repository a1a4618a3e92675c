"""A highway in road coordinates: a gently curving centreline, US lane markings and its ground texture.

Road coordinates are ``s``, metres along the centreline (the middle of the camera's lane), and
``d``, metres to its right. The ground texture is drawn in those coordinates, so the markings
follow the curves: the renderer maps each ground hit to (s, d) and looks the texture up there.
Markings follow the US MUTCD: lanes 3.66 m (12 ft) wide, broken lines of 3.05 m (10 ft) dashes
and 9.14 m (30 ft) gaps, solid edge lines.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .route import GROUND_TEXEL_M
from .textures import _noise, _paint

LANE_WIDTH_M = 3.6576  # 12 ft
DASH_M = 3.048  # 10 ft
GAP_M = 9.144  # 30 ft
DASH_CYCLE_M = DASH_M + GAP_M
LINE_WIDTH_M = 0.15
# The tile holds five dash cycles: 60.96 m is a whole 1524 ground texels, so it repeats seamlessly.
TILE_ALONG_M = 5 * DASH_CYCLE_M
TILE_ACROSS_M = 64.0
VERGE_FROM_M = 14.0  # past this far from the lane centre the ground is verge only, folded into the tile
STEP_M = 0.25  # centreline sampling
NEWTON_STEPS = 3


@dataclass(frozen=True)
class Highway:
    """The carriageway across the road: lanes, the camera's lane, shoulders (metres)."""

    lanes: int = 3
    lane: int = 1  # the camera's lane, 0 the leftmost
    left_shoulder_m: float = 1.2
    right_shoulder_m: float = 3.0

    @property
    def line_offsets_m(self) -> np.ndarray:
        """Lateral offsets of the lane lines from the centre of the camera's lane, left to right."""
        return (np.arange(self.lanes + 1) - self.lane - 0.5) * LANE_WIDTH_M

    @property
    def asphalt_m(self) -> tuple[float, float]:
        """Where the paved surface ends, left and right, from the centre of the camera's lane."""
        lines = self.line_offsets_m
        return float(lines[0] - self.left_shoulder_m), float(lines[-1] + self.right_shoulder_m)


@dataclass(frozen=True)
class Road:
    """A centreline in the scene's ground plane (x, z), sampled every STEP_M of arc length s."""

    s0: float  # arc length of the first sample
    xz: np.ndarray  # (M, 2)
    tangent: np.ndarray  # (M, 2) unit
    highway: Highway

    @classmethod
    def curving(
        cls, *, s_range: tuple[float, float], min_radius_m: float, wavelength_m: float, phase: float, highway
    ) -> Road:
        """A road whose curvature swings as ``sin(2 pi s / wavelength + phase) / min_radius`` (0: straight).

        The heading is 0 (along +z) at s = 0, where the road passes through the origin.
        """
        s = np.arange(s_range[0], s_range[1] + STEP_M, STEP_M)
        k = 2 * np.pi / wavelength_m
        curvature = 0.0 if not np.isfinite(min_radius_m) else 1.0 / min_radius_m
        # The integral of the curvature, zero at s = 0.
        heading = -curvature / k * (np.cos(k * s + phase) - np.cos(phase))
        tangent = np.stack([np.sin(heading), np.cos(heading)], axis=1)
        # Positions integrate the tangent (trapezoids), re-based onto s = 0.
        steps = 0.5 * (tangent[1:] + tangent[:-1]) * STEP_M
        xz = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
        xz -= np.array([np.interp(0.0, s, xz[:, 0]), np.interp(0.0, s, xz[:, 1])])
        return cls(s0=float(s[0]), xz=xz, tangent=tangent, highway=highway)

    @property
    def s(self) -> np.ndarray:
        return self.s0 + STEP_M * np.arange(len(self.xz))

    def frame_at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., 2) centreline points and unit tangents at arc lengths ``s``."""
        grid = self.s
        point = np.stack([np.interp(s, grid, self.xz[:, k]) for k in (0, 1)], axis=-1)
        tangent = np.stack([np.interp(s, grid, self.tangent[:, k]) for k in (0, 1)], axis=-1)
        return point, tangent / np.linalg.norm(tangent, axis=-1, keepdims=True)

    def heading_at(self, s: np.ndarray) -> np.ndarray:
        """Yaw in radians at ``s``: forward is (sin, cos) in (x, z)."""
        _, tangent = self.frame_at(s)
        return np.arctan2(tangent[..., 0], tangent[..., 1])

    def to_scene(self, s: np.ndarray, d: np.ndarray) -> np.ndarray:
        """(..., 2) scene (x, z) of road coordinates (s along, d to the right)."""
        point, tangent = self.frame_at(np.asarray(s, np.float64))
        right = np.stack([tangent[..., 1], -tangent[..., 0]], axis=-1)
        return point + np.asarray(d, np.float64)[..., None] * right

    def road_coords(
        self, x: np.ndarray, z: np.ndarray, *, near_xz: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Road coordinates (s, d) of scene points, found by Newton steps from the sample nearest ``near_xz``."""
        start = int(np.argmin(np.sum((self.xz - near_xz) ** 2, axis=1)))
        grid0 = self.s0 + STEP_M * start
        c, t = self.xz[start], self.tangent[start]
        s = grid0 + (x - np.float32(c[0])) * np.float32(t[0]) + (z - np.float32(c[1])) * np.float32(t[1])
        grid = self.s.astype(np.float32)
        columns = [self.xz[:, 0], self.xz[:, 1], self.tangent[:, 0], self.tangent[:, 1]]
        columns = [col.astype(np.float32) for col in columns]
        for _ in range(NEWTON_STEPS):
            cx, cz, tx, tz = (np.interp(s, grid, col).astype(np.float32) for col in columns)
            s = s + (x - cx) * tx + (z - cz) * tz
        cx, cz, tx, tz = (np.interp(s, grid, col).astype(np.float32) for col in columns)
        d = (x - cx) * tz - (z - cz) * tx
        return s, d

    def tile_coords(
        self, x: np.ndarray, z: np.ndarray, *, near_xz: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Scene points -> ground tile coordinates in tile periods (across, along)."""
        s, d = self.road_coords(x, z, near_xz=near_xz)
        # Far out the verge repeats within its own band, so the tile's wrap never brings a road back.
        far = np.abs(d) > VERGE_FROM_M
        band = TILE_ACROSS_M / 2 - VERGE_FROM_M - 1.0
        folded = np.sign(d) * (VERGE_FROM_M + np.mod(np.abs(d) - VERGE_FROM_M, band))
        d = np.where(far, folded, d)
        return d / TILE_ACROSS_M + 0.5, s / TILE_ALONG_M


def highway_tile(rng: np.random.Generator, highway: Highway) -> np.ndarray:
    """(along, across) BGR ground tile in road coordinates: smooth asphalt, lane lines, verges."""
    across = round(TILE_ACROSS_M / GROUND_TEXEL_M)
    along = round(TILE_ALONG_M / GROUND_TEXEL_M)
    # Texel i sits at i texels, as the renderer looks texels up (their centres on whole coordinates).
    d = np.arange(across, dtype=np.float32)[None, :] * GROUND_TEXEL_M - TILE_ACROSS_M / 2
    s = np.arange(along, dtype=np.float32)[:, None] * GROUND_TEXEL_M
    # Highway asphalt is smooth: faint grain, slightly darker wheel tracks, rare specks.
    grain = _noise(rng, along, across, [(256, 0.02), (64, 0.012), (8, 0.008), (2, 0.01), (1, 0.01)])
    speck = (rng.random((along, across), dtype=np.float32) < 0.004) * np.float32(0.08)
    lane_pos = np.mod(d + LANE_WIDTH_M / 2, LANE_WIDTH_M) - LANE_WIDTH_M / 2  # from the nearest lane centre
    tracks = np.exp(-(((np.abs(lane_pos) - 0.85) / 0.35) ** 2)) * np.float32(-0.025)
    lum = 0.38 + grain + speck + tracks
    left, right = highway.asphalt_m
    asphalt = (d > left) & (d < right)
    lines = highway.line_offsets_m
    paint = np.zeros((along, across), bool)
    dash = np.mod(s, DASH_CYCLE_M) < DASH_M  # a dash starts at every whole cycle of s
    for k, offset in enumerate(lines):
        on_line = np.abs(d - offset) < LINE_WIDTH_M / 2
        paint |= on_line & (dash if 0 < k < len(lines) - 1 else True)
    worn = 0.9 + 0.1 * np.clip(1.0 + _noise(rng, along, across, [(16, 0.3), (2, 0.2)]), 0, 1)
    verge = 0.42 + _noise(rng, along, across, [(128, 0.08), (16, 0.08), (4, 0.08), (1, 0.08)])
    lum = np.where(paint, 0.9 * worn + grain, np.where(asphalt, lum, verge))
    # The left edge line is yellow, as on a US divided highway.
    yellow = paint & (np.abs(d - lines[0]) < LINE_WIDTH_M)
    material = np.where(yellow, 2, np.where(asphalt, 0, 1)).astype(np.uint8)
    return _paint(lum.astype(np.float32), material, [(200, 200, 200), (90, 150, 130), (60, 190, 230)])

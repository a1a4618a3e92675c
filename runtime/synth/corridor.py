"""A world built around a given camera path (a real KITTI trajectory): streets that follow it.

The path's camera-0 poses are kept exactly; the world is generated to fit them. A road of random
width runs along the path (the camera in its right-hand lane), kerbs line it, and each side is cut
into stretches that are built up (buildings at a random set-back, street lights, parked vans) or
open (fields with distant buildings, car parks, vegetation). Oncoming vans stand in the other
lane. Everything is an oriented box, kept clear of every point of the path, so the camera never
passes through geometry. The ground is a local plane below the path (``route.terrain_under``).

Every choice comes from the sequence's generators, so a (seed, sequence name) fixes the world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree

from .city import CLEARANCE_M, Scene, SyntheticSequence, walls_from_quads
from .route import CAMERA_HEIGHT_M, FRAME_RATE_HZ, GROUND_TEXEL_M, StreetGrid, sequence_rngs, terrain_under
from .textures import SHADE_GAIN, SKY_BGR, TextureAtlas, open_ground_tile

EXTEND_M = 120.0  # the road goes on this far straight past the path's ends, in view of its cameras
SAMPLE_M = 1.0  # placement step along the path
KERB_HEIGHT_M = 0.14


@dataclass(frozen=True)
class CorridorStyle:
    """Per-sequence layout randomisation (metres unless named otherwise)."""

    camera_height_m: float
    road_half_width: float  # road centre line to kerb
    lane_offset: float  # the camera drives this far right of the road centre line
    sidewalk_width: float
    setback_max: float  # facades stand 0..setback_max behind the sidewalk
    open_share: float  # fraction of stretches with no buildings (fields, car parks, vegetation)
    clutter_per_100m: float  # trees and bushes per 100 m per side
    parked_share: float  # fraction of parking slots taken
    oncoming_per_100m: float
    shade_gain: float  # facades turned from the sun
    facade_tint_bgr: tuple[float, float, float]
    sky_bgr: tuple[int, int, int]

    @classmethod
    def draw(cls, rng: np.random.Generator, *, camera_height_m: float) -> CorridorStyle:
        rw = float(rng.uniform(3.5, 8.5))
        sky = np.array(SKY_BGR) * rng.uniform(0.75, 1.1) + rng.uniform(-8, 8, 3)
        return cls(
            camera_height_m=camera_height_m,
            road_half_width=rw,
            lane_offset=float(rng.uniform(1.3, min(2.2, rw - 1.6))),
            sidewalk_width=float(rng.uniform(1.0, 4.5)),
            setback_max=float(rng.uniform(0.0, 8.0)),
            open_share=float(rng.uniform(0.0, 0.6)),
            clutter_per_100m=float(rng.uniform(0.0, 14.0)),
            parked_share=float(rng.uniform(0.0, 0.6)),
            oncoming_per_100m=float(rng.uniform(0.0, 3.0)),
            shade_gain=float(np.clip(SHADE_GAIN + rng.uniform(-0.25, 0.2), 0.35, 0.95)),
            facade_tint_bgr=tuple(float(v) for v in rng.uniform(0.85, 1.15, 3)),
            sky_bgr=tuple(int(v) for v in np.clip(sky, 0, 255)),
        )


@dataclass(frozen=True)
class _Centreline:
    """The path resampled every SAMPLE_M metres, extended straight at both ends."""

    xz: np.ndarray  # (M, 2)
    tangent: np.ndarray  # (M, 2) unit, smoothed

    @property
    def right(self) -> np.ndarray:
        return np.stack([self.tangent[:, 1], -self.tangent[:, 0]], axis=1)


def _centreline(path_xz: np.ndarray) -> _Centreline:
    step = np.linalg.norm(np.diff(path_xz, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(step)])
    s, first = np.unique(s, return_index=True)
    pts = path_xz[first]
    if len(pts) < 2:  # a camera that never moves: a road straight ahead of it
        pts = np.stack([path_xz[0], path_xz[0] + (0.0, 1.0)])
        s = np.array([0.0, 1.0])

    def end_direction(a: int, b: int) -> np.ndarray:
        d = pts[b] - pts[a]
        return d / np.linalg.norm(d)

    # The heading over the last few metres at each end sets the extensions' direction.
    k0 = int(np.searchsorted(s, min(10.0, s[-1])))
    k1 = int(np.searchsorted(s, max(s[-1] - 10.0, 0.0)))
    head = end_direction(0, max(k0, 1))
    tail = end_direction(min(k1, len(pts) - 2), len(pts) - 1)
    s_grid = np.arange(0.0, s[-1] + 1e-9, SAMPLE_M)
    inner = np.stack([np.interp(s_grid, s, pts[:, 0]), np.interp(s_grid, s, pts[:, 1])], axis=1)
    ext = np.arange(SAMPLE_M, EXTEND_M + 1e-9, SAMPLE_M)[:, None]
    xz = np.concatenate([pts[0] - ext[::-1] * head, inner, pts[-1] + ext * tail])
    d = np.gradient(xz, axis=0)
    d = gaussian_filter1d(d, 3.0 / SAMPLE_M, axis=0, mode="nearest")
    return _Centreline(xz=xz, tangent=d / np.linalg.norm(d, axis=1, keepdims=True))


def _oriented_box(centre: np.ndarray, along: np.ndarray, length: float, depth: float) -> np.ndarray:
    """(4, 2) corners of a box ``length`` along ``along`` and ``depth`` across, outward normals to the right."""
    across = np.array([-along[1], along[0]])
    a, b = along * (length / 2), across * (depth / 2)
    return np.stack([centre - a - b, centre + a - b, centre + a + b, centre - a + b])


class _Builder:
    """Places boxes beside the centreline: ``(corners, height, tile, clearance)``."""

    def __init__(self, rng: np.random.Generator, line: _Centreline, style: CorridorStyle) -> None:
        self.rng, self.line, self.style = rng, line, style
        self.boxes: list[tuple[np.ndarray, float, str, float]] = []
        self.edge = {
            +1: style.road_half_width - style.lane_offset,
            -1: style.road_half_width + style.lane_offset,
        }

    def facade(self) -> str:
        return f"facade{self.rng.integers(TextureAtlas.FACADES)}"

    def box(
        self,
        s: float,
        side: int,
        lateral: float,
        length: float,
        depth: float,
        height: float,
        tile: str,
        clearance: float = CLEARANCE_M,
    ) -> None:
        """A box whose near face is ``lateral`` metres to the ``side`` of the path at arc length ``s``."""
        i = int(np.clip(round(s / SAMPLE_M), 0, len(self.line.xz) - 1))
        centre = self.line.xz[i] + side * self.line.right[i] * (lateral + depth / 2)
        corners = _oriented_box(centre, self.line.tangent[i], length, depth)
        self.boxes.append((corners, height, tile, clearance))

    def stretch(self, s0: float, s1: float, side: int) -> None:
        rng, st = self.rng, self.style
        edge = self.edge[side]
        line = edge + st.sidewalk_width
        open_kind = rng.choice(["field", "car_park", "vegetation"]) if rng.random() < st.open_share else None
        # Kerb and street lights line every stretch.
        for s in np.arange(s0, s1 - 2.0, 4.0):
            self.box(s + 2.0, side, edge, 4.0, 0.25, KERB_HEIGHT_M, "pole")
        s = s0 + rng.uniform(0.0, 15.0)
        while s < s1:
            self.box(s, side, edge + 0.5, 0.25, 0.25, rng.uniform(5.0, 8.0), "pole")
            s += rng.uniform(18.0, 40.0)
        if open_kind is None:
            facade = self.facade()
            s = s0
            while s1 - s > 4.0:
                width = min(rng.uniform(8.0, 26.0), s1 - s)
                depth, height = rng.uniform(8.0, 18.0), rng.uniform(5.0, 28.0)
                tile = facade if rng.random() < 0.5 else self.facade()
                setback = rng.uniform(0.0, st.setback_max)
                self.box(
                    s + width / 2, side, line + setback, width, depth, height, tile, clearance=edge + 1.0
                )
                s += width + (rng.uniform(2.0, 10.0) if rng.random() < 0.3 else 0.0)
            self.parked(s0, s1, side, edge)
        elif open_kind == "field":
            s = s0 + rng.uniform(0.0, 30.0)
            while s < s1:  # a far row of buildings across the field
                width = rng.uniform(10.0, 40.0)
                self.box(
                    s,
                    side,
                    line + rng.uniform(25.0, 80.0),
                    width,
                    rng.uniform(8, 20),
                    rng.uniform(5, 25),
                    self.facade(),
                    clearance=edge + 1.0,
                )
                s += width + rng.uniform(5.0, 40.0)
        elif open_kind == "car_park":
            for row in range(int(rng.integers(1, 4))):
                lateral = line + 1.0 + row * rng.uniform(6.0, 8.0)
                for s in np.arange(s0 + 2.0, s1 - 2.0, rng.uniform(2.6, 3.2)):
                    if rng.random() < 0.7:
                        self.box(
                            s,
                            side,
                            lateral,
                            rng.uniform(1.7, 2.0),
                            rng.uniform(4.2, 5.2),
                            rng.uniform(1.4, 2.2),
                            "van",
                        )
            self.parked(s0, s1, side, edge)
        else:  # hedges along the sidewalk, dense bushes and trees behind
            s = s0
            while s1 - s > 2.0:
                width = min(rng.uniform(6.0, 20.0), s1 - s)
                if rng.random() < 0.8:
                    self.box(
                        s + width / 2,
                        side,
                        line + rng.uniform(0.0, 1.0),
                        width,
                        rng.uniform(0.8, 1.6),
                        rng.uniform(1.0, 3.0),
                        "hedge",
                    )
                s += width + rng.uniform(0.5, 4.0)
            self.clutter(s0, s1, side, line, per_100m=3.0 * st.clutter_per_100m + 10.0)
        self.clutter(s0, s1, side, line, per_100m=st.clutter_per_100m)

    def parked(self, s0: float, s1: float, side: int, edge: float) -> None:
        rng = self.rng
        s = s0 + rng.uniform(2.0, 8.0)
        while s < s1 - 6.0:
            length = rng.uniform(3.8, 6.0)
            if rng.random() < self.style.parked_share:
                self.box(s + length / 2, side, edge - 2.1, length, 1.9, rng.uniform(1.4, 2.8), "van")
            s += length + rng.uniform(0.8, 6.0)

    def clutter(self, s0: float, s1: float, side: int, line: float, *, per_100m: float) -> None:
        rng = self.rng
        for _ in range(rng.poisson(per_100m * (s1 - s0) / 100.0)):
            size = rng.uniform(0.8, 4.0)
            self.box(
                rng.uniform(s0, s1),
                side,
                line + rng.uniform(0.0, 12.0),
                size,
                size * rng.uniform(0.6, 1.4),
                rng.uniform(1.0, 5.0),  # the hedge tile is 5.12 m tall
                "hedge",
            )

    def oncoming(self, length_m: float) -> None:
        rng, st = self.rng, self.style
        lane = st.lane_offset + st.road_half_width / 2  # the middle of the other half of the road
        for _ in range(rng.poisson(st.oncoming_per_100m * length_m / 100.0)):
            self.box(
                rng.uniform(0.0, length_m),
                -1,
                lane - 0.95,
                rng.uniform(3.8, 6.0),
                1.9,
                rng.uniform(1.4, 2.8),
                "van",
            )


def _clear_of(path_xz: np.ndarray, boxes: list[tuple[np.ndarray, float, str, float]]) -> list[int]:
    """Indices of the boxes whose footprint stays ``clearance`` away from every path point."""
    tree = cKDTree(path_xz)
    keep = []
    for index, (corners, _, _, clearance) in enumerate(boxes):
        centre = corners.mean(axis=0)
        along, across = corners[1] - corners[0], corners[3] - corners[0]
        half = np.array([np.linalg.norm(along), np.linalg.norm(across)]) / 2
        near = tree.query_ball_point(centre, float(np.hypot(*half)) + clearance)
        if near:
            d = path_xz[near] - centre
            u = np.abs(d @ (along / (2 * half[0]))) - half[0]
            v = np.abs(d @ (across / (2 * half[1]))) - half[1]
            if np.min(np.hypot(np.maximum(u, 0.0), np.maximum(v, 0.0))) < clearance:
                continue
        keep.append(index)
    return keep


def _dense(path_xz: np.ndarray, step_m: float = 0.25) -> np.ndarray:
    """The path with points at most ``step_m`` apart, so clearance holds between frames too."""
    pieces = [path_xz[:1]]
    for a, b in zip(path_xz[:-1], path_xz[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step_m)))
        pieces.append(a + np.outer(np.arange(1, n + 1) / n, b - a))
    return np.concatenate(pieces)


def roadside_quads(
    rng: np.random.Generator, path_xz: np.ndarray, style: CorridorStyle
) -> list[tuple[np.ndarray, float, str]]:
    """Boxes ((4, 2) corners, height, tile) along both sides of a path, clear of it and its extensions."""
    line = _centreline(path_xz)
    builder = _Builder(rng, line, style)
    length = (len(line.xz) - 1) * SAMPLE_M
    for side in (+1, -1):
        s = 0.0
        while s < length:
            stretch = float(rng.uniform(30.0, 120.0))
            builder.stretch(s, min(s + stretch, length), side)
            s += stretch
    builder.oncoming(length)
    # Clear of the camera path itself and of its straight extensions, where the cameras look.
    keep = _clear_of(np.concatenate([_dense(path_xz), line.xz]), builder.boxes)
    return [builder.boxes[i][:3] for i in keep]


def make_path_sequence(*, seed: int, sequence: str, poses_world_cam: np.ndarray) -> SyntheticSequence:
    """A world built around given camera-0 poses ``T_world_cam`` (world y down), which are kept as given."""
    poses = np.asarray(poses_world_cam, np.float64)
    route_rng, city_rng, texture_rng, _ = sequence_rngs(seed, sequence)
    style = CorridorStyle.draw(
        route_rng, camera_height_m=CAMERA_HEIGHT_M + float(route_rng.uniform(-0.08, 0.08))
    )
    terrain = terrain_under(poses, camera_height_m=style.camera_height_m)
    quads = roadside_quads(city_rng, poses[:, [0, 2], 3], style)
    # The ground texture repeats every pitch; no street grid is drawn on it.
    tile_m = 64 * GROUND_TEXEL_M
    grid = StreetGrid(
        pitch_x=tile_m * int(texture_rng.integers(12, 20)),
        pitch_z=tile_m * int(texture_rng.integers(12, 20)),
        road_half_width=style.road_half_width,
        sidewalk_width=style.sidewalk_width,
        lane_offset=style.lane_offset,
        slope_x=0.0,
        slope_z=0.0,
    )
    atlas = TextureAtlas(
        rng=texture_rng,
        grid=grid,
        ground=open_ground_tile(texture_rng, grid),
        shade_gain=style.shade_gain,
        facade_tint_bgr=style.facade_tint_bgr,
    )
    walls = walls_from_quads(city_rng, terrain.ground_y, quads, atlas)
    scene = Scene(
        grid=grid, walls=walls, atlas=atlas, T_scene_world=np.eye(4), terrain=terrain, sky_bgr=style.sky_bgr
    )
    times = np.arange(len(poses)) / FRAME_RATE_HZ
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) * FRAME_RATE_HZ
    speeds = np.concatenate([steps[:1], steps]) if len(steps) else np.zeros(1)
    return SyntheticSequence(scene, poses, times, speeds, style.camera_height_m)

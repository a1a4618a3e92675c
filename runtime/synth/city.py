"""The city around a drive: blocks of buildings, street lights, hedges and vans, as vertical quads."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .road import Road
from .route import CAMERA_HEIGHT_M, VIEW_RANGE_M, StreetGrid, Terrain, _drive, sequence_rngs
from .textures import SHADE_SUFFIX, SKY_BGR, TextureAtlas

CLEARANCE_M = 1.8  # nothing stands closer than this to the driven centreline


@dataclass(frozen=True)
class Walls:
    """Vertical quads as arrays: segment ends in (x, z), top height, texture placement."""

    p0: np.ndarray  # (N, 2) the outward normal points to the right of p0 -> p1
    p1: np.ndarray  # (N, 2)
    y_top: np.ndarray  # (N,) scene y (down) of the top edge; quads reach down below the ground
    u0: np.ndarray  # (N,) atlas x (level 0) where p0 sits
    v0: np.ndarray  # (N,) atlas y (level 0) of the top edge
    texel_m: np.ndarray  # (N,)
    two_sided: np.ndarray  # (N,) bool: low objects show their inner faces where one looks over them

    def __len__(self) -> int:
        return len(self.y_top)


@dataclass(frozen=True)
class _Box:
    x0: float
    z0: float
    x1: float
    z1: float
    height: float
    tile: str


def _block_boxes(rng: np.random.Generator, grid: StreetGrid, i: int, j: int) -> list[_Box]:
    """Buildings (or a park's hedges), street lights and parked vans of block (i, j)."""
    rw, sw = grid.road_half_width, grid.sidewalk_width
    bx0, bz0 = i * grid.pitch_x, j * grid.pitch_z
    bx1, bz1 = bx0 + grid.pitch_x, bz0 + grid.pitch_z
    line = rw + sw  # building line from the street centre
    x0, x1, z0, z1 = bx0 + line, bx1 - line, bz0 + line, bz1 - line
    boxes: list[_Box] = []

    park = rng.random() < 0.15

    def place(a: float, b: float, side: int, tile: str, hedge_height: float) -> None:
        if park:
            setback, depth, h, t = 0.3, 1.2, hedge_height, "hedge"
            if rng.random() < 0.2:
                return  # an entrance
            b = min(b, a + 18.0) - 0.5
        else:
            setback = rng.uniform(0.0, 2.5) if rng.random() < 0.6 else 0.0
            # Boxes from opposite sides must not meet: coplanar faces would z-fight.
            room = ((z1 - z0) if side < 2 else (x1 - x0)) / 2 - setback - 0.5
            depth, h = min(rng.uniform(9.0, 18.0), room), rng.uniform(6.0, 28.0)
            t = tile if rng.random() < 0.5 else f"facade{rng.integers(TextureAtlas.FACADES)}"
        if side == 0:
            boxes.append(_Box(a, z0 + setback, b, z0 + setback + depth, h, t))
        elif side == 1:
            boxes.append(_Box(a, z1 - setback - depth, b, z1 - setback, h, t))
        elif side == 2:
            boxes.append(_Box(x0 + setback, a, x0 + setback + depth, b, h, t))
        else:
            boxes.append(_Box(x1 - setback - depth, a, x1 - setback, b, h, t))

    for side in range(4):
        hedge_height = rng.uniform(2.4, 3.0) if park else 0.0
        tile = "hedge" if park else f"facade{rng.integers(TextureAtlas.FACADES)}"
        # Sides along z start clear of the corner boxes of the sides along x (no shared planes).
        corner = 1.6 if park else 21.0
        pos, stop = (x0, x1) if side < 2 else (z0 + corner, z1 - corner)
        while stop - pos > 4.0:
            width = min(rng.uniform(8.0, 26.0), stop - pos)
            place(pos, pos + width, side, tile, hedge_height)
            pos += width + (rng.uniform(2.0, 8.0) if rng.random() < 0.3 else 0.0)

    # Street lights on the sidewalk and vans in the parking strip, along the block's four sides.
    for side in range(4):
        lo, hi = (bx0, bx1) if side < 2 else (bz0, bz1)
        fixed = [bz0, bz1, bx0, bx1][side]
        sign = 1.0 if side in (0, 2) else -1.0
        pos = lo + rw + 3.0 + rng.uniform(0, 10)
        while pos < hi - rw - 3.0:
            lat = fixed + sign * (rw + 0.6)
            half = rng.uniform(0.1, 0.15)
            h = rng.uniform(5.0, 8.0)
            if side < 2:
                boxes.append(_Box(pos - half, lat - half, pos + half, lat + half, h, "pole"))
            else:
                boxes.append(_Box(lat - half, pos - half, lat + half, pos + half, h, "pole"))
            pos += rng.uniform(18.0, 32.0)
        pos = lo + rw + 8.0 + rng.uniform(0, 10)
        while pos < hi - rw - 14.0:
            if rng.random() < 0.3:
                length, h = rng.uniform(4.8, 6.0), rng.uniform(2.3, 3.0)
                lat = fixed + sign * (rw - 1.2)
                if side < 2:
                    boxes.append(_Box(pos, lat - 1.0, pos + length, lat + 1.0, h, "van"))
                else:
                    boxes.append(_Box(lat - 1.0, pos, lat + 1.0, pos + length, h, "van"))
            pos += rng.uniform(7.0, 14.0)
    return boxes


def box_corners(box: _Box) -> np.ndarray:
    """(4, 2) corners of an axis-aligned box, ordered so each face's outward normal is to its right."""
    # Walking x0->x1 at z0 the right-hand side is -z: outward for the z0 face. Same all round.
    return np.array([(box.x0, box.z0), (box.x1, box.z0), (box.x1, box.z1), (box.x0, box.z1)], np.float64)


def walls_from_quads(
    rng: np.random.Generator,
    ground_y: Callable[[float, float], float],
    quads: Sequence[tuple[np.ndarray, float, str]],
    atlas: TextureAtlas,
) -> Walls:
    """Walls of boxes given as ((4, 2) corners, height in m, tile name), facades shaded by a random sun."""
    p0, p1, y_top, u0, v0, texel, two_sided = [], [], [], [], [], [], []
    sun = rng.uniform(0.0, 2 * np.pi)
    sun_xz = np.array([np.sin(sun), np.cos(sun)])
    for corners, height, tile_name in quads:
        centre = corners.mean(axis=0)
        top = float(ground_y(centre[0], centre[1])) - height
        for a, b in zip(corners, np.roll(corners, -1, axis=0)):
            normal = np.array([b[1] - a[1], a[0] - b[0]])  # outward, to the right of a -> b
            shaded = tile_name.startswith("facade") and normal @ sun_xz < 0
            tile = atlas.tiles[tile_name + SHADE_SUFFIX if shaded else tile_name]
            length = np.hypot(b[0] - a[0], b[1] - a[1])
            room = max(0.0, tile.width - length / tile.texel_m)
            p0.append(a)
            p1.append(b)
            y_top.append(top)
            u0.append(tile.x + rng.uniform(0.0, room))
            v0.append(tile.y)
            texel.append(tile.texel_m)
            two_sided.append(height < 4.0)
    return Walls(
        p0=np.asarray(p0, np.float64).reshape(-1, 2),
        p1=np.asarray(p1, np.float64).reshape(-1, 2),
        y_top=np.asarray(y_top, np.float64),
        u0=np.asarray(u0, np.float64),
        v0=np.asarray(v0, np.float64),
        texel_m=np.asarray(texel, np.float64),
        two_sided=np.asarray(two_sided, bool),
    )


def _build_city(
    rng: np.random.Generator, grid: StreetGrid, path_xz: np.ndarray, atlas: TextureAtlas
) -> Walls:
    tree = cKDTree(path_xz[::2])
    lo, hi = path_xz.min(axis=0) - VIEW_RANGE_M, path_xz.max(axis=0) + VIEW_RANGE_M
    boxes: list[_Box] = []
    half_diag = 0.5 * np.hypot(grid.pitch_x, grid.pitch_z)
    for i in range(int(np.floor(lo[0] / grid.pitch_x)), int(np.ceil(hi[0] / grid.pitch_x))):
        for j in range(int(np.floor(lo[1] / grid.pitch_z)), int(np.ceil(hi[1] / grid.pitch_z))):
            # Each block draws from its own stream so blocks do not shift when the route grows.
            block_rng = np.random.default_rng([int(rng.integers(2**32)), i & 0xFFFF, j & 0xFFFF])
            centre = ((i + 0.5) * grid.pitch_x, (j + 0.5) * grid.pitch_z)
            if tree.query(centre)[0] > VIEW_RANGE_M + half_diag:
                continue
            boxes.extend(_block_boxes(block_rng, grid, i, j))
    if boxes:
        lo_xz = np.array([[b.x0, b.z0] for b in boxes])
        hi_xz = np.array([[b.x1, b.z1] for b in boxes])
        centres, radii = (lo_xz + hi_xz) / 2, np.linalg.norm(hi_xz - lo_xz, axis=1) / 2 + CLEARANCE_M
        keep = []
        for box, near in zip(boxes, tree.query_ball_point(centres, radii)):
            if near:
                pts = tree.data[near]
                gap = np.maximum(np.maximum([box.x0, box.z0] - pts, pts - [box.x1, box.z1]), 0.0)
                if np.min(np.hypot(gap[:, 0], gap[:, 1])) < CLEARANCE_M:
                    continue  # the drive passes here: leave it open
            keep.append(box)
        boxes = keep
    return walls_from_quads(rng, grid.ground_y, [(box_corners(b), b.height, b.tile) for b in boxes], atlas)


@dataclass(frozen=True)
class Scene:
    """A sequence's world: street grid, walls, textures, and where the KITTI world frame sits."""

    grid: StreetGrid
    walls: Walls
    atlas: TextureAtlas
    T_scene_world: np.ndarray  # (4, 4) the world frame (camera 0's first pose) in scene coordinates
    terrain: Terrain | None = None  # local ground planes along a given path; None: the grid's plane
    sky_bgr: tuple[int, int, int] = SKY_BGR
    road: Road | None = None  # the ground texture follows this road's coordinates; None: the grid's

    def ground_plane(self, x: float, z: float) -> tuple[float, float, float]:
        """``(slope_x, slope_z, y0)`` of the ground plane ``y = slope_x x + slope_z z + y0`` under (x, z)."""
        if self.terrain is None:
            return self.grid.slope_x, self.grid.slope_z, 0.0
        return self.terrain.plane_at(x, z)


@dataclass(frozen=True)
class SyntheticSequence:
    """A scene and the camera-0 drive through it."""

    scene: Scene
    poses_world_cam: np.ndarray  # (N, 4, 4) camera 0
    times_s: np.ndarray
    speeds_mps: np.ndarray
    camera_height_m: float  # camera 0 over the road, what vo-run --camera-height should be told


def make_sequence(*, seed: int, sequence: str, frames: int) -> SyntheticSequence:
    """Build the drive and the city around it for one (seed, sequence name)."""
    route_rng, city_rng, texture_rng, _ = sequence_rngs(seed, sequence)
    drive = _drive(route_rng, frames)
    atlas = TextureAtlas(rng=texture_rng, grid=drive.grid)
    walls = _build_city(city_rng, drive.grid, drive.path_xz, atlas)
    scene = Scene(grid=drive.grid, walls=walls, atlas=atlas, T_scene_world=drive.T_scene_world)
    return SyntheticSequence(scene, drive.poses_world_cam, drive.times_s, drive.speeds_mps, CAMERA_HEIGHT_M)

"""Procedural textures (facades, ground, objects) packed into one mip-mapped atlas."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .route import GROUND_TEXEL_M, StreetGrid

# Texture resolution in metres per texel (the ground's, GROUND_TEXEL_M, sets the street pitches).
FACADE_TEXEL_M = 0.03
OBJECT_TEXEL_M = 0.02
MIP_LEVELS = 7
SHADE_SUFFIX = "_shade"
SHADE_GAIN = 0.68  # facades turned away from the sun
SKY_BGR = (232, 212, 196)


@dataclass(frozen=True)
class Tile:
    """A rectangle of the level-0 atlas and the size of one of its texels on the surface."""

    x: int
    y: int
    width: int
    height: int
    texel_m: float


def _noise(rng: np.random.Generator, h: int, w: int, octaves: Sequence[tuple[int, float]]) -> np.ndarray:
    """Multi-octave value noise, periodic over (h, w): each octave is (cell in texels, amplitude)."""
    out = np.zeros((h, w), np.float32)
    for cell, amp in octaves:
        gh, gw = max(1, h // cell), max(1, w // cell)
        grid = rng.standard_normal((gh, gw)).astype(np.float32)
        if cell == 1:
            out += amp * grid[:h, :w]
            continue
        # Wrap-padding before upsampling keeps the octave periodic over the tile.
        padded = np.pad(grid, 2, mode="wrap")
        up = cv2.resize(padded, ((gw + 4) * cell, (gh + 4) * cell), interpolation=cv2.INTER_CUBIC)
        out += amp * cv2.resize(up[2 * cell : (gh + 2) * cell, 2 * cell : (gw + 2) * cell], (w, h))
    return out


def _cell_random(rng: np.random.Generator, iy: np.ndarray, ix: np.ndarray, n: int = 97) -> np.ndarray:
    """A random value per integer cell (bricks, slabs, windows) from a small table."""
    return rng.random((n, n), dtype=np.float32)[iy % n, ix % n]


def _paint(lum: np.ndarray, material: np.ndarray, palette: Sequence[Sequence[float]]) -> np.ndarray:
    """(H, W) luminance times the BGR colour of each texel's material -> (H, W, 3) uint8."""
    colours = np.asarray(palette, np.float32)[material]  # (H, W, 3)
    return np.clip(colours * lum[..., None], 0, 255).astype(np.uint8)


def _facade_tile(rng: np.random.Generator, size: int) -> np.ndarray:
    coords = np.arange(size, dtype=np.float32) * FACADE_TEXEL_M
    ym, xm = coords[:, None], coords[None, :]  # metres below the top, metres along
    style = rng.integers(4)
    walls = [
        (150, 170, 190),
        (110, 125, 165),
        (175, 175, 170),
        (95, 110, 140),
        (160, 150, 135),
        (120, 140, 150),
    ]
    wall = np.asarray(walls[rng.integers(len(walls))]) * rng.uniform(0.8, 1.15)
    lum = 1.0 + _noise(rng, size, size, [(256, 0.08), (64, 0.06), (16, 0.05), (4, 0.05), (1, 0.05)])
    if style == 0:  # bricks with per-brick shade and mortar joints
        bh, bw = 0.09, 0.27
        row = np.floor(ym / bh).astype(np.int32)
        shifted = xm + (row % 2) * (bw / 2)
        lum *= 0.85 + 0.3 * _cell_random(rng, row, np.floor(shifted / bw).astype(np.int32))
        joint = ((ym % bh) < 0.02) | ((shifted % bw) < 0.02)
        lum = np.where(joint, 0.75 + 0.1 * lum, lum)
    elif style == 1:  # concrete panels
        ph, pw = rng.uniform(1.2, 1.8), rng.uniform(1.8, 3.2)
        row, col = np.floor(ym / ph).astype(np.int32), np.floor(xm / pw).astype(np.int32)
        lum *= 0.9 + 0.2 * _cell_random(rng, row, col)
        lum = np.where(((ym % ph) < 0.04) | ((xm % pw) < 0.04), lum * 0.6, lum)
    elif style == 2:  # plaster with horizontal bands
        lum *= 1.0 + 0.08 * np.sign(np.sin(ym * (2 * np.pi / rng.uniform(0.6, 1.4))))

    floor_h, spacing = rng.uniform(3.0, 3.6), rng.uniform(2.4, 4.0)
    win_w, win_h = rng.uniform(1.0, 0.7 * spacing), rng.uniform(1.3, 1.9)
    if style == 3:  # curtain wall: panes fill nearly the whole cell
        win_w, win_h = spacing - 0.15, floor_h - 0.3
    x_off, y_off = rng.uniform(0, spacing), rng.uniform(0.4, 1.0)
    cx, cy = (xm - x_off) % spacing, (ym - y_off) % floor_h
    x0, y0 = (spacing - win_w) / 2, 0.5
    in_x, in_y = (cx > x0) & (cx < x0 + win_w), (cy > y0) & (cy < y0 + win_h) & (ym > 0.6)
    frame_x = (cx > x0 - 0.08) & (cx < x0 + win_w + 0.08)
    frame_y = (cy > y0 - 0.08) & (cy < y0 + win_h + 0.12) & (ym > 0.6)
    inside = in_x & in_y
    variety = _cell_random(
        rng,
        np.floor((ym - y_off) / floor_h).astype(np.int32),
        np.floor((xm - x_off) / spacing).astype(np.int32),
    )
    # Materials: 0 wall, 1 frame, 2 glass, 3 lit window, 4 drawn curtain.
    material = np.where(frame_x & frame_y, 1, 0).astype(np.uint8)
    glass = np.where(
        variety > 0.9, 3, np.where((variety > 0.55) & (variety < 0.75) & (cy - y0 < 0.45 * win_h), 4, 2)
    )
    material = np.where(inside, glass, material).astype(np.uint8)
    reflect = (
        0.6 + 0.4 * variety + 0.25 * (cy - y0) / win_h + _noise(rng, size, size, [(32, 0.12), (2, 0.08)])
    )
    lum = np.where(inside, reflect * np.where(material == 4, 1.0, 0.6) + 0.1 * lum, lum)
    lum[: round(0.5 / FACADE_TEXEL_M)] *= 0.7  # a darker ledge along the roof line
    palette = [wall, 0.9 * np.array([215, 215, 210]), (120, 95, 80), (150, 210, 235), (180, 180, 185)]
    return _paint(lum.astype(np.float32), material, palette)


def _ground_tile(rng: np.random.Generator, grid: StreetGrid) -> np.ndarray:
    gw, gh = round(grid.pitch_x / GROUND_TEXEL_M), round(grid.pitch_z / GROUND_TEXEL_M)
    xm = np.arange(gw, dtype=np.float32)[None, :] * GROUND_TEXEL_M
    zm = np.arange(gh, dtype=np.float32)[:, None] * GROUND_TEXEL_M
    sx = np.where(xm < grid.pitch_x / 2, xm, xm - grid.pitch_x)  # signed offset from the street along z
    sz = np.where(zm < grid.pitch_z / 2, zm, zm - grid.pitch_z)
    ax, az = np.abs(sx), np.abs(sz)
    rw, sw = grid.road_half_width, grid.sidewalk_width
    road_z, road_x = ax < rw, az < rw
    road = road_z | road_x
    sidewalk = ~road & ((ax < rw + sw) | (az < rw + sw))

    grain = _noise(rng, gh, gw, [(128, 0.05), (32, 0.05), (8, 0.05), (2, 0.06), (1, 0.07)])
    speckle = (rng.random((gh, gw), dtype=np.float32) < 0.03) * rng.uniform(-0.25, 0.25, (gh, gw)).astype(
        np.float32
    )

    def markings(lat, along, a_lat, a_along):
        dashes = (a_lat < 0.07) & ((along % 9.0) < 3.0)
        edges = np.abs(a_lat - (rw - 0.45)) < 0.07
        zebra = (a_along > rw + 0.8) & (a_along < rw + 3.8) & ((lat % 1.0) < 0.5) & (a_lat < rw - 0.6)
        stop = (a_along > rw + 4.2) & (a_along < rw + 4.6) & (a_lat < rw - 0.6)
        return (dashes | edges | zebra | stop) & (a_along > rw)

    paint = (road_z & markings(sx, zm, ax, az)) | (road_x & markings(sz, xm, az, ax))
    worn = 0.75 + 0.25 * np.clip(1.0 + _noise(rng, gh, gw, [(16, 0.3), (2, 0.2)]), 0, 1)
    lum = np.where(paint, 0.85 * worn + 0.5 * grain, 0.36 + grain + speckle)

    slab = 0.5
    paving = 0.62 + 0.12 * _cell_random(
        rng, np.floor(zm / slab).astype(np.int32), np.floor(xm / slab).astype(np.int32)
    )
    paving = paving + 0.8 * grain
    paving = np.where(((xm % slab) < 0.03) | ((zm % slab) < 0.03), paving * 0.6, paving)
    curb = (np.minimum(np.abs(ax - rw), np.abs(az - rw)) < 0.15) & ~road
    paving = np.where(curb, 0.8 + grain, paving)
    lum = np.where(sidewalk, paving, np.where(road, lum, 0.5 + 2.0 * grain))
    material = np.where(road, 0, np.where(sidewalk, 1, 2)).astype(np.uint8)  # road, sidewalk, grass
    return _paint(lum.astype(np.float32), material, [(200, 200, 200), (185, 195, 200), (70, 150, 110)])


def open_ground_tile(rng: np.random.Generator, grid: StreetGrid) -> np.ndarray:
    """Asphalt with patches, seams and wear over one (pitch_z, pitch_x) period: no street grid.

    For worlds built around a given path, whose streets do not follow the tile's axes.
    """
    gw, gh = round(grid.pitch_x / GROUND_TEXEL_M), round(grid.pitch_z / GROUND_TEXEL_M)
    xm = np.arange(gw, dtype=np.float32)[None, :] * GROUND_TEXEL_M
    zm = np.arange(gh, dtype=np.float32)[:, None] * GROUND_TEXEL_M
    grain = _noise(rng, gh, gw, [(256, 0.06), (64, 0.05), (16, 0.05), (4, 0.05), (2, 0.06), (1, 0.07)])
    speckle = (rng.random((gh, gw), dtype=np.float32) < 0.04) * rng.uniform(-0.3, 0.3, (gh, gw)).astype(
        np.float32
    )
    # Repair patches: a few slabs of slightly different asphalt, and dark tar seams.
    patch = _noise(rng, gh, gw, [(512, 1.0), (128, 0.4)])
    lum = rng.uniform(0.3, 0.45) + grain + speckle + 0.05 * np.sign(patch) * (np.abs(patch) > 0.8)
    seams = np.abs(_noise(rng, gh, gw, [(128, 1.0), (32, 0.3)])) < 0.02
    lum = np.where(seams, lum * 0.55, lum)
    slab = rng.uniform(3.0, 6.0)
    joints = ((xm % slab) < 0.05) | ((zm % slab) < 0.05)
    lum = np.where(joints & (rng.random() < 0.5), lum * 0.8, lum)
    tone = np.asarray([(200, 200, 200), (185, 195, 205), (195, 200, 190)][rng.integers(3)], np.float32)
    return _paint(lum.astype(np.float32), np.zeros((gh, gw), np.uint8), [tone * rng.uniform(0.85, 1.15)])


def _object_tile(rng: np.random.Generator, kind: str, w: int, h: int) -> np.ndarray:
    ym = np.arange(h, dtype=np.float32)[:, None] * OBJECT_TEXEL_M
    xm = np.arange(w, dtype=np.float32)[None, :] * OBJECT_TEXEL_M
    zero = np.zeros((h, w), np.uint8)
    if kind == "pole":
        lum = 0.55 + _noise(rng, h, w, [(64, 0.05), (8, 0.06), (1, 0.05)]) + 0.1 * np.sin(xm * 40.0)
        return _paint(lum, zero, [(170, 175, 180)])
    if kind == "hedge":
        lum = 0.55 + _noise(rng, h, w, [(32, 0.12), (8, 0.15), (2, 0.15), (1, 0.1)])
        return _paint(lum, zero, [(60, 150, 90)])
    lum = 0.9 + _noise(rng, h, w, [(64, 0.05), (8, 0.04), (1, 0.04)])
    lum = np.where((xm % rng.uniform(0.8, 1.6)) < 0.03, lum * 0.6, lum)
    windows = (ym > 0.3) & (ym < 0.9) & ((xm % 2.5) > 0.3)
    lum = np.where(windows, 0.3 + 0.3 * lum, lum)
    return _paint(lum.astype(np.float32), windows.astype(np.uint8), [(205, 200, 190), (110, 90, 80)])


class TextureAtlas:
    """Every texture in one mip-mapped image, so a single cv2.remap shades the whole frame."""

    PAD = 16
    FACADES = 6
    FACADE_SIZE = 1024

    def __init__(
        self,
        *,
        rng: np.random.Generator,
        grid: StreetGrid,
        ground: np.ndarray | None = None,
        shade_gain: float = SHADE_GAIN,
        facade_tint_bgr: tuple[float, float, float] = (1.0, 1.0, 1.0),
    ) -> None:
        """``ground``: a (pitch_z, pitch_x) BGR tile in ground texels instead of the grid's streets."""
        pad, fs = self.PAD, self.FACADE_SIZE
        ground = _ground_tile(rng, grid) if ground is None else ground
        gh, gw = ground.shape[:2]
        self.tiles: dict[str, Tile] = {"ground": Tile(pad, pad, gw, gh, GROUND_TEXEL_M)}
        fx0 = gw + 2 * pad
        # Each facade twice: sunlit (row 0) and in shade (row 1), chosen per face by its normal.
        for k in range(self.FACADES):
            x = fx0 + k * (fs + 2 * pad) + pad
            self.tiles[f"facade{k}"] = Tile(x, pad, fs, fs, FACADE_TEXEL_M)
            self.tiles[f"facade{k}{SHADE_SUFFIX}"] = Tile(x, fs + 3 * pad, fs, fs, FACADE_TEXEL_M)
        oy = max(2 * (fs + 2 * pad), gh + 2 * pad) + pad
        fx0 = pad  # objects go below the ground tile
        self.tiles["pole"] = Tile(fx0 + pad, oy, 256, 512, OBJECT_TEXEL_M)
        self.tiles["van"] = Tile(fx0 + 256 + 3 * pad, oy, 512, 256, OBJECT_TEXEL_M)
        self.tiles["hedge"] = Tile(fx0 + 768 + 5 * pad, oy, 1024, 256, OBJECT_TEXEL_M)
        align = 2 ** (MIP_LEVELS - 1)
        width = -(-(gw + 2 * pad + self.FACADES * (fs + 2 * pad)) // align) * align
        height = -(-max(gh + 2 * pad, oy + 512 + pad) // align) * align
        level0 = np.full((height, width, 3), 128, np.uint8)

        def place(tile: Tile, img: np.ndarray, mode: str) -> None:
            # Padding repeats the tile's edge (or wraps it, for the periodic ground) so bilinear
            # taps and coarse mips at a tile's border see the tile, not its neighbour.
            padded = np.pad(img, ((pad, pad), (pad, pad), (0, 0)), mode=mode)
            level0[tile.y - pad : tile.y + tile.height + pad, tile.x - pad : tile.x + tile.width + pad] = (
                padded
            )

        place(self.tiles["ground"], ground, "wrap")
        for k in range(self.FACADES):
            lit = _facade_tile(rng, fs)
            if facade_tint_bgr != (1.0, 1.0, 1.0):
                lit = np.clip(lit * np.asarray(facade_tint_bgr, np.float32), 0, 255).astype(np.uint8)
            place(self.tiles[f"facade{k}"], lit, "edge")
            place(self.tiles[f"facade{k}{SHADE_SUFFIX}"], (lit * shade_gain).astype(np.uint8), "edge")
        for kind in ("pole", "van", "hedge"):
            tile = self.tiles[kind]
            place(tile, _object_tile(rng, kind, tile.width, tile.height), "edge")

        # Mip levels sit to the right of level 0, stacked downwards (the classic mipmap layout).
        self.level0_size = (width, height)
        self.image = np.zeros((height, width + width // 2, 3), np.uint8)
        self.image[:, :width] = level0
        self.scale_lut = np.zeros((1, 256), np.float32)
        self.offset_x_lut = np.zeros((1, 256), np.float32)
        self.offset_y_lut = np.zeros((1, 256), np.float32)
        level = level0
        for lvl in range(MIP_LEVELS):
            s = 2.0**-lvl
            ox = 0 if lvl == 0 else width
            oy = 0 if lvl == 0 else round(height * (1 - 2.0 ** (1 - lvl)))
            if lvl:
                level = cv2.pyrDown(level)
                self.image[oy : oy + level.shape[0], ox : ox + level.shape[1]] = level
            # Level-l texel centres: x_l = (x_0 + 0.5) * 2^-l - 0.5, shifted to the level's place.
            self.scale_lut[0, lvl:] = s
            self.offset_x_lut[0, lvl:] = 0.5 * s - 0.5 + ox
            self.offset_y_lut[0, lvl:] = 0.5 * s - 0.5 + oy


def mip_level(footprint: np.ndarray) -> np.ndarray:
    """uint8 mip level floor(log2(texels per pixel)), clipped to the atlas' levels."""
    # The float32 exponent field is floor(log2(x)) + 127: no log needed.
    exponent = (np.ascontiguousarray(footprint, np.float32).view(np.int32) >> 23) - 127
    return np.clip(exponent, 0, MIP_LEVELS - 1).astype(np.uint8)

"""Synthetic KITTI-format driving sequences: a procedural city, a driven path, exact depth and flow.

The world is a Manhattan street grid on a gently sloping ground plane: roads with lane markings,
sidewalks, building boxes set back along every block, street lights, hedges and parked vans. A
sequence's route is planned on that grid first (straights, smooth 90-degree turns, stops at
intersections) and the city is then built around it, dropping anything within reach of the path,
so the camera never passes through geometry.

Rendering is vectorised ray casting against analytic surfaces. Every object is a vertical quad
(a face of an axis-aligned box) and the ground is one plane, so the horizontal direction of a ray
alone decides which faces it can meet and in which order. Each frame the faces are binned into
thin slices of horizontal direction (a quarter pixel wide), each slice keeps the faces a ray can
see over the nearer ones, and each pixel then takes its face from its slice and intersects that
plane exactly. Depth is therefore exact per pixel, and ground-truth flow follows from depth, the
relative pose and the intrinsics. Textures live in one mip-mapped atlas sampled by one
``cv2.remap``. Only numpy, scipy and OpenCV are used.

Dataset layout written by :func:`generate_dataset` (the KITTI odometry layout)::

    OUT/sequences/XX/image_0/NNNNNN.png   # camera 0, gray
    OUT/sequences/XX/image_2/NNNNNN.png   # camera 2, colour (BGR PNG), rendered from its own centre
    OUT/sequences/XX/calib.txt            # P0..P3, KITTI format, intrinsics scaled to the image size
    OUT/sequences/XX/times.txt            # 10 Hz timestamps
    OUT/poses/XX.txt                      # camera-0 poses T_world_cam (world = first camera-0 frame)
    OUT/sequences/XX/flow_0/NNNNNN.npy    # --flow: (2, H, W) float32 [dx, dy] camera-0 flow from
                                          #   frame N to N+1, NaN where no valid flow (sky, leaves
                                          #   the image, occluded in frame N+1)
    OUT/videos/XX.mp4                     # --video: camera 2 at 10 fps, 'mp4v'; width and height
                                          #   rounded down to even numbers, as the codec needs
"""

from __future__ import annotations

import re
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree

from ..core.camera import KITTI_INTRINSICS, CameraIntrinsics
from ..core.errors import DeepVOError, InputError
from ..core.geometry import euler_to_matrix, invert
from ..core.poses_io import write_kitti_poses

FRAME_RATE_HZ = 10.0
CAMERA_HEIGHT_M = 1.65
SKY_BGR = (232, 212, 196)

# Geometry and rendering constants.
VIEW_RANGE_M = 160.0  # faces farther than this are not drawn
BINS_PER_PIXEL = 4  # slices of horizontal ray direction per pixel column
MAX_LAYERS = 4  # faces per slice a ray may see over the nearer ones
NEAR_M = 0.05
PATH_STEP_M = 0.1
CLEARANCE_M = 1.8  # nothing stands closer than this to the driven centreline

# Texture resolution in metres per texel.
GROUND_TEXEL_M = 0.04
FACADE_TEXEL_M = 0.03
OBJECT_TEXEL_M = 0.02
MIP_LEVELS = 7
SHADE_SUFFIX = "_shade"
SHADE_GAIN = 0.68  # facades turned away from the sun


# The fourth columns of KITTI odometry sequence 00's rectified P1..P3 and the K they were made with:
# they give each camera's centre in camera 0's frame (a 0.54 m stereo baseline, colour cameras
# about 6 cm left of their gray twins).
_KITTI_00_K = np.array([[718.856, 0.0, 607.1928], [0.0, 718.856, 185.2157], [0.0, 0.0, 1.0]])
_KITTI_00_P_COLUMN4 = {
    0: (0.0, 0.0, 0.0),
    1: (-386.1448, 0.0, 0.0),
    2: (45.38225, -0.1130887, 0.003779761),
    3: (-337.2877, 2.369057, 0.004915215),
}


def camera_offset_cam0(camera: int) -> np.ndarray:
    """``T_cam0_camk``: where KITTI camera ``camera`` sits in camera 0's frame (same rotation)."""
    T = np.eye(4)
    T[:3, 3] = -np.linalg.solve(_KITTI_00_K, np.asarray(_KITTI_00_P_COLUMN4[camera]))
    return T


def projection_matrices(intrinsics: CameraIntrinsics) -> dict[str, np.ndarray]:
    """Rectified (3, 4) projection matrices P0..P3 ``K [I | -c_k]`` for this image size."""
    out = {}
    for camera in range(4):
        P = np.zeros((3, 4))
        P[:, :3] = intrinsics.K
        P[:, 3] = intrinsics.K @ -camera_offset_cam0(camera)[:3, 3]
        out[f"P{camera}"] = P
    return out


def format_calib(intrinsics: CameraIntrinsics) -> str:
    """``calib.txt`` text in KITTI's format: one ``Pk: 12 numbers`` line per camera."""
    rows = projection_matrices(intrinsics)
    return "".join(
        f"{name}: " + " ".join(f"{v:.12e}" for v in P.reshape(-1)) + "\n" for name, P in rows.items()
    )


# --------------------------------------------------------------------------------------------
# Street grid and route
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StreetGrid:
    """A Manhattan grid: streets along z at x = i * pitch_x, streets along x at z = j * pitch_z."""

    pitch_x: float
    pitch_z: float
    road_half_width: float  # street centre line to curb
    sidewalk_width: float
    lane_offset: float  # the car drives this far right of the centre line
    slope_x: float  # ground y (down) per metre of x
    slope_z: float

    def ground_y(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Scene y (down) of the ground below (x, z)."""
        return self.slope_x * np.asarray(x) + self.slope_z * np.asarray(z)


def _draw_grid(rng: np.random.Generator) -> StreetGrid:
    # Pitches are whole multiples of 64 ground texels so the ground tile (and its mips) tile exactly.
    tile_m = 64 * GROUND_TEXEL_M
    slope = rng.uniform(0.0, 0.015)
    slope_dir = rng.uniform(0.0, 2 * np.pi)
    return StreetGrid(
        pitch_x=tile_m * int(rng.integers(25, 38)),
        pitch_z=tile_m * int(rng.integers(25, 38)),
        road_half_width=float(rng.uniform(7.5, 9.5)),
        sidewalk_width=float(rng.uniform(3.0, 4.5)),
        lane_offset=float(rng.uniform(1.6, 2.0)),
        slope_x=slope * np.cos(slope_dir),
        slope_z=slope * np.sin(slope_dir),
    )


_TURN_RAMP = 0.35  # fraction of a turn spent ramping curvature up (and again down)


def _unit_turn(n: int = 4000) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A 90-degree right turn of unit length: node params, heading, forward and rightward offsets."""
    sigma = (np.arange(n) + 0.5) / n
    ramp = np.clip(np.minimum(sigma, 1.0 - sigma) / _TURN_RAMP, 0.0, 1.0)
    # Curvature ramps with a smoothstep so the yaw rate (and its change) stays continuous.
    kappa = ramp * ramp * (3.0 - 2.0 * ramp)
    heading = np.concatenate([[0.0], np.cumsum(kappa)])
    heading *= (np.pi / 2) / heading[-1]
    mid = 0.5 * (heading[1:] + heading[:-1])
    forward = np.concatenate([[0.0], np.cumsum(np.cos(mid)) / n])
    right = np.concatenate([[0.0], np.cumsum(np.sin(mid)) / n])
    return np.linspace(0.0, 1.0, n + 1), heading, forward, right


_UNIT_TURN = _unit_turn()
_UNIT_TURN_SIZE = float(_UNIT_TURN[2][-1])  # forward (= rightward) displacement per metre of turn
_UNIT_TURN_PEAK_CURVATURE = (np.pi / 2) / (1.0 - _TURN_RAMP)  # per metre of turn: divide by length
_DIRECTIONS = np.array([[0.0, 1.0], [1.0, 0.0], [0.0, -1.0], [-1.0, 0.0]])  # (x, z) headings, right turns +1


@dataclass(frozen=True)
class Route:
    """A planned drive on the grid: dense centreline samples with headings and speed limits."""

    xz: np.ndarray  # (M, 2) centreline positions, PATH_STEP_M apart
    heading: np.ndarray  # (M,) yaw in radians, forward = (sin, cos) in (x, z)
    speed_limit: np.ndarray  # (M,) m/s; 0 marks a stop
    dwell_s: np.ndarray  # (M,) standstill time at each stop sample (0 elsewhere)


def _plan_route(rng: np.random.Generator, grid: StreetGrid, length_m: float) -> Route:
    rw, lane = grid.road_half_width, grid.lane_offset
    d = 0
    pos = np.array([lane, rng.uniform(rw + 5.0, grid.pitch_z - rw - 25.0)])
    psi = 0.0
    xs, hs, lims = [pos[None]], [np.array([psi])], [np.array([0.0])]
    stops: list[tuple[int, float]] = []
    n_samples = 1
    cruise = rng.uniform(7.0, 14.5)
    lims[0][0] = cruise

    def straight(dist: float, limit: float) -> None:
        nonlocal pos, n_samples
        h = _DIRECTIONS[d]
        n = max(1, round(dist / PATH_STEP_M))
        pts = pos + np.outer(np.arange(1, n + 1) * (dist / n), h)
        xs.append(pts)
        hs.append(np.full(n, psi))
        lims.append(np.full(n, limit))
        pos = pts[-1]
        n_samples += n

    def turn(size_m: float, side: int) -> None:
        nonlocal pos, psi, d, n_samples
        h, right = _DIRECTIONS[d], np.array([_DIRECTIONS[d][1], -_DIRECTIONS[d][0]])
        length = size_m / _UNIT_TURN_SIZE
        n = max(2, round(length / PATH_STEP_M))
        node, heading, fwd, rgt = _UNIT_TURN
        sigma = np.arange(1, n + 1) / n
        f = np.interp(sigma, node, fwd) * length
        r = np.interp(sigma, node, rgt) * length
        th = np.interp(sigma, node, heading)
        pts = pos + np.outer(f, h) + side * np.outer(r, right)
        v_turn = min(rng.uniform(4.5, 7.0), np.sqrt(2.5 / (_UNIT_TURN_PEAK_CURVATURE / length)))
        xs.append(pts)
        hs.append(psi + side * th)
        lims.append(np.full(n, v_turn))
        pos = pts[-1]
        psi = psi + side * np.pi / 2
        d = (d + side) % 4
        n_samples += n

    travelled = 0.0
    since_turn = since_stop = 0  # intersections crossed without one
    while travelled < length_m:
        h = _DIRECTIONS[d]
        pitch_along = grid.pitch_z if d % 2 == 0 else grid.pitch_x
        along = float(pos @ h)
        centre = np.ceil((along + rw + 10.0) / pitch_along) * pitch_along
        # Random choices, but never more than two straight crossings or three without a stop.
        if rng.random() < 0.35 or since_stop >= 3:
            to_stop = centre - rw - 3.0 - along
            straight(to_stop, cruise)
            stops.append((n_samples - 1, rng.uniform(2.0, 6.0)))
            along = float(pos @ h)
            since_stop = 0
        else:
            since_stop += 1
        action = rng.choice(3, p=[0.5, 0.25, 0.25]) if since_turn < 2 else rng.choice([1, 2])
        since_turn = since_turn + 1 if action == 0 else 0
        if action == 0:
            straight(centre + rw + 2.0 - along, cruise)
        else:
            # A 90-degree turn moves the car `size` forward and `size` sideways: start it where that
            # lands the car in the right-hand lane of the crossing street.
            side = 1 if action == 1 else -1
            size = rw - lane - 0.3 if side == 1 else rw + lane - 1.0
            start = centre - lane - size if side == 1 else centre + lane - size
            straight(start - along, cruise)
            turn(size, side)
        cruise = rng.uniform(7.0, 14.5)
        travelled = n_samples * PATH_STEP_M

    xz = np.concatenate(xs)
    limit = np.concatenate(lims)
    dwell = np.zeros(len(xz))
    for index, seconds in stops:
        limit[index] = 0.0
        dwell[index] = seconds
    if rng.random() < 0.4:  # some sequences start from standstill
        limit[0] = 0.0
        dwell[0] = rng.uniform(0.5, 2.0)
    return Route(xz=xz, heading=np.concatenate(hs), speed_limit=limit, dwell_s=dwell)


def _speed_profile(route: Route, *, accel: float, decel: float) -> np.ndarray:
    """Fastest speeds under the limits with bounded acceleration and braking (m/s per sample)."""
    step = np.linalg.norm(np.diff(route.xz, axis=0), axis=1)
    v = route.speed_limit.copy()
    for i in range(1, len(v)):
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * accel * step[i - 1]))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * decel * step[i]))
    return v


def _smooth_noise(rng: np.random.Generator, t: np.ndarray, amplitude: float, freqs_hz: tuple) -> np.ndarray:
    """A smooth random signal: a few sinusoids of random frequency and phase, std about ``amplitude``."""
    out = np.zeros_like(t)
    n = 4
    for f in rng.uniform(*freqs_hz, size=n):
        out += np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return out * amplitude * np.sqrt(2.0 / n)


@dataclass(frozen=True)
class Drive:
    """A driven camera-0 trajectory in the scene frame plus the path the city keeps clear of."""

    grid: StreetGrid
    T_scene_cam: np.ndarray  # (N, 4, 4) camera 0, scene frame (y down, gravity-aligned)
    times_s: np.ndarray  # (N,)
    speeds_mps: np.ndarray  # (N,)
    path_xz: np.ndarray  # (M, 2) the stretch of centreline driven, densely sampled

    @property
    def T_scene_world(self) -> np.ndarray:
        """The world frame is camera 0's first pose, as in KITTI."""
        return self.T_scene_cam[0]

    @property
    def poses_world_cam(self) -> np.ndarray:
        """(N, 4, 4) camera-0 poses ``T_world_cam``; the first is the identity."""
        poses = invert(self.T_scene_world) @ self.T_scene_cam
        poses[0] = np.eye(4)
        return poses


def _drive(rng: np.random.Generator, frames: int) -> Drive:
    grid = _draw_grid(rng)
    duration = (frames - 1) / FRAME_RATE_HZ
    route = _plan_route(rng, grid, length_m=duration * 14.5 + 40.0)
    v = _speed_profile(route, accel=rng.uniform(1.5, 2.5), decel=3.0)
    step = np.linalg.norm(np.diff(route.xz, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(step)])
    mean_v = np.maximum(0.5 * (v[1:] + v[:-1]), 1e-3)
    t_arrive = np.concatenate([[0.0], np.cumsum(step / mean_v)]) + np.cumsum(
        np.concatenate([[0.0], route.dwell_s[:-1]])
    )
    # Each stop is a standstill: the path position holds from arrival until arrival + dwell.
    t_knots = np.stack([t_arrive, t_arrive + route.dwell_s], axis=1).reshape(-1)
    s_knots = np.repeat(s, 2)
    # Before the first frame the car was already moving at its initial speed (or standing).
    t_knots = np.concatenate([[-10.0], t_knots])
    s_knots = np.concatenate([[-10.0 * v[0]], s_knots])
    times = np.arange(frames) / FRAME_RATE_HZ
    # Smoothing position in time removes the jumps in acceleration (and pitch) of the bang-bang
    # profile; a truncated kernel keeps standstills exactly still in their middle.
    pad = 1.0
    t_fine = np.arange(-pad, duration + pad + 1e-9, 0.02)
    s_fine = gaussian_filter1d(np.interp(t_fine, t_knots, s_knots), sigma=15.0, truncate=3.0, mode="nearest")
    s_frames = np.interp(times, t_fine, s_fine)
    speeds = np.gradient(s_frames, 1.0 / FRAME_RATE_HZ) if frames > 1 else np.zeros(1)
    accel = np.gradient(speeds, 1.0 / FRAME_RATE_HZ) if frames > 2 else np.zeros(frames)

    heading = np.unwrap(route.heading)
    curvature = np.gradient(heading, s)
    x = np.interp(s_frames, s, route.xz[:, 0])
    z = np.interp(s_frames, s, route.xz[:, 1])
    psi = np.interp(s_frames, s, heading)
    kappa = np.interp(s_frames, s, curvature)

    forward = np.stack([np.sin(psi), np.cos(psi)], axis=1)
    right = np.stack([np.cos(psi), -np.sin(psi)], axis=1)
    slope = np.array([grid.slope_x, grid.slope_z])
    # Nose up on climbs, nose down when braking, leaning out of turns, plus a little road vibration.
    pitch = -np.arctan(forward @ slope) + 0.004 * accel + _smooth_noise(rng, times, 0.0015, (0.3, 1.5))
    roll = (
        np.arctan(right @ slope) - 0.004 * speeds**2 * kappa + _smooth_noise(rng, times, 0.0015, (0.3, 1.5))
    )
    y = grid.ground_y(x, z) - CAMERA_HEIGHT_M + _smooth_noise(rng, times, 0.004, (1.0, 3.0))
    yaw = psi + _smooth_noise(rng, times, 0.0005, (0.2, 1.0))

    T = np.zeros((frames, 4, 4))
    T[:, :3, :3] = euler_to_matrix(np.stack([yaw, pitch, roll], axis=1))
    T[:, :3, 3] = np.stack([x, y, z], axis=1)
    T[:, 3, 3] = 1.0
    driven = s <= s_frames[-1] + VIEW_RANGE_M
    return Drive(grid=grid, T_scene_cam=T, times_s=times, speeds_mps=speeds, path_xz=route.xz[driven])


def _sequence_rngs(seed: int, sequence: str) -> tuple[np.random.Generator, ...]:
    """Independent generators (route, city, textures) seeded by the seed and the sequence name."""
    root = np.random.SeedSequence([int(seed), *sequence.encode()])
    return tuple(np.random.default_rng(child) for child in root.spawn(3))


def make_drive(*, seed: int, sequence: str, frames: int) -> Drive:
    """The drive of a sequence: the same one :func:`make_sequence` builds its city around."""
    route_rng, _, _ = _sequence_rngs(seed, sequence)
    return _drive(route_rng, frames)


def make_trajectory(*, seed: int, sequence: str, frames: int) -> np.ndarray:
    """(N, 4, 4) camera-0 poses ``T_world_cam`` of a sequence's drive (the first is the identity)."""
    return make_drive(seed=seed, sequence=sequence, frames=frames).poses_world_cam


# --------------------------------------------------------------------------------------------
# Textures
# --------------------------------------------------------------------------------------------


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

    def __init__(self, *, rng: np.random.Generator, grid: StreetGrid) -> None:
        pad, fs = self.PAD, self.FACADE_SIZE
        ground = _ground_tile(rng, grid)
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
            place(self.tiles[f"facade{k}"], lit, "edge")
            place(self.tiles[f"facade{k}{SHADE_SUFFIX}"], (lit * SHADE_GAIN).astype(np.uint8), "edge")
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


# --------------------------------------------------------------------------------------------
# City
# --------------------------------------------------------------------------------------------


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


def _walls_from_boxes(
    rng: np.random.Generator, grid: StreetGrid, boxes: list[_Box], atlas: TextureAtlas
) -> Walls:
    p0, p1, y_top, u0, v0, texel, two_sided = [], [], [], [], [], [], []
    sun = rng.uniform(0.0, 2 * np.pi)
    sun_xz = np.array([np.sin(sun), np.cos(sun)])
    for box in boxes:
        top = float(grid.ground_y((box.x0 + box.x1) / 2, (box.z0 + box.z1) / 2)) - box.height
        # Corners ordered so each face's outward normal is to the right of its direction.
        corners = [(box.x0, box.z0), (box.x1, box.z0), (box.x1, box.z1), (box.x0, box.z1)]
        faces = [
            (corners[0], corners[1]),
            (corners[1], corners[2]),
            (corners[2], corners[3]),
            (corners[3], corners[0]),
        ]
        # Walking x0->x1 at z0 the right-hand side is -z: outward for the z0 face. Same all round.
        for a, b in faces:
            normal = np.array([b[1] - a[1], a[0] - b[0]])  # outward, to the right of a -> b
            shaded = box.tile.startswith("facade") and normal @ sun_xz < 0
            tile = atlas.tiles[box.tile + SHADE_SUFFIX if shaded else box.tile]
            length = np.hypot(b[0] - a[0], b[1] - a[1])
            room = max(0.0, tile.width - length / tile.texel_m)
            p0.append(a)
            p1.append(b)
            y_top.append(top)
            u0.append(tile.x + rng.uniform(0.0, room))
            v0.append(tile.y)
            texel.append(tile.texel_m)
            two_sided.append(box.height < 4.0)
    return Walls(
        p0=np.asarray(p0, np.float64).reshape(-1, 2),
        p1=np.asarray(p1, np.float64).reshape(-1, 2),
        y_top=np.asarray(y_top),
        u0=np.asarray(u0),
        v0=np.asarray(v0, np.float64),
        texel_m=np.asarray(texel),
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
    return _walls_from_boxes(rng, grid, boxes, atlas)


@dataclass(frozen=True)
class Scene:
    """A sequence's world: street grid, walls, textures, and where the KITTI world frame sits."""

    grid: StreetGrid
    walls: Walls
    atlas: TextureAtlas
    T_scene_world: np.ndarray  # (4, 4) the world frame (camera 0's first pose) in scene coordinates


@dataclass(frozen=True)
class SyntheticSequence:
    """A scene and the camera-0 drive through it."""

    scene: Scene
    poses_world_cam: np.ndarray  # (N, 4, 4) camera 0
    times_s: np.ndarray
    speeds_mps: np.ndarray


def make_sequence(*, seed: int, sequence: str, frames: int) -> SyntheticSequence:
    """Build the drive and the city around it for one (seed, sequence name)."""
    route_rng, city_rng, texture_rng = _sequence_rngs(seed, sequence)
    drive = _drive(route_rng, frames)
    atlas = TextureAtlas(rng=texture_rng, grid=drive.grid)
    walls = _build_city(city_rng, drive.grid, drive.path_xz, atlas)
    scene = Scene(grid=drive.grid, walls=walls, atlas=atlas, T_scene_world=drive.T_scene_world)
    return SyntheticSequence(scene, drive.poses_world_cam, drive.times_s, drive.speeds_mps)


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------


class Renderer:
    """Ray-casts a scene for one camera: a BGR image and exact per-pixel depth (inf for sky).

    ``render`` takes the pose of the camera drawn, in the world frame (camera 0's first pose):
    camera k of the rig at camera-0 pose ``T`` is ``T @ camera_offset_cam0(k)``.
    """

    def __init__(self, *, scene: Scene, intrinsics: CameraIntrinsics) -> None:
        self.scene = scene
        self.intrinsics = intrinsics
        k = intrinsics
        self._xn = (np.arange(k.width) - k.cx) / k.fx  # (W,) normalised image x of each column
        self._yn = (np.arange(k.height) - k.cy) / k.fy  # (H,)
        self._zeros = np.zeros((k.height, k.width), np.float32)
        atlas, ground = scene.atlas, scene.atlas.tiles["ground"]
        # Ground position in tile periods -> atlas coordinates at each mip level, looked up by level.
        self._ground_u_scale = atlas.scale_lut * ground.width
        self._ground_v_scale = atlas.scale_lut * ground.height
        self._ground_u_offset = ground.x * atlas.scale_lut + atlas.offset_x_lut
        self._ground_v_offset = ground.y * atlas.scale_lut + atlas.offset_y_lut

    def _affine(self, c: np.ndarray, rows: slice = slice(None)) -> np.ndarray:
        """(H, W) float32 image of c0 * xn + c1 * yn + c2 over pixels (the rows selected)."""
        row = (c[0] * self._xn + c[2]).astype(np.float32)
        col = (c[1] * self._yn[rows]).astype(np.float32)
        return np.add(col[:, None], row[None, :])

    def render(self, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Render the camera at ``T_world_cam``: ((H, W, 3) uint8 BGR, (H, W) float32 depth in m)."""
        scene, k = self.scene, self.intrinsics
        T = scene.T_scene_world @ np.asarray(T_world_cam, np.float64)
        R, o = T[:3, :3], T[:3, 3]
        # Ray d = R K^-1 [u, v, 1] has camera z = 1, so the ray parameter of a hit is its depth.
        # Its components are affine over pixels; c_* hold their coefficients over (xn, yn, 1).
        # Walls are handled in the camera's heading frame: f forward and l right, both horizontal.
        psi = np.arctan2(R[0, 2], R[2, 2])
        h, r = np.array([np.sin(psi), np.cos(psi)]), np.array([np.cos(psi), -np.sin(psi)])
        c_l = r[0] * R[0] + r[1] * R[2]
        c_f = h[0] * R[0] + h[1] * R[2]
        corners = np.array([[x, y, 1.0] for x in self._xn[[0, -1]] for y in self._yn[[0, -1]]])
        q_corner = (corners @ c_l) / (corners @ c_f)  # q = d_l / d_f: the ray's horizontal direction
        dq = 1.0 / (k.fx * BINS_PER_PIXEL)
        q_min = q_corner.min() - 2 * dq
        n_slices = int(np.ceil((q_corner.max() + 2 * dq - q_min) / dq)) + 1
        neg_mu, coef, vert = self._slice_tables(o, h, r, q_min, dq, n_slices)

        d_f = self._affine(c_f)
        sigma = self._affine((c_l - q_min * c_f) / dq) / d_f  # slice coordinate (q - q_min) / dq
        ry = self._affine(R[1]) / d_f  # metres down per metre forward
        nmu = cv2.remap(neg_mu, sigma, self._zeros, cv2.INTER_NEAREST)  # (H, W, 4)
        # The ray sees the first face of its slice whose top it passes under.
        layer = np.add(
            np.add(nmu[..., 0] >= ry, nmu[..., 1] >= ry, dtype=np.uint8),
            np.add(nmu[..., 2] >= ry, nmu[..., 3] >= ry, dtype=np.uint8),
            dtype=np.float32,
        )
        coef_px = cv2.remap(coef, sigma, layer, cv2.INTER_NEAREST)  # (H, W, 4)
        vert_px = cv2.remap(vert, sigma, layer, cv2.INTER_NEAREST)  # (H, W, 2)
        inv_s = coef_px[..., 0] * sigma + coef_px[..., 1]  # 1 / forward distance of the hit; 0: sky
        s_wall = 1.0 / np.maximum(inv_s, 1e-9)
        map_x = (coef_px[..., 2] * sigma + coef_px[..., 3]) * s_wall
        map_y = vert_px[..., 0] * (ry * s_wall) + vert_px[..., 1]
        inv_depth = inv_s * d_f

        grid = scene.grid
        height = float(grid.ground_y(o[0], o[2]) - o[1])
        c_g = (R[1] - grid.slope_x * R[0] - grid.slope_z * R[2]) / height  # ground 1/depth, affine
        first = self._first_ground_row(c_g)
        if first < k.height:
            rows = slice(first, None)
            inv_g = self._affine(c_g, rows)
            t_g = 1.0 / np.maximum(inv_g, 1e-4)
            # Ground hit in periods of the ground tile, which repeats once per block.
            gx = self._affine(R[0] / grid.pitch_x, rows) * t_g + (o[0] / grid.pitch_x) % 1.0
            gz = self._affine(R[2] / grid.pitch_z, rows) * t_g + (o[2] / grid.pitch_z) % 1.0
            gx -= np.floor(gx)
            gz -= np.floor(gz)
            # Texels per pixel: t / f across the view, growing with t^2 along it at grazing angles.
            # The mip level is taken per row, at the centre column: depth varies little along a
            # row at small roll, and it saves per-pixel work.
            t_row = 1.0 / np.maximum(c_g[0] * self._xn[k.width // 2] + c_g[1] * self._yn[rows] + c_g[2], 1e-4)
            level = _mip_level(t_row * (1.0 + t_row * abs(c_g[1])) / (k.fy * GROUND_TEXEL_M))[:, None]
            u_g = gx * self._ground_u_scale[0, level] + self._ground_u_offset[0, level]
            v_g = gz * self._ground_v_scale[0, level] + self._ground_v_offset[0, level]
            ground = (inv_g > inv_depth[rows]).astype(np.float32)
            for dst, src in ((map_x[rows], u_g), (map_y[rows], v_g)):
                dst += ground * (src - dst)
            np.maximum(inv_depth[rows], inv_g, out=inv_depth[rows])

        with np.errstate(divide="ignore"):
            depth = 1.0 / inv_depth
        image = cv2.remap(
            scene.atlas.image,
            map_x,
            map_y,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=SKY_BGR,
        )
        return image, depth

    def _first_ground_row(self, c_g: np.ndarray) -> int:
        """The first image row where any pixel's ray meets the ground in front of the camera."""
        if c_g[1] <= 0:
            return 0
        # 1/depth is affine, so along a row it is largest at the first or last column.
        starts = [-(c_g[0] * xn + c_g[2]) / c_g[1] for xn in self._xn[[0, -1]]]
        row = np.floor(min(starts) * self.intrinsics.fy + self.intrinsics.cy)
        return int(np.clip(row, 0, self.intrinsics.height))

    def _slice_tables(self, o, h, r, q_min, dq, n_slices):
        """Per slice of horizontal direction, the faces a ray can see, nearest first.

        Returns ``neg_mu`` (1, S, 4): minus each visible face's cutoff, the rise per metre
        forward below which a ray meets it under its top; ``coef`` (L+1, S, 4) and ``vert``
        (L+1, S, 2): per layer and slice, the face's plane and texture coefficients in terms of
        the slice coordinate sigma (see ``render``), with the face's mip level folded in. Rows
        past a slice's last face hold sky.
        """
        walls, atlas = self.scene.walls, self.scene.atlas
        neg_mu = np.full((1, n_slices, MAX_LAYERS), -np.inf, np.float32)
        coef = np.tile(np.array([0.0, 0.0, 0.0, -1.0], np.float32), (MAX_LAYERS + 1, n_slices, 1))
        vert = np.tile(np.array([0.0, -1e7], np.float32), (MAX_LAYERS + 1, n_slices, 1))
        if len(walls) == 0:
            return neg_mu, coef, vert
        o_xz = o[[0, 2]]
        rel0, rel1 = walls.p0 - o_xz, walls.p1 - o_xz
        edge = walls.p1 - walls.p0
        facing = rel0[:, 0] * edge[:, 1] - rel0[:, 1] * edge[:, 0] < 0  # camera on the outward side
        mid_dist = np.hypot(*((rel0 + rel1) / 2).T) - np.hypot(*edge.T) / 2
        keep = np.flatnonzero((facing | walls.two_sided) & (mid_dist < VIEW_RANGE_M))
        l0, f0 = rel0[keep] @ r, rel0[keep] @ h
        l1, f1 = rel1[keep] @ r, rel1[keep] @ h
        front = (f0 > NEAR_M) | (f1 > NEAR_M)
        keep, l0, f0, l1, f1 = keep[front], l0[front], f0[front], l1[front], f1[front]
        # Clip what lies behind the camera off each face; only its slice range needs that.
        cl0, cf0, cl1, cf1 = l0.copy(), f0.copy(), l1.copy(), f1.copy()
        for la, fa, lb, fb in ((cl0, cf0, l1, f1), (cl1, cf1, l0, f0)):
            behind = fa < NEAR_M
            w = (NEAR_M - fa[behind]) / (fb[behind] - fa[behind])
            la[behind] += w * (lb[behind] - la[behind])
            fa[behind] = NEAR_M
        span = np.clip(np.stack([cl0 / cf0, cl1 / cf1]), q_min - 1.0, q_min + n_slices * dq + 1.0)
        k0 = np.maximum(np.ceil((span.min(axis=0) - q_min) / dq), 0).astype(np.int64)
        k1 = np.minimum(np.floor((span.max(axis=0) - q_min) / dq), n_slices - 1).astype(np.int64)
        count = k1 - k0 + 1
        seen = count > 0
        keep, l0, f0, l1, f1, k0, count = (a[seen] for a in (keep, l0, f0, l1, f1, k0, count))
        if len(keep) == 0:
            return neg_mu, coef, vert

        # Each face's plane n . X = c in heading coordinates; along a ray X = s (q, 1).
        n_l, n_f = f1 - f0, -(l1 - l0)
        c = n_l * l0 + n_f * f0
        alpha, beta = n_l / c, n_f / c  # 1 / s = alpha q + beta
        seg_len = np.hypot(n_l, n_f)
        e_l, e_f = (l1 - l0) / seg_len, (f1 - f0) / seg_len
        texel = walls.texel_m[keep]
        # Atlas x at level 0 is (a q + b) s: the face's u0 plus metres along it from p0, in texels.
        m = walls.u0[keep] * texel - (l0 * e_l + f0 * e_f)
        a, b = (e_l + m * alpha) / texel, (e_f + m * beta) / texel
        height_above = o[1] - walls.y_top[keep]  # of the face's top over the camera
        kappa = walls.v0[keep] + height_above / texel  # atlas y at level 0 is ry s / texel + kappa

        # One entry per (face, slice it covers), sorted by slice then distance.
        seg = np.repeat(np.arange(len(keep)), count)
        slc = k0[seg] + (np.arange(len(seg)) - np.repeat(np.cumsum(count) - count, count))
        q = q_min + slc * dq
        s = 1.0 / (alpha[seg] * q + beta[seg])  # forward distance of the hit at the slice centre
        ok = s > 0
        seg, slc, q, s = seg[ok], slc[ok], q[ok], s[ok]
        mu = np.clip(height_above[seg] / s, -1e3, 1e3)
        order = np.lexsort((s, slc))
        seg, slc, q, s, mu = seg[order], slc[order], q[order], s[order], mu[order]
        # A face shows only where it rises above every nearer face of its slice: a running max of
        # mu per slice (slices are offset apart so that one accumulate does them all).
        key = mu + slc * 1e4
        shown = key > np.concatenate([[-np.inf], np.maximum.accumulate(key)[:-1]])
        seg, slc, q, s, mu = seg[shown], slc[shown], q[shown], s[shown], mu[shown]
        first = np.concatenate([[True], slc[1:] != slc[:-1]])
        index = np.arange(len(slc))
        rank = index - np.maximum.accumulate(np.where(first, index, 0))
        top = rank < MAX_LAYERS
        seg, slc, q, s, mu, rank = seg[top], slc[top], q[top], s[top], mu[top], rank[top]

        # Texels per pixel: |dw/dq| / fx along the face, s / fy up it; that picks the mip level.
        ds_dq = -s * s * alpha[seg]
        dw_dq = e_l[seg] * (ds_dq * q + s) + e_f[seg] * ds_dq
        footprint = np.maximum(np.abs(dw_dq) / self.intrinsics.fx, s / self.intrinsics.fy) / texel[seg]
        level = _mip_level(footprint.astype(np.float32))
        scale = atlas.scale_lut[0, level]
        off_x, off_y = atlas.offset_x_lut[0, level], atlas.offset_y_lut[0, level]
        big_a = a[seg] * scale + off_x * alpha[seg]  # level-l atlas x = (A q + B) s
        big_b = b[seg] * scale + off_x * beta[seg]
        neg_mu[0, slc, rank] = -mu
        coef[rank, slc] = np.stack(
            [alpha[seg] * dq, alpha[seg] * q_min + beta[seg], big_a * dq, big_a * q_min + big_b], axis=1
        )
        vert[rank, slc] = np.stack([scale / texel[seg], kappa[seg] * scale + off_y], axis=1)
        return neg_mu, coef, vert


def _mip_level(footprint: np.ndarray) -> np.ndarray:
    """uint8 mip level floor(log2(texels per pixel)), clipped to the atlas' levels."""
    # The float32 exponent field is floor(log2(x)) + 127: no log needed.
    exponent = (np.ascontiguousarray(footprint, np.float32).view(np.int32) >> 23) - 127
    return np.clip(exponent, 0, MIP_LEVELS - 1).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# Ground-truth flow
# --------------------------------------------------------------------------------------------


def flow_from_depth(
    depth: np.ndarray,
    T_next_cur: np.ndarray,
    intrinsics: CameraIntrinsics,
    *,
    depth_next: np.ndarray | None = None,
    occlusion_tol: float = 0.03,
) -> np.ndarray:
    """Exact flow of a static scene: (2, H, W) float32 [dx, dy] from this frame to the next.

    A pixel's flow is ``project(T_next_cur @ unproject(p, depth)) - p``; it is NaN where the
    depth is infinite (sky), where the point leaves the next image, and, given ``depth_next``,
    where something nearer covers it in the next frame.
    """
    k = intrinsics
    height, width = depth.shape
    u = np.arange(width, dtype=np.float64)[None, :]
    v = np.arange(height, dtype=np.float64)[:, None]
    z = depth.astype(np.float64)
    finite = np.isfinite(z)
    z = np.where(finite, z, 1.0)
    X = np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z])  # (3, H, W) in this camera
    R, t = T_next_cur[:3, :3], T_next_cur[:3, 3]
    Xn = np.einsum("ij,jhw->ihw", R, X) + t[:, None, None]
    zn = Xn[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        un = k.fx * Xn[0] / zn + k.cx
        vn = k.fy * Xn[1] / zn + k.cy
    valid = finite & (zn > NEAR_M) & (un >= 0) & (un <= width - 1) & (vn >= 0) & (vn <= height - 1)
    if depth_next is not None:
        seen = cv2.remap(
            depth_next.astype(np.float32),
            np.where(valid, un, -1).astype(np.float32),
            np.where(valid, vn, -1).astype(np.float32),
            cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0.0,
        )
        valid &= zn <= seen * (1.0 + occlusion_tol) + 0.05
    flow = np.stack([un - u, vn - v]).astype(np.float32)
    flow[:, ~valid] = np.nan
    return flow


# --------------------------------------------------------------------------------------------
# Dataset writer
# --------------------------------------------------------------------------------------------

_SEQUENCE_NAME = re.compile(r"^[A-Za-z0-9_]{1,32}$")
MIN_SIZE = (32, 16)
MAX_SIZE = (4096, 4096)


def check_request(*, sequences: Sequence[str], frames: int, seed: int, width: int, height: int) -> None:
    """Reject a request ``generate_dataset`` cannot honour, with the reason."""
    if seed < 0:
        raise InputError(f"--seed must be 0 or more, got {seed}")
    if not sequences:
        raise InputError("no sequences requested; expected names like 00,01")
    for name in sequences:
        if not _SEQUENCE_NAME.match(name):
            raise InputError(f"bad sequence name {name!r}; expected 1-32 letters, digits or '_', like 00")
    if len(set(sequences)) != len(sequences):
        raise InputError(f"sequence names repeat: {','.join(sequences)}")
    if frames < 2:
        raise InputError(f"--frames must be at least 2 (a sequence needs a frame pair), got {frames}")
    if not (MIN_SIZE[0] <= width <= MAX_SIZE[0] and MIN_SIZE[1] <= height <= MAX_SIZE[1]):
        raise InputError(
            f"image size {width}x{height} out of range; expected width {MIN_SIZE[0]}..{MAX_SIZE[0]} "
            f"and height {MIN_SIZE[1]}..{MAX_SIZE[1]}"
        )


def _make_dir(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{path}: cannot create output folder ({exc.strerror or exc})") from None


def _write(path: Path, write, *args) -> None:
    """Call ``write(*args)``, turning a failure to write ``path`` into an InputError."""
    try:
        ok = write(*args)
    except (OSError, cv2.error) as exc:
        raise InputError(f"{path}: cannot write ({exc})") from None
    if ok is False:
        raise InputError(f"{path}: cannot write")


def _check_video(path: Path, frames: int, size: tuple[int, int]) -> None:
    """Read a written video back: every frame, at the size written."""
    capture = cv2.VideoCapture(str(path))
    count, shape = 0, None
    while capture.isOpened():
        ok, frame = capture.read()
        if not ok:
            break
        count, shape = count + 1, frame.shape[1::-1]
    capture.release()
    if count != frames or shape != size:
        raise DeepVOError(
            f"{path}: reads back as {count} frames of {shape}, expected {frames} of {size} "
            "(is OpenCV's 'mp4v' codec available?)"
        )


def generate_dataset(
    out: Path,
    *,
    sequences: Sequence[str],
    frames: int,
    seed: int,
    width: int = 1241,
    height: int = 376,
    video: bool = False,
    flow: bool = False,
    progress: bool = False,
) -> list[Path]:
    """Write synthetic sequences in the KITTI odometry layout (see module doc); return their folders."""
    sequences = list(sequences)
    check_request(sequences=sequences, frames=frames, seed=seed, width=width, height=height)
    out = Path(out)
    _make_dir(out / "poses")
    intrinsics = KITTI_INTRINSICS.scaled(width=width, height=height)
    T_cam0_cam2 = camera_offset_cam0(2)
    written = []
    for name in sequences:
        seq = make_sequence(seed=seed, sequence=name, frames=frames)
        seq_dir = out / "sequences" / name
        for sub in ("image_0", "image_2", "flow_0"):
            # Frames of an earlier, longer run would outnumber this run's poses and timestamps.
            for stale in sorted((seq_dir / sub).glob("[0-9][0-9][0-9][0-9][0-9][0-9].*")):
                _write(stale, stale.unlink)
        for sub in ("image_0", "image_2") + (("flow_0",) if flow else ()):
            _make_dir(seq_dir / sub)
        calib_path, times_path = seq_dir / "calib.txt", seq_dir / "times.txt"
        _write(calib_path, calib_path.write_text, format_calib(intrinsics))
        times = "".join(f"{t:.6e}\n" for t in seq.times_s)
        _write(times_path, times_path.write_text, times)
        poses_path = out / "poses" / f"{name}.txt"
        _write(poses_path, write_kitti_poses, poses_path, seq.poses_world_cam)

        renderer = Renderer(scene=seq.scene, intrinsics=intrinsics)
        writer = None
        if video:
            _make_dir(out / "videos")
            video_path = out / "videos" / f"{name}.mp4"
            even = (width - width % 2, height - height % 2)
            writer = cv2.VideoWriter(str(video_path), cv2.VideoWriter.fourcc(*"mp4v"), FRAME_RATE_HZ, even)
            if not writer.isOpened():
                raise DeepVOError(f"{video_path}: OpenCV cannot open an 'mp4v' video writer")
        previous = None
        started = time.perf_counter()
        try:
            for index, T_world_cam0 in enumerate(seq.poses_world_cam):
                bgr0, depth0 = renderer.render(T_world_cam0)
                bgr2, _ = renderer.render(T_world_cam0 @ T_cam0_cam2)
                gray_path = seq_dir / "image_0" / f"{index:06d}.png"
                colour_path = seq_dir / "image_2" / f"{index:06d}.png"
                _write(gray_path, cv2.imwrite, str(gray_path), cv2.cvtColor(bgr0, cv2.COLOR_BGR2GRAY))
                _write(colour_path, cv2.imwrite, str(colour_path), bgr2)
                if writer is not None:
                    writer.write(np.ascontiguousarray(bgr2[: even[1], : even[0]]))
                if flow and previous is not None:
                    prev_depth, prev_T = previous
                    flow_path = seq_dir / "flow_0" / f"{index - 1:06d}.npy"
                    pair = flow_from_depth(
                        prev_depth, invert(T_world_cam0) @ prev_T, intrinsics, depth_next=depth0
                    )
                    _write(flow_path, np.save, flow_path, pair)
                previous = (depth0, T_world_cam0)
                if progress and (index % 10 == 9 or index == frames - 1):
                    rate = (index + 1) / (time.perf_counter() - started)
                    print(
                        f"\rvo-synth: sequence {name}: frame {index + 1}/{frames} ({rate:.1f} frames/s)",
                        end="\n" if index == frames - 1 else "",
                        file=sys.stderr,
                        flush=True,
                    )
        finally:
            if writer is not None:
                writer.release()
        if writer is not None:
            _check_video(video_path, frames, even)
        written.append(seq_dir)
    return written

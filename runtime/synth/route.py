"""The driven camera: a street grid, a route planned on it, and the camera-0 trajectory along it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree

from ..motion.scale import KITTI_CAMERA_HEIGHT_M
from ..poses.se3 import euler_to_matrix, invert

FRAME_RATE_HZ = 10.0
CAMERA_HEIGHT_M = KITTI_CAMERA_HEIGHT_M  # the synthetic city drives are filmed from KITTI's rig
VIEW_RANGE_M = 160.0  # faces farther than this are not drawn, nor built
PATH_STEP_M = 0.1
GROUND_TEXEL_M = 0.04  # ground texture metres per texel; street pitches are whole 64-texel tiles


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


def sequence_rngs(seed: int, sequence: str) -> tuple[np.random.Generator, ...]:
    """Independent generators (route, city, textures, look) seeded by the seed and the sequence name."""
    root = np.random.SeedSequence([int(seed), *sequence.encode()])
    return tuple(np.random.default_rng(child) for child in root.spawn(4))


def make_drive(*, seed: int, sequence: str, frames: int) -> Drive:
    """The drive of a sequence: the same one :func:`make_sequence` builds its city around."""
    route_rng, *_ = sequence_rngs(seed, sequence)
    return _drive(route_rng, frames)


def make_trajectory(*, seed: int, sequence: str, frames: int) -> np.ndarray:
    """(N, 4, 4) camera-0 poses ``T_world_cam`` of a sequence's drive (the first is the identity)."""
    return make_drive(seed=seed, sequence=sequence, frames=frames).poses_world_cam


@dataclass(frozen=True)
class Terrain:
    """The ground under a given path as local planes, one per path sample, looked up by position."""

    xz: np.ndarray  # (M, 2) path samples
    planes: np.ndarray  # (M, 3) slope_x, slope_z, y0 of the plane y = slope_x x + slope_z z + y0
    _tree: cKDTree = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_tree", cKDTree(self.xz))

    def plane_at(self, x: float, z: float) -> tuple[float, float, float]:
        """The plane of the path sample nearest to (x, z)."""
        slope_x, slope_z, y0 = self.planes[self._tree.query((x, z))[1]]
        return float(slope_x), float(slope_z), float(y0)

    def ground_y(self, x: float, z: float) -> float:
        slope_x, slope_z, y0 = self.plane_at(x, z)
        return slope_x * x + slope_z * z + y0


def terrain_under(poses_world_cam: np.ndarray, *, camera_height_m: float, window_m: float = 12.0) -> Terrain:
    """Local ground planes ``camera_height_m`` below a camera path, smoothed over ``window_m`` of path.

    Each plane passes through the smoothed point below the camera (along its own down axis) with
    the smoothed down axis as its normal, so the camera stays at about ``camera_height_m`` above
    it while suspension bumps and braking pitch, which are camera motion, stay in the poses.
    """
    p = poses_world_cam[:, :3, 3]
    down = poses_world_cam[:, :3, 1]  # each camera's y axis in the world
    ground = p + camera_height_m * down
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    s, first = np.unique(s, return_index=True)  # standstills repeat a position
    step = 0.5
    s_grid = np.arange(0.0, s[-1] + step, step)
    sigma = window_m / 2 / step

    def smooth(values: np.ndarray) -> np.ndarray:  # (N, 3) per pose -> (M, 3) on the grid
        grid = np.stack([np.interp(s_grid, s, values[first, k]) for k in range(values.shape[1])], axis=1)
        return gaussian_filter1d(grid, sigma, axis=0, mode="nearest") if len(grid) > 1 else grid

    g, n = smooth(ground), smooth(down)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    xz = np.stack([np.interp(s_grid, s, p[first, 0]), np.interp(s_grid, s, p[first, 2])], axis=1)
    planes = np.stack([-n[:, 0] / n[:, 1], -n[:, 2] / n[:, 1], np.einsum("ij,ij->i", n, g) / n[:, 1]], axis=1)
    return Terrain(xz=xz, planes=planes)

"""A dashcam drive: a highway at speed, seen through a tilted, distorting lens, written as users' footage.

The camera is mounted on a car driving the middle of its lane along a gently curving, flat highway
(:mod:`.road`). It sits ``camera_height_m`` over the road, pitched down and rolled against it, and
its lens has OpenCV's radial distortion. Frames are ray-cast through a pinhole camera wide enough
to hold the lens' field, then warped through the distortion model once per frame.

Layout written by :func:`render_dashcam`::

    OUT/sequences/XX/image_0/NNNNNN.png   # gray frames as the lens gives them (distorted)
    OUT/sequences/XX/calib.txt            # P0 = [K | 0] of the lens, KITTI format
    OUT/sequences/XX/calib.yaml           # OpenCV calibration: camera_matrix, distortion_coefficients
    OUT/sequences/XX/camera.json          # the same camera, machine-readable
    OUT/sequences/XX/truth.json           # what the poses mean; the true pitch, roll, height, speed
    OUT/sequences/XX/times.txt            # 1 / fps apart
    OUT/poses/XX.txt                      # T_world_cam of the camera itself (world: its first frame)
    OUT/videos/XX.mp4                     # colour; H.264 (ffmpeg's libx264) or OpenCV's 'mp4v'
"""

from __future__ import annotations

import functools
import json
import math
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..camera.intrinsics import CameraIntrinsics
from ..errors import DeepVOError, InputError
from ..files import atomic_write_text
from ..poses.formats import write_kitti_poses
from ..poses.se3 import euler_to_matrix, invert
from .city import Scene, walls_from_quads
from .corridor import CorridorStyle, roadside_quads
from .dataset import _check_video, _make_dir, _write, check_request
from .render import Renderer
from .road import TILE_ACROSS_M, TILE_ALONG_M, Highway, Road, highway_tile
from .route import StreetGrid, sequence_rngs
from .textures import SKY_BGR, TextureAtlas

# The Udacity dashcam's chessboard calibration (1280x720, 57.9 deg across): k1, k2, k3. Radial
# coefficients act on normalised coordinates, so they carry over to any frame with the same field.
UDACITY_DISTORTION = (-0.267, 0.103, -0.196)
H264_CRF = 23  # libx264's default quality, about what a dashcam records
VIDEO_CODECS = ("h264", "mp4v")
ROAD_MARGIN_M = 300.0  # road beyond the drive's ends, further than anything is drawn
MARGIN_PX = 3  # of the pinhole render around the lens' field, for bilinear taps


@dataclass(frozen=True, kw_only=True)
class DashcamConfig:
    """A dashcam drive: lens, mounting, road and speed (metres, degrees, seconds)."""

    frames: int = 100
    fps: float = 25.0
    width: int = 960
    height: int = 540
    hfov_deg: float = 58.0  # of the pinhole K; barrel distortion shows a little more
    pitch_down_deg: float = 4.5  # optical axis below the road's horizon
    roll_deg: float = 1.5  # about the optical axis; positive turns image-right down towards the road
    camera_height_m: float = 1.3  # camera centre over the road surface
    speed_mps: float = 27.0
    # The tightest curve: 50 m (a winding road, a ramp) or more; inf drives straight.
    min_curve_radius_m: float = 1500.0
    curve_wavelength_m: float = 2000.0  # the road swings left and right over this distance
    distortion: tuple[float, float, float] = (0.0, 0.0, 0.0)  # OpenCV radial k1, k2, k3
    roadside: bool = True  # poles, verges, trees and buildings beside the road
    seed: int = 0

    def __post_init__(self) -> None:
        check_request(
            sequences=["00"], frames=self.frames, seed=self.seed, width=self.width, height=self.height
        )
        checks = {
            "fps": (self.fps, 1.0, 240.0),
            "hfov_deg": (self.hfov_deg, 10.0, 120.0),
            "pitch_down_deg": (self.pitch_down_deg, -20.0, 20.0),
            "roll_deg": (self.roll_deg, -20.0, 20.0),
            "camera_height_m": (self.camera_height_m, 0.3, 5.0),
            "speed_mps": (self.speed_mps, 0.0, 70.0),
            "min_curve_radius_m": (self.min_curve_radius_m, 50.0, math.inf),
            "curve_wavelength_m": (self.curve_wavelength_m, 100.0, 1e6),
        }
        for name, (value, lo, hi) in checks.items():
            if not (lo <= value <= hi):
                raise InputError(f"dashcam {name} must be in {lo}..{hi}, got {value}")
        if len(self.distortion) != 3 or not all(math.isfinite(k) for k in self.distortion):
            raise InputError(f"dashcam distortion must be three numbers k1,k2,k3, got {self.distortion}")

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """The lens' pinhole K at the frame size (principal point at the centre, square pixels)."""
        f = self.width / (2.0 * math.tan(math.radians(self.hfov_deg) / 2.0))
        return CameraIntrinsics(f, f, self.width / 2.0, self.height / 2.0, self.width, self.height)

    @property
    def distortion_coefficients(self) -> tuple[float, float, float, float, float]:
        """OpenCV's order (k1, k2, p1, p2, k3); this lens has no tangential terms."""
        k1, k2, k3 = self.distortion
        return (k1, k2, 0.0, 0.0, k3)

    @property
    def R_vehicle_cam(self) -> np.ndarray:
        """The camera's axes in the car's (x right, y down along gravity, z forward along the road)."""
        pitch, roll = math.radians(self.pitch_down_deg), math.radians(self.roll_deg)
        return euler_to_matrix(np.array([0.0, -pitch, roll]))


def _radial(k: tuple[float, float, float], r2: np.ndarray) -> np.ndarray:
    return 1.0 + r2 * (k[0] + r2 * (k[1] + r2 * k[2]))


@dataclass(frozen=True)
class Lens:
    """The pinhole camera a frame is ray-cast with, and the warp from it through the distortion."""

    render_intrinsics: CameraIntrinsics
    map_x: np.ndarray | None  # (H, W) float32 pinhole pixel of each output pixel; None: no warp
    map_y: np.ndarray | None

    @classmethod
    def of(cls, config: DashcamConfig) -> Lens:
        k = config.intrinsics
        if not any(config.distortion):
            return cls(k, None, None)
        u, v = np.meshgrid(np.arange(k.width, dtype=np.float64), np.arange(k.height, dtype=np.float64))
        xd, yd = (u - k.cx) / k.fx, (v - k.cy) / k.fy
        rd = np.hypot(xd, yd)
        # Newton on r_u * radial(r_u^2) = r_d, per pixel, from r_u = r_d.
        ru = rd.copy()
        a, b, c = config.distortion
        for _ in range(30):
            r2 = ru * ru
            g = ru * _radial(config.distortion, r2) - rd
            slope = 1.0 + r2 * (3 * a + r2 * (5 * b + r2 * 7 * c))
            if np.any(slope <= 0.05):
                raise InputError(
                    f"distortion {config.distortion} folds the image over within its corners; "
                    "expected a lens whose radius grows monotonically"
                )
            ru = ru - g / slope
        if not np.allclose(ru * _radial(config.distortion, ru * ru), rd, atol=1e-9):
            raise InputError(f"distortion {config.distortion} cannot be inverted within the frame")
        scale = np.divide(ru, rd, out=np.ones_like(rd), where=rd > 0)
        xu, yu = xd * scale, yd * scale
        # Same focal length as the lens: the pinhole render samples the centre as finely as the output.
        x0, x1 = xu.min() * k.fx - MARGIN_PX, xu.max() * k.fx + MARGIN_PX
        y0, y1 = yu.min() * k.fy - MARGIN_PX, yu.max() * k.fy + MARGIN_PX
        width, height = int(math.ceil(x1 - x0)) + 1, int(math.ceil(y1 - y0)) + 1
        render = CameraIntrinsics(k.fx, k.fy, -x0, -y0, width, height)
        map_x = (xu * k.fx - x0).astype(np.float32)
        map_y = (yu * k.fy - y0).astype(np.float32)
        return cls(render, map_x, map_y)

    def apply(self, image: np.ndarray) -> np.ndarray:
        if self.map_x is None:
            return image
        return cv2.remap(image, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


@dataclass(frozen=True)
class DashcamScene:
    """A highway world and the camera's drive through it (scene frame: y down, ground at y = 0)."""

    scene: Scene
    road: Road
    poses_world_cam: np.ndarray  # (N, 4, 4), the first the identity
    s_m: np.ndarray  # (N,) the car's arc length along its lane centre


def make_dashcam_scene(config: DashcamConfig, *, name: str = "00") -> DashcamScene:
    """Build the road, the drive along it and, with ``roadside``, the world beside it."""
    route_rng, city_rng, texture_rng, _ = sequence_rngs(config.seed, name)
    highway = Highway()
    s_m = config.speed_mps * np.arange(config.frames) / config.fps
    road = Road.curving(
        s_range=(-ROAD_MARGIN_M, float(s_m[-1]) + ROAD_MARGIN_M),
        min_radius_m=config.min_curve_radius_m,
        wavelength_m=config.curve_wavelength_m,
        phase=float(route_rng.uniform(0.0, 2 * np.pi)),
        highway=highway,
    )
    xz = road.to_scene(s_m, np.zeros_like(s_m))
    yaw = road.heading_at(s_m)
    T_scene_vehicle = np.zeros((config.frames, 4, 4))
    T_scene_vehicle[:, :3, :3] = euler_to_matrix(np.stack([yaw, 0 * yaw, 0 * yaw], axis=1))
    T_scene_vehicle[:, :3, 3] = np.stack([xz[:, 0], np.zeros_like(yaw), xz[:, 1]], axis=1)
    T_scene_vehicle[:, 3, 3] = 1.0
    T_scene_cam = T_scene_vehicle @ vehicle_to_camera(config)

    grid = StreetGrid(
        pitch_x=TILE_ACROSS_M,
        pitch_z=TILE_ALONG_M,
        road_half_width=0.0,
        sidewalk_width=0.0,
        lane_offset=0.0,
        slope_x=0.0,
        slope_z=0.0,
    )
    atlas = TextureAtlas(rng=texture_rng, grid=grid, ground=highway_tile(texture_rng, highway))
    quads = []
    if config.roadside:
        left, right = highway.asphalt_m
        style = CorridorStyle(
            camera_height_m=config.camera_height_m,
            road_half_width=(right - left) / 2,
            lane_offset=-(right + left) / 2,  # the lane centre sits this far left of the paved middle
            sidewalk_width=float(city_rng.uniform(3.0, 8.0)),  # verge before anything is built
            setback_max=30.0,
            open_share=0.8,
            clutter_per_100m=float(city_rng.uniform(2.0, 8.0)),
            parked_share=0.0,
            oncoming_per_100m=0.0,
            shade_gain=0.7,
            facade_tint_bgr=(1.0, 1.0, 1.0),
            sky_bgr=SKY_BGR,
        )
        quads = roadside_quads(city_rng, road.xz[:: int(round(1.0 / 0.25))], style)
    walls = walls_from_quads(city_rng, lambda x, z: 0.0, quads, atlas)
    scene = Scene(grid=grid, walls=walls, atlas=atlas, T_scene_world=T_scene_cam[0], road=road)
    poses = invert(T_scene_cam[0]) @ T_scene_cam
    poses[0] = np.eye(4)
    return DashcamScene(scene=scene, road=road, poses_world_cam=poses, s_m=s_m)


def vehicle_to_camera(config: DashcamConfig) -> np.ndarray:
    """``T_vehicle_cam``: the car frame has its origin on the road below the camera (y down, z forward)."""
    T = np.eye(4)
    T[:3, :3] = config.R_vehicle_cam
    T[1, 3] = -config.camera_height_m
    return T


def opencv_calibration_yaml(intrinsics: CameraIntrinsics, distortion_5: tuple[float, ...]) -> str:
    """An OpenCV FileStorage YAML, as OpenCV's calibration sample writes it (readable by cv2.FileStorage)."""
    storage = cv2.FileStorage("calib.yaml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    storage.write("image_width", intrinsics.width)
    storage.write("image_height", intrinsics.height)
    storage.write("camera_matrix", intrinsics.K)
    storage.write("distortion_coefficients", np.asarray(distortion_5, np.float64).reshape(1, 5))
    return storage.releaseAndGetString()


def camera_description(config: DashcamConfig) -> dict:
    """The lens as JSON: the pinhole K at its resolution and OpenCV's radial-tangential coefficients."""
    k = config.intrinsics
    return {
        "model": "opencv_radial_tangential",
        "intrinsics": k.to_dict(),
        "K": k.K.tolist(),
        "hfov_deg": k.hfov_deg,
        "distortion_coefficients": list(config.distortion_coefficients),
        "distortion_order": ["k1", "k2", "p1", "p2", "k3"],
        "note": "pixel centres at whole coordinates (OpenCV); distortion acts on normalised coordinates",
    }


def _truth(config: DashcamConfig, drive: DashcamScene, name: str) -> dict:
    T_vc = vehicle_to_camera(config)
    down_cam = config.R_vehicle_cam.T @ np.array([0.0, 1.0, 0.0])
    k = config.intrinsics
    # The horizon, the vanishing line of the road plane: pixels (u, v) with down_cam . K^-1 (u, v, 1) = 0.
    horizon = down_cam @ np.linalg.inv(k.K)
    positions = drive.poses_world_cam[:, :3, 3]
    return {
        "poses": (
            f"poses/{name}.txt: T_world_cam of the dashcam itself, KITTI 3x4 row-major camera-to-world; "
            "camera axes x right, y down, z forward (pitched and rolled with the camera); world = the "
            "camera's first frame, so the first pose is the identity and the road is not level in it"
        ),
        "attitude": (
            "R_vehicle_cam = Rx(-pitch_down) @ Rz(roll), the camera's axes in the car frame (x right, "
            "y down along the road normal, z forward along the lane); pitch_down > 0 aims the optical axis "
            "below the horizon, roll > 0 turns the image's right side down towards the road, so the "
            "horizon rises to the right"
        ),
        "fps": config.fps,
        "frames": config.frames,
        "speed_mps": config.speed_mps,
        "camera_height_m": config.camera_height_m,
        "pitch_down_deg": config.pitch_down_deg,
        "roll_deg": config.roll_deg,
        "hfov_deg": config.hfov_deg,
        "T_vehicle_cam": T_vc.tolist(),
        "road_normal_cam": down_cam.tolist(),
        "road_plane_cam": "points X (camera frame) on the road: road_normal_cam . X = camera_height_m",
        "horizon_line": horizon.tolist(),
        "horizon_note": "undistorted pixels (u, v) on the horizon: a u + b v + c = 0 with (a, b, c) = horizon_line",
        "distance_m": float(np.sum(np.linalg.norm(np.diff(positions, axis=0), axis=1))),
        "lane_width_m": 3.6576,
        "dash_m": 3.048,
        "gap_m": 9.144,
        "config": asdict(config),
    }


class _VideoOut:
    """Frames to an mp4: libx264 through an ffmpeg pipe, or OpenCV's 'mp4v'."""

    def __init__(self, path: Path, *, codec: str, fps: float, size: tuple[int, int]) -> None:
        self.path, self.size = path, size
        self._process = self._writer = None
        if codec == "h264":
            if shutil.which("ffmpeg") is None:
                raise InputError("an H.264 video needs the ffmpeg binary (apt install ffmpeg); or use mp4v")
            argv = [
                "ffmpeg",
                "-hide_banner",
                "-loglevel",
                "error",
                "-y",
                "-f",
                "rawvideo",
                "-pix_fmt",
                "bgr24",
            ]
            argv += ["-s", f"{size[0]}x{size[1]}", "-r", f"{fps}", "-i", "-", "-an", "-c:v", "libx264"]
            argv += ["-crf", str(H264_CRF), "-pix_fmt", "yuv420p", str(path)]
            self._process = subprocess.Popen(argv, stdin=subprocess.PIPE, stderr=subprocess.PIPE)
        else:
            self._writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), fps, size)
            if not self._writer.isOpened():
                raise DeepVOError(f"{path}: OpenCV cannot open an 'mp4v' video writer")

    def write(self, bgr: np.ndarray) -> None:
        frame = np.ascontiguousarray(bgr[: self.size[1], : self.size[0]])
        if self._writer is not None:
            self._writer.write(frame)
            return
        try:
            self._process.stdin.write(frame.tobytes())
        except BrokenPipeError:
            self.close()  # raises with ffmpeg's own message

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            return
        if self._process.stdin and not self._process.stdin.closed:
            try:
                self._process.stdin.close()
            except BrokenPipeError:
                pass
        error = self._process.stderr.read().decode(errors="replace").strip()
        if self._process.wait() != 0:
            raise DeepVOError(f"{self.path}: ffmpeg failed: {error or 'no message'}")


@dataclass(frozen=True)
class DashcamDrive:
    """What :func:`render_dashcam` wrote, and the truth to compare a run with."""

    sequence_dir: Path
    poses_path: Path
    video_path: Path | None
    calib_yaml: Path
    camera_json: Path
    truth_json: Path
    config: DashcamConfig
    poses_world_cam: np.ndarray = field(repr=False)
    truth: dict = field(repr=False)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.config.intrinsics


def render_dashcam(
    out: Path,
    *,
    config: DashcamConfig = DashcamConfig(),
    name: str = "00",
    video: str | None = "h264",
    progress: bool = False,
) -> DashcamDrive:
    """Render a dashcam drive into ``out`` (layout in the module doc); ``video``: 'h264', 'mp4v' or None."""
    if video is not None and video not in VIDEO_CODECS:
        raise InputError(f"video codec must be one of {', '.join(VIDEO_CODECS)}, got {video!r}")
    check_request(
        sequences=[name], frames=config.frames, seed=config.seed, width=config.width, height=config.height
    )
    out = Path(out)
    seq_dir = out / "sequences" / name
    for stale in sorted((seq_dir / "image_0").glob("[0-9][0-9][0-9][0-9][0-9][0-9].png")):
        _write(stale, stale.unlink)  # an earlier, longer run's frames would outnumber these poses
    for folder in (out / "poses", seq_dir / "image_0"):
        _make_dir(folder)
    lens = Lens.of(config)
    drive = make_dashcam_scene(config, name=name)
    k = config.intrinsics
    paths = {
        "calib.txt": "P0: "
        + " ".join(f"{v:.12e}" for v in np.hstack([k.K, np.zeros((3, 1))]).reshape(-1))
        + "\n",
        "calib.yaml": opencv_calibration_yaml(k, config.distortion_coefficients),
        "camera.json": json.dumps(camera_description(config), indent=2) + "\n",
        "truth.json": json.dumps(_truth(config, drive, name), indent=2) + "\n",
        "times.txt": "".join(f"{i / config.fps:.6e}\n" for i in range(config.frames)),
    }
    for file_name, text in paths.items():
        atomic_write_text(seq_dir / file_name, text)
    poses_path = out / "poses" / f"{name}.txt"
    _write(poses_path, functools.partial(write_kitti_poses, digits=17), poses_path, drive.poses_world_cam)

    renderer = Renderer(scene=drive.scene, intrinsics=lens.render_intrinsics)
    writer, video_path = None, None
    even = (config.width - config.width % 2, config.height - config.height % 2)
    if video is not None:
        _make_dir(out / "videos")
        video_path = out / "videos" / f"{name}.mp4"
        writer = _VideoOut(video_path, codec=video, fps=config.fps, size=even)
    started = time.perf_counter()
    try:
        for index, T_world_cam in enumerate(drive.poses_world_cam):
            bgr = lens.apply(renderer.render(T_world_cam)[0])
            gray_path = seq_dir / "image_0" / f"{index:06d}.png"
            _write(gray_path, cv2.imwrite, str(gray_path), cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
            if writer is not None:
                writer.write(bgr)
            if progress and (index % 10 == 9 or index == config.frames - 1):
                rate = (index + 1) / (time.perf_counter() - started)
                print(
                    f"\rvo-synth: dashcam {name}: frame {index + 1}/{config.frames} ({rate:.1f} frames/s)",
                    end="\n" if index == config.frames - 1 else "",
                    file=sys.stderr,
                    flush=True,
                )
    finally:
        if writer is not None:
            writer.close()
    if video_path is not None:
        _check_video(video_path, config.frames, even)
    truth = json.loads(paths["truth.json"])
    return DashcamDrive(
        sequence_dir=seq_dir,
        poses_path=poses_path,
        video_path=video_path,
        calib_yaml=seq_dir / "calib.yaml",
        camera_json=seq_dir / "camera.json",
        truth_json=seq_dir / "truth.json",
        config=config,
        poses_world_cam=drive.poses_world_cam,
        truth=truth,
    )

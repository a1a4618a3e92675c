"""Dashcam drives: the lens, the mounting and the road drawn where the written calibration and truth say."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from deepvo.runtime.cli.synth import app
from deepvo.runtime.errors import InputError
from deepvo.runtime.poses.formats import read_kitti_poses
from deepvo.runtime.synth.dashcam import DashcamConfig

DASH_CYCLE_M, DASH_M, LINE_M = 3.048 + 9.144, 3.048, 3.6576 / 2  # US lines, either side of the lane centre


def read_opencv_yaml(path) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    K = storage.getNode("camera_matrix").mat()
    D = storage.getNode("distortion_coefficients").mat()
    size = (int(storage.getNode("image_width").real()), int(storage.getNode("image_height").real()))
    storage.release()
    return K, D, size


def car_to_camera(truth: dict) -> np.ndarray:
    """T_cam_vehicle from the truth's pitch, roll and height alone, as its attitude text defines them."""
    R_vc = Rotation.from_euler("XZ", [-truth["pitch_down_deg"], truth["roll_deg"]], degrees=True).as_matrix()
    T_vc = np.eye(4)
    T_vc[:3, :3], T_vc[1, 3] = R_vc, -truth["camera_height_m"]
    return np.linalg.inv(T_vc)


def gray(drive, index: int) -> np.ndarray:
    return cv2.imread(str(drive.sequence_dir / "image_0" / f"{index:06d}.png"), cv2.IMREAD_GRAYSCALE)


@pytest.mark.slow
def test_lane_dashes_land_where_the_distorted_lens_puts_them(dashcam):
    drive = dashcam(video=None, frames=8, min_curve_radius_m=math.inf, roadside=False)
    K, D, size = read_opencv_yaml(drive.calib_yaml)
    assert size == (960, 540) and D.ravel()[[0, 1, 4]] == pytest.approx([-0.267, 0.103, -0.196])
    assert math.degrees(2 * math.atan(size[0] / 2 / K[0, 0])) == pytest.approx(58.0)
    truth = drive.truth
    T_cam_car = car_to_camera(truth)
    checked = 0
    for index in (0, 5):
        image = gray(drive, index)
        s_car = truth["speed_mps"] * index / truth["fps"]  # straight road: the car is s metres along it
        asphalt = float(np.median(image[-60:, 430:530]))
        for cycle in range(1, 3):
            for side in (-1, 1):
                for along, lateral, bright in (
                    (DASH_M / 2, 0.0, True),  # a dash's middle
                    (DASH_M + 4.5, 0.0, False),  # the gap's middle
                    (DASH_M / 2, 0.25, False),  # beside the dash
                ):
                    z = cycle * DASH_CYCLE_M + along - s_car
                    x = side * (LINE_M + lateral)
                    X_cam = (T_cam_car @ [x, 0.0, z, 1.0])[:3]
                    uv, _ = cv2.projectPoints(X_cam[None], np.zeros(3), np.zeros(3), K, D)
                    u, v = np.round(uv.ravel()).astype(int)
                    # Nearer than 4 m is below the frame; past 30 m a line is under 5 pixels wide.
                    if not (0 <= u < size[0] and 0 <= v < size[1]) or not 4.0 < z < 30.0:
                        continue
                    value = float(image[v, u])
                    if bright:
                        assert value > asphalt + 40, (index, cycle, side, u, v, value, asphalt)
                    else:
                        assert abs(value - asphalt) < 25, (index, cycle, side, u, v, value, asphalt)
                    checked += 1
    assert checked >= 16


@pytest.mark.slow
@pytest.mark.parametrize("distortion", [(0.0, 0.0, 0.0), (-0.267, 0.103, -0.196)])
def test_horizon_lies_where_pitch_and_roll_put_it(dashcam, distortion):
    drive = dashcam(
        video=None, frames=2, roadside=False, pitch_down_deg=5.0, roll_deg=-1.8, distortion=distortion
    )
    K, D, (width, height) = read_opencv_yaml(drive.calib_yaml)
    pitch, roll = math.radians(drive.truth["pitch_down_deg"]), math.radians(drive.truth["roll_deg"])
    # The road's normal (down) in the camera: Rz(-roll) Rx(pitch) (0, 1, 0); rays at right angles to it
    # meet the ground at infinity.
    down = np.array([math.sin(roll) * math.cos(pitch), math.cos(roll) * math.cos(pitch), math.sin(pitch)])
    assert drive.truth["road_normal_cam"] == pytest.approx(down.tolist())
    xn = np.linspace(-0.6, 0.6, 25)
    yn = -(down[0] * xn + down[2]) / down[1]
    rays = np.stack([xn, yn, np.ones_like(xn)], axis=1)
    uv, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, D)
    image = gray(drive, 0).astype(np.float32)
    sky = float(np.median(image[:20]))
    found = 0
    for u, v in uv.reshape(-1, 2):
        col = int(round(u))
        if not (0 <= col < width and 10 < v < height - 10):
            continue
        # The first row that is not sky, at sub-pixel: where the column crosses halfway to the ground.
        column = image[:, col]
        ground = float(np.median(column[int(v) + 3 : int(v) + 8]))
        first = int(np.argmax(np.abs(column - sky) > abs(ground - sky) / 2))
        assert abs(first - v) < 1.5, (u, v, first)
        found += 1
    assert found >= 15


@pytest.mark.slow
def test_poses_move_at_the_speed_over_the_road_at_the_height(dashcam):
    drive = dashcam(
        video=None, frames=12, fps=30.0, speed_mps=29.0, camera_height_m=1.45, min_curve_radius_m=400.0
    )
    poses = read_kitti_poses(drive.poses_path)
    assert np.allclose(poses, drive.poses_world_cam, atol=1e-12)
    assert np.allclose(poses[0], np.eye(4))
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert steps * 30.0 == pytest.approx(np.full(11, 29.0), rel=1e-4)
    # The road is flat: in every frame the camera is 1.45 m over it along the same normal, which in
    # the first frame (the world) is the truth's, from the pitch and roll alone.
    T_cam_car = car_to_camera(drive.truth)
    down_world = T_cam_car[:3, :3] @ [0.0, 1.0, 0.0]
    ground_world = T_cam_car[:3, 3]  # the road point below the first camera
    heights = (ground_world - poses[:, :3, 3]) @ down_world
    assert heights == pytest.approx(np.full(12, 1.45), abs=1e-9)
    for T in poses:
        assert T[:3, :3].T @ down_world == pytest.approx(drive.truth["road_normal_cam"], abs=1e-9)
    # The road curves: the heading turns, about the road's normal.
    yaw = Rotation.from_matrix(poses[-1, :3, :3]).magnitude()
    assert yaw > 1e-3
    assert json.loads(drive.truth_json.read_text())["camera_height_m"] == 1.45


@pytest.mark.slow
def test_h264_video_reads_back_through_opencv(dashcam):
    drive = dashcam(frames=20)
    capture = cv2.VideoCapture(str(drive.video_path))
    fourcc = int(capture.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode()
    assert fourcc.lower() in ("avc1", "h264")
    assert capture.get(cv2.CAP_PROP_FPS) == pytest.approx(25.0)
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    assert len(frames) == 20 and frames[0].shape == (540, 960, 3)
    # The video holds the same frames as the lossless folder, up to H.264's loss.
    assert cv2.absdiff(cv2.cvtColor(frames[7], cv2.COLOR_BGR2GRAY), gray(drive, 7)).mean() < 4.0
    camera = json.loads(drive.camera_json.read_text())
    assert camera["intrinsics"]["width"] == 960 and camera["hfov_deg"] == pytest.approx(58.0)


@pytest.mark.parametrize(
    "fields",
    [{"hfov_deg": 200.0}, {"fps": 0.0}, {"distortion": (-0.267, 0.103)}, {"camera_height_m": -1.0}],
)
def test_bad_configs_are_refused(fields):
    with pytest.raises(InputError):
        DashcamConfig(**fields)


def test_a_lens_that_folds_over_is_refused(tmp_path):
    from deepvo.runtime.synth.dashcam import Lens

    with pytest.raises(InputError, match="folds"):
        Lens.of(DashcamConfig(distortion=(-0.9, 0.0, 0.0)))


def test_cli_writes_a_dashcam_drive_with_its_options(tmp_path):
    args = [str(tmp_path), "--dashcam", "--frames", "3", "--width", "320", "--height", "180", "--quiet"]
    args += ["--hfov", "55", "--pitch", "3", "--roll", "-2", "--camera-height", "1.2", "--fps", "30"]
    args += ["--distortion", "udacity", "--video", "--codec", "mp4v"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    seq = tmp_path / "sequences" / "00"
    assert result.stdout.strip() == str(seq)
    truth = json.loads((seq / "truth.json").read_text())
    assert (truth["pitch_down_deg"], truth["roll_deg"], truth["camera_height_m"], truth["fps"]) == (
        3,
        -2,
        1.2,
        30,
    )
    K, D, size = read_opencv_yaml(seq / "calib.yaml")
    assert size == (320, 180) and math.degrees(2 * math.atan(160 / K[0, 0])) == pytest.approx(55.0)
    assert len(list((seq / "image_0").glob("*.png"))) == 3 and (tmp_path / "videos" / "00.mp4").is_file()


def test_cli_refuses_a_bad_distortion(tmp_path):
    result = CliRunner().invoke(app, [str(tmp_path), "--dashcam", "--distortion", "1,2"])
    assert result.exit_code == 1 and "bad --distortion '1,2'" in result.output

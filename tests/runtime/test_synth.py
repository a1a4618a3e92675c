"""The synthetic sequence generator: geometry, flow, trajectories and the written KITTI layout."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from deepvo.runtime.camera.calibration import read_kitti_calib
from deepvo.runtime.camera.intrinsics import KITTI_INTRINSICS, CameraIntrinsics
from deepvo.runtime.errors import InputError
from deepvo.runtime.model.flow_dis import DisFlow
from deepvo.runtime.poses.formats import read_kitti_poses
from deepvo.runtime.poses.se3 import invert, matrix_to_euler, relative_motions, rotation_angle
from deepvo.runtime.sources.kitti import camera_offset, open_sequence, read_times
from deepvo.runtime.synth import (
    CAMERA_HEIGHT_M,
    FRAME_RATE_HZ,
    camera_offset_cam0,
    flow_from_depth,
    format_calib,
    generate_dataset,
    make_sequence,
    make_trajectory,
)
from deepvo.runtime.synth.city import Scene, SyntheticSequence, Walls
from deepvo.runtime.synth.render import Renderer
from deepvo.runtime.synth.route import make_drive
from deepvo.runtime.synth.textures import FACADE_TEXEL_M

SMALL = KITTI_INTRINSICS.scaled(width=384, height=128)


@pytest.fixture(scope="module")
def sequence() -> SyntheticSequence:
    return make_sequence(seed=3, sequence="00", frames=80)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    written = generate_dataset(out, sequences=["00", "01"], frames=6, seed=5, width=192, height=64, flow=True)
    return out, written


def test_calib_has_kitti_intrinsics_and_stereo_offsets(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text(format_calib(KITTI_INTRINSICS))
    assert [line.split(":")[0] for line in path.read_text().splitlines()] == ["P0", "P1", "P2", "P3"]
    calib = read_kitti_calib(path)
    np.testing.assert_allclose(calib["P0"][:, :3], [[718.856, 0, 607.19], [0, 718.856, 185.22], [0, 0, 1]])
    baseline = camera_offset(calib, 1)[0, 3]
    assert 0.53 < baseline < 0.55
    offset2 = camera_offset(calib, 2)[:3, 3]
    assert -0.07 < offset2[0] < -0.05 and np.abs(offset2[1:]).max() < 0.01  # colour camera 6 cm left
    for camera in range(4):
        np.testing.assert_allclose(camera_offset(calib, camera), camera_offset_cam0(camera), atol=1e-9)
    small = read_calib_text(tmp_path, format_calib(SMALL))
    np.testing.assert_allclose(small["P0"][0, 0], 718.856 * 384 / 1241)
    np.testing.assert_allclose(small["P0"][1, 2], 185.22 * 128 / 376)
    np.testing.assert_allclose(camera_offset(small, 3), camera_offset_cam0(3), atol=1e-9)


def read_calib_text(folder, text):
    path = folder / "calib_small.txt"
    path.write_text(text)
    return read_kitti_calib(path)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_trajectory_drives_like_a_car(seed):
    frames = 600
    drive = make_drive(seed=seed, sequence="00", frames=frames)
    poses = drive.poses_world_cam
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(make_trajectory(seed=seed, sequence="00", frames=frames), poses)

    speeds = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) * FRAME_RATE_HZ
    assert speeds.max() <= 15.0 and speeds.max() > 7.0
    stopped = speeds < 0.05
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], stopped.astype(int), [0]]))))[::2]
    assert runs.max() >= 5, "expected a standstill of at least half a second"

    forward = drive.T_scene_cam[:, :3, 2]
    yaw = np.unwrap(np.arctan2(forward[:, 0], forward[:, 2]))
    assert np.degrees(yaw.max() - yaw.min()) > 80.0, "expected at least one turn"
    yaw_rate = np.diff(yaw) * FRAME_RATE_HZ
    assert np.abs(yaw_rate).max() < np.radians(60)
    assert np.abs(np.diff(yaw_rate)).max() < np.radians(15), "yaw rate should change smoothly"
    steps = np.degrees(rotation_angle(relative_motions(poses)[:, :3, :3]))
    assert steps.max() < 7.0

    # Pitch and roll against gravity stay small; the camera rides 1.65 m over the road.
    _, pitch, roll = np.degrees(matrix_to_euler(drive.T_scene_cam[:, :3, :3])).T
    assert np.abs(pitch).max() < 3.0 and np.abs(roll).max() < 3.0
    x, y, z = drive.T_scene_cam[:, :3, 3].T
    np.testing.assert_allclose(drive.grid.ground_y(x, z) - y, CAMERA_HEIGHT_M, atol=0.02)


def test_city_keeps_clear_of_the_drive(sequence):
    walls = sequence.scene.walls
    T_scene_cam = sequence.scene.T_scene_world @ sequence.poses_world_cam
    cams = T_scene_cam[:, [0, 2], 3]  # (N, 2)
    edge = walls.p1 - walls.p0
    w = np.clip(
        np.einsum("nij,ij->ni", cams[:, None] - walls.p0, edge) / np.einsum("ij,ij->i", edge, edge), 0, 1
    )
    closest = walls.p0 + w[..., None] * edge
    assert np.linalg.norm(cams[:, None] - closest, axis=2).min() > 1.5
    assert len(walls) > 500  # a city, not an empty plane


def test_depth_is_exact_for_a_known_wall(sequence):
    scene = sequence.scene
    # One wall 12 m ahead of the first camera, facing it, tall and wide.
    T = scene.T_scene_world
    forward = T[[0, 2], 2] / np.linalg.norm(T[[0, 2], 2])
    right = np.array([forward[1], -forward[0]])
    centre = T[[0, 2], 3] + 12.0 * forward
    walls = Walls(
        p0=(centre - 20 * right)[None],
        p1=(centre + 20 * right)[None],
        y_top=np.array([T[1, 3] - 30.0]),
        u0=np.array([scene.atlas.tiles["facade0"].x]),
        v0=np.array([float(scene.atlas.tiles["facade0"].y)]),
        texel_m=np.array([FACADE_TEXEL_M]),
        two_sided=np.array([False]),
    )
    lone = Scene(grid=scene.grid, walls=walls, atlas=scene.atlas, T_scene_world=scene.T_scene_world)
    _, depth = Renderer(scene=lone, intrinsics=SMALL).render(np.eye(4))
    # Camera-frame points of the wall pixels lie on the wall's plane, 12 m along the heading.
    v, u = np.mgrid[0 : SMALL.height, 0 : SMALL.width]
    rays = np.stack([(u - SMALL.cx) / SMALL.fx, (v - SMALL.cy) / SMALL.fy, np.ones_like(u, float)])
    points = np.einsum("ij,jhw->ihw", T[:3, :3], rays * depth) + T[:3, 3, None, None]
    along = (points[0] - T[0, 3]) * forward[0] + (points[2] - T[2, 3]) * forward[1]
    upper = v < SMALL.cy - 5  # above the horizon: all wall
    np.testing.assert_allclose(along[upper], 12.0, atol=1e-3)
    # Below the wall's foot the ground is nearer and the camera sits 1.65 m above it.
    ground = along < 11.9
    assert ground.mean() > 0.1
    heights = scene.grid.ground_y(points[0][ground], points[2][ground]) - points[1][ground]
    np.testing.assert_allclose(heights, 0.0, atol=1e-3)


def test_flow_is_exact_for_a_plane():
    depth = np.full((SMALL.height, SMALL.width), 8.0, np.float32)
    depth[:10] = np.inf
    T_next_cur = np.eye(4)
    T_next_cur[0, 3] = -0.4  # the camera moves 0.4 m right, points move left in its frame
    flow = flow_from_depth(depth, T_next_cur, SMALL)
    assert flow.shape == (2, SMALL.height, SMALL.width) and flow.dtype == np.float32
    assert np.isnan(flow[:, :10]).all()  # sky
    expected = -SMALL.fx * 0.4 / 8.0
    inside = np.isfinite(flow[0])
    np.testing.assert_allclose(flow[0][inside], expected, rtol=1e-5)
    np.testing.assert_allclose(flow[1][inside], 0.0, atol=1e-4)
    assert np.isnan(flow[0, 20, :3]).all()  # these pixels leave the image
    nearer = depth.copy()
    nearer[:, 100:200] = 2.0  # something close covers the middle of the next frame
    occluded = flow_from_depth(depth, T_next_cur, SMALL, depth_next=nearer)
    assert np.isnan(occluded[0, 50, 140]) and np.isfinite(occluded[0, 50, 300])


def warp_error(image_k, image_next, flow):
    """Mean gray error of frame k+1 warped back with the flow, over valid pixels; and without warping."""
    valid = np.isfinite(flow[0])
    v, u = np.mgrid[0 : flow.shape[1], 0 : flow.shape[2]].astype(np.float32)
    map_x = np.where(valid, u + flow[0], -1).astype(np.float32)
    map_y = np.where(valid, v + flow[1], -1).astype(np.float32)
    gray_k, gray_next = (
        cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) if im.ndim == 3 else im for im in (image_k, image_next)
    )
    warped = cv2.remap(gray_next, map_x, map_y, cv2.INTER_LINEAR)
    err = np.abs(warped.astype(float) - gray_k)[valid]
    still = np.abs(gray_next.astype(float) - gray_k)[valid]
    return valid.mean(), np.median(err), err.mean(), still.mean()


@pytest.mark.parametrize("frame", [40, 70])
def test_ground_truth_flow_warps_next_frame_onto_this_one(sequence, frame):
    renderer = Renderer(scene=sequence.scene, intrinsics=SMALL)
    poses = sequence.poses_world_cam
    image_k, depth_k = renderer.render(poses[frame])
    image_next, depth_next = renderer.render(poses[frame + 1])
    assert sequence.speeds_mps[frame] > 3.0  # a moving pair, with parallax
    flow = flow_from_depth(depth_k, invert(poses[frame + 1]) @ poses[frame], SMALL, depth_next=depth_next)
    valid, median, mean, still = warp_error(image_k, image_next, flow)
    assert valid > 0.6
    assert np.nanmax(np.abs(flow)) > 5.0
    assert median <= 2.0 and mean < 0.35 * still, (median, mean, still)
    # A flow from the wrong motion (half the true one) does clearly worse.
    half = np.eye(4)
    half[:3, 3] = 0.5 * (invert(poses[frame + 1]) @ poses[frame])[:3, 3]
    wrong = flow_from_depth(depth_k, half, SMALL, depth_next=depth_next)
    assert warp_error(image_k, image_next, wrong)[2] > 1.5 * mean


def test_dis_flow_can_track_the_textures(sequence):
    renderer = Renderer(scene=sequence.scene, intrinsics=SMALL)
    poses = sequence.poses_world_cam
    image_k, depth_k = renderer.render(poses[70])
    image_next, depth_next = renderer.render(poses[71])
    truth = flow_from_depth(depth_k, invert(poses[71]) @ poses[70], SMALL, depth_next=depth_next)
    gray = [cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) for im in (image_k, image_next)]
    estimate = DisFlow(preset="medium").flow_gray(*gray)
    valid = np.isfinite(truth[0])
    epe = np.linalg.norm(estimate - truth, axis=0)[valid]
    magnitude = np.linalg.norm(truth, axis=0)[valid]
    assert np.median(epe) < 0.5 and epe.mean() < 0.2 * magnitude.mean(), (np.median(epe), epe.mean())


def test_rendering_is_deterministic_and_sequences_differ(sequence):
    again = make_sequence(seed=3, sequence="00", frames=80)
    other = make_sequence(seed=3, sequence="01", frames=80)
    np.testing.assert_array_equal(again.poses_world_cam, sequence.poses_world_cam)
    image, depth = Renderer(scene=sequence.scene, intrinsics=SMALL).render(sequence.poses_world_cam[20])
    image2, depth2 = Renderer(scene=again.scene, intrinsics=SMALL).render(again.poses_world_cam[20])
    np.testing.assert_array_equal(image, image2)
    np.testing.assert_array_equal(depth, depth2)
    assert np.abs(other.poses_world_cam[-1, :3, 3] - sequence.poses_world_cam[-1, :3, 3]).max() > 1.0
    image3, _ = Renderer(scene=other.scene, intrinsics=SMALL).render(sequence.poses_world_cam[20])
    assert np.abs(image3.astype(int) - image).mean() > 10


def test_dataset_layout_opens_as_kitti_for_both_cameras(dataset):
    out, written = dataset
    assert written == [out / "sequences" / "00", out / "sequences" / "01"]
    for name in ("00", "01"):
        gray = open_sequence(out, name, camera=0)
        colour = open_sequence(out, name, camera=2)
        assert len(gray) == len(colour) == 6
        np.testing.assert_allclose(gray.times_s, np.arange(6) * 0.1, atol=1e-9)
        np.testing.assert_allclose(read_times(out / "sequences" / name / "times.txt"), gray.times_s)
        first = cv2.imread(str(gray.image_paths[0]), cv2.IMREAD_UNCHANGED)
        assert first.shape == (64, 192) and first.dtype == np.uint8
        assert cv2.imread(str(colour.image_paths[0]), cv2.IMREAD_UNCHANGED).shape == (64, 192, 3)
        np.testing.assert_allclose(gray.poses_world_cam[0], np.eye(4), atol=1e-9)
        # Camera 2 rides with camera 0: its poses are camera 0's seen from 6 cm to the left.
        np.testing.assert_allclose(
            colour.poses_world_cam[:, :3, :3], gray.poses_world_cam[:, :3, :3], atol=1e-9
        )
        np.testing.assert_allclose(colour.T_cam0_cam, camera_offset_cam0(2), atol=1e-9)
    assert not np.allclose(
        read_kitti_poses(out / "poses" / "00.txt"), read_kitti_poses(out / "poses" / "01.txt")
    )


def test_saved_images_are_the_renders_of_the_saved_poses(dataset):
    out, _ = dataset
    seq = make_sequence(seed=5, sequence="01", frames=6)
    calib = read_kitti_calib(out / "sequences" / "01" / "calib.txt")
    K = calib["P0"][:, :3]
    intrinsics = CameraIntrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], 192, 64)
    renderer = Renderer(scene=seq.scene, intrinsics=intrinsics)
    gray, colour = open_sequence(out, "01", camera=0), open_sequence(out, "01", camera=2)
    for k in (0, 5):
        bgr, _ = renderer.render(gray.poses_world_cam[k])
        saved = cv2.imread(str(gray.image_paths[k]), cv2.IMREAD_GRAYSCALE)
        assert np.mean(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) == saved) > 0.99
        # Camera 2's world is its own first frame: T_world0_cam2 = T_cam0_cam2 @ T_world2_cam2.
        bgr2, _ = renderer.render(colour.T_cam0_cam @ colour.poses_world_cam[k])
        saved2 = cv2.imread(str(colour.image_paths[k]), cv2.IMREAD_COLOR)
        assert np.mean(bgr2 == saved2) > 0.99
        other_view = cv2.cvtColor(bgr2, cv2.COLOR_BGR2GRAY).astype(float)
        assert np.abs(other_view - saved).mean() > 1.0  # camera 2 is not camera 0


def test_saved_flow_files(dataset):
    out, _ = dataset
    seq_dir = out / "sequences" / "00"
    files = sorted((seq_dir / "flow_0").glob("*.npy"))
    assert [f.name for f in files] == [f"{k:06d}.npy" for k in range(5)]
    flow = np.load(files[2])
    assert flow.shape == (2, 64, 192) and flow.dtype == np.float32
    assert np.isnan(flow).any() and np.isfinite(flow).mean() > 0.5
    images = [cv2.imread(str(seq_dir / "image_0" / f"{k:06d}.png"), cv2.IMREAD_GRAYSCALE) for k in (2, 3)]
    _, median, mean, still = warp_error(images[0], images[1], flow)
    assert median <= 2.0 and mean <= still


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"frames": 1}, "at least 2"),
        ({"sequences": []}, "no sequences"),
        ({"sequences": ["0/1"]}, "bad sequence name"),
        ({"sequences": ["00", "00"]}, "repeat"),
        ({"width": 8}, "out of range"),
        ({"seed": -1}, "seed must be 0 or more"),
    ],
)
def test_bad_requests_are_input_errors(tmp_path, options, message):
    request = {"sequences": ["00"], "frames": 3, "seed": 0, **options}
    with pytest.raises(InputError, match=message):
        generate_dataset(tmp_path / "out", **request)
    assert not (tmp_path / "out").exists()


def test_unwritable_output_is_an_input_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(InputError, match="cannot create output folder"):
        generate_dataset(blocker / "out", sequences=["00"], frames=2, seed=0, width=64, height=32)

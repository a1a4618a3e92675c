"""Drives along a given trajectory: exact poses, a world that keeps clear of the path, randomised looks."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from deepvo.runtime.camera.intrinsics import KITTI_INTRINSICS
from deepvo.runtime.cli.synth import app
from deepvo.runtime.errors import InputError
from deepvo.runtime.poses.formats import read_kitti_poses, write_kitti_poses
from deepvo.runtime.poses.se3 import invert
from deepvo.runtime.synth import (
    flow_from_depth,
    generate_dataset,
    load_path,
    make_path_sequence,
    make_trajectory,
)
from deepvo.runtime.synth.city import CLEARANCE_M
from deepvo.runtime.synth.look import NEUTRAL, Look
from deepvo.runtime.synth.render import Renderer

SMALL = KITTI_INTRINSICS.scaled(width=384, height=128)


@pytest.fixture(scope="module")
def pose_file(tmp_path_factory) -> Path:
    """A 90-frame drive with turns and stops, not at the identity at frame 0, as a KITTI file."""
    poses = make_trajectory(seed=4, sequence="00", frames=90)
    offset = np.eye(4)
    offset[:3, :3] = cv2.Rodrigues(np.array([0.01, 0.7, -0.02]))[0]
    offset[:3, 3] = (30.0, -2.0, 55.0)
    path = tmp_path_factory.mktemp("poses") / "07.txt"
    write_kitti_poses(path, offset @ poses, digits=17)
    return path


def _distance_to_walls(walls, points_xz: np.ndarray) -> np.ndarray:
    """Horizontal distance from each point to the nearest wall segment."""
    a, ab = walls.p0[None], (walls.p1 - walls.p0)[None]  # (1, W, 2)
    p = points_xz[:, None]  # (P, 1, 2)
    t = np.clip(np.sum((p - a) * ab, axis=2) / np.sum(ab * ab, axis=2), 0.0, 1.0)
    return np.min(np.linalg.norm(p - (a + t[..., None] * ab), axis=2), axis=1)


def test_load_path_rebases_onto_the_start_frame_unless_it_is_the_identity(pose_file):
    raw = read_kitti_poses(pose_file)
    poses = load_path(pose_file, start=10, frames=50)
    assert poses.shape == (50, 4, 4)
    np.testing.assert_allclose(poses, invert(raw[10]) @ raw[10:60], atol=1e-12)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    # The relative motions are the input's, whatever the re-basing.
    np.testing.assert_allclose(invert(poses[:-1]) @ poses[1:], invert(raw[10:59]) @ raw[11:60], atol=1e-9)
    identity_start = invert(raw[0]) @ raw
    path = pose_file.with_name("identity.txt")
    write_kitti_poses(path, identity_start, digits=17)
    np.testing.assert_array_equal(load_path(path), read_kitti_poses(path))  # used exactly as read
    for kwargs, match in (
        ({"start": 90}, "--start"),
        ({"start": 80, "frames": 20}, "--frames"),
        ({"frames": 1}, "--frames"),
    ):
        with pytest.raises(InputError, match=match):
            load_path(pose_file, **kwargs)


def test_written_poses_equal_the_input_and_frames_cover_them(pose_file, tmp_path):
    poses = load_path(pose_file, start=5, frames=40)
    generate_dataset(tmp_path, sequences=["a"], frames=0, seed=1, width=192, height=64, path_poses=poses)
    written = read_kitti_poses(tmp_path / "poses" / "a.txt")
    assert np.abs(written - poses).max() < 1e-9
    assert len(list((tmp_path / "sequences" / "a" / "image_0").glob("*.png"))) == 40
    assert len((tmp_path / "sequences" / "a" / "times.txt").read_text().splitlines()) == 40


def test_the_world_keeps_clear_of_the_path_and_the_camera_rides_at_its_height(pose_file):
    poses = load_path(pose_file)
    seq = make_path_sequence(seed=2, sequence="x", poses_world_cam=poses)
    np.testing.assert_array_equal(seq.poses_world_cam, poses)
    walls = seq.scene.walls
    assert len(walls) > 200  # buildings, kerbs, lights, vehicles
    # Every point on the path, between frames too, is clear of every wall.
    fine = np.concatenate([np.linspace(a, b, 5) for a, b in zip(poses[:-1, :3, 3], poses[1:, :3, 3])])
    assert _distance_to_walls(walls, fine[:, [0, 2]]).min() >= CLEARANCE_M - 0.05
    # The ground plane under each camera is about 1.65 m below it (the draw varies it by +-8 cm).
    terrain = seq.scene.terrain
    heights = np.array([terrain.ground_y(T[0, 3], T[2, 3]) - T[1, 3] for T in poses])
    assert 1.5 < heights.min() and heights.max() < 1.8 and np.ptp(heights) < 0.1
    # Buildings line both sides: walls are found left and right of the path within 40 m.
    mid = poses[len(poses) // 2]
    right = mid[:3, 0][[0, 2]]
    lateral = (walls.p0 - mid[[0, 2], 3]) @ right
    assert (lateral > 2).sum() > 10 and (lateral < -2).sum() > 10


def test_worlds_are_fixed_by_seed_and_name_and_differ_between_names(pose_file):
    poses = load_path(pose_file, frames=30)
    a = make_path_sequence(seed=2, sequence="x", poses_world_cam=poses).scene
    b = make_path_sequence(seed=2, sequence="x", poses_world_cam=poses).scene
    c = make_path_sequence(seed=2, sequence="y", poses_world_cam=poses).scene
    np.testing.assert_array_equal(a.walls.p0, b.walls.p0)
    np.testing.assert_array_equal(a.atlas.image, b.atlas.image)
    assert len(a.walls) != len(c.walls) or not np.array_equal(a.walls.p0, c.walls.p0)


def test_ground_truth_flow_warps_the_next_frame_onto_this_one(pose_file):
    poses = load_path(pose_file)
    seq = make_path_sequence(seed=2, sequence="x", poses_world_cam=poses)
    renderer = Renderer(scene=seq.scene, intrinsics=SMALL)
    k = 40
    image_k, depth_k = renderer.render(poses[k])
    image_n, depth_n = renderer.render(poses[k + 1])

    def warp_error(T_next_cur: np.ndarray) -> float:
        flow = flow_from_depth(depth_k, T_next_cur, SMALL, depth_next=depth_n)
        u, v = np.meshgrid(
            np.arange(SMALL.width, dtype=np.float32), np.arange(SMALL.height, dtype=np.float32)
        )
        warped = cv2.remap(image_n, u + np.nan_to_num(flow[0]), v + np.nan_to_num(flow[1]), cv2.INTER_LINEAR)
        valid = np.isfinite(flow[0])
        assert valid.mean() > 0.2  # the ground and the walls, not the sky
        return float(np.median(np.abs(warped.astype(float) - image_k.astype(float)).mean(axis=2)[valid]))

    truth = warp_error(invert(poses[k + 1]) @ poses[k])
    assert np.linalg.norm(poses[k + 1, :3, 3] - poses[k, :3, 3]) > 0.3  # the camera moves here
    assert truth < 4.0
    assert warp_error(invert(poses[k + 6]) @ poses[k]) > 2 * truth  # a wrong motion does not warp


def test_looks_are_drawn_per_sequence_and_change_only_pixels():
    rng = np.random.default_rng(0)
    image = (rng.random((64, 96, 3)) * 255).astype(np.uint8)
    assert NEUTRAL.apply(image, rng=rng) is image
    look = Look.draw(np.random.default_rng(1))
    assert look == Look.draw(np.random.default_rng(1)) and look != Look.draw(np.random.default_rng(2))
    once = look.apply(image, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(once, look.apply(image, rng=np.random.default_rng(5)))
    assert once.shape == image.shape and once.dtype == np.uint8 and not np.array_equal(once, image)
    # Motion blur follows the given image motion: a horizontal flow smears along x only.
    stripes = np.zeros((32, 64, 3), np.uint8)
    stripes[:, ::8] = 255
    flow = np.zeros((2, 32, 64), np.float32)
    flow[0] = 6.0
    blurred = Look(blur_fraction=1.0).apply(stripes, rng=rng, flow_exposure=flow)
    assert np.all(blurred[:, 2:8].max(axis=2) > 0)  # light spread between the stripes
    np.testing.assert_array_equal(blurred[0], blurred[-1])  # nothing moved vertically


def test_randomized_sequences_differ_in_look_but_not_in_poses(pose_file, tmp_path):
    poses = load_path(pose_file, frames=12)
    for name, randomize in (("plain", False), ("rand", True)):
        generate_dataset(
            tmp_path,
            sequences=[name],
            frames=0,
            seed=1,
            width=192,
            height=64,
            path_poses=poses,
            randomize=randomize,
            video=True,
        )
    np.testing.assert_array_equal(
        read_kitti_poses(tmp_path / "poses" / "plain.txt"), read_kitti_poses(tmp_path / "poses" / "rand.txt")
    )
    look = Look.draw(np.random.default_rng(np.random.SeedSequence([1, *b"rand"]).spawn(4)[3]))
    assert not look.is_neutral
    assert (tmp_path / "videos" / "rand.mp4").stat().st_size > 0


def test_cli_drives_a_pose_file_and_names_the_sequence_after_it(pose_file, tmp_path):
    runner = CliRunner()
    out = tmp_path / "out"
    args = [
        str(out),
        "--poses",
        str(pose_file),
        "--start",
        "3",
        "--frames",
        "10",
        "--width",
        "96",
        "--height",
        "32",
    ]
    result = runner.invoke(app, [*args, "--quiet"])
    assert result.exit_code == 0, result.output
    assert result.output.strip() == str(out / "sequences" / "07")
    written = read_kitti_poses(out / "poses" / "07.txt")
    assert np.abs(written - load_path(pose_file, start=3, frames=10)).max() < 1e-9
    bad = runner.invoke(app, [str(out), "--start", "3"])
    assert bad.exit_code == 1 and "--start needs --poses" in bad.output
    beyond = runner.invoke(app, [str(out), "--poses", str(pose_file), "--start", "95"])
    assert beyond.exit_code == 1 and "--start 95 out of range" in beyond.output


def test_a_real_kitti_trajectory_renders_with_its_poses_exact(tmp_path, shared_file):
    kitti_05 = shared_file("kitti_gt_poses/05.txt")
    poses = load_path(kitti_05, start=1200, frames=25)
    generate_dataset(tmp_path, sequences=["05"], frames=0, seed=0, width=96, height=32, path_poses=poses)
    raw = read_kitti_poses(kitti_05)
    assert (
        np.abs(read_kitti_poses(tmp_path / "poses" / "05.txt") - invert(raw[1200]) @ raw[1200:1225]).max()
        < 1e-9
    )

"""Two-view geometry from flow: exact synthetic flow, standstill, pure rotation, squashed frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from deepvo.runtime.camera.intrinsics import KITTI_INTRINSICS, CameraIntrinsics
from deepvo.runtime.motion.epipolar import (
    estimate_two_view,
    percentile,
    rotation_only,
    texture_score,
    textured_correspondences,
)
from deepvo.runtime.poses.se3 import euler_to_matrix, invert
from deepvo.runtime.sources.kitti import open_sequence
from deepvo.runtime.synth import generate_dataset

WIDTH, HEIGHT = 384, 128


def rotation_angle(R: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


@pytest.fixture(scope="module")
def exact_flow_drive(tmp_path_factory):
    """A vo-synth drive at 384x128 with its exact camera-0 flow: (sequence, flows, camera)."""
    out = tmp_path_factory.mktemp("synth-flow")
    generate_dataset(out, sequences=["00"], frames=12, seed=3, width=WIDTH, height=HEIGHT, flow=True)
    sequence = open_sequence(out, "00")
    flows = [np.load(out / "sequences" / "00" / "flow_0" / f"{k:06d}.npy") for k in range(len(sequence) - 1)]
    return sequence, flows, KITTI_INTRINSICS.scaled(width=WIDTH, height=HEIGHT)


def test_exact_flow_gives_the_true_rotation_and_direction(exact_flow_drive):
    sequence, flows, camera = exact_flow_drive
    checked = 0
    for k, flow in enumerate(flows):
        T_prev_curr = invert(sequence.poses_world_cam[k]) @ sequence.poses_world_cam[k + 1]
        distance = np.linalg.norm(T_prev_curr[:3, 3])
        pair = estimate_two_view(flow, camera)
        if distance < 0.2:  # the drive may start slowly: too little parallax is reported, not guessed
            assert pair.status in ("essential", "low_parallax", "static")
            continue
        assert pair.status == "essential", (k, pair.status)
        assert rotation_angle(pair.R_prev_curr.T @ T_prev_curr[:3, :3]) < 1e-3
        direction = T_prev_curr[:3, 3] / distance
        assert np.linalg.norm(pair.t_prev_curr_unit) == pytest.approx(1.0)
        assert float(np.arccos(np.clip(pair.t_prev_curr_unit @ direction, -1, 1))) < 5e-3
        checked += 1
    assert checked >= len(flows) // 2


def scene_flow(camera: CameraIntrinsics, R_prev_curr: np.ndarray, t_prev_curr: np.ndarray) -> np.ndarray:
    """Exact (2, H, W) flow of a road plane 1.65 m below and a wall 30 m ahead, for the motion T_prev_curr."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
    x, y = (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy
    depth = np.where(y > 0.055, np.minimum(1.65 / np.maximum(y, 1e-9), 30.0), 30.0)
    X = np.stack([x * depth, y * depth, depth], axis=-1)  # (H, W, 3) in the previous camera
    X_curr = (X - t_prev_curr) @ R_prev_curr  # R^T (X - t), row vectors
    u2 = camera.fx * X_curr[..., 0] / X_curr[..., 2] + camera.cx
    v2 = camera.fy * X_curr[..., 1] / X_curr[..., 2] + camera.cy
    return np.stack([u2 - u, v2 - v]).astype(np.float32)


def checkered_speckle(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A (HEIGHT, WIDTH) uint8 frame of speckled blocks between flat grey ones, and the speckled pixels' mask."""
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH]
    textured = (u // 24 + v // 16) % 2 == 0
    gray = np.full((HEIGHT, WIDTH), 120, np.uint8)
    gray[textured] = np.random.default_rng(seed).integers(0, 255, int(textured.sum()))
    return gray, textured


def test_textured_correspondences_keep_the_best_textured_share_of_the_grid():
    gray, textured = checkered_speckle()
    flow = np.zeros((2, HEIGHT, WIDTH), np.float32)
    score = texture_score(gray)
    p1, p2 = textured_correspondences(flow, score, step_px=7, border_px=4, share=0.5)
    v, u = np.mgrid[4 : HEIGHT - 4 : 7, 4 : WIDTH - 4 : 7]
    assert abs(len(p1) - u.size // 2) <= 2 and np.array_equal(p1, p2)
    kept = np.zeros((HEIGHT, WIDTH), bool)
    kept[p1[:, 1].astype(int), p1[:, 0].astype(int)] = True
    assert score[v, u][kept[v, u]].min() >= score[v, u][~kept[v, u]].max()
    # Flat blocks have texture only where the speckle is in reach: the points kept are the speckle's.
    assert textured[kept].mean() > 0.9


def test_a_mostly_flat_frame_still_keeps_only_the_share_asked_for():
    # A frame flat over most of it (sky, a dark night, black borders) scores zero there: a threshold
    # on the score would keep every flat point; the share kept is still the share asked for.
    gray = np.full((HEIGHT, WIDTH), 120, np.uint8)
    gray[:, :64] = np.random.default_rng(1).integers(0, 255, (HEIGHT, 64))
    score = texture_score(gray)
    flow = np.zeros((2, HEIGHT, WIDTH), np.float32)
    p1, _ = textured_correspondences(flow, score, step_px=7, border_px=4, share=0.5)
    v, u = np.mgrid[4 : HEIGHT - 4 : 7, 4 : WIDTH - 4 : 7]
    assert (score[v, u] == 0).mean() > 0.5  # the flat part ties at zero
    assert len(p1) == int(np.ceil(0.5 * u.size))
    textured = score[v, u] > 0
    kept = score[p1[:, 1].astype(int), p1[:, 0].astype(int)]
    assert (kept > 0).sum() == textured.sum()  # every textured point is among them


def test_flow_smoothed_into_flat_regions_bends_the_grid_and_not_the_textured_points():
    # Dense flow where the image cannot pin it (asphalt, sky, along a lane line) is the neighbours'
    # smoothed in. Exact where the frame is speckled and blurred elsewhere, the whole grid's
    # direction is off by a fifth of a degree; the textured half's stays within a twentieth.
    camera = KITTI_INTRINSICS.scaled(width=WIDTH, height=HEIGHT)
    R, t = euler_to_matrix(np.array([0.004, 0.001, 0.0])), np.array([0.0, 0.0, 1.0])
    exact = scene_flow(camera, R, t)
    gray, textured = checkered_speckle()
    smoothed = np.stack([cv2.GaussianBlur(f, (0, 0), 8.0) for f in exact])
    flow = np.where(textured, exact, smoothed)
    errors = {}
    for name, texture in (("grid", None), ("textured", texture_score(gray))):
        pair = estimate_two_view(flow, camera, texture=texture)
        assert pair.status == "essential"
        errors[name] = np.degrees(np.arccos(np.clip(pair.t_prev_curr_unit @ t, -1, 1)))
    assert errors["grid"] > 0.1 and errors["textured"] < 0.05, errors
    with pytest.raises(ValueError, match="texture of shape"):
        estimate_two_view(flow, camera, texture=texture_score(gray)[:-1])


@pytest.mark.parametrize("n", [1, 2, 7, 456])
def test_percentile_is_numpys(n):
    values = np.random.default_rng(n).exponential(size=n)
    for q in (0.0, 12.5, 50.0, 80.0, 95.0, 100.0):
        assert percentile(values, q) == pytest.approx(np.percentile(values, q), rel=1e-12, abs=1e-15)


def test_standstill_is_static():
    camera = KITTI_INTRINSICS.scaled(width=WIDTH, height=HEIGHT)
    noise = np.random.default_rng(0).normal(0.0, 0.03, (2, HEIGHT, WIDTH)).astype(np.float32)
    pair = estimate_two_view(noise, camera)
    assert pair.status == "static"


def test_pure_rotation_is_low_parallax_not_a_direction():
    camera = KITTI_INTRINSICS.scaled(width=WIDTH, height=HEIGHT)
    R = euler_to_matrix(np.array([0.03, 0.005, 0.0]))
    pair = estimate_two_view(scene_flow(camera, R, np.zeros(3)), camera)
    assert pair.status == "low_parallax"
    assert rotation_angle(pair.R_prev_curr.T @ R) < 1e-4  # the rotation alone is still exact
    assert not pair.t_prev_curr_unit.any()


def test_rotation_only_ignores_a_moving_object():
    camera = KITTI_INTRINSICS.scaled(width=WIDTH, height=HEIGHT)
    R = euler_to_matrix(np.array([-0.02, 0.01, 0.003]))
    flow = scene_flow(camera, R, np.zeros(3))
    flow[:, 40:90, 150:230] += np.array([6.0, -1.0], np.float32)[:, None, None]  # a passing van
    v, u = np.mgrid[4 : HEIGHT - 4 : 10, 4 : WIDTH - 4 : 10]
    p1 = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
    p2 = p1 + flow[:, v, u].reshape(2, -1).T
    assert (
        rotation_angle(rotation_only(camera.undistort_points(p1), camera.undistort_points(p2)).T @ R) < 1e-4
    )


def test_squashed_16_9_frame_keeps_its_geometry():
    # A 1280x720 camera squashed whole into 384x128 (what preprocess_frame does): fy != fx at the
    # model's size, and the anisotropic K still gives the true motion.
    source = CameraIntrinsics(fx=1000.0, fy=1000.0, cx=640.0, cy=360.0, width=1280, height=720)
    camera = source.scaled(width=WIDTH, height=HEIGHT)
    assert camera.fy / camera.fx == pytest.approx((128 / 720) / (384 / 1280))
    R = euler_to_matrix(np.array([0.02, -0.004, 0.002]))
    t = np.array([0.05, -0.01, 1.0])
    pair = estimate_two_view(scene_flow(camera, R, t), camera)
    assert pair.status == "essential"
    assert rotation_angle(pair.R_prev_curr.T @ R) < 1e-3
    assert float(np.arccos(pair.t_prev_curr_unit @ (t / np.linalg.norm(t)))) < 5e-3
    # Treating the squashed frame as square-pixelled (the wrong K) bends the motion.
    square = CameraIntrinsics(camera.fx, camera.fx, camera.cx, camera.cy, WIDTH, HEIGHT)
    wrong = estimate_two_view(scene_flow(camera, R, t), square)
    assert (
        not wrong.ok
        or float(np.arccos(np.clip(wrong.t_prev_curr_unit @ (t / np.linalg.norm(t)), -1, 1))) > 5e-3
    )

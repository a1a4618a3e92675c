"""vo-run --flow-preview's parts: the Middlebury colour wheel, the bounded sampler, the PNG grid."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from deepvo.runtime.errors import InputError
from deepvo.runtime.outputs.flow_preview import (
    FlowSampler,
    colour_wheel,
    flow_to_colour,
    save_flow_preview,
    source_flow,
)
from deepvo.runtime.poses.records import PoseRecord
from deepvo.runtime.sources.frames import Frame


def record(frame: int) -> PoseRecord:
    return PoseRecord(frame=frame, time_s=frame / 10.0, T_world_cam=np.eye(4), distance_m=0.0, motion="head")


def test_the_colours_are_torchvisions_flow_to_image():
    torch = pytest.importorskip(
        "torch", reason="compares with torchvision, from the train extra: pip install 'deepvo[train]'"
    )
    flow_to_image = pytest.importorskip(
        "torchvision.utils", reason="needs the train extra: pip install 'deepvo[train]'"
    ).flow_to_image
    rng = np.random.default_rng(0)
    flow = (rng.normal(size=(2, 30, 50)) * 4).astype(np.float32)
    expected = flow_to_image(torch.from_numpy(flow)).numpy().transpose(1, 2, 0)
    np.testing.assert_array_equal(flow_to_colour(flow.transpose(1, 2, 0)), expected)


def test_still_is_white_and_colour_grows_with_magnitude_along_one_hue():
    assert len(colour_wheel()) == 55
    flow = np.zeros((1, 5, 2))
    flow[0, :, 0] = [0.0, 1.0, 2.0, 3.0, 4.0]  # rightwards, growing
    rgb = flow_to_colour(flow, max_norm=4.0)[0].astype(int)
    np.testing.assert_array_equal(rgb[0], [255, 255, 255])
    saturation = rgb.max(axis=1) - rgb.min(axis=1)
    assert np.all(np.diff(saturation) > 0) and saturation[-1] > 200
    # Opposite directions at full magnitude get far apart colours.
    opposite = flow_to_colour(np.array([[[4.0, 0.0], [-4.0, 0.0]]]), max_norm=4.0)[0].astype(int)
    assert np.abs(opposite[0] - opposite[1]).sum() > 300


def test_model_flow_scales_back_to_source_pixels():
    flow = np.zeros((1, 2, 16, 48), np.float32)
    flow[0, 0], flow[0, 1] = 1.0, 2.0  # 1 px right, 2 px down at 48x16
    uv = source_flow(flow, source_size=(480, 64), size=(96, 32))
    assert uv.shape == (32, 96, 2)
    np.testing.assert_allclose(uv[..., 0], 10.0)  # 480 / 48
    np.testing.assert_allclose(uv[..., 1], 8.0)  # 64 / 16


def test_the_sampler_keeps_evenly_spaced_pairs_in_bounded_memory():
    sampler = FlowSampler(rows=4, tile_width=32)
    image, flow = np.zeros((20, 40, 3), np.uint8), np.zeros((1, 2, 8, 16), np.float32)
    sampler(Frame(0, 0.0, image), record(0), None)  # the start has no pair: not kept
    most = 0
    for k in range(1, 1001):
        sampler(Frame(k, k / 10.0, image), record(k), flow)
        most = max(most, len(sampler.kept))
    assert most <= 4 * 4 + 1
    frames = [frame for _, frame, _, _ in sampler.chosen()]
    assert len(frames) == 4 and frames[0] == 1 and frames[-1] > 800
    gaps = np.diff(frames)
    assert gaps.min() > 0 and gaps.max() <= 1.5 * gaps.min()
    # A short stream shows every pair it had.
    short = FlowSampler(rows=4, tile_width=32)
    for k in range(3):
        short(Frame(k, k / 10.0, image), record(k), flow)
    assert [frame for _, frame, _, _ in short.chosen()] == [0, 1, 2]


def test_the_grid_is_a_readable_png_with_frames_beside_their_flow(tmp_path):
    sampler = FlowSampler(rows=3, tile_width=120)
    gray = np.full((60, 120), 90, np.uint8)  # gray source frames (KITTI) become BGR tiles
    for k in range(6):
        flow = np.zeros((1, 2, 15, 30), np.float32)
        flow[0, 0, :, 15:] = k  # the right half moves right, more each pair
        sampler(Frame(k, k / 10.0, gray), record(k), flow)
    path = save_flow_preview(tmp_path / "f.png", sampler, title="test")
    grid = cv2.imread(str(path))
    rows = 3
    assert grid.shape[1] == 240 and grid.shape[0] > rows * 60
    tile = grid[2 * 60 : 3 * 60]  # the last row: frame 4 or 5
    frame_tile, flow_tile = tile[:, :120], tile[:, 120:]
    assert np.all(frame_tile[40:, :].astype(int) - 90 == 0)  # the frame as it was, below the label
    still, moving = flow_tile[40:, 10:50], flow_tile[40:, 70:110]
    assert np.all(still == 255) and np.ptp(moving.reshape(-1, 3).mean(axis=0)) > 100


def test_a_stream_without_pairs_has_no_preview(tmp_path):
    with pytest.raises(InputError, match="fewer than two usable frames"):
        save_flow_preview(tmp_path / "f.png", FlowSampler())
    assert not (tmp_path / "f.png").exists()

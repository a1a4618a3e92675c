"""The Python API: `deepvo.track` and `track_frames`, the same poses as vo-run, a real generator that lets go."""

from __future__ import annotations

import collections.abc
import csv
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import deepvo
from deepvo import InputError, PoseRecord, Track, track, track_frames
from deepvo.runtime.camera.intrinsics import KITTI_INTRINSICS
from deepvo.runtime.poses.formats import format_kitti_row
from deepvo.runtime.sources.video import VideoSource

pytest.importorskip(
    "onnx", reason="builds its test models with onnx: pip install 'deepvo[export]' (or onnx alone)"
)

KITTI_SEQ = Path("kitti_clip") / "sequences" / "06"
ORIGIN = (49.049526, 8.396598)


@pytest.fixture(scope="module")
def flow_model(make_model) -> Path:
    """A model whose forward motion follows the mean flow, so poses depend on every image."""
    return make_model(motion=(0.01, 0.0, 0.0, 0.0, 0.0, 1.0), flow_gain=0.5)


def write_video(path: Path, frames: list[np.ndarray]) -> Path:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (w, h))
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


def test_api_and_vo_run_give_identical_poses_on_the_kitti_clip(shared_data, flow_model, tmp_path):
    sequence = shared_data / KITTI_SEQ
    poses = list(track(sequence, model=flow_model, origin=ORIGIN, heading=350, provider="cpu"))
    prefix = tmp_path / "cli"
    result = subprocess.run(
        [
            Path(sys.executable).with_name("vo-run"),
            sequence,
            "--model",
            flow_model,
            "--out",
            prefix,
            "--origin",
            f"{ORIGIN[0]},{ORIGIN[1]}",
            "--heading",
            "350",
            "--provider",
            "cpu",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert len(poses) == 51 and all(isinstance(p, PoseRecord) for p in poses)
    # Byte for byte the same KITTI rows, so the same float64 poses up to the file's precision.
    cli_rows = Path(f"{prefix}.kitti.txt").read_text().splitlines()
    assert cli_rows == [format_kitti_row(p.T_world_cam) for p in poses]
    with open(f"{prefix}.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["frame"]) for r in rows] == [p.frame for p in poses]
    assert [r["time_s"] for r in rows] == [f"{p.time_s:.6f}" for p in poses]
    assert [(r["lat"], r["lon"]) for r in rows] == [(f"{p.lat:.9f}", f"{p.lon:.9f}") for p in poses]
    # The clip's frames moved the poses: not the model's constant 1 m per frame.
    steps = np.linalg.norm(np.diff([p.position_xyz for p in poses], axis=0), axis=1)
    assert np.ptp(steps) > 0.01


def test_numpy_frames_give_the_poses_of_the_same_images_on_disk(flow_model, tmp_path, make_frames):
    images = make_frames(8)
    folder = tmp_path / "frames"
    folder.mkdir()
    for k, image in enumerate(images):
        cv2.imwrite(str(folder / f"{k:06d}.png"), image)
    from_disk = list(track(folder, model=flow_model, fps=10.0, provider="cpu"))
    in_memory = list(track_frames(images, model=flow_model, fps=10.0, provider="cpu"))
    as_rgb = list(track_frames((im[:, :, ::-1] for im in images), model=flow_model, fps=10.0, colour="rgb"))
    assert len(from_disk) == len(in_memory) == len(as_rgb) == 8
    for a, b, c in zip(from_disk, in_memory, as_rgb):
        assert a.frame == b.frame == c.frame and a.time_s == b.time_s == c.time_s
        np.testing.assert_array_equal(a.T_world_cam, b.T_world_cam)
        np.testing.assert_array_equal(a.T_world_cam, c.T_world_cam)
    assert in_memory[-1].lat is None and in_memory[-1].lon is None  # no origin


def test_gray_and_16_bit_frames_are_accepted(tiny_model, make_frames):
    images = make_frames(4)
    frames = [
        images[0][:, :, 0],
        images[1].astype(np.uint16) * 257,
        images[2],
        images[3].astype(np.float32) / 255,
    ]
    # The tiny model's training camera (KITTI's field of view): every pair of the pan is then essential.
    poses = track_frames(frames, model=tiny_model, origin=ORIGIN, hfov_deg=KITTI_INTRINSICS.hfov_deg)
    out = list(poses)
    assert [p.frame for p in out] == [0, 1, 2, 3] and poses.stats.skipped == 0
    assert out[-1].distance_m == pytest.approx(3.0) and out[-1].lat > ORIGIN[0] - 1e-3


def test_a_frame_that_is_not_an_array_is_an_input_error(tiny_model, make_frames):
    with pytest.raises(InputError, match="frame 1: expected a numpy array"):
        list(track_frames([make_frames(1)[0], "not an image"], model=tiny_model))


def test_closing_early_releases_the_video(tiny_model, tmp_path, make_frames):
    video = write_video(tmp_path / "drive.mp4", make_frames(20, height=48, width=80))
    poses = track(video, model=tiny_model)
    assert isinstance(poses, collections.abc.Generator) and isinstance(poses, Track)
    assert isinstance(poses.source, VideoSource) and poses.source.capture.isOpened()
    first = [next(poses) for _ in range(3)]
    poses.close()
    assert not poses.source.capture.isOpened()
    assert poses.stats.interrupted and poses.stats.frames == 3 and [p.frame for p in first] == [0, 1, 2]
    with pytest.raises(StopIteration):
        next(poses)


def test_breaking_out_of_a_with_block_releases_the_callers_generator(tiny_model, make_frames):
    images = make_frames(10)
    released = []

    def camera():
        try:
            yield from images
        finally:
            released.append(True)

    with track_frames(camera(), model=tiny_model) as poses:
        for pose in poses:
            if pose.frame == 2:
                break
    assert released == [True] and poses.stats.frames == 3


def test_the_source_is_released_when_the_stream_ends(tiny_model, tmp_path, make_frames):
    video = write_video(tmp_path / "drive.mp4", make_frames(5, height=48, width=80))
    poses = track(video, model=tiny_model, max_frames=4)
    assert len(list(poses)) == 4 and not poses.stats.interrupted
    assert not poses.source.capture.isOpened()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"origin": (95.0, 8.0)}, "origin must lie on the globe"),
        ({"origin": "49,8"}, "origin must be"),
        ({"max_frames": 0}, "max_frames must be a positive whole number"),
        ({"threads": 1.5}, "threads must be a positive whole number"),
        ({"provider": "tpu"}, "unknown provider"),
        ({"fps": -1.0}, "fps must be a frame rate"),
        ({"precision": "fp16"}, "precision must be one of auto, fp32, int8, got 'fp16'"),
        ({"precision": "int8"}, "this model has its head in fp32 only, not int8"),
    ],
)
def test_bad_arguments_fail_before_any_frame(tiny_model, make_frames, options, message):
    with pytest.raises(InputError, match=message):
        track_frames(make_frames(2), model=tiny_model, **options)


def test_a_missing_source_or_model_fails_at_the_call(tiny_model, tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        track(tmp_path / "missing.mp4", model=tiny_model)
    with pytest.raises(deepvo.ContractError, match="no manifest.json"):
        track_frames([], model=tmp_path)


def test_importing_deepvo_loads_neither_torch_nor_the_runtime_until_used():
    code = (
        "import sys, deepvo\n"
        "assert 'deepvo.runtime.stream.track' not in sys.modules and 'onnxruntime' not in sys.modules\n"
        "deepvo.track\n"
        "assert 'onnxruntime' in sys.modules and 'torch' not in sys.modules, sorted(sys.modules)\n"
        "print(sorted(deepvo.__all__))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "track_frames" in result.stdout
    with pytest.raises(AttributeError, match="no attribute 'trak'"):
        deepvo.trak  # noqa: B018

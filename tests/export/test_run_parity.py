"""vo-run on graphs exported by vo-export reproduces the PyTorch model's own trajectory.

The reference is training's ``predict_motions`` over the very frames vo-run decodes, with the
checkpoint's state reset period; vo-run's trajectory is read back from its KITTI output. Both
sides must agree per step within the export parity tolerance (``export.parity.FLOAT32``) and
along the whole path within the end-point bound that tolerance implies.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")

from typer.testing import CliRunner  # noqa: E402

from deepvo.export.parity import FLOAT32, trajectory_limit  # noqa: E402
from deepvo.runtime.cli.run import app  # noqa: E402
from deepvo.runtime.files import read_image  # noqa: E402
from deepvo.runtime.model.preprocess import preprocess_frame  # noqa: E402
from deepvo.runtime.poses.formats import read_kitti_poses, read_tum_trajectory  # noqa: E402
from deepvo.runtime.poses.se3 import absolute_to_relative, path_length, relative_to_absolute  # noqa: E402
from deepvo.runtime.sources.kitti import list_images  # noqa: E402
from deepvo.runtime.synth import generate_dataset  # noqa: E402
from deepvo.training.checkpoint import load_checkpoint  # noqa: E402
from deepvo.training.predict import predict_motions  # noqa: E402

DASH_FRAMES = 6
ORIGIN = ("--origin", "49.049526,8.396598", "--heading", "350")


def reference_motions(
    checkpoint_path: Path, images: list[np.ndarray], *, state_reset_period: int | None = None
):
    checkpoint = load_checkpoint(checkpoint_path)
    config = checkpoint.model_config
    frames = [preprocess_frame(image, width=config.width, height=config.height) for image in images]
    period = checkpoint.state_reset_period if state_reset_period is None else state_reset_period
    return predict_motions(checkpoint.model, frames, state_reset_period=period), checkpoint


def assert_same_trajectory(poses_run: np.ndarray, motions_ref: np.ndarray) -> None:
    assert len(poses_run) == len(motions_ref) + 1
    np.testing.assert_array_equal(poses_run[0], np.eye(4))
    step_limit = FLOAT32.pose.limit(float(np.abs(motions_ref).max()))
    assert np.abs(absolute_to_relative(poses_run) - motions_ref).max() <= step_limit
    poses_ref = relative_to_absolute(motions_ref)
    end_limit = trajectory_limit(len(motions_ref), step_limit, float(path_length(poses_ref[:, :3, 3])[-1]))
    assert np.linalg.norm(poses_run[:, :3, 3] - poses_ref[:, :3, 3], axis=1).max() <= end_limit


def run_on_kitti_folder(sequence: Path, model_dir: Path, prefix: Path) -> np.ndarray:
    # --motion deepvo: the head's motions composed as they come, the path parity is about.
    args = [
        str(sequence),
        "--model",
        str(model_dir),
        "--out",
        str(prefix),
        "--provider",
        "cpu",
        "--motion",
        "deepvo",
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    return read_kitti_poses(Path(f"{prefix}.kitti.txt"))


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["dis", "raft"])
def test_vo_run_on_a_kitti_folder_matches_pytorch(backend, request, kitti_clip, tmp_path):
    checkpoint_path = request.getfixturevalue(f"{backend}_checkpoint")
    sequence = kitti_clip / "sequences" / "00"
    poses_run = run_on_kitti_folder(sequence, request.getfixturevalue(f"{backend}_export"), tmp_path / "run")
    images = [read_image(p) for p in list_images(sequence / "image_0")]
    motions_ref, checkpoint = reference_motions(checkpoint_path, images)
    # The roll crosses several state resets, so they are part of what matches.
    assert 0 < checkpoint.state_reset_period < len(motions_ref) // 2
    assert_same_trajectory(poses_run, motions_ref)
    stamps, _ = read_tum_trajectory(tmp_path / "run.tum.txt")
    np.testing.assert_allclose(stamps, np.loadtxt(sequence / "times.txt"), atol=1e-6)


def test_the_comparison_tells_a_missing_state_reset_apart(dis_checkpoint, dis_export, kitti_clip, tmp_path):
    # Guards the comparison itself: the same model run without its resets must not pass.
    sequence = kitti_clip / "sequences" / "00"
    poses_run = run_on_kitti_folder(sequence, dis_export, tmp_path / "run")
    images = [read_image(p) for p in list_images(sequence / "image_0")]
    motions_no_reset, _ = reference_motions(dis_checkpoint, images, state_reset_period=0)
    step_limit = FLOAT32.pose.limit(float(np.abs(motions_no_reset).max()))
    assert np.abs(absolute_to_relative(poses_run) - motions_no_reset).max() > step_limit


@pytest.fixture
def run_torch_free(torch_free):
    """vo-run with these arguments where torch cannot be imported; it must succeed."""

    def run(*args) -> None:
        result = torch_free.run(*args, "--motion", "deepvo", timeout=300)
        assert result.returncode == 0, result.stderr

    return run


def decode_video(path: Path, max_frames: int | None = None) -> list[np.ndarray]:
    """The frames exactly as vo-run decodes them (mp4 is lossy, so the reference must see these)."""
    capture = cv2.VideoCapture(str(path))
    frames = []
    while (max_frames is None or len(frames) < max_frames) and (frame := capture.read())[0]:
        frames.append(frame[1])
    capture.release()
    return frames


def assert_all_outputs(prefix: Path) -> None:
    for suffix in (".csv", ".geojson", ".kitti.txt", ".tum.txt"):
        assert Path(f"{prefix}{suffix}").stat().st_size > 0


def test_torch_free_vo_run_on_an_mp4_matches_pytorch(
    video_writer, run_torch_free, dis_checkpoint, dis_export, kitti_clip, tmp_path
):
    images = [read_image(p) for p in list_images(kitti_clip / "sequences" / "00" / "image_0")]
    video = tmp_path / "drive.mp4"
    h, w = images[0].shape[:2]
    video_writer(video, [cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) for image in images])
    run_torch_free(video, "--model", dis_export, "--out", tmp_path / "drive", *ORIGIN)
    assert_all_outputs(tmp_path / "drive")
    decoded = decode_video(video)
    assert len(decoded) == len(images)
    motions_ref, _ = reference_motions(dis_checkpoint, decoded)
    assert_same_trajectory(read_kitti_poses(tmp_path / "drive.kitti.txt"), motions_ref)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["dis", "raft"])
def test_torch_free_vo_run_on_the_dash_video_matches_pytorch(
    run_torch_free, backend, request, shared_data, tmp_path
):
    video = shared_data / "video" / "solidWhiteRight.mp4"
    model_dir = request.getfixturevalue(f"{backend}_export")
    run_torch_free(
        video, "--model", model_dir, "--out", tmp_path / "dash", "--max-frames", DASH_FRAMES, *ORIGIN
    )
    assert_all_outputs(tmp_path / "dash")
    motions_ref, _ = reference_motions(
        request.getfixturevalue(f"{backend}_checkpoint"), decode_video(video, DASH_FRAMES)
    )
    assert_same_trajectory(read_kitti_poses(tmp_path / "dash.kitti.txt"), motions_ref)


@pytest.mark.slow
def test_vo_run_on_the_synthetic_generator_matches_pytorch(
    run_torch_free, dis_checkpoint, dis_export, tmp_path
):
    checkpoint = load_checkpoint(dis_checkpoint)
    config = checkpoint.model_config
    root = tmp_path / "data"
    generate_dataset(
        root, sequences=["00"], frames=11, seed=3, width=config.width, height=config.height, video=True
    )
    # The KITTI folder, through the manifest's camera...
    sequence = root / "sequences" / "00"
    poses_run = run_on_kitti_folder(sequence, dis_export, tmp_path / "run")
    images = [read_image(p) for p in list_images(sequence / f"image_{checkpoint.camera}")]
    assert_same_trajectory(poses_run, reference_motions(dis_checkpoint, images)[0])
    # ...and the generator's mp4, torch-free.
    video = root / "videos" / "00.mp4"
    run_torch_free(video, "--model", dis_export, "--out", tmp_path / "video", *ORIGIN)
    assert_all_outputs(tmp_path / "video")
    motions_ref, _ = reference_motions(dis_checkpoint, decode_video(video))
    assert_same_trajectory(read_kitti_poses(tmp_path / "video.kitti.txt"), motions_ref)

"""Tiny checkpoints, their exports and a KITTI-layout clip, made once per session for the export tests.

torch is imported inside the fixtures: every test file here starts with importorskip("torch"),
so a base install skips them instead of failing in this conftest.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from deepvo.runtime.model.config import FlowConfig, ModelConfig
from deepvo.runtime.model.preprocess import preprocess_frame

RAFT_CONFIG = ModelConfig(
    width=384, height=128, flow=FlowConfig(backend="raft_small", iters=2, weights="none"), hidden_size=16
)
DIS_CONFIG = ModelConfig(
    width=192, height=64, flow=FlowConfig(backend="dis", dis_preset="fast"), hidden_size=16
)
# chunk_frames 5 -> the runtime resets the LSTM state every 4 steps: a 20-step roll crosses 4 resets.
CHUNK_FRAMES = 5
CLIP_FRAMES = 21


@pytest.fixture(scope="session")
def tiny_raft_config() -> ModelConfig:
    return RAFT_CONFIG


@pytest.fixture(scope="session")
def tiny_dis_config() -> ModelConfig:
    return DIS_CONFIG


def make_checkpoint(path: Path, config: ModelConfig, *, seed: int, chunk_frames: int = CHUNK_FRAMES) -> Path:
    import torch

    from deepvo.training.checkpoint import save_checkpoint
    from deepvo.training.config import TrainConfig
    from deepvo.training.model import DeepVO

    torch.manual_seed(seed)
    model = DeepVO(config=config, load_flow_weights=False)
    return save_checkpoint(path, model=model, train_config=TrainConfig(chunk_frames=chunk_frames), epoch=2)


def drive_images(count: int, *, width: int, height: int, seed: int = 0) -> list[np.ndarray]:
    """Gray frames of a textured plane sliding right and zooming in a little: a smooth, known flow."""
    rng = np.random.default_rng(seed)
    texture = cv2.resize(
        rng.integers(0, 256, (height // 4 + 8, width // 4 + 40), dtype=np.uint8),
        (width + 32 + 4 * count, height + 32),
        interpolation=cv2.INTER_CUBIC,
    )
    frames = []
    for k in range(count):
        x0 = 2 * k
        crop = texture[16 - k // 4 : 16 + height + k // 4, 16 + x0 : 16 + x0 + width + k // 2]
        frames.append(cv2.resize(crop, (width, height), interpolation=cv2.INTER_AREA))
    return frames


@pytest.fixture(scope="session")
def checkpoint_factory():
    """``make(path, config, *, seed, chunk_frames=5) -> path``: a checkpoint of a fresh random model."""
    return make_checkpoint


@pytest.fixture(scope="session")
def kitti_clip(tmp_path_factory) -> Path:
    """DATA/sequences/00 in KITTI layout (image_0, calib.txt, times.txt; no poses), 21 frames."""
    root = tmp_path_factory.mktemp("kitti")
    sequence = root / "sequences" / "00"
    (sequence / "image_0").mkdir(parents=True)
    for k, image in enumerate(drive_images(CLIP_FRAMES, width=RAFT_CONFIG.width, height=RAFT_CONFIG.height)):
        cv2.imwrite(str(sequence / "image_0" / f"{k:06d}.png"), image)
    projection = "700 0 192 0 0 700 64 0 0 0 1 0"
    (sequence / "calib.txt").write_text(f"P0: {projection}\n")
    (sequence / "times.txt").write_text("".join(f"{0.1 * k:.6e}\n" for k in range(CLIP_FRAMES)))
    return root


@pytest.fixture(scope="session")
def raft_frames() -> list[np.ndarray]:
    """The clip's frames preprocessed at the tiny RAFT model's resolution."""
    images = drive_images(CLIP_FRAMES, width=RAFT_CONFIG.width, height=RAFT_CONFIG.height)
    return [preprocess_frame(image, width=RAFT_CONFIG.width, height=RAFT_CONFIG.height) for image in images]


@pytest.fixture(scope="session")
def dis_frames() -> list[np.ndarray]:
    images = drive_images(CLIP_FRAMES, width=RAFT_CONFIG.width, height=RAFT_CONFIG.height)
    return [preprocess_frame(image, width=DIS_CONFIG.width, height=DIS_CONFIG.height) for image in images]


@pytest.fixture(scope="session")
def raft_checkpoint(tmp_path_factory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("raft_run") / "best.pt", RAFT_CONFIG, seed=0)


@pytest.fixture(scope="session")
def dis_checkpoint(tmp_path_factory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("dis_run") / "best.pt", DIS_CONFIG, seed=0)


def export_checkpoint(checkpoint_path: Path, out: Path) -> Path:
    from deepvo.export.exporter import export_model
    from deepvo.training.checkpoint import load_checkpoint

    checkpoint = load_checkpoint(checkpoint_path)
    out.mkdir(parents=True)
    export_model(
        checkpoint.model, out, camera=checkpoint.camera, state_reset_period=checkpoint.state_reset_period
    )
    return out


@pytest.fixture(scope="session")
def raft_export(raft_checkpoint, tmp_path_factory) -> Path:
    """A model folder exported from ``raft_checkpoint``; tests copy it before changing anything."""
    return export_checkpoint(raft_checkpoint, tmp_path_factory.mktemp("raft_export") / "onnx")


@pytest.fixture(scope="session")
def dis_export(dis_checkpoint, tmp_path_factory) -> Path:
    return export_checkpoint(dis_checkpoint, tmp_path_factory.mktemp("dis_export") / "onnx")

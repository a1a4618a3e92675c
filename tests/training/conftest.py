"""Tiny synthetic data and model/train configs shared by the training tests (as factory fixtures)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

torch = pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")

from deepvo.runtime.model.config import FlowConfig, ModelConfig  # noqa: E402
from deepvo.training.config import TrainConfig  # noqa: E402

# 13 frames = 3 chunks of 5 frames with overlap 1: enough for batches, streams and a trajectory.
SYNTH_FRAMES = 13


@pytest.fixture(autouse=True)
def one_thread():
    # Several engineers share two cores: one thread per test keeps torch from fighting over them.
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def synth_data(tmp_path_factory) -> Path:
    """A synthetic KITTI-layout folder with sequences 00, 01 and 02 of 13 frames each."""
    from deepvo.runtime.synth import generate_dataset

    root = tmp_path_factory.mktemp("synth")
    generate_dataset(root, sequences=["00", "01", "02"], frames=SYNTH_FRAMES, seed=0, width=384, height=128)
    return root


@pytest.fixture
def dis_config() -> Callable[..., ModelConfig]:
    """The tiny DIS model: 64x192, hidden 16 (keyword overrides)."""

    def make(**overrides) -> ModelConfig:
        return ModelConfig(
            **{"width": 192, "height": 64, "flow": FlowConfig(backend="dis"), "hidden_size": 16, **overrides}
        )

    return make


@pytest.fixture
def raft_config() -> Callable[..., ModelConfig]:
    """The tiny RAFT model: raft_small at 128x384, 2 iterations, random weights, hidden 16."""

    def make(**overrides) -> ModelConfig:
        flow = FlowConfig(backend="raft_small", iters=2, weights="none")
        return ModelConfig(**{"width": 384, "height": 128, "flow": flow, "hidden_size": 16, **overrides})

    return make


@pytest.fixture
def train_config(synth_data) -> Callable[..., TrainConfig]:
    """Train on 00, validate on 01, batch 2, no workers, CPU, 2 epochs (keyword overrides)."""

    def make(**overrides) -> TrainConfig:
        settings = {
            "data": str(synth_data),
            "train_seqs": ("00",),
            "val_seqs": ("01",),
            "batch_size": 2,
            "workers": 0,
            "max_epochs": 2,
            "device": "cpu",
            **overrides,
        }
        return TrainConfig(**settings)

    return make

"""The DeepVO model: a frozen optical-flow front-end and the seed's conv+LSTM pose head."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from deepvo.runtime.errors import InputError
from deepvo.runtime.model.config import CONV_LAYERS, FlowConfig, ModelConfig
from deepvo.runtime.model.flow_dis import DisFlow

LSTMState = tuple[torch.Tensor, torch.Tensor]


class FlowFrontEnd(nn.Module):
    """Frozen flow: ``forward((B, 3, H, W), (B, 3, H, W))`` in [-1, 1] -> (B, 2, H, W) pixels, image1 to image2."""

    def train(self, mode: bool = True) -> FlowFrontEnd:
        # Frozen means frozen: batch statistics and dropout must never change with the head's mode.
        return super().train(False)


class RaftFlow(FlowFrontEnd):
    """torchvision RAFT (large or small); only the last of its iterative estimates is used."""

    def __init__(self, *, config: FlowConfig, load_weights: bool = True) -> None:
        super().__init__()
        from torchvision.models.optical_flow import (
            Raft_Large_Weights,
            Raft_Small_Weights,
            raft_large,
            raft_small,
        )

        build, weights_enum = {
            "raft_large": (raft_large, Raft_Large_Weights),
            "raft_small": (raft_small, Raft_Small_Weights),
        }[config.backend]
        self.iters = config.iters
        if config.weights == "default" and load_weights:
            try:
                self.raft = build(weights=weights_enum.DEFAULT, progress=False)
            except Exception as exc:  # torch hub raises URLError/HTTPError/OSError variants offline
                raise InputError(
                    f"cannot load torchvision's pretrained {config.backend} weights ({type(exc).__name__}: {exc}); "
                    "offline, pass --raft-weights none (random init) or --raft-weights PATH to a state dict"
                ) from None
        else:
            self.raft = build(weights=None, progress=False)
            if config.weights not in ("default", "none") and load_weights:
                self.raft.load_state_dict(load_state_dict_file(config.weights))
        for p in self.raft.parameters():
            p.requires_grad_(False)
        self.train(False)

    @torch.no_grad()
    def forward(self, image1: torch.Tensor, image2: torch.Tensor) -> torch.Tensor:
        return self.raft(image1, image2, num_flow_updates=self.iters)[-1]


class DisTorchFlow(FlowFrontEnd):
    """OpenCV DIS (the runtime's very implementation) behind the torch front-end interface."""

    def __init__(self, *, config: FlowConfig) -> None:
        super().__init__()
        self.dis = DisFlow(preset=config.dis_preset)

    @torch.no_grad()
    def forward(self, image1: torch.Tensor, image2: torch.Tensor) -> torch.Tensor:
        frames1 = image1.detach().float().cpu().numpy()
        frames2 = image2.detach().float().cpu().numpy()
        flows = np.stack([self.dis(a, b) for a, b in zip(frames1, frames2)])  # (B, 2, H, W)
        return torch.from_numpy(flows).to(image1.device)


def load_state_dict_file(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a RAFT state dict (a bare state dict or a {'state_dict': ...} wrapper)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(
            f"RAFT weights file {path} does not exist; expected default, none or a readable PATH"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise InputError(f"RAFT weights file {path} is unreadable ({type(exc).__name__}: {exc})") from None
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise InputError(f"RAFT weights file {path}: expected a state dict, got {type(state).__name__}")
    return state


def build_flow(config: FlowConfig, *, load_weights: bool = True) -> FlowFrontEnd:
    """The front-end a flow config names; ``load_weights=False`` when a checkpoint supplies them."""
    if config.is_raft:
        return RaftFlow(config=config, load_weights=load_weights)
    return DisTorchFlow(config=config)


class DeepVOHead(nn.Module):
    """The seed's head: conv encoder per flow field (optionally batch-normalised), a 2-layer LSTM, angle and translation heads."""

    def __init__(self, *, config: ModelConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        in_channels = 2
        for out_channels, kernel, stride, padding in CONV_LAYERS:
            layers.append(nn.Conv2d(in_channels, out_channels, kernel, stride, padding))
            if config.conv_norm == "batch":
                layers.append(nn.BatchNorm2d(out_channels))
            layers.append(nn.ReLU(inplace=True))
            in_channels = out_channels
        self.encoder = nn.Sequential(*layers)
        self.standardize = config.feature_norm == "standardize"
        if self.standardize:
            # Set once from the training flows (training/refit.py), then fixed like the weights.
            self.register_buffer("feature_mean", torch.zeros(config.feature_size))
            self.register_buffer("feature_scale", torch.ones(config.feature_size))
        self.lstm = nn.LSTM(config.feature_size, config.hidden_size, config.num_layers, batch_first=True)
        self.dropout = nn.Dropout(config.dropout)
        self.angles = nn.Linear(config.hidden_size, 3)
        self.translations = nn.Linear(config.hidden_size, 3)

    def forward(
        self, flow: torch.Tensor, state: LSTMState | None = None, *, features: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, LSTMState]:
        """(B, T, 2, H, W) flow -> angles (B, T, 3), translations (B, T, 3), (h, c) each (layers, B, hidden).

        ``features`` (B, T, feature_size), the encoder's output for this flow, skips the encoder.
        """
        B, T = flow.shape[:2]
        if features is None:
            features = self.encoder(flow.flatten(0, 1))  # (B*T, 1024, h, w)
        x = features.reshape(B, T, -1)  # (B, T, feature_size)
        if self.standardize:
            x = (x - self.feature_mean) * self.feature_scale
        x, state = self.lstm(x, state)  # (B, T, hidden)
        x = self.dropout(x)
        return self.angles(x), self.translations(x), state


class DeepVO(nn.Module):
    """Frozen flow front-end + trainable head over a clip of consecutive frames."""

    def __init__(self, *, config: ModelConfig, load_flow_weights: bool = True) -> None:
        super().__init__()
        self.config = config
        self.flow = build_flow(config.flow, load_weights=load_flow_weights)
        self.head = DeepVOHead(config=config)

    def flow_pairs(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, T+1, 3, H, W) frames -> (B, T, 2, H, W) flow of each consecutive pair."""
        B, T1 = frames.shape[:2]
        prev = frames[:, :-1].flatten(0, 1)  # (B*T, 3, H, W)
        curr = frames[:, 1:].flatten(0, 1)  # (B*T, 3, H, W)
        return self.flow(prev, curr).reshape(B, T1 - 1, 2, *frames.shape[-2:])  # (B, T, 2, H, W)

    def forward(
        self, frames: torch.Tensor, state: LSTMState | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, LSTMState]:
        """(B, T+1, 3, H, W) frames -> per-step angles (B, T, 3), translations (B, T, 3) and LSTM state."""
        return self.head(self.flow_pairs(frames), state)

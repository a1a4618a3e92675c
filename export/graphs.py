"""The modules each exported graph traces: thin wrappers giving a DeepVO part the contract's I/O."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F
from torchvision.models.optical_flow._utils import make_coords_grid, upsample_flow

from deepvo.runtime.model.config import ModelConfig
from deepvo.runtime.model.contract import (
    ENCODER_INPUTS,
    ENCODER_OUTPUTS,
    FLOW_INPUTS,
    FLOW_OUTPUTS,
    HEAD_INPUTS,
    HEAD_OUTPUTS,
    UPDATE_INPUTS,
    UPDATE_OUTPUTS,
    io_shapes,
)
from deepvo.training.model import DeepVO, DeepVOHead, RaftFlow

from .correlation import with_gather_lookup


class FlowGraph(nn.Module):
    """``image1``, ``image2`` (1, 3, H, W) in [-1, 1] -> ``flow`` (1, 2, H, W): the final RAFT estimate only.

    The traced RAFT looks correlations up with gathers (``correlation.GatherCorrBlock``), the same
    values as torchvision's ``grid_sample`` lookup in a graph onnxruntime runs several times faster.
    """

    def __init__(self, *, flow: RaftFlow) -> None:
        super().__init__()
        self.raft = with_gather_lookup(flow.raft)
        self.iters = flow.iters

    @torch.no_grad()
    def forward(self, image1: torch.Tensor, image2: torch.Tensor) -> torch.Tensor:
        return self.raft(image1, image2, num_flow_updates=self.iters)[-1]


class EncoderGraph(nn.Module):
    """``image`` (1, 3, H, W) -> RAFT's ``features`` and ``context`` of that one frame (1/8 resolution).

    torchvision encodes both frames of a pair in one batch and the first frame's context; both
    encoders work per image (instance norm, or batch norm in eval mode), so encoding each frame
    alone gives the same values, and a stream needs each frame's encoders once.
    """

    def __init__(self, *, flow: RaftFlow) -> None:
        super().__init__()
        self.feature_encoder = flow.raft.feature_encoder
        self.context_encoder = flow.raft.context_encoder

    @torch.no_grad()
    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.feature_encoder(image), self.context_encoder(image)


class UpdateGraph(nn.Module):
    """``features1``, ``features2``, ``context1`` -> ``flow`` (1, 2, H, W): the rest of torchvision's RAFT.forward.

    The correlation pyramid, the hidden state and context from the first frame's context output,
    ``iters`` update steps with the gather lookup, and the upsampling of the final estimate only
    (the earlier estimates are never used).
    """

    def __init__(self, *, flow: RaftFlow) -> None:
        super().__init__()
        raft = with_gather_lookup(flow.raft)
        self.corr_block = raft.corr_block
        self.update_block = raft.update_block
        self.mask_predictor = raft.mask_predictor
        self.iters = flow.iters

    @torch.no_grad()
    def forward(
        self, features1: torch.Tensor, features2: torch.Tensor, context1: torch.Tensor
    ) -> torch.Tensor:
        batch_size, _, h, w = features1.shape  # h, w: 1/8 of the frame
        self.corr_block.build_pyramid(features1, features2)
        hidden_size = self.update_block.hidden_state_size
        hidden_state, context = torch.split(context1, [hidden_size, context1.shape[1] - hidden_size], dim=1)
        hidden_state = torch.tanh(hidden_state)
        context = F.relu(context)
        coords0 = make_coords_grid(batch_size, h, w).to(features1.device)
        coords1 = make_coords_grid(batch_size, h, w).to(features1.device)
        for _ in range(self.iters):
            corr_features = self.corr_block.index_pyramid(centroids_coords=coords1)
            hidden_state, delta_flow = self.update_block(
                hidden_state, context, corr_features, coords1 - coords0
            )
            coords1 = coords1 + delta_flow
        up_mask = None if self.mask_predictor is None else self.mask_predictor(hidden_state)
        return upsample_flow(flow=coords1 - coords0, up_mask=up_mask)


class HeadStepGraph(nn.Module):
    """One head step with explicit LSTM state: ``flow``, ``h``, ``c`` -> angles, translations, h_out, c_out."""

    def __init__(self, *, head: DeepVOHead) -> None:
        super().__init__()
        self.head = head

    def forward(
        self, flow: torch.Tensor, h: torch.Tensor, c: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        angles, translations, (h_out, c_out) = self.head(flow[:, None], (h, c))  # flow (1, 1, 2, H, W)
        return angles[:, 0], translations[:, 0], h_out, c_out  # (1, 3), (1, 3), (layers, 1, hidden) x2


def example_inputs(role: str, config: ModelConfig) -> tuple[torch.Tensor, ...]:
    """Trace inputs of the graph's fixed shapes; values in the ranges the runtime feeds."""
    generator = torch.Generator().manual_seed(0)
    inputs, _ = io_shapes(role, config)
    if role in ("flow", "encoder"):
        return tuple(torch.rand(shape, generator=generator) * 2 - 1 for shape in inputs.values())
    if role == "update":
        return tuple(torch.randn(shape, generator=generator) for shape in inputs.values())
    state = torch.zeros(config.num_layers, 1, config.hidden_size)
    return torch.randn(1, 2, config.height, config.width, generator=generator), state, state.clone()


def graph_modules(
    model: DeepVO, *, split_flow: bool = True
) -> dict[str, tuple[nn.Module, tuple[str, ...], tuple[str, ...]]]:
    """{role: (module, input names, output names)}; DIS models have no flow graph (the runtime runs OpenCV).

    RAFT's flow is the split encoder and update graphs, or with ``split_flow=False`` the one flow
    graph earlier exports wrote (the runtime reads both).
    """
    model = model.eval()
    graphs: dict[str, tuple[nn.Module, tuple[str, ...], tuple[str, ...]]] = {}
    if model.config.flow.is_raft and split_flow:
        graphs["encoder"] = (EncoderGraph(flow=model.flow).eval(), ENCODER_INPUTS, ENCODER_OUTPUTS)
        graphs["update"] = (UpdateGraph(flow=model.flow).eval(), UPDATE_INPUTS, UPDATE_OUTPUTS)
    elif model.config.flow.is_raft:
        graphs["flow"] = (FlowGraph(flow=model.flow).eval(), FLOW_INPUTS, FLOW_OUTPUTS)
    graphs["head"] = (HeadStepGraph(head=model.head).eval(), HEAD_INPUTS, HEAD_OUTPUTS)
    return graphs

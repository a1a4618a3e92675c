"""The modules each exported graph traces: thin wrappers giving a DeepVO part the contract's I/O."""

from __future__ import annotations

import torch
from torch import nn

from deepvo.runtime.core.config import ModelConfig
from deepvo.runtime.core.contract import FLOW_INPUTS, FLOW_OUTPUTS, HEAD_INPUTS, HEAD_OUTPUTS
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
    shape = (1, 3, config.height, config.width)
    if role == "flow":
        return tuple(torch.rand(shape, generator=generator) * 2 - 1 for _ in FLOW_INPUTS)
    state = torch.zeros(config.num_layers, 1, config.hidden_size)
    return torch.randn(1, 2, config.height, config.width, generator=generator), state, state.clone()


def graph_modules(model: DeepVO) -> dict[str, tuple[nn.Module, tuple[str, ...], tuple[str, ...]]]:
    """{role: (module, input names, output names)}; DIS models have no flow graph (the runtime runs OpenCV)."""
    model = model.eval()
    graphs: dict[str, tuple[nn.Module, tuple[str, ...], tuple[str, ...]]] = {}
    if model.config.flow.is_raft:
        graphs["flow"] = (FlowGraph(flow=model.flow).eval(), FLOW_INPUTS, FLOW_OUTPUTS)
    graphs["head"] = (HeadStepGraph(head=model.head).eval(), HEAD_INPUTS, HEAD_OUTPUTS)
    return graphs

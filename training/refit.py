"""A run that starts from another run's conv encoder, and the LSTM input standardisation measured on it.

A linear read-out of a trained encoder's features predicts the motion several times better than the
LSTM trained with it end to end (the shipped model's card has the figures): the encoder has learned
the flow, the LSTM has not learned to read it. So a second run keeps the encoder (``init_from``,
``freeze_encoder``) and trains a fresh LSTM on its features, standardised per feature and scaled by
1/sqrt(feature_size). The ReLU features have means far from zero and spreads that differ by orders
of magnitude; and PyTorch's LSTM init, U(-1/sqrt(hidden), 1/sqrt(hidden)), sums 12,288 unit-variance
inputs into gate pre-activations of standard deviation ~6 at 384x128 and hidden 128: saturated
gates, which pass little gradient. Scaled by 1/sqrt(feature_size), they start near 0.05, where
the gates are linear and Adam can grow the weights the read-out needs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import torch

from deepvo.runtime.errors import InputError

from .augment import mirror_flow
from .checkpoint import load_checkpoint
from .model import DeepVO

# Features whose spread over the training flows is below this are near-dead ReLUs: dividing by their
# tiny spread would turn any activation on other footage into a huge LSTM input.
MIN_FEATURE_STD = 1e-2
# Settings the encoder's weights are only meaningful under.
ENCODER_SETTINGS = ("width", "height", "flow", "conv_norm")
PAIRS_PER_CALL = 16


def load_encoder(model: DeepVO, checkpoint_path: str) -> None:
    """Copy the conv encoder (and its batch-norm statistics) of ``checkpoint_path`` into ``model``."""
    source = load_checkpoint(checkpoint_path)
    differ = [
        f"{name} {getattr(source.model_config, name)!r} (this run: {getattr(model.config, name)!r})"
        for name in ENCODER_SETTINGS
        if getattr(source.model_config, name) != getattr(model.config, name)
    ]
    if differ:
        raise InputError(
            f"init_from {checkpoint_path}: its encoder was trained with other settings: {'; '.join(differ)}"
        )
    model.head.encoder.load_state_dict(source.model.head.encoder.state_dict())


@torch.no_grad()
def measure_feature_stats(
    model: DeepVO,
    flows_per_sequence: Iterable[Iterable[torch.Tensor]],
    *,
    mirror: bool,
    memo: FeatureMemo | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and floored standard deviation (feature_size,) of the eval-mode encoder's features over every pair.

    With ``mirror`` each pair also counts mirrored left-right, as training may show it. A ``memo`` of
    the same split keeps every feature computed here, so training never runs the frozen encoder.
    """
    encoder = model.head.encoder
    was_training = encoder.training
    encoder.eval()
    device = next(encoder.parameters()).device
    total = torch.zeros(model.config.feature_size, dtype=torch.float64)
    total_sq = torch.zeros_like(total)
    count = 0

    def add(block: list[torch.Tensor], sequence: int, first_pair: int) -> None:
        nonlocal total, total_sq, count
        flow = torch.stack(block).float()  # (n, 2, H, W)
        variants = [(False, flow)]
        if mirror:
            variants.append((True, torch.from_numpy(mirror_flow(flow.numpy()))))
        for mirrored, x in variants:
            x = x.to(device)
            if memo is None:
                features = encoder(x).flatten(1)  # (n, feature_size)
            else:
                features = memo.encode([(sequence, first_pair + i, mirrored) for i in range(len(x))], x)
            features = features.double().cpu()
            total += features.sum(0)
            total_sq += (features**2).sum(0)
            count += len(features)

    for sequence, flows in enumerate(flows_per_sequence):
        block: list[torch.Tensor] = []
        first_pair = 0
        for flow_2hw in flows:
            block.append(flow_2hw.cpu())
            if len(block) == PAIRS_PER_CALL:
                add(block, sequence, first_pair)
                first_pair += len(block)
                block = []
        if block:
            add(block, sequence, first_pair)
    encoder.train(was_training)
    if count == 0:
        raise InputError("no training pairs to measure the feature statistics on")
    mean = total / count
    std = (total_sq / count - mean**2).clamp(min=0.0).sqrt()
    return mean.float(), std.clamp(min=MIN_FEATURE_STD).float()


def set_feature_stats(model: DeepVO, mean: torch.Tensor, std: torch.Tensor) -> None:
    """Store the statistics in a standardising head: its LSTM then reads (features - mean) / (std sqrt(F))."""
    model.head.feature_mean.copy_(mean)
    model.head.feature_scale.copy_(1.0 / (std * math.sqrt(model.config.feature_size)))


# A pair of a split: (sequence index in the split, pair index in the sequence, mirrored).
PairKey = tuple[int, int, bool]


class FeatureMemo:
    """The frozen encoder's features of each pair, computed the first time the pair comes and kept in memory.

    A frozen encoder in eval mode gives a pair the same features every epoch, and it is most of the
    head's compute, so a refit's epochs only run the LSTM. The memo is per split and keyed per pair,
    so the feature statistics (training split), the chunks and the validation trajectories all reuse
    one encoding; the encoder's output for a pair does not depend on what it is batched with. Memory
    grows to pairs x feature_size float32 per variant seen (about 0.7 GB for the shipped model's
    refit, 47 training drives mirrored and plain).
    """

    def __init__(self, encoder: torch.nn.Module) -> None:
        self.encoder = encoder
        self.features: dict[PairKey, torch.Tensor] = {}

    @torch.no_grad()
    def encode(self, keys: list[PairKey], flow: torch.Tensor) -> torch.Tensor:
        """(N, 2, H, W) flow of the pairs ``keys`` -> their features (N, feature_size); computes the missing ones."""
        missing = [i for i, key in enumerate(keys) if key not in self.features]
        if missing:
            computed = self.encoder(flow[missing].float()).flatten(1)  # (M, feature_size)
            for i, features in zip(missing, computed):
                self.features[keys[i]] = features
        return torch.stack([self.features[key] for key in keys])

    def sequence_encoder(self, sequence: int) -> Callable[[int, torch.Tensor], torch.Tensor]:
        """``encode(first_pair, flow)`` over one sequence's plain pairs, as ``predict_motions_from_flow`` takes it."""

        def encode(first_pair: int, flow: torch.Tensor) -> torch.Tensor:
            return self.encode([(sequence, first_pair + i, False) for i in range(len(flow))], flow)

        return encode

    def lookup(self, batch: dict[str, torch.Tensor], flow: torch.Tensor) -> torch.Tensor:
        """(B, T, 2, H, W) flow of ``batch``'s chunks -> their features (B, T, feature_size)."""
        B, T = flow.shape[:2]
        keys = [
            (int(s), int(start) + t, bool(m))
            for s, start, m in zip(batch["sequence"], batch["start"], batch["mirrored"])
            for t in range(T)
        ]
        return self.encode(keys, flow.flatten(0, 1)).reshape(B, T, -1)  # (B, T, feature_size)

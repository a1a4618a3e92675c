"""Run a PyTorch DeepVO over a sequence with the runtime's state semantics (parity checks, validation, benches).

The runtime (runtime/session.py VisualOdometer) steps the head one pair at a time, carrying the LSTM
state and zeroing it before step k whenever ``period`` steps have passed since the last reset, i.e.
every ``period`` steps from the start (period 0: never). Running the LSTM over a run of steps with
the same state is the same computation, so the pairs here go through the head in runs that end at
each reset, several runs batched together when they all start from zero.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator

import numpy as np
import torch

from deepvo.runtime.poses.se3 import path_length

from .model import DeepVO, DeepVOHead, LSTMState

# Pairs per head call when the state is carried over the whole sequence (period 0).
STEP_BLOCK = 32


@torch.no_grad()
def predict_motions_from_flow(
    head: DeepVOHead,
    flows: Iterable[torch.Tensor],
    *,
    state_reset_period: int,
    encode: Callable[[int, torch.Tensor], torch.Tensor] | None = None,
) -> np.ndarray:
    """(2, H, W) flow per pair, in order -> (N-1, 6) motions [yaw, pitch, roll, tx, ty, tz].

    ``encode(first_pair, flow)``, (n, 2, H, W) -> (n, feature_size), stands in for the head's encoder
    (a frozen encoder's :class:`~deepvo.training.refit.FeatureMemo`).
    """
    was_training = head.training
    head.eval()
    device = next(head.parameters()).device
    period = state_reset_period
    # A block is a whole number of reset periods, so every run inside it starts at a reset.
    block = period * max(1, STEP_BLOCK // period) if period > 0 else STEP_BLOCK
    state: LSTMState | None = None
    out: list[np.ndarray] = []
    pending: list[torch.Tensor] = []
    done = 0  # pairs predicted so far

    def run(pairs: list[torch.Tensor]) -> None:
        nonlocal state, done
        flow = torch.stack(pairs).to(device=device, dtype=torch.float32)  # (n, 2, H, W)
        features = encode(done, flow) if encode is not None else None  # (n, feature_size)
        done += len(flow)
        if period == 0:
            if features is not None:
                features = features[None]
            angles, translations, state = head(flow[None], state, features=features)  # (1, n, 3) each
            out.append(torch.cat([angles, translations], -1)[0].double().cpu().numpy())  # (n, 6)
            return
        whole = len(flow) // period * period
        # Runs that start at a reset are independent: batch them, one row per reset period.
        for first, stop, steps in ((0, whole, period), (whole, len(flow), len(flow) - whole)):
            if stop > first:
                runs = flow[first:stop].reshape(-1, steps, *flow.shape[1:])  # (R, T, 2, H, W)
                run_features = None if features is None else features[first:stop].reshape(*runs.shape[:2], -1)
                angles, translations, _ = head(runs, features=run_features)
                out.append(torch.cat([angles, translations], -1).reshape(-1, 6).double().cpu().numpy())

    for flow_2hw in flows:
        pending.append(torch.as_tensor(flow_2hw))
        if len(pending) == block:
            run(pending)
            pending = []
    if pending:
        run(pending)
    head.train(was_training)
    return np.concatenate(out) if out else np.zeros((0, 6))


@torch.no_grad()
def predict_motions(
    model: DeepVO,
    frames_chw: torch.Tensor | Iterable[np.ndarray],
    *,
    state_reset_period: int,
    flow_batch: int = 8,
) -> np.ndarray:
    """(N, 3, H, W) preprocessed frames (a tensor or any iterable of arrays) -> (N-1, 6) motions.

    Flow of each consecutive pair from the model's front-end (``flow_batch`` pairs at a time, frames read
    as they come, so a lazy iterable keeps memory flat), then the head with the state carried and reset
    every ``state_reset_period`` steps (0: never), as the runtime steps.
    """
    device = next(model.head.parameters()).device

    def flows() -> Iterator[torch.Tensor]:
        block: list[torch.Tensor] = []
        for frame in frames_chw:
            block.append(torch.as_tensor(np.asarray(frame, dtype=np.float32)))
            if len(block) == flow_batch + 1:
                stacked = torch.stack(block).to(device)  # (K+1, 3, H, W)
                yield from model.flow(stacked[:-1], stacked[1:])  # K x (2, H, W)
                block = block[-1:]
        if len(block) > 1:
            stacked = torch.stack(block).to(device)  # (K+1, 3, H, W)
            yield from model.flow(stacked[:-1], stacked[1:])

    return predict_motions_from_flow(model.head, flows(), state_reset_period=state_reset_period)


def endpoint_drift_pct(gt_poses_world_cam: np.ndarray, pred_poses_world_cam: np.ndarray) -> float | None:
    """Distance between the final positions in % of the ground-truth path length (None for no motion).

    A figure for sequences too short for the KITTI 100-800 m segment errors.
    """
    length_m = path_length(gt_poses_world_cam[:, :3, 3])[-1]
    if length_m <= 0:
        return None
    gap_m = np.linalg.norm(pred_poses_world_cam[-1, :3, 3] - gt_poses_world_cam[-1, :3, 3])
    return float(100.0 * gap_m / length_m)

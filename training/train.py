"""The training loop: plain PyTorch, top to bottom. Runs alone, or under ``torchrun`` with DDP.

One epoch: chunks of frames (or their cached flow) -> frozen flow -> head -> weighted MSE on the
relative motions; then the validation loss, and each validation sequence run as the runtime runs
it (state reset every ``state_reset_period`` steps) and integrated into a trajectory against the
ground truth. Adam, ReduceLROnPlateau and early stopping on the validation loss.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler

from deepvo.runtime.core.config import ModelConfig
from deepvo.runtime.core.errors import InputError
from deepvo.runtime.core.geometry import relative_to_absolute
from deepvo.runtime.core.io import atomic_write_bytes
from deepvo.runtime.evaluation.metrics import evaluate

from .cache import FlowCache, quantize_flow
from .checkpoint import BEST_FILE, LAST_FILE, Checkpoint, save_checkpoint
from .config import TrainConfig, run_config_dict
from .data import ChunkDataset, SequenceData, StreamSampler, open_sequences, read_frame
from .model import DeepVO, LSTMState
from .predict import endpoint_drift_pct, predict_motions_from_flow

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"


@dataclass(frozen=True)
class TrainResult:
    """What a finished (or early-stopped) run produced."""

    out_dir: Path
    epochs: int
    best_val_loss: float
    stopped_early: bool
    history: list[dict[str, float | int | str]]


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


class ProgressLine:
    """One stderr line per phase: batches done, running loss and throughput, redrawn in place on a terminal."""

    def __init__(self, label: str, *, total: int, enabled: bool) -> None:
        self.label, self.total, self.enabled = label, total, enabled
        self.tty = sys.stderr.isatty()
        self.start = self.last_draw = time.perf_counter()
        self.pairs = 0
        self.text = ""

    def update(self, done: int, *, pairs: int, loss: float | None = None) -> None:
        self.pairs += pairs
        now = time.perf_counter()
        rate = self.pairs / max(now - self.start, 1e-9)
        shown = "" if loss is None else f" loss {loss:.4f}"
        self.text = f"{self.label} {done}/{self.total}{shown} {rate:.1f} pairs/s"
        if self.enabled and self.tty and (now - self.last_draw > 0.2 or done == self.total):
            print(f"\r{self.text}\033[K", end="", file=sys.stderr, flush=True)
            self.last_draw = now

    def close(self) -> None:
        if self.enabled and self.text:
            print(f"\r{self.text}\033[K" if self.tty else self.text, file=sys.stderr, flush=True)


def resolve_device(name: str, local_rank: int) -> torch.device:
    """``auto`` is CUDA when present; under torchrun each process takes the GPU of its local rank."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(name)
    except RuntimeError:
        raise InputError(f"unknown device {name!r}; expected auto, cpu, cuda or cuda:N") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError("device cuda requested but this torch build sees no CUDA GPU; use --device cpu")
        device = torch.device("cuda", local_rank if device.index is None else device.index)
    return device


def motion_loss(
    angles: torch.Tensor, translations: torch.Tensor, targets: torch.Tensor, config: TrainConfig
) -> torch.Tensor:
    """The seed's loss: ``angle_weight * MSE(angles) + translation_weight * MSE(translations)``."""
    return config.angle_weight * F.mse_loss(
        angles, targets[..., :3]
    ) + config.translation_weight * F.mse_loss(translations, targets[..., 3:])


def carry_state(
    state: LSTMState | None,
    previous: tuple[torch.Tensor, torch.Tensor] | None,
    current: tuple[torch.Tensor, torch.Tensor],
    *,
    steps: int,
) -> LSTMState | None:
    """Keep a row's (detached) state where its chunk continues that row's previous chunk, zero it elsewhere."""
    if state is None or previous is None or len(previous[0]) != len(current[0]):
        return None
    (prev_seq, prev_start), (seq, start) = previous, current
    keep = (seq == prev_seq) & (start == prev_start + steps)  # (B,)
    keep = keep.to(device=state[0].device, dtype=state[0].dtype)[None, :, None]  # (1, B, 1)
    return state[0] * keep, state[1] * keep


def run_epoch(
    *,
    model: DeepVO,
    head: torch.nn.Module,
    loader: DataLoader,
    config: TrainConfig,
    device: torch.device,
    label: str,
    limit: int | None,
    optimizer: torch.optim.Optimizer | None = None,
    scaler: torch.amp.GradScaler | None = None,
    use_amp: bool = False,
    show: bool = True,
) -> float:
    """One pass over ``loader``; trains when given an optimizer. Returns the mean loss over all ranks."""
    training = optimizer is not None
    model.train(training)
    n_batches = len(loader) if limit is None else min(len(loader), limit)
    progress = ProgressLine(label, total=n_batches, enabled=show)
    totals = torch.zeros(2, dtype=torch.float64, device=device)  # (loss x chunks, chunks)
    state: LSTMState | None = None
    previous = None
    for i, batch in zip(range(n_batches), loader):
        targets = batch["targets"].to(device)  # (B, T, 6)
        if "flow" in batch:
            flow = batch["flow"].to(device, non_blocking=True)  # (B, T, 2, H, W)
        else:
            # The same float16 rounding as the cache, so a cache never changes what the head sees.
            flow = quantize_flow(model.flow_pairs(batch["frames"].to(device)))  # (B, T, 2, H, W)
        ids = (batch["sequence"], batch["start"])
        if config.stateful:
            state = carry_state(state, previous, ids, steps=targets.shape[1])
        with torch.set_grad_enabled(training), torch.autocast(device.type, enabled=use_amp):
            angles, translations, new_state = head(flow, state)  # (B, T, 3) each
            loss = motion_loss(angles.float(), translations.float(), targets, config)
        if training:
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(optimizer)
            scaler.update()
        if config.stateful:
            # Truncated BPTT: the state goes on, its gradient history stops at the chunk boundary.
            state = (new_state[0].detach().float(), new_state[1].detach().float())
            previous = ids
        totals += torch.stack([loss.detach().double() * len(targets), totals.new_tensor(len(targets))])
        progress.update(i + 1, loss=(totals[0] / totals[1]).item(), pairs=targets.shape[0] * targets.shape[1])
    progress.close()
    if dist.is_initialized():
        dist.all_reduce(totals)
    return (totals[0] / totals[1]).item() if totals[1] > 0 else math.nan


def sequence_flows(
    model: DeepVO, seq: SequenceData, *, cache: FlowCache | None, device: torch.device, batch_pairs: int = 8
) -> Iterator[torch.Tensor]:
    """(2, H, W) flow of each pair of a sequence, in order, as the training step sees it."""
    if cache is not None:
        for a, b in zip(seq.image_paths[:-1], seq.image_paths[1:]):
            yield torch.from_numpy(cache.load(a, b))
        return
    width, height = model.config.width, model.config.height
    for first in range(0, len(seq) - 1, batch_pairs):
        paths = seq.image_paths[first : first + batch_pairs + 1]
        frames = torch.from_numpy(np.stack([read_frame(p, width=width, height=height) for p in paths]))
        frames = frames.to(device)  # (K+1, 3, H, W)
        yield from quantize_flow(model.flow(frames[:-1], frames[1:]))  # K x (2, H, W)


def validate_trajectories(
    model: DeepVO,
    sequences: list[SequenceData],
    *,
    cache: FlowCache | None,
    period: int,
    device: torch.device,
) -> dict[str, dict[str, float | None]]:
    """Per validation sequence: integrate the runtime-style predictions and score them against ground truth."""
    scores = {}
    for seq in sequences:
        motions = predict_motions_from_flow(
            model.head, sequence_flows(model, seq, cache=cache, device=device), state_reset_period=period
        )  # (N-1, 6)
        pred_poses = relative_to_absolute(motions, seq.poses_world_cam[0])  # (N, 4, 4)
        result = evaluate(seq.poses_world_cam, pred_poses, align="none")
        scores[seq.name] = {
            "drift_pct": endpoint_drift_pct(seq.poses_world_cam, pred_poses),
            "t_rel_pct": result.t_rel_pct,
            "ate_rmse_m": result.ate_rmse_m,
        }
    return scores


def _mean(values: list[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return float(np.mean(present)) if present and len(present) == len(values) else None


def write_metrics(path: Path, history: list[dict[str, float | int | str]]) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(history[0]))
    writer.writeheader()
    writer.writerows(history)
    atomic_write_bytes(path, buffer.getvalue().encode())


def _fmt(value: float | None) -> str:
    return "" if value is None else f"{value:.6g}"


def train(
    model_config: ModelConfig,
    train_config: TrainConfig,
    *,
    out_dir: str | Path,
    resume_from: Checkpoint | None = None,
) -> TrainResult:
    """Train a DeepVO head on KITTI-layout data; writes config.json, best.pt, last.pt and metrics.csv."""
    cfg = train_config
    out_dir = Path(out_dir)

    # Processes: torchrun sets RANK/WORLD_SIZE/LOCAL_RANK; alone, this is rank 0 of 1.
    ddp = "RANK" in os.environ and "WORLD_SIZE" in os.environ
    rank = int(os.environ.get("RANK", 0))
    world_size = int(os.environ.get("WORLD_SIZE", 1))
    device = resolve_device(cfg.device, int(os.environ.get("LOCAL_RANK", 0)))
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if ddp and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    master = rank == 0
    use_amp = cfg.amp and device.type == "cuda"
    try:
        # Data: the ground truth in the training camera's frame, and the chunks of each split.
        train_seqs = open_sequences(
            cfg.data, cfg.train_seqs, camera=cfg.camera, chunk_frames=cfg.chunk_frames
        )
        val_seqs = open_sequences(cfg.data, cfg.val_seqs, camera=cfg.camera, chunk_frames=cfg.chunk_frames)

        # Model: the same seed on every rank, since DDP wraps only the head and 'none' RAFT weights are random.
        if resume_from is not None:
            if resume_from.model_config != model_config:
                raise InputError(
                    f"--resume continues {resume_from.path} as saved; its model config "
                    f"{resume_from.model_config} differs from {model_config}"
                )
            model = resume_from.model
        else:
            torch.manual_seed(cfg.seed)
            model = DeepVO(config=model_config)
        model.to(device)
        if master:
            out_dir.mkdir(parents=True, exist_ok=True)
            config_json = json.dumps(run_config_dict(model_config, cfg), indent=2) + "\n"
            atomic_write_bytes(out_dir / CONFIG_FILE, config_json.encode())

        # Flow cache: the front-end is frozen, so its output per pair is computed once for all epochs and runs.
        cache = None
        if cfg.cache_dir:
            cache = FlowCache(root=cfg.cache_dir, config=model_config, flow_state=model.flow.state_dict())
            fill_progress = ProgressLine("flow cache", total=0, enabled=master)

            def on_block(done: int, total: int, computed: int) -> None:
                fill_progress.total = total
                fill_progress.update(done, pairs=computed)

            written = cache.fill(
                # An augmented training split computes its flow every step (training/augment.py).
                ([] if cfg.augment.enabled else train_seqs) + val_seqs,
                flow=model.flow,
                device=device,
                rank=rank,
                world_size=world_size,
                on_block=on_block,
            )
            fill_progress.close()
            written_t = torch.tensor([written], device=device)
            if dist.is_initialized():
                dist.all_reduce(written_t)  # also the barrier: no rank trains before the cache is whole
            if master:
                log(f"flow cache {cache.dir}: {int(written_t)} pairs computed, the others were cached")

        # Loaders: shuffled chunks (DistributedSampler shards them), or B parallel streams when stateful.
        def dataset(seqs: list[SequenceData], *, augment: bool = False) -> ChunkDataset:
            return ChunkDataset(
                sequences=seqs,
                chunk_frames=cfg.chunk_frames,
                overlap=cfg.overlap,
                width=model_config.width,
                height=model_config.height,
                cache=None if augment else cache,
                augment=cfg.augment if augment else None,
            )

        train_set, val_set = dataset(train_seqs, augment=cfg.augment.enabled), dataset(val_seqs)
        if cfg.stateful:
            val_batch = max(1, min(cfg.batch_size, len(val_set) // world_size))
            train_sampler = StreamSampler(
                dataset=train_set,
                batch_size=cfg.batch_size,
                num_replicas=world_size,
                rank=rank,
                seed=cfg.seed,
            )
            val_sampler = StreamSampler(
                dataset=val_set, batch_size=val_batch, num_replicas=world_size, rank=rank, shuffle=False
            )
        else:
            val_batch = cfg.batch_size
            train_sampler = DistributedSampler(
                train_set, num_replicas=world_size, rank=rank, shuffle=True, seed=cfg.seed
            )
            val_sampler = DistributedSampler(val_set, num_replicas=world_size, rank=rank, shuffle=False)
        loader_args = dict(num_workers=cfg.workers, pin_memory=device.type == "cuda")
        train_loader = DataLoader(train_set, batch_size=cfg.batch_size, sampler=train_sampler, **loader_args)
        val_loader = DataLoader(val_set, batch_size=val_batch, sampler=val_sampler, **loader_args)

        # Optimisation: only the head learns; DDP averages its gradients across ranks.
        head: torch.nn.Module = model.head
        if ddp:
            head = DistributedDataParallel(
                model.head, device_ids=[device.index] if device.type == "cuda" else None
            )
        optimizer = torch.optim.Adam(model.head.parameters(), lr=cfg.lr)
        scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
            optimizer, mode="min", patience=cfg.lr_patience
        )
        scaler = torch.amp.GradScaler(device.type, enabled=use_amp)
        start_epoch, best_val, bad_epochs, history = 0, math.inf, 0, []
        if resume_from is not None:
            optimizer.load_state_dict(resume_from.optimizer_state)
            scheduler.load_state_dict(resume_from.scheduler_state)
            # A resumed run may change settings such as the patience; those flags win over the saved ones.
            scheduler.patience = cfg.lr_patience
            extra = resume_from.extra
            if use_amp and extra["scaler"]:  # a run begun on the CPU has no scale to restore
                scaler.load_state_dict(extra["scaler"])
            start_epoch, best_val, bad_epochs = resume_from.epoch, extra["best_val_loss"], extra["bad_epochs"]
            history = list(extra["history"])
            if master:
                log(f"resuming {resume_from.path} after epoch {start_epoch}")

        def checkpoint_extra(*, interrupted: bool) -> dict:
            return {
                "best_val_loss": best_val,
                "bad_epochs": bad_epochs,
                "history": history,
                "scaler": scaler.state_dict(),
                "interrupted": interrupted,
            }

        completed, stopped_early = start_epoch, False
        try:
            for epoch in range(start_epoch, cfg.max_epochs):
                started = time.perf_counter()
                # Randomness (dropout) is a function of seed, epoch and rank: a resumed run draws what the
                # uninterrupted one would have drawn.
                torch.manual_seed(cfg.seed + 1_000_003 * (epoch + 1) + rank)
                train_sampler.set_epoch(epoch)
                tag = f"epoch {epoch + 1}/{cfg.max_epochs}"
                train_loss = run_epoch(
                    model=model,
                    head=head,
                    loader=train_loader,
                    config=cfg,
                    device=device,
                    label=f"{tag} train",
                    limit=cfg.limit_train_batches,
                    optimizer=optimizer,
                    scaler=scaler,
                    use_amp=use_amp,
                    show=master,
                )
                val_loss = run_epoch(
                    model=model,
                    head=model.head,
                    loader=val_loader,
                    config=cfg,
                    device=device,
                    label=f"{tag} val",
                    limit=cfg.limit_val_batches,
                    use_amp=use_amp,
                    show=master,
                )
                scheduler.step(val_loss)
                if val_loss < best_val:
                    best_val, bad_epochs = val_loss, 0
                else:
                    bad_epochs += 1
                if master:
                    scores = validate_trajectories(
                        model, val_seqs, cache=cache, period=cfg.state_reset_period, device=device
                    )
                    row: dict[str, float | int | str] = {
                        "epoch": epoch + 1,
                        "train_loss": _fmt(train_loss),
                        "val_loss": _fmt(val_loss),
                        "val_drift_pct": _fmt(_mean([s["drift_pct"] for s in scores.values()])),
                        "val_t_rel_pct": _fmt(_mean([s["t_rel_pct"] for s in scores.values()])),
                        "lr": _fmt(optimizer.param_groups[0]["lr"]),
                        "seconds": f"{time.perf_counter() - started:.1f}",
                    }
                    row.update({f"drift_pct_{name}": _fmt(s["drift_pct"]) for name, s in scores.items()})
                    history.append(row)
                    extra = checkpoint_extra(interrupted=False)
                    save_checkpoint(
                        out_dir / LAST_FILE,
                        model=model,
                        train_config=cfg,
                        epoch=epoch + 1,
                        optimizer=optimizer,
                        scheduler=scheduler,
                        extra=extra,
                    )
                    if bad_epochs == 0:
                        save_checkpoint(
                            out_dir / BEST_FILE, model=model, train_config=cfg, epoch=epoch + 1, extra=extra
                        )
                    write_metrics(out_dir / METRICS_FILE, history)
                    per_seq = ", ".join(f"{name} {_fmt(s['drift_pct'])}%" for name, s in scores.items())
                    log(
                        f"{tag}: train {train_loss:.4f} val {val_loss:.4f} drift {per_seq} "
                        f"lr {optimizer.param_groups[0]['lr']:.2g} ({row['seconds']} s)"
                    )
                completed = epoch + 1
                if bad_epochs >= cfg.early_stop_patience:
                    stopped_early = True
                    if master:
                        log(f"early stop: no val improvement in {bad_epochs} epochs")
                    break
        except KeyboardInterrupt:
            if master:
                # Weights mid-epoch, counted as the last whole epoch: --resume redoes the interrupted one.
                save_checkpoint(
                    out_dir / LAST_FILE,
                    model=model,
                    train_config=cfg,
                    epoch=completed,
                    optimizer=optimizer,
                    scheduler=scheduler,
                    extra=checkpoint_extra(interrupted=True),
                )
            raise
        return TrainResult(
            out_dir=out_dir,
            epochs=completed,
            best_val_loss=best_val,
            stopped_early=stopped_early,
            history=history,
        )
    finally:
        if ddp and dist.is_initialized():
            dist.destroy_process_group()

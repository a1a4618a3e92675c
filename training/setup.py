"""What a training run sets up before its first epoch: processes (DDP), the model, the flow cache, loaders, optimiser.

Each piece is one function that train() calls in order, so the loop itself reads top to bottom.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler

from deepvo.runtime.cli.progress import ProgressLine
from deepvo.runtime.errors import InputError
from deepvo.runtime.model.config import ModelConfig

from .cache import FlowCache
from .checkpoint import Checkpoint
from .config import TrainConfig
from .data import ChunkDataset, SequenceData, StreamSampler
from .model import DeepVO
from .refit import load_encoder


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def phase_line(*, enabled: bool) -> ProgressLine:
    """A phase's progress on stderr: redrawn in place on a terminal; where ``enabled`` off one, its last line."""
    return ProgressLine(stream=sys.stderr, enabled=enabled and sys.stderr.isatty())


def phase_text(
    label: str, done: int, total: int, *, pairs: int, elapsed_s: float, loss: float | None = None
) -> str:
    """A phase's line: batches done, the running loss and the pairs per second so far."""
    shown = "" if loss is None else f" loss {loss:.4f}"
    return f"{label} {done}/{total}{shown} {pairs / max(elapsed_s, 1e-9):.1f} pairs/s"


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


@dataclass(frozen=True)
class Processes:
    """This process's place in the run: rank of world_size (0 of 1 without torchrun), device and AMP."""

    ddp: bool
    rank: int
    world_size: int
    device: torch.device
    use_amp: bool

    @property
    def master(self) -> bool:
        return self.rank == 0


def start_processes(cfg: TrainConfig) -> Processes:
    """torchrun sets RANK/WORLD_SIZE/LOCAL_RANK; alone, this is rank 0 of 1."""
    ddp = "RANK" in os.environ and "WORLD_SIZE" in os.environ
    device = resolve_device(cfg.device, int(os.environ.get("LOCAL_RANK", 0)))
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if ddp and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return Processes(
        ddp=ddp,
        rank=int(os.environ.get("RANK", 0)),
        world_size=int(os.environ.get("WORLD_SIZE", 1)),
        device=device,
        use_amp=cfg.amp and device.type == "cuda",
    )


def build_model(model_config: ModelConfig, cfg: TrainConfig, resume_from: Checkpoint | None) -> DeepVO:
    """The resumed model, or a fresh one from the seed (with init_from's encoder): the same on every rank.

    ('none' RAFT weights are random, from the same seed.)
    """
    if resume_from is None:
        torch.manual_seed(cfg.seed)
        model = DeepVO(config=model_config)
        if cfg.init_from is not None:
            load_encoder(model, cfg.init_from)
        return model
    if resume_from.model_config != model_config:
        raise InputError(
            f"--resume continues {resume_from.path} as saved; its model config "
            f"{resume_from.model_config} differs from {model_config}"
        )
    return resume_from.model


def fill_flow_cache(model: DeepVO, seqs: list[SequenceData], cfg: TrainConfig, procs: Processes) -> FlowCache:
    """The front-end is frozen, so its output per pair is computed once for all epochs and runs."""
    cache = FlowCache(root=cfg.cache_dir, config=model.config, flow_state=model.flow.state_dict())
    progress = phase_line(enabled=procs.master)
    pairs = 0

    def on_block(done: int, total: int, computed: int) -> None:
        nonlocal pairs
        pairs += computed
        text = phase_text("flow cache", done, total, pairs=pairs, elapsed_s=progress.elapsed_s)
        progress.update(text, force=done == total)

    written = cache.fill(
        [seq.image_paths for seq in seqs],
        flow=model.flow,
        device=procs.device,
        rank=procs.rank,
        world_size=procs.world_size,
        on_block=on_block,
    )
    progress.close(keep=procs.master)
    written_t = torch.tensor([written], device=procs.device)
    if dist.is_initialized():
        dist.all_reduce(written_t)  # also the barrier: no rank trains before the cache is whole
    if procs.master:
        log(f"flow cache {cache.dir}: {int(written_t)} pairs computed, the others were cached")
    return cache


@dataclass(frozen=True)
class Loaders:
    train: DataLoader
    val: DataLoader
    train_sampler: DistributedSampler | StreamSampler


def make_loaders(
    train_seqs: list[SequenceData],
    val_seqs: list[SequenceData],
    *,
    cfg: TrainConfig,
    model_config: ModelConfig,
    cache: FlowCache | None,
    procs: Processes,
) -> Loaders:
    """Shuffled chunks (DistributedSampler shards them), or B parallel streams when stateful."""
    augment = cfg.augment if cfg.augment.enabled else None  # training split only, never validation
    train_set, val_set = (
        ChunkDataset(
            sequences=seqs,
            chunk_frames=cfg.chunk_frames,
            overlap=cfg.overlap,
            width=model_config.width,
            height=model_config.height,
            cache=None if seq_augment else cache,
            augment=seq_augment,
            mirror=mirror,
        )
        for seqs, seq_augment, mirror in ((train_seqs, augment, cfg.mirror), (val_seqs, None, 0.0))
    )
    ranks = dict(num_replicas=procs.world_size, rank=procs.rank)
    if cfg.stateful:
        val_batch = max(1, min(cfg.batch_size, len(val_set) // procs.world_size))
        train_sampler = StreamSampler(dataset=train_set, batch_size=cfg.batch_size, seed=cfg.seed, **ranks)
        val_sampler = StreamSampler(dataset=val_set, batch_size=val_batch, shuffle=False, **ranks)
    else:
        val_batch = cfg.batch_size
        train_sampler = DistributedSampler(train_set, shuffle=True, seed=cfg.seed, **ranks)
        val_sampler = DistributedSampler(val_set, shuffle=False, **ranks)
    loader_args = dict(num_workers=cfg.workers, pin_memory=procs.device.type == "cuda")
    return Loaders(
        train=DataLoader(train_set, batch_size=cfg.batch_size, sampler=train_sampler, **loader_args),
        val=DataLoader(val_set, batch_size=val_batch, sampler=val_sampler, **loader_args),
        train_sampler=train_sampler,
    )


@dataclass(frozen=True)
class Optimisation:
    """Only the head learns; under DDP ``head`` is its wrapper, which averages gradients across ranks."""

    head: torch.nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.ReduceLROnPlateau
    scaler: torch.amp.GradScaler

    @property
    def lr(self) -> float:
        return self.optimizer.param_groups[0]["lr"]


def make_optimisation(model: DeepVO, cfg: TrainConfig, procs: Processes) -> Optimisation:
    if cfg.freeze_encoder:
        # Adam skips weights without a gradient, so its state keeps one layout whichever is frozen.
        model.head.encoder.requires_grad_(False)
    head: torch.nn.Module = model.head
    if procs.ddp:
        device_ids = [procs.device.index] if procs.device.type == "cuda" else None
        head = DistributedDataParallel(model.head, device_ids=device_ids)
    optimizer = torch.optim.Adam(model.head.parameters(), lr=cfg.lr)
    return Optimisation(
        head=head,
        optimizer=optimizer,
        scheduler=torch.optim.lr_scheduler.ReduceLROnPlateau(optimizer, mode="min", patience=cfg.lr_patience),
        scaler=torch.amp.GradScaler(procs.device.type, enabled=procs.use_amp),
    )

"""The training loop: plain PyTorch, top to bottom. Runs alone, or under ``torchrun`` with DDP.

One epoch: chunks of frames (or their cached flow) -> frozen flow -> head -> weighted MSE on the
relative motions; then the validation loss, and each validation sequence run as the runtime runs
it (state reset every ``state_reset_period`` steps) and integrated into a trajectory against the
ground truth. Adam, ReduceLROnPlateau and early stopping on the validation loss; best.pt is the
epoch best by ``best_metric``: the validation loss, or the validation drives' mean t_rel.
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch.utils.data import DataLoader

from deepvo.runtime.errors import DeepVOError
from deepvo.runtime.evaluation.metrics import evaluate, format_metric
from deepvo.runtime.files import atomic_write_bytes
from deepvo.runtime.model.config import ModelConfig
from deepvo.runtime.poses.se3 import relative_to_absolute

from .cache import FlowCache, quantize_flow
from .checkpoint import BEST_FILE, LAST_FILE, Checkpoint, save_checkpoint
from .config import TrainConfig, run_config_dict
from .data import SequenceData, open_sequences, read_frame
from .model import DeepVO, LSTMState
from .predict import endpoint_drift_pct, predict_motions_from_flow
from .progress import Progress, check_best_metric, keep_best
from .refit import FeatureMemo, measure_feature_stats, set_feature_stats
from .setup import (
    Loaders,
    Optimisation,
    Processes,
    build_model,
    fill_flow_cache,
    log,
    make_loaders,
    make_optimisation,
    phase_line,
    phase_text,
    start_processes,
)

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"


class TrainingDiverged(DeepVOError):
    """The loss became NaN or infinite: nothing more can be learned from this run's settings."""


@dataclass(frozen=True)
class TrainResult:
    """What a finished (or early-stopped) run produced."""

    out_dir: Path
    epochs: int
    best_value: float  # of the run's best_metric
    best_epoch: int
    stopped_early: bool
    history: list[dict[str, float | int | str]]

    @classmethod
    def of(cls, out_dir: Path, progress: Progress, *, stopped_early: bool) -> TrainResult:
        return cls(
            out_dir=out_dir,
            epochs=progress.epoch,
            best_value=progress.best_value,
            best_epoch=progress.best_epoch,
            stopped_early=stopped_early,
            history=list(progress.history),
        )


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
    memo: FeatureMemo | None = None,
) -> float:
    """One pass over ``loader``; trains when given an optimizer. Returns the mean loss over all ranks.

    With ``memo`` (a frozen encoder) each cached chunk's features are computed once, in its first epoch.
    """
    training = optimizer is not None
    model.train(training)
    if config.freeze_encoder:
        model.head.encoder.eval()  # its batch norms keep the statistics the features were measured with
    n_batches = len(loader) if limit is None else min(len(loader), limit)
    progress = phase_line(enabled=show)
    pairs = 0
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
        features = memo.lookup(batch, flow) if memo is not None and "flow" in batch else None
        with torch.set_grad_enabled(training), torch.autocast(device.type, enabled=use_amp):
            angles, translations, new_state = head(flow, state, features=features)  # (B, T, 3) each
            loss = motion_loss(angles.float(), translations.float(), targets, config)
        if not torch.isfinite(loss):
            # Before the step: the weights stay those of the last finite batch.
            progress.break_line()
            raise TrainingDiverged(f"non-finite loss ({loss.item()}) in {label}, batch {i + 1}/{n_batches}")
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
        pairs += targets.shape[0] * targets.shape[1]
        text = phase_text(
            label,
            i + 1,
            n_batches,
            pairs=pairs,
            elapsed_s=progress.elapsed_s,
            loss=(totals[0] / totals[1]).item(),
        )
        progress.update(text, force=i + 1 == n_batches)
    progress.close(keep=show)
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
    memo: FeatureMemo | None = None,
) -> dict[str, dict[str, float | None]]:
    """Per validation sequence: integrate the runtime-style predictions and score them against ground truth.

    ``memo``, the validation split's (a frozen encoder), encodes each pair of cached flow once per run.
    """
    scores = {}
    for index, seq in enumerate(sequences):
        encode = memo.sequence_encoder(index) if memo is not None and cache is not None else None
        motions = predict_motions_from_flow(
            model.head,
            sequence_flows(model, seq, cache=cache, device=device),
            state_reset_period=period,
            encode=encode,
        )  # (N-1, 6)
        pred_poses = relative_to_absolute(motions, seq.poses_world_cam[0])  # (N, 4, 4)
        result = evaluate(seq.poses_world_cam, pred_poses, align="none")
        scores[seq.name] = {
            "drift_pct": endpoint_drift_pct(seq.poses_world_cam, pred_poses),
            "t_rel_pct": result.t_rel_pct,
            "ate_rmse_m": result.ate_rmse_m,
        }
    return scores


def standardize_features(
    model: DeepVO,
    train_seqs: list[SequenceData],
    *,
    cache: FlowCache | None,
    cfg: TrainConfig,
    procs: Processes,
    memos: dict[str, FeatureMemo] | None,
) -> None:
    """Set the LSTM input standardisation from the encoder's features over every training pair."""
    train_cache = None if cfg.augment.enabled else cache  # augmented runs cache validation only
    flows = (sequence_flows(model, seq, cache=train_cache, device=procs.device) for seq in train_seqs)
    # The memo keeps what this pass encodes: the frozen encoder then never runs on a training pair again.
    memo = memos["train"] if memos is not None and train_cache is not None else None
    set_feature_stats(model, *measure_feature_stats(model, flows, mirror=cfg.mirror > 0, memo=memo))


def _mean(values: list[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return float(np.mean(present)) if present and len(present) == len(values) else None


def _fmt(value: float | None) -> str:
    return format_metric(value, ".6g", null="")


def write_metrics(path: Path, history: list[dict[str, float | int | str]]) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(history[0]))
    writer.writeheader()
    writer.writerows(history)
    atomic_write_bytes(path, buffer.getvalue().encode())


def restore(resume_from: Checkpoint, opt: Optimisation, cfg: TrainConfig, procs: Processes) -> Progress:
    """Optimiser, scheduler, scaler and progress as a checkpoint left them.

    The best epoch and the patience count are replayed from the history, so a resumed run may
    change its ``best_metric``.
    """
    opt.optimizer.load_state_dict(resume_from.optimizer_state)
    opt.scheduler.load_state_dict(resume_from.scheduler_state)
    # A resumed run may change settings such as the patience; those flags win over the saved ones.
    opt.scheduler.patience = cfg.lr_patience
    if cfg.lr != resume_from.train_config.lr:  # a new --lr replaces the saved (perhaps reduced) rate
        for group in opt.optimizer.param_groups:
            group["lr"] = cfg.lr
    extra = resume_from.extra
    if procs.use_amp and extra["scaler"]:  # a run begun on the CPU has no scale to restore
        opt.scaler.load_state_dict(extra["scaler"])
    if procs.master:
        log(f"resuming {resume_from.path} after epoch {resume_from.epoch}")
    return Progress.replay(extra["history"], cfg.best_metric)


def one_epoch(
    epoch: int,
    *,
    model: DeepVO,
    loaders: Loaders,
    opt: Optimisation,
    cfg: TrainConfig,
    procs: Processes,
    memos: dict[str, FeatureMemo] | None = None,
) -> tuple[float, float]:
    """Train on every training batch, then the validation loss; returns (train loss, val loss)."""
    # Randomness (dropout) is a function of seed, epoch and rank: a resumed run draws what the
    # uninterrupted one would have drawn.
    torch.manual_seed(cfg.seed + 1_000_003 * (epoch + 1) + procs.rank)
    loaders.train_sampler.set_epoch(epoch)
    tag = f"epoch {epoch + 1}/{cfg.max_epochs}"
    shared = dict(model=model, config=cfg, device=procs.device, use_amp=procs.use_amp, show=procs.master)
    train_loss = run_epoch(
        head=opt.head,
        loader=loaders.train,
        label=f"{tag} train",
        limit=cfg.limit_train_batches,
        optimizer=opt.optimizer,
        scaler=opt.scaler,
        memo=None if memos is None else memos["train"],
        **shared,
    )
    val_loss = run_epoch(
        head=model.head,
        loader=loaders.val,
        label=f"{tag} val",
        limit=cfg.limit_val_batches,
        memo=None if memos is None else memos["val"],
        **shared,
    )
    opt.scheduler.step(val_loss)
    return train_loss, val_loss


def epoch_record(
    epoch: int, *, train_loss: float, val_loss: float, scores: dict, lr: float, seconds: float
) -> dict[str, float | int | str]:
    """One metrics.csv row: losses, mean and per-sequence validation drift, learning rate, time."""
    row: dict[str, float | int | str] = {
        "epoch": epoch + 1,
        "train_loss": _fmt(train_loss),
        "val_loss": _fmt(val_loss),
        "val_drift_pct": _fmt(_mean([s["drift_pct"] for s in scores.values()])),
        "val_t_rel_pct": _fmt(_mean([s["t_rel_pct"] for s in scores.values()])),
        "lr": _fmt(lr),
        "seconds": f"{seconds:.1f}",
    }
    row.update({f"drift_pct_{name}": _fmt(s["drift_pct"]) for name, s in scores.items()})
    return row


def save_last(
    out_dir: Path,
    model: DeepVO,
    cfg: TrainConfig,
    opt: Optimisation,
    progress: Progress,
    *,
    interrupted: bool = False,
) -> None:
    extra = progress.extra(opt, interrupted=interrupted)
    save_checkpoint(
        out_dir / LAST_FILE,
        model=model,
        train_config=cfg,
        epoch=progress.epoch,
        optimizer=opt.optimizer,
        scheduler=opt.scheduler,
        extra=extra,
    )


def write_run_config(out_dir: Path, model_config: ModelConfig, cfg: TrainConfig) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    config_json = json.dumps(run_config_dict(model_config, cfg), indent=2) + "\n"
    atomic_write_bytes(out_dir / CONFIG_FILE, config_json.encode())


def train(
    model_config: ModelConfig,
    train_config: TrainConfig,
    *,
    out_dir: str | Path,
    resume_from: Checkpoint | None = None,
) -> TrainResult:
    """Train a DeepVO head on KITTI-layout data; writes config.json, best.pt, last.pt and metrics.csv."""
    cfg, out_dir = train_config, Path(out_dir)
    procs = start_processes(cfg)
    try:
        # The ground truth in the training camera's frame, and the chunks of each split.
        train_seqs, val_seqs = (
            open_sequences(cfg.data, names, camera=cfg.camera, chunk_frames=cfg.chunk_frames)
            for names in (cfg.train_seqs, cfg.val_seqs)
        )
        check_best_metric(cfg, val_seqs)
        model = build_model(model_config, cfg, resume_from).to(procs.device)
        # An augmented training split computes its flow every step (training/augment.py): only validation is cached.
        cached_seqs = ([] if cfg.augment.enabled else train_seqs) + val_seqs
        cache = fill_flow_cache(model, cached_seqs, cfg, procs) if cfg.cache_dir else None
        memos = (
            {split: FeatureMemo(model.head.encoder) for split in ("train", "val")}
            if cfg.freeze_encoder
            else None
        )
        if resume_from is None and model.head.standardize:
            standardize_features(model, train_seqs, cache=cache, cfg=cfg, procs=procs, memos=memos)
        loaders = make_loaders(
            train_seqs, val_seqs, cfg=cfg, model_config=model_config, cache=cache, procs=procs
        )
        opt = make_optimisation(model, cfg, procs)
        progress = Progress() if resume_from is None else restore(resume_from, opt, cfg, procs)
        if resume_from is not None:
            keep_best(out_dir, progress, resume_from, model, cfg, write=procs.master)
        if procs.master:  # after keep_best, which may refuse the new settings
            write_run_config(out_dir, model_config, cfg)
        stopped_early = progress.bad_epochs >= cfg.early_stop_patience
        done = stopped_early or progress.epoch >= cfg.max_epochs
        if resume_from is not None and procs.master and done and cfg != resume_from.train_config:
            # No epoch will store a resume's new settings (a new best_metric, say), so last.pt takes
            # them now; an epoch that runs stores them when it ends, finite.
            save_last(out_dir, model, cfg, opt, progress, interrupted=resume_from.extra["interrupted"])
        try:
            while progress.epoch < cfg.max_epochs and not stopped_early:
                started = time.perf_counter()
                losses = one_epoch(
                    progress.epoch, model=model, loaders=loaders, opt=opt, cfg=cfg, procs=procs, memos=memos
                )
                progress = record_epoch(
                    out_dir, progress, losses=losses, started=started, model=model, val_seqs=val_seqs,
                    cache=cache, cfg=cfg, opt=opt, procs=procs, memo=None if memos is None else memos["val"],
                )  # fmt: skip
                stopped_early = progress.bad_epochs >= cfg.early_stop_patience
            if stopped_early and procs.master:
                log(f"early stop: no val loss improvement in {progress.bad_epochs} epochs")
        except KeyboardInterrupt:
            if procs.master:
                # Weights mid-epoch, counted as the last whole epoch: --resume redoes the interrupted one.
                save_last(out_dir, model, cfg, opt, progress, interrupted=True)
            raise
        except TrainingDiverged as exc:
            kept = (
                f"{out_dir / LAST_FILE} holds epoch {progress.epoch}"
                if progress.epoch
                else "nothing was saved"
            )
            raise TrainingDiverged(f"{exc}; {kept}, the last finite one (try a lower --lr)") from None
        return TrainResult.of(out_dir, progress, stopped_early=stopped_early)
    finally:
        if procs.ddp and dist.is_initialized():
            dist.destroy_process_group()


def record_epoch(
    out_dir: Path,
    progress: Progress,
    *,
    losses: tuple[float, float],
    started: float,
    model: DeepVO,
    val_seqs: list[SequenceData],
    cache: FlowCache | None,
    cfg: TrainConfig,
    opt: Optimisation,
    procs: Processes,
    memo: FeatureMemo | None = None,
) -> Progress:
    """The progress after an epoch; rank 0 also scores the validation trajectories and writes last.pt,
    best.pt (when the best metric improved), metrics.csv and a log line."""
    train_loss, val_loss = losses
    scores = {}
    if procs.master:
        period = cfg.state_reset_period
        scores = validate_trajectories(
            model, val_seqs, cache=cache, period=period, device=procs.device, memo=memo
        )
    row = epoch_record(
        progress.epoch, train_loss=train_loss, val_loss=val_loss, scores=scores, lr=opt.lr,
        seconds=time.perf_counter() - started,
    )  # fmt: skip
    # Every rank stops on the same (all-reduced) loss; only rank 0 scores trajectories and writes best.pt.
    progress = progress.after(row, cfg.best_metric)
    if not procs.master:
        return progress
    save_last(out_dir, model, cfg, opt, progress)
    if progress.best_epoch == progress.epoch:
        extra = progress.extra(opt, interrupted=False)
        save_checkpoint(out_dir / BEST_FILE, model=model, train_config=cfg, epoch=progress.epoch, extra=extra)
    write_metrics(out_dir / METRICS_FILE, list(progress.history))
    per_seq = ", ".join(f"{name} {_fmt(s['drift_pct'])}%" for name, s in scores.items())
    log(
        f"epoch {progress.epoch}/{cfg.max_epochs}: train {train_loss:.4f} val {val_loss:.4f} drift {per_seq} "
        f"lr {opt.lr:.2g} ({row['seconds']} s)"
    )
    return progress

"""Checkpoints: everything needed to rebuild the model with no other input, and to resume training.

A checkpoint is a ``torch.save`` dict (read back with ``weights_only=True``): the ModelConfig and
TrainConfig as plain dicts, the full model state dict (the front-end's weights included: 'none' RAFT
weights are random, so only the saved ones rebuild the same model), the epoch, and optionally
optimizer, scheduler and ``extra`` state. The camera and the state reset period a runtime must use
are read from the TrainConfig; version 1 files also stored them beside it, and still load.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from deepvo.runtime.errors import ContractError, InputError
from deepvo.runtime.files import atomic_write_bytes
from deepvo.runtime.model.config import ModelConfig
from deepvo.runtime.model.contract import MAX_CAMERA

from .config import TrainConfig
from .model import DeepVO

CHECKPOINT_FORMAT = "deepvo-checkpoint"
CHECKPOINT_VERSION = 2
# Version 1 repeated the camera and state reset period beside the train config; it reads the same.
READABLE_VERSIONS = (1, CHECKPOINT_VERSION)
BEST_FILE = "best.pt"
LAST_FILE = "last.pt"


@dataclass
class Checkpoint:
    """A loaded checkpoint: the rebuilt model (eval mode) and what it was trained with."""

    model: DeepVO
    model_config: ModelConfig
    train_config: TrainConfig
    epoch: int
    path: Path
    optimizer_state: dict[str, Any] | None = None
    scheduler_state: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def state_reset_period(self) -> int:
        return self.train_config.state_reset_period

    @property
    def camera(self) -> int:
        return self.train_config.camera


def save_checkpoint(
    path: str | Path,
    *,
    model: DeepVO,
    train_config: TrainConfig,
    epoch: int,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint atomically (a temporary file renamed over ``path``)."""
    path = Path(path)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "model_config": model.config.to_dict(),
        "train_config": train_config.to_dict(),
        "epoch": int(epoch),
        "model_state": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "scheduler": None if scheduler is None else scheduler.state_dict(),
        "extra": dict(extra or {}),
    }
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buffer.getvalue())
    return path


def load_checkpoint(path: str | Path, *, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint and rebuild its model from the saved config and weights alone."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"checkpoint {path} does not exist")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # truncated zip, foreign pickle, ...: torch raises many types
        raise InputError(
            f"checkpoint {path} is unreadable or corrupt ({type(exc).__name__}: {exc})"
        ) from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise ContractError(f"{path}: expected a {CHECKPOINT_FORMAT} file, got {got!r}")
    if data.get("format_version") not in READABLE_VERSIONS:
        raise ContractError(
            f"{path}: expected checkpoint version {' or '.join(map(str, READABLE_VERSIONS))}, "
            f"got {data.get('format_version')!r}"
        )
    missing = [k for k in ("model_config", "train_config", "model_state") if data.get(k) is None]
    if missing:
        raise ContractError(f"{path}: checkpoint lacks {', '.join(missing)}; cannot rebuild its model")
    for key, high in (("camera", MAX_CAMERA), ("state_reset_period", None), ("epoch", None)):
        if key != "epoch" and key not in data:  # only version 1 stored the camera and period here
            continue
        value = data.get(key)
        if (
            not isinstance(value, int)
            or isinstance(value, bool)
            or value < 0
            or (high is not None and value > high)
        ):
            span = f"from 0 to {high}" if high is not None else ">= 0"
            raise ContractError(f"{path}: {key} must be an integer {span}, got {value!r:.60}")
    for key in ("model_config", "train_config", "model_state"):
        if not isinstance(data[key], dict):
            raise ContractError(f"{path}: {key} must be a dict, got {type(data[key]).__name__}")
    model_config = ModelConfig.from_dict(data["model_config"])
    train_config = TrainConfig.from_dict(data["train_config"])
    for name in ("camera", "state_reset_period"):  # version 1's copies must agree with the config
        if name in data and data[name] != getattr(train_config, name):
            raise ContractError(f"{path}: {name} {data[name]!r} disagrees with its train config's")
    model = DeepVO(config=model_config, load_flow_weights=False)
    try:
        model.load_state_dict(data["model_state"])
    except RuntimeError as exc:
        raise ContractError(f"{path}: weights do not match the saved model config ({exc})") from None
    model.to(map_location).eval()
    return Checkpoint(
        model=model,
        model_config=model_config,
        train_config=train_config,
        epoch=data["epoch"],
        path=path,
        optimizer_state=data.get("optimizer"),
        scheduler_state=data.get("scheduler"),
        extra=dict(data.get("extra") or {}),
    )


def resolve_checkpoint(run_dir_or_file: str | Path) -> Path:
    """A checkpoint file as given, or a run folder's best.pt."""
    path = Path(run_dir_or_file)
    if path.is_dir():
        best = path / BEST_FILE
        if not best.is_file():
            raise InputError(f"run folder {path} has no {BEST_FILE}; expected a vo-train --out folder")
        return best
    if not path.is_file():
        raise InputError(f"{path}: no such checkpoint file or run folder")
    return path

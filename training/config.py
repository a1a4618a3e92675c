"""The training configuration and the presets in models/presets (model + train settings by name)."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deepvo.runtime.errors import ContractError, InputError
from deepvo.runtime.model.config import FlowConfig, ModelConfig, check_int, check_real

from .augment import PhotometricAugmentation

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable

# The presets are package data of deepvo.models (the models/ folder), so a wheel install has them too.
PRESETS = resources.files("deepvo.models") / "presets"
PRESET_SECTIONS = ("model", "train")

# The seed's KITTI split.
SEED_TRAIN_SEQS = ("00", "02", "08", "09")
SEED_VAL_SEQS = ("03", "04", "06", "07", "10")

# Bounds beyond which a setting is a typo rather than a choice.
MAX_CHUNK_FRAMES = 10_000
MAX_BATCH_SIZE = 65_536
MAX_WORKERS = 256
MAX_EPOCHS = 1_000_000
MAX_SEED = 2**32 - 1  # the per-epoch seeds derived from it stay within torch's 64-bit range
# The validation figures best.pt can be chosen by (lower is better): the loss, or the mean KITTI
# t_rel of the validation drives run as the runtime runs them (drives of over 100 m).
BEST_METRICS = ("val_loss", "val_t_rel")


@dataclass(frozen=True)
class TrainConfig:
    """Data, chunking, optimisation and run settings; saved in every checkpoint beside the ModelConfig."""

    data: str = ""
    train_seqs: tuple[str, ...] = SEED_TRAIN_SEQS
    val_seqs: tuple[str, ...] = SEED_VAL_SEQS
    camera: int = 0
    chunk_frames: int = 5
    overlap: int = 1
    stateful: bool = False
    batch_size: int = 8
    workers: int = 2
    lr: float = 1e-4
    max_epochs: int = 100
    lr_patience: int = 3
    early_stop_patience: int = 6
    angle_weight: float = 100.0
    translation_weight: float = 1.0
    seed: int = 0
    device: str = "auto"
    amp: bool = True
    limit_train_batches: int | None = None
    limit_val_batches: int | None = None
    cache_dir: str | None = None
    augment: PhotometricAugmentation = PhotometricAugmentation()  # training split only
    mirror: float = 0.0  # probability a training chunk is mirrored left-right (training/augment.py)
    best_metric: str = "val_loss"  # which epoch best.pt keeps (early stopping follows the loss)
    init_from: str | None = None  # a checkpoint whose conv encoder starts the run; the rest starts fresh
    freeze_encoder: bool = False  # train only the LSTM and the output layers on the encoder's features

    def __post_init__(self) -> None:
        # Presets and checkpoints give a dict; the frozen config keeps the dataclass.
        object.__setattr__(self, "augment", PhotometricAugmentation.from_value(self.augment))
        # JSON gives lists; the frozen config keeps tuples so it stays hashable and comparable.
        object.__setattr__(self, "train_seqs", tuple(str(s) for s in self.train_seqs))
        object.__setattr__(self, "val_seqs", tuple(str(s) for s in self.val_seqs))
        if not self.train_seqs or not self.val_seqs:
            raise InputError(
                f"expected at least one train and one val sequence, got {self.train_seqs} and {self.val_seqs}"
            )
        check_int("camera", self.camera, low=0, high=3)
        check_int("chunk_frames", self.chunk_frames, low=2, high=MAX_CHUNK_FRAMES)
        check_int("overlap", self.overlap, low=0, high=self.chunk_frames - 1)
        if self.stateful and self.overlap != 1:
            # Carried state needs each chunk to start on the previous chunk's last frame: no pair twice or skipped.
            raise InputError(f"stateful training needs overlap 1 (consecutive chunks), got {self.overlap}")
        check_int("batch_size", self.batch_size, low=1, high=MAX_BATCH_SIZE)
        check_int("workers", self.workers, low=0, high=MAX_WORKERS)
        for name in ("max_epochs", "lr_patience", "early_stop_patience"):
            check_int(name, getattr(self, name), low=1, high=MAX_EPOCHS)
        for name in ("limit_train_batches", "limit_val_batches"):
            if getattr(self, name) is not None:
                check_int(name, getattr(self, name), low=1)
        check_real("mirror", self.mirror, low=0.0, high=1.0)
        if self.stateful and self.mirror > 0:
            # Chunks are mirrored one by one: a carried state would cross from a mirrored chunk to a plain one.
            raise InputError(
                f"stateful training cannot mirror chunks one by one; expected mirror 0, got {self.mirror}"
            )
        if self.best_metric not in BEST_METRICS:
            raise InputError(
                f"best_metric: expected one of {', '.join(BEST_METRICS)}, got {self.best_metric!r}"
            )
        if self.init_from is not None and (not isinstance(self.init_from, str) or not self.init_from):
            raise InputError(f"init_from: expected a checkpoint path, got {self.init_from!r}")
        if not isinstance(self.freeze_encoder, bool):
            raise InputError(f"freeze_encoder: expected true or false, got {self.freeze_encoder!r}")
        if self.freeze_encoder and self.init_from is None:
            # A frozen random conv stack would stay random.
            raise InputError(
                "freeze_encoder keeps the encoder a run starts with; give init_from a trained checkpoint"
            )
        check_int("seed", self.seed, low=0, high=MAX_SEED)
        # No upper bound on the rate: too large a one shows as a non-finite loss, which stops the run.
        check_real("lr", self.lr, low=0.0, low_open=True)
        for name in ("angle_weight", "translation_weight"):
            check_real(name, getattr(self, name), low=0.0)
        if self.angle_weight == self.translation_weight == 0:
            raise InputError("angle_weight and translation_weight are both 0: the loss would be 0")

    @property
    def state_reset_period(self) -> int:
        """Steps between LSTM state resets a runtime must use: one chunk's pairs, or 0 (never) when stateful."""
        return 0 if self.stateful else self.chunk_frames - 1

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["train_seqs"] = list(self.train_seqs)
        out["val_seqs"] = list(self.val_seqs)
        out["augment"] = self.augment.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Rebuild from :meth:`to_dict` output (a checkpoint); unknown keys are a contract error."""
        try:
            return cls(**data)
        except TypeError as exc:
            raise ContractError(f"train config does not match TrainConfig ({exc}): {data!r}") from None


def available_presets() -> list[str]:
    return sorted(p.name.removesuffix(".json") for p in PRESETS.iterdir() if p.name.endswith(".json"))


def preset_path(name_or_path: str) -> Path | Traversable:
    """models/presets/NAME.json (package data) for a bare name, else the JSON file the argument names."""
    path = Path(name_or_path)
    if path.suffix == ".json" or len(path.parts) > 1:
        if not path.is_file():
            raise InputError(f"preset file {path} does not exist")
        return path
    preset = PRESETS / f"{name_or_path}.json"
    if not preset.is_file():
        raise InputError(
            f"unknown preset {name_or_path!r}; available: {', '.join(available_presets())} "
            "(or a path to a JSON file)"
        )
    return preset


def load_preset(name_or_path: str) -> dict[str, dict[str, Any]]:
    """A preset as {'model': {...}, 'train': {...}} (either may be empty), keys checked against the configs."""
    path = preset_path(name_or_path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"preset {path} is not readable JSON ({exc})") from None
    if not isinstance(data, dict) or set(data) - set(PRESET_SECTIONS):
        raise InputError(
            f"preset {path}: expected an object with keys {' and '.join(PRESET_SECTIONS)}, "
            f"got {sorted(data) if isinstance(data, dict) else type(data).__name__}"
        )
    sections = {name: dict(data.get(name) or {}) for name in PRESET_SECTIONS}
    known = {
        "model": {f.name for f in dataclasses.fields(ModelConfig)},
        "train": {f.name for f in dataclasses.fields(TrainConfig)},
    }
    for name, values in sections.items():
        unknown = set(values) - known[name]
        if unknown:
            raise InputError(
                f"preset {path}: unknown {name} settings {', '.join(sorted(unknown))}; "
                f"expected some of {', '.join(sorted(known[name]))}"
            )
    flow = sections["model"].get("flow", {})
    unknown_flow = set(flow) - {f.name for f in dataclasses.fields(FlowConfig)}
    if unknown_flow:
        raise InputError(f"preset {path}: unknown flow settings {', '.join(sorted(unknown_flow))}")
    return sections


def build_model_config(base: dict[str, Any], overrides: dict[str, Any]) -> ModelConfig:
    """A ModelConfig from preset values and flag overrides; flow keys (backend, iters, ...) may be flat."""
    flow_names = {f.name for f in dataclasses.fields(FlowConfig)}
    flow = dict(base.get("flow", {}))
    model = {k: v for k, v in base.items() if k != "flow"}
    for key, value in overrides.items():
        (flow if key in flow_names else model)[key] = value
    try:
        return ModelConfig(**model, flow=FlowConfig(**flow))
    except TypeError as exc:
        raise InputError(f"invalid model settings ({exc})") from None


def build_train_config(base: dict[str, Any], overrides: dict[str, Any]) -> TrainConfig:
    """A TrainConfig from preset (or checkpoint) values with flag overrides on top."""
    try:
        return TrainConfig(**{**base, **overrides})
    except TypeError as exc:
        raise InputError(f"invalid train settings ({exc})") from None


def run_config_dict(model_config: ModelConfig, train_config: TrainConfig) -> dict[str, Any]:
    """The run's config.json: the preset layout, so a run's config can itself be passed as --preset."""
    return {"model": model_config.to_dict(), "train": train_config.to_dict()}

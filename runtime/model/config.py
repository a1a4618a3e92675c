"""The model configuration: frozen, saved in every checkpoint and manifest, shared by all stages."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from ..errors import ContractError, InputError

FLOW_BACKENDS = ("raft_large", "raft_small", "dis")
RAFT_BACKENDS = ("raft_large", "raft_small")
DIS_PRESETS = ("ultrafast", "fast", "medium")
# "none" is the seed's stack; "batch" puts a BatchNorm between each conv and its ReLU, which keeps the
# features (and so the LSTM's gate pre-activations) near unit scale, where the seed's grew into saturation.
CONV_NORMS = ("none", "batch")
FEATURE_NORMS = ("none", "standardize")

# The seed's conv stack: (out_channels, kernel, stride, padding) per layer, ReLU after each.
CONV_LAYERS = ((64, 5, 2, 2), (128, 5, 2, 2), (256, 5, 2, 2), (512, 3, 2, 1), (1024, 3, 4, 1))

# RAFT works at 1/8 resolution and its correlation pyramid needs feature maps of at least 16 (torchvision).
RAFT_MULTIPLE = 8
RAFT_MIN_SIZE = 128
# Below this, DIS's coarsest pyramid level is a handful of pixels and the flow is meaningless.
MIN_SIZE = 32
# Upper bounds that no real model comes near; past them a setting is a typo, not a choice.
MAX_SIZE = 8192
MAX_HIDDEN_SIZE = 65536
MAX_LAYERS = 16
MAX_FLOW_ITERS = 1000


def check_int(name: str, value: Any, *, low: int, high: int | None = None) -> None:
    """Refuse anything but an integer in [low, high] (bool is not an integer here)."""
    if (
        isinstance(value, bool)
        or not isinstance(value, int)
        or value < low
        or (high is not None and value > high)
    ):
        span = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise InputError(f"{name} must be an integer {span}, got {value!r}")


def check_real(
    name: str,
    value: Any,
    *,
    low: float,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
) -> None:
    """Refuse anything but a finite number in the interval (open at an end where asked)."""
    number = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
    if number:
        number = (value > low if low_open else value >= low) and (
            high is None or (value < high if high_open else value <= high)
        )
    if not number:
        if high is None:
            span = f"{'>' if low_open else '>='} {low:g}"
        else:
            span = f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise InputError(f"{name} must be a finite number {span}, got {value!r}")


@dataclass(frozen=True)
class FlowConfig:
    """The frozen optical-flow front-end and its settings."""

    backend: str = "raft_large"
    iters: int = 12
    weights: str = "default"
    dis_preset: str = "medium"

    def __post_init__(self) -> None:
        if self.backend not in FLOW_BACKENDS:
            raise InputError(
                f"unknown flow backend {self.backend!r}; expected one of {', '.join(FLOW_BACKENDS)}"
            )
        if self.dis_preset not in DIS_PRESETS:
            raise InputError(
                f"unknown DIS preset {self.dis_preset!r}; expected one of {', '.join(DIS_PRESETS)}"
            )
        check_int("flow iterations", self.iters, low=1, high=MAX_FLOW_ITERS)

    @property
    def is_raft(self) -> bool:
        return self.backend in RAFT_BACKENDS


def conv_output_size(size: int) -> int:
    """Spatial size after the seed's conv stack, for one axis."""
    for _, kernel, stride, padding in CONV_LAYERS:
        size = (size + 2 * padding - kernel) // stride + 1
    return size


@dataclass(frozen=True)
class ModelConfig:
    """Resolution, front-end and head sizes: everything needed to rebuild a model."""

    width: int = 640
    height: int = 192
    flow: FlowConfig = field(default_factory=FlowConfig)
    hidden_size: int = 1000
    num_layers: int = 2
    dropout: float = 0.5
    conv_norm: str = "none"
    # "standardize": the LSTM reads the conv features less their mean, over their standard deviation
    # times sqrt(feature_size), both measured on the training flows by the encoder a run starts from
    # (training/refit.py).
    feature_norm: str = "none"

    def __post_init__(self) -> None:
        for name, value in (("width", self.width), ("height", self.height)):
            check_int(name, value, low=1, high=MAX_SIZE)
        if self.conv_norm not in CONV_NORMS:
            raise InputError(f"unknown conv_norm {self.conv_norm!r}; expected one of {', '.join(CONV_NORMS)}")
        if self.feature_norm not in FEATURE_NORMS:
            raise InputError(
                f"unknown feature_norm {self.feature_norm!r}; expected one of {', '.join(FEATURE_NORMS)}"
            )
        check_int("hidden_size", self.hidden_size, low=1, high=MAX_HIDDEN_SIZE)
        check_int("num_layers", self.num_layers, low=1, high=MAX_LAYERS)
        check_real("dropout", self.dropout, low=0.0, high=1.0, high_open=True)
        if self.flow.is_raft:
            for name, value in (("width", self.width), ("height", self.height)):
                if value % RAFT_MULTIPLE or value < RAFT_MIN_SIZE:
                    raise InputError(
                        f"{self.flow.backend} needs {name} to be a multiple of {RAFT_MULTIPLE} and at least "
                        f"{RAFT_MIN_SIZE}, got {value}"
                    )
        for name, value in (("width", self.width), ("height", self.height)):
            if value < MIN_SIZE:
                raise InputError(f"{name} must be at least {MIN_SIZE} px for optical flow, got {value}")

    @property
    def feature_size(self) -> int:
        """LSTM input size: 1024 channels times the conv stack's output grid (30720 at 640x192)."""
        return CONV_LAYERS[-1][0] * conv_output_size(self.height) * conv_output_size(self.width)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Rebuild from :meth:`to_dict` output; unknown or missing keys, or a wrong type, are a contract error."""
        try:
            _check_types(FlowConfig, data["flow"])
            _check_types(cls, {k: v for k, v in data.items() if k != "flow"})
            flow = FlowConfig(**data["flow"])
            return cls(**{**data, "flow": flow})
        except (KeyError, TypeError) as exc:
            raise ContractError(f"model config does not match ModelConfig ({exc}): {data!r:.300}") from None


# What a saved config's JSON values may be: exactly an int for int fields (not 128.0, not true).
_JSON_TYPES = {"int": (int,), "float": (int, float), "str": (str,)}


def _check_types(cls: type, data: Any) -> None:
    """Raise TypeError unless ``data`` is a dict whose scalar values have ``cls``'s field types."""
    if not isinstance(data, dict):
        raise TypeError(f"expected an object for {cls.__name__}, got {type(data).__name__}")
    for f in dataclasses.fields(cls):
        allowed = _JSON_TYPES.get(str(f.type))
        if allowed is None or f.name not in data:
            continue  # nested configs are checked on their own; a missing key fails in the constructor
        value = data[f.name]
        if isinstance(value, bool) or not isinstance(value, allowed):
            raise TypeError(
                f"{cls.__name__}.{f.name} must be {f.type}, got {type(value).__name__} {value!r:.40}"
            )

"""The export settings' defaults and bounds, torch-free so vo-export can show them before importing torch."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from deepvo.runtime.errors import InputError
from deepvo.runtime.model.contract import MAX_OPSET, MIN_OPSET

# GridSample (RAFT's correlation lookup) needs 16; 17 is the oldest opset the contract promises
# (contract.MIN_OPSET), 20 the newest the TorchScript exporter writes (MAX_OPSET).
DEFAULT_OPSET = 17
# Parity frame pairs: long enough for state errors to compound and, at the usual chunk sizes, to
# cross several state resets.
MIN_STEPS = 20


def check_opset(opset: int) -> int:
    if not MIN_OPSET <= opset <= MAX_OPSET:
        raise InputError(f"opset must be between {MIN_OPSET} and {MAX_OPSET}, got {opset}")
    return opset


DEFAULT_CALIBRATION_PAIRS = 24


@dataclass(frozen=True, kw_only=True)
class CheckOptions:
    """What an export is checked on: ``data``'s ``sequence`` (or a synthetic drive), ``steps`` frame pairs,
    and ``calibration_pairs`` flow fields to calibrate an int8 head on."""

    data: Path | None = None
    sequence: str | None = None
    steps: int = MIN_STEPS
    calibration_pairs: int = DEFAULT_CALIBRATION_PAIRS

    def __post_init__(self) -> None:
        if (self.data is None) != (self.sequence is None):
            raise InputError("--data and --sequence go together: a KITTI folder and one of its sequences")
        if self.steps < MIN_STEPS:
            raise InputError(f"--steps must be at least {MIN_STEPS}, got {self.steps}")
        if self.calibration_pairs < 1:
            raise InputError(f"--calibration-pairs must be at least 1, got {self.calibration_pairs}")

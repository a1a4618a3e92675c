"""The export settings' defaults and bounds, torch-free so vo-export can show them before importing torch."""

from __future__ import annotations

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

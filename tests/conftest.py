"""Fixtures shared by every test folder, and the torch blocker behind `make test`'s runtime pass."""

from __future__ import annotations

import importlib.abc
import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
BLOCKED = ("torch", "torchvision")


class _BlockTorch(importlib.abc.MetaPathFinder):
    """Make torch unimportable, as on a base (runtime-only) install."""

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r} (blocked by DEEPVO_BLOCK_TORCH)")
        return None


# `make test` runs tests/runtime a second time with DEEPVO_BLOCK_TORCH=1: the runtime's tests must pass
# on an install without the train extra, so nothing they exercise may reach for torch.
if os.environ.get("DEEPVO_BLOCK_TORCH") == "1":
    sys.meta_path.insert(0, _BlockTorch())


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real test data beside the checkout (`../shared/data`); skips where a clone has none."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real test data not present at {SHARED_DATA}")
    return SHARED_DATA

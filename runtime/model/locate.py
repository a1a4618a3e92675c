"""Where the runtime looks for a model it is not told about.

The search order: ``--model``, ``$DEEPVO_MODEL``, the checkout's ``models/default`` (where ``make demo``
exports), then the model shipped as package data in ``models/pretrained/NAME/``. The ``models`` folder
is the data package ``deepvo.models``, found through importlib.resources, so a wheel install searches
its own copy (which has no ``default`` folder: that one is never packaged).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from ..errors import InputError
from .contract import MANIFEST_FILE

MODEL_ENV = "DEEPVO_MODEL"
MODELS_PACKAGE = "deepvo.models"


@dataclass(frozen=True)
class ModelChoice:
    """A model folder and why it was chosen (for vo-run's first line)."""

    path: Path
    origin: str


def models_dir() -> Path:
    """The ``deepvo.models`` data package: the checkout's models/ (editable install) or the installed copy."""
    return Path(str(resources.files(MODELS_PACKAGE)))


def checkout_model_dir() -> Path:
    """``models/default``, where the checkout's ``make demo`` exports its model."""
    return models_dir() / "default"


def shipped_model_dirs() -> list[Path]:
    """The pretrained model folders shipped in ``models/pretrained/``, by name."""
    pretrained = models_dir() / "pretrained"
    return sorted(p.parent for p in pretrained.glob(f"*/{MANIFEST_FILE}")) if pretrained.is_dir() else []


def find_model(model: Path | None) -> ModelChoice:
    """The model folder vo-run loads, by the search order above; an InputError when none exists."""
    if model is not None:
        return ModelChoice(model, "--model")
    override = os.environ.get(MODEL_ENV)
    if override:
        if not Path(override).is_dir():
            raise InputError(
                f"no --model given and ${MODEL_ENV} names {override}, which does not exist; pass --model DIR "
                f"or point {MODEL_ENV} at an exported model folder"
            )
        return ModelChoice(Path(override), f"${MODEL_ENV}")
    if checkout_model_dir().is_dir():
        return ModelChoice(checkout_model_dir(), "the checkout's models/default")
    shipped = shipped_model_dirs()
    if shipped:
        return ModelChoice(shipped[0], "the shipped pretrained model")
    raise InputError(
        f"no --model given, {MODEL_ENV} is not set, and neither {checkout_model_dir()} nor a shipped model in "
        f"{models_dir() / 'pretrained'} exists; pass --model DIR (export one with `vo-export RUN --out DIR`)"
    )

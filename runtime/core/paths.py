"""Where the runtime looks for things it is not told about: the default model folder."""

from __future__ import annotations

import os
from pathlib import Path

MODEL_ENV = "DEEPVO_MODEL"


def checkout_model_dir() -> Path:
    """``models/default`` in the checkout this package was installed from (editable install)."""
    return Path(__file__).resolve().parents[2] / "models" / "default"


def default_model_dir() -> Path:
    """The model folder used when none is given: ``$DEEPVO_MODEL``, else the checkout's ``models/default``."""
    override = os.environ.get(MODEL_ENV)
    return Path(override) if override else checkout_model_dir()

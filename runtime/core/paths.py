"""Where the runtime looks for a model it is not told about.

The search order: ``$DEEPVO_MODEL``, then the checkout's ``models/default`` (a model the user
exported there), then the shipped pretrained model ``models/pretrained/<PRETRAINED_MODEL>``.
"""

from __future__ import annotations

import importlib.resources
import os
from pathlib import Path

MODEL_ENV = "DEEPVO_MODEL"
PRETRAINED_MODEL = "deepvo-dis-384x128"


def checkout_model_dir() -> Path:
    """``models/default`` in the checkout this package was installed from (editable install)."""
    return Path(__file__).resolve().parents[2] / "models" / "default"


def shipped_model_dir() -> Path:
    """The pretrained model that ships with deepvo: the ``deepvo.models`` package's, else the checkout's."""
    try:
        shipped = importlib.resources.files("deepvo.models") / "pretrained" / PRETRAINED_MODEL
        if shipped.is_dir():
            return Path(str(shipped))
    except ModuleNotFoundError:  # models/ is not installed as a package: an editable checkout
        pass
    return Path(__file__).resolve().parents[2] / "models" / "pretrained" / PRETRAINED_MODEL


def find_default_model() -> tuple[Path, str]:
    """The model folder used when none is given, and why: (path, 'DEEPVO_MODEL' | 'models/default' | 'shipped')."""
    override = os.environ.get(MODEL_ENV)
    if override:
        return Path(override), MODEL_ENV
    checkout = checkout_model_dir()
    if checkout.is_dir():
        return checkout, "models/default"
    return shipped_model_dir(), "shipped"


def default_model_dir() -> Path:
    """The model folder used when none is given (see :func:`find_default_model`)."""
    return find_default_model()[0]

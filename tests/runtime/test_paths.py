"""The default model folder: the checkout's models/default unless DEEPVO_MODEL says otherwise."""

from __future__ import annotations

from pathlib import Path

import deepvo.runtime
from deepvo.runtime.core.paths import MODEL_ENV, checkout_model_dir, default_model_dir

REPO = Path(__file__).resolve().parents[2]


def test_default_is_models_default_in_the_checkout(monkeypatch):
    monkeypatch.delenv(MODEL_ENV, raising=False)
    assert checkout_model_dir() == Path(deepvo.runtime.__file__).resolve().parents[1] / "models" / "default"
    assert default_model_dir() == REPO / "models" / "default"


def test_environment_variable_overrides(monkeypatch, tmp_path):
    monkeypatch.setenv(MODEL_ENV, str(tmp_path / "m"))
    assert default_model_dir() == tmp_path / "m"
    monkeypatch.setenv(MODEL_ENV, "")
    assert default_model_dir() == checkout_model_dir()

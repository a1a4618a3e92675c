"""The default model search: $DEEPVO_MODEL, the checkout's models/default, then the shipped model."""

from __future__ import annotations

from pathlib import Path

import deepvo.runtime
from deepvo.runtime.core import paths
from deepvo.runtime.core.paths import MODEL_ENV, PRETRAINED_MODEL, checkout_model_dir, find_default_model

REPO = Path(deepvo.runtime.__file__).resolve().parents[1]


def test_checkout_default_is_models_default_beside_the_packages():
    assert checkout_model_dir() == REPO / "models" / "default"


def test_environment_variable_wins(monkeypatch, tmp_path):
    monkeypatch.setenv(MODEL_ENV, str(tmp_path / "m"))
    assert find_default_model() == (tmp_path / "m", MODEL_ENV)


def test_models_default_wins_over_the_shipped_model_only_where_it_exists(monkeypatch, tmp_path):
    monkeypatch.setenv(MODEL_ENV, "")  # empty counts as unset
    monkeypatch.setattr(paths, "checkout_model_dir", lambda: tmp_path / "default")
    path, why = find_default_model()
    assert why == "shipped" and path.parts[-2:] == ("pretrained", PRETRAINED_MODEL)
    (tmp_path / "default").mkdir()
    assert find_default_model() == (tmp_path / "default", "models/default")

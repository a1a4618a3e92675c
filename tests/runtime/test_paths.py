"""vo-run's model search order: --model, $DEEPVO_MODEL, the checkout's models/default, a shipped model."""

from __future__ import annotations

from pathlib import Path

import pytest

from deepvo.runtime.errors import InputError
from deepvo.runtime.model import locate as paths
from deepvo.runtime.model.contract import MANIFEST_FILE
from deepvo.runtime.model.locate import MODEL_ENV, find_model

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def models(tmp_path, monkeypatch) -> Path:
    """An empty stand-in for the deepvo.models package folder, with no $DEEPVO_MODEL set."""
    monkeypatch.setattr(paths, "models_dir", lambda: tmp_path / "models")
    monkeypatch.delenv(MODEL_ENV, raising=False)
    (tmp_path / "models").mkdir()
    return tmp_path / "models"


def shipped(models: Path, name: str) -> Path:
    folder = models / "pretrained" / name
    folder.mkdir(parents=True)
    (folder / MANIFEST_FILE).write_text("{}")
    return folder


def test_each_step_of_the_search_order_wins_over_the_next(models, monkeypatch, tmp_path):
    first = shipped(models, "b_model")
    shipped(models, "c_model")
    (models / "pretrained" / "a_no_manifest").mkdir()  # not a model folder: never chosen
    assert find_model(None).path == first

    (models / "default").mkdir()
    assert find_model(None).path == models / "default"

    (tmp_path / "env").mkdir()
    monkeypatch.setenv(MODEL_ENV, str(tmp_path / "env"))
    assert find_model(None).path == tmp_path / "env"

    assert find_model(tmp_path / "given").path == tmp_path / "given"
    assert [find_model(m).origin for m in (None, tmp_path / "given")] == [f"${MODEL_ENV}", "--model"]


def test_an_empty_variable_is_unset_and_a_missing_folder_is_one_error(models, monkeypatch):
    monkeypatch.setenv(MODEL_ENV, "")
    with pytest.raises(InputError, match="no --model given"):
        find_model(None)
    monkeypatch.setenv(MODEL_ENV, str(models / "nowhere"))
    with pytest.raises(InputError, match="nowhere, which does not exist"):
        find_model(None)


def test_the_editable_install_finds_the_checkouts_models_folder():
    # The package data is read in place from the checkout under `pip install -e .`.
    assert paths.models_dir() == REPO / "models"
    assert (paths.models_dir() / "presets" / "quickstart.json").is_file()

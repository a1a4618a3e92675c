"""TrainConfig checks and round trip; the presets and how flags override them."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")

from deepvo.runtime.errors import ContractError, InputError  # noqa: E402
from deepvo.training.config import (  # noqa: E402
    TrainConfig,
    available_presets,
    build_model_config,
    build_train_config,
    load_preset,
    run_config_dict,
)


def test_defaults_are_the_seed_split_and_loss():
    config = TrainConfig()
    assert config.train_seqs == ("00", "02", "08", "09")
    assert config.val_seqs == ("03", "04", "06", "07", "10")
    assert (config.lr, config.lr_patience, config.early_stop_patience) == (1e-4, 3, 6)
    assert (config.angle_weight, config.translation_weight, config.chunk_frames, config.overlap) == (
        100,
        1,
        5,
        1,
    )


def test_state_reset_period_is_one_chunk_or_never():
    assert TrainConfig(chunk_frames=7).state_reset_period == 6
    assert TrainConfig(stateful=True).state_reset_period == 0


@pytest.mark.parametrize(
    "settings",
    [
        {"chunk_frames": 1},
        {"overlap": 5},
        {"stateful": True, "overlap": 0},
        {"batch_size": 0},
        {"limit_train_batches": 0},
        {"lr": 0},
        {"camera": 4},
        {"val_seqs": ()},
        {"lr": float("nan")},
        {"lr": float("inf")},
        {"angle_weight": -1.0},
        {"translation_weight": float("nan")},
        {"angle_weight": 0.0, "translation_weight": 0.0},
        {"workers": 10**6},
        {"batch_size": True},
        {"max_epochs": 1.5},
        {"seed": -1},
        {"lr": "0.001"},
        {"init_from": ""},
        {"init_from": 3},
        {"freeze_encoder": "yes"},
    ],
)
def test_bad_settings_are_input_errors(settings):
    with pytest.raises(InputError):
        TrainConfig(**settings)


def test_a_frozen_encoder_needs_a_trained_one_to_start_from():
    with pytest.raises(InputError, match="give init_from a trained checkpoint"):
        TrainConfig(freeze_encoder=True)
    assert TrainConfig(freeze_encoder=True, init_from="run/best.pt").freeze_encoder


def test_round_trip_through_a_dict_and_json():
    config = TrainConfig(
        data="/d",
        train_seqs=("01",),
        stateful=True,
        limit_val_batches=3,
        cache_dir="/c",
        init_from="/r/best.pt",
        freeze_encoder=True,
    )
    assert TrainConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    with pytest.raises(ContractError):
        TrainConfig.from_dict({**config.to_dict(), "unknown": 1})


def test_presets_hold_the_documented_models():
    assert set(available_presets()) >= {"seed", "edge", "dis"}
    models = {name: build_model_config(load_preset(name)["model"], {}) for name in ("seed", "edge", "dis")}
    seed, edge, dis = models["seed"], models["edge"], models["dis"]
    assert (seed.flow.backend, seed.width, seed.height, seed.hidden_size, seed.flow.iters) == (
        "raft_large",
        640,
        192,
        1000,
        12,
    )
    assert edge.flow.backend == "raft_small" and edge.flow.iters < 12 and edge.hidden_size < 1000
    assert dis.flow.backend == "dis" and dis.hidden_size < edge.hidden_size
    assert dis.width * dis.height < seed.width * seed.height
    for name in ("seed", "edge", "dis"):
        build_train_config(load_preset(name)["train"], {})


def test_raft_presets_augment_their_training_frames_and_the_dis_presets_do_not():
    # RAFT's learned front-end sees the looks; the DIS presets train on cached flow, which augmentation bypasses.
    for name in ("seed", "edge"):
        train = build_train_config(load_preset(name)["train"], {})
        assert train.augment.enabled
        assert TrainConfig.from_dict(train.to_dict()).augment == train.augment  # kept in config.json
    for name in ("dis", "quickstart", "pretrained"):
        assert not build_train_config(load_preset(name)["train"], {}).augment.enabled


def test_flags_override_preset_values():
    sections = load_preset("edge")
    model = build_model_config(
        sections["model"], {"width": 384, "height": 128, "iters": 2, "weights": "none"}
    )
    assert (model.width, model.height, model.flow.iters, model.flow.weights) == (384, 128, 2, "none")
    assert model.flow.backend == "raft_small" and model.hidden_size == 256  # untouched preset values stay
    train = build_train_config(sections["train"], {"batch_size": 3})
    assert train.batch_size == 3


def test_a_json_path_works_as_a_preset(tmp_path):
    path = tmp_path / "mine.json"
    path.write_text(
        json.dumps({"model": {"hidden_size": 64, "flow": {"backend": "dis"}}, "train": {"lr": 0.01}})
    )
    sections = load_preset(str(path))
    assert build_model_config(sections["model"], {}).hidden_size == 64
    assert build_train_config(sections["train"], {}).lr == 0.01


def test_a_run_config_is_itself_a_preset(tmp_path):
    model = build_model_config({"flow": {"backend": "dis"}}, {"hidden_size": 8})
    train = TrainConfig(batch_size=5)
    path = tmp_path / "config.json"
    path.write_text(json.dumps(run_config_dict(model, train)))
    sections = load_preset(str(path))
    assert build_model_config(sections["model"], {}) == model
    assert build_train_config(sections["train"], {}) == train


def test_unknown_preset_lists_the_available_ones():
    with pytest.raises(
        InputError, match=r"unknown preset 'fast'; available: dis, edge, pretrained, quickstart, seed"
    ):
        load_preset("fast")


@pytest.mark.parametrize(
    "content",
    ["{not json", '{"model": {"hidden": 3}}', '{"optimizer": {}}', '{"model": {"flow": {"speed": 1}}}'],
)
def test_malformed_presets_are_input_errors(tmp_path, content):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(InputError):
        load_preset(str(path))

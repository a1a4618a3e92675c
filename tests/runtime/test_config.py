"""ModelConfig: derived sizes, validation and the dict round trip saved in checkpoints and manifests."""

from __future__ import annotations

import pytest

from deepvo.runtime.errors import ContractError, InputError
from deepvo.runtime.model.config import FlowConfig, ModelConfig, conv_output_size


def test_seed_feature_size_is_30720():
    assert (conv_output_size(192), conv_output_size(640)) == (3, 10)
    assert ModelConfig().feature_size == 1024 * 3 * 10


def test_dict_round_trip():
    config = ModelConfig(
        width=384, height=128, flow=FlowConfig(backend="dis", dis_preset="fast"), hidden_size=16
    )
    assert ModelConfig.from_dict(config.to_dict()) == config


def test_a_config_saved_before_conv_norm_reads_as_the_seed_stack():
    data = ModelConfig(conv_norm="batch").to_dict()
    assert ModelConfig.from_dict(data).conv_norm == "batch"
    del data["conv_norm"]
    assert ModelConfig.from_dict(data).conv_norm == "none"


def test_a_config_saved_before_feature_norm_reads_as_raw_lstm_input():
    data = ModelConfig(feature_norm="standardize").to_dict()
    assert ModelConfig.from_dict(data).feature_norm == "standardize"
    del data["feature_norm"]
    assert ModelConfig.from_dict(data).feature_norm == "none"


def test_from_dict_rejects_foreign_keys():
    data = ModelConfig().to_dict() | {"colour": "red"}
    with pytest.raises(ContractError, match="does not match ModelConfig"):
        ModelConfig.from_dict(data)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"width": 100}, "multiple of 8"),
        ({"height": 64}, "at least 128"),
        ({"hidden_size": 0}, "hidden_size"),
        ({"dropout": 1.0}, "dropout"),
        ({"conv_norm": "layer"}, "unknown conv_norm 'layer'; expected one of none, batch"),
        ({"feature_norm": "batch"}, "unknown feature_norm 'batch'; expected one of none, standardize"),
    ],
)
def test_invalid_model_configs(kwargs, message):
    with pytest.raises(InputError, match=message):
        ModelConfig(flow=FlowConfig(backend="raft_small"), **kwargs)


def test_dis_allows_small_non_multiple_sizes_but_not_tiny_ones():
    assert ModelConfig(width=100, height=40, flow=FlowConfig(backend="dis")).feature_size == 1024 * 1 * 2
    with pytest.raises(InputError, match="at least 32 px"):
        ModelConfig(width=100, height=16, flow=FlowConfig(backend="dis"))


@pytest.mark.parametrize(
    ("kwargs", "message"), [({"backend": "flownet"}, "unknown flow backend"), ({"iters": 0}, "iterations")]
)
def test_invalid_flow_configs(kwargs, message):
    with pytest.raises(InputError, match=message):
        FlowConfig(**kwargs)

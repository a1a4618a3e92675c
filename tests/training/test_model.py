"""The model: the seed's head sized from the config, a frozen front-end, flow in pixels at model resolution."""

from __future__ import annotations

from urllib.error import URLError

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")

from deepvo.runtime.errors import InputError  # noqa: E402
from deepvo.runtime.model.config import FlowConfig, ModelConfig  # noqa: E402
from deepvo.runtime.model.flow_dis import DisFlow  # noqa: E402
from deepvo.training.model import DeepVO, DisTorchFlow, RaftFlow, build_flow  # noqa: E402


def test_head_is_the_seed_stack_with_the_lstm_input_from_the_resolution(dis_config):
    model = DeepVO(config=dis_config(hidden_size=24))
    convs = [m for m in model.head.encoder if isinstance(m, torch.nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size[0], c.stride[0]) for c in convs] == [
        (2, 64, 5, 2),
        (64, 128, 5, 2),
        (128, 256, 5, 2),
        (256, 512, 3, 2),
        (512, 1024, 3, 4),
    ]
    # 64x192 -> 1x3 after the stack: 1024 * 3 inputs per step.
    assert model.head.lstm.input_size == 1024 * 3 == model.config.feature_size
    assert (model.head.lstm.hidden_size, model.head.lstm.num_layers) == (24, 2)
    angles, translations, (h, c) = model.head(torch.zeros(2, 3, 2, 64, 192))
    assert angles.shape == translations.shape == (2, 3, 3)
    assert h.shape == c.shape == (2, 2, 24)
    assert ModelConfig().feature_size == 30720  # the seed's 640x192


def test_batch_norm_sits_between_each_conv_and_its_relu(dis_config):
    seed = [type(m).__name__ for m in DeepVO(config=dis_config()).head.encoder]
    assert seed == ["Conv2d", "ReLU"] * 5
    normed = [type(m).__name__ for m in DeepVO(config=dis_config(conv_norm="batch")).head.encoder]
    assert normed == ["Conv2d", "BatchNorm2d", "ReLU"] * 5


def test_batch_norm_keeps_the_lstm_input_scale_whatever_the_flow_scale(dis_config):
    # The seed's stack passes the flow's scale on to the LSTM's gates; training grew it into
    # saturation. Normalised, a flow 100x larger gives the same features while training.
    torch.manual_seed(0)
    flow = torch.randn(4, 2, 64, 192)
    for norm, expect_same in (("none", False), ("batch", True)):
        encoder = DeepVO(config=dis_config(conv_norm=norm)).head.encoder.train()
        with torch.no_grad():
            small, large = encoder(flow), encoder(100 * flow)
        assert torch.allclose(small, large, rtol=1e-3, atol=1e-4) == expect_same, norm


def test_a_standardising_head_feeds_the_lstm_its_features_less_the_mean_over_the_deviation(dis_config):
    torch.manual_seed(0)
    head = DeepVO(config=dis_config(feature_norm="standardize")).head.eval()
    plain = DeepVO(config=dis_config()).head.eval()
    # The seed's head has no statistics, so checkpoints saved before the option still load.
    assert set(head.state_dict()) - set(plain.state_dict()) == {"feature_mean", "feature_scale"}
    with torch.no_grad():
        head.feature_mean.normal_()
        head.feature_scale.uniform_(0.5, 2.0)
        flow = torch.randn(2, 3, 2, 64, 192)
        angles, translations, _ = head(flow)
        features = head.encoder(flow.flatten(0, 1)).reshape(2, 3, -1)  # (B, T, feature_size)
        hidden, _ = head.lstm((features - head.feature_mean) * head.feature_scale)
    torch.testing.assert_close(angles, head.angles(hidden))
    torch.testing.assert_close(translations, head.translations(hidden))


def test_raft_rejects_a_resolution_it_cannot_take():
    flow = FlowConfig(backend="raft_small", weights="none")
    with pytest.raises(InputError, match="multiple of 8"):
        ModelConfig(width=380, height=128, flow=flow)
    with pytest.raises(InputError, match="at least 128"):
        ModelConfig(width=384, height=120, flow=flow)


def test_front_end_is_frozen_and_stays_in_eval_mode(raft_config):
    model = DeepVO(config=raft_config())
    model.train()
    assert model.head.training and not model.flow.training
    assert not any(m.training for m in model.flow.modules())
    assert not any(p.requires_grad for p in model.flow.parameters())
    frames = torch.rand(1, 2, 3, 128, 384) * 2 - 1
    flow = model.flow_pairs(frames)
    assert flow.shape == (1, 1, 2, 128, 384) and not flow.requires_grad
    # The RAFT weights are part of the model's state dict, so a checkpoint carries them.
    assert any(k.startswith("flow.raft.") for k in model.state_dict())


def test_dis_front_end_is_the_runtime_dis_in_pixels(dis_config):
    config = dis_config()
    flow = build_flow(config.flow)
    assert isinstance(flow, DisTorchFlow)
    rng = np.random.default_rng(0)
    base = rng.uniform(-1, 1, (3, 64, 200)).astype(np.float32)
    a, b = base[:, :, :192], base[:, :, 3:195]  # b is a shifted 3 px left
    expected = DisFlow(preset=config.flow.dis_preset)(a, b)
    got = flow(torch.from_numpy(a)[None], torch.from_numpy(b)[None])[0].numpy()
    np.testing.assert_array_equal(got, expected)
    assert np.median(got[0]) == pytest.approx(-3, abs=0.5)


def test_raft_iterations_come_from_the_config(raft_config):
    model = DeepVO(config=raft_config(flow=FlowConfig(backend="raft_small", iters=3, weights="none")))
    assert isinstance(model.flow, RaftFlow) and model.flow.iters == 3


def test_unreadable_raft_weights_are_an_input_error(tmp_path):
    path = tmp_path / "weights.pt"
    path.write_bytes(b"garbage")
    with pytest.raises(InputError, match="unreadable"):
        build_flow(FlowConfig(backend="raft_small", weights=str(path)))
    with pytest.raises(InputError, match="does not exist"):
        build_flow(FlowConfig(backend="raft_small", weights=str(tmp_path / "missing.pt")))


def test_raft_weights_path_loads_that_state_dict(tmp_path):
    torch.manual_seed(1)
    source = build_flow(FlowConfig(backend="raft_small", weights="none"))
    path = tmp_path / "raft.pt"
    torch.save(source.raft.state_dict(), path)
    loaded = build_flow(FlowConfig(backend="raft_small", weights=str(path)))
    for name, tensor in source.raft.state_dict().items():
        assert torch.equal(tensor, loaded.raft.state_dict()[name])


def test_offline_default_weights_name_the_other_choices(monkeypatch):
    import torchvision.models.optical_flow as optical_flow

    def offline(**kwargs):
        raise URLError("no network")

    monkeypatch.setattr(optical_flow, "raft_small", offline)
    with pytest.raises(InputError, match="--raft-weights none .* --raft-weights PATH"):
        build_flow(FlowConfig(backend="raft_small", weights="default"))

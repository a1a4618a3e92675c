"""The traced wrappers compute exactly what the model computes, with the contract's I/O."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")

from deepvo.export.graphs import (  # noqa: E402
    EncoderGraph,
    FlowGraph,
    HeadStepGraph,
    UpdateGraph,
    example_inputs,
    graph_modules,
)
from deepvo.runtime.model.config import FlowConfig, ModelConfig  # noqa: E402
from deepvo.runtime.model.contract import (  # noqa: E402
    ENCODER_INPUTS,
    FLOW_INPUTS,
    HEAD_INPUTS,
    HEAD_OUTPUTS,
    UPDATE_INPUTS,
    head_io_shapes,
    io_shapes,
)
from deepvo.training.model import DeepVO  # noqa: E402


def model(config: ModelConfig, seed: int = 0) -> DeepVO:
    torch.manual_seed(seed)
    return DeepVO(config=config, load_flow_weights=False).eval()


def test_raft_models_get_split_flow_graphs_and_dis_models_only_the_head(tiny_raft_config, tiny_dis_config):
    raft = graph_modules(model(tiny_raft_config))
    assert list(raft) == ["encoder", "update", "head"]
    assert isinstance(raft["encoder"][0], EncoderGraph) and raft["encoder"][1] == ENCODER_INPUTS
    assert isinstance(raft["update"][0], UpdateGraph) and raft["update"][1] == UPDATE_INPUTS
    whole = graph_modules(model(tiny_raft_config), split_flow=False)
    assert list(whole) == ["flow", "head"]
    assert isinstance(whole["flow"][0], FlowGraph) and whole["flow"][1] == FLOW_INPUTS
    dis = graph_modules(model(tiny_dis_config))
    assert list(dis) == ["head"]
    assert isinstance(dis["head"][0], HeadStepGraph)
    assert dis["head"][1:] == (HEAD_INPUTS, HEAD_OUTPUTS)


@pytest.mark.slow
def test_flow_graph_is_the_front_end_with_the_gather_lookup(tiny_raft_config):
    deepvo = model(tiny_raft_config)
    image1, image2 = example_inputs("flow", tiny_raft_config)
    assert image1.shape == (1, 3, 128, 384) and image1.min() >= -1 and image1.max() <= 1
    assert not torch.equal(image1, image2)
    flow = FlowGraph(flow=deepvo.flow)(image1, image2)
    assert flow.shape == (1, 2, 128, 384)
    # Not bit-identical: the gather lookup skips torchvision's coordinate normalisation round trip
    # (tests/export/test_correlation.py); the difference stays at float32 roundoff.
    torch.testing.assert_close(flow, deepvo.flow(image1, image2), rtol=1e-4, atol=1e-4)
    # The wrapper traces its own RAFT: the front-end the head trains on keeps torchvision's lookup.
    assert type(deepvo.flow.raft.corr_block).__name__ == "CorrBlock"


@pytest.mark.parametrize("backend", ["raft_small", "raft_large"])
def test_split_graphs_compose_to_the_front_end_with_the_contracts_shapes(backend):
    config = ModelConfig(
        width=128, height=128, flow=FlowConfig(backend=backend, iters=2, weights="none"), hidden_size=8
    )
    deepvo = model(config, seed=1)
    frames = example_inputs("flow", config)
    encoder, update = EncoderGraph(flow=deepvo.flow).eval(), UpdateGraph(flow=deepvo.flow).eval()
    encoded = [encoder(frame) for frame in frames]
    _, encoder_outputs = io_shapes("encoder", config)
    assert [list(t.shape) for t in encoded[0]] == list(encoder_outputs.values())
    assert [list(t.shape) for t in example_inputs("update", config)] == list(
        io_shapes("update", config)[0].values()
    )
    (features1, context1), (features2, _) = encoded
    flow = update(features1, features2, context1)
    assert list(flow.shape) == io_shapes("update", config)[1]["flow"]
    # Each frame encoded alone gives torchvision's batched encodings; the lookup differs by roundoff.
    torch.testing.assert_close(flow, deepvo.flow(*frames), rtol=1e-4, atol=1e-4)
    # The flow is the pair's, not the reverse pair's: swapping the frames changes it.
    assert not torch.allclose(update(features2, features1, encoded[1][1]), flow, atol=1e-3)


def test_head_step_matches_the_head_over_a_sequence(tiny_dis_config):
    deepvo = model(tiny_dis_config)
    step = HeadStepGraph(head=deepvo.head).eval()
    flows = torch.randn(1, 3, 2, tiny_dis_config.height, tiny_dis_config.width)  # (B, T, 2, H, W)
    with torch.no_grad():
        angles, translations, (h_seq, c_seq) = deepvo.head(flows)
        _, h, c = example_inputs("head", tiny_dis_config)
        assert [list(t.shape) for t in (h, c)] == [head_io_shapes(tiny_dis_config)[0]["h"]] * 2
        for t in range(3):
            step_angles, step_translations, h, c = step(flows[:, t], h, c)
            assert step_angles.shape == step_translations.shape == (1, 3)
            torch.testing.assert_close(step_angles, angles[:, t])
            torch.testing.assert_close(step_translations, translations[:, t])
    torch.testing.assert_close(h, h_seq)
    torch.testing.assert_close(c, c_seq)


def test_head_step_ignores_dropout_in_eval(tiny_dis_config):
    deepvo = model(tiny_dis_config)
    deepvo.train()  # the wrappers are traced in eval mode whatever mode the model was left in
    module = graph_modules(deepvo)["head"][0]
    inputs = example_inputs("head", tiny_dis_config)
    with torch.no_grad():
        first, second = module(*inputs), module(*inputs)
    for a, b in zip(first, second):
        torch.testing.assert_close(a, b, rtol=0, atol=0)

"""predict_motions: the PyTorch model stepped with the runtime's state reset semantics."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")

from deepvo.training.model import DeepVO  # noqa: E402
from deepvo.training.predict import endpoint_drift_pct, predict_motions, predict_motions_from_flow  # noqa: E402


def step_by_step(model: DeepVO, frames: torch.Tensor, period: int) -> np.ndarray:
    """What runtime/session.py VisualOdometer does: one head step per pair, reset when period steps passed."""
    state, since_reset, out = None, 0, []
    with torch.no_grad():
        for prev, curr in zip(frames[:-1], frames[1:]):
            if period and since_reset >= period:
                state, since_reset = None, 0
            flow = model.flow(prev[None], curr[None])  # (1, 2, H, W)
            angles, translations, state = model.head(flow[None], state)
            since_reset += 1
            out.append(torch.cat([angles, translations], -1).reshape(6).double().numpy())
    return np.stack(out)


@pytest.fixture
def model_and_frames(dis_config):
    torch.manual_seed(0)
    model = DeepVO(config=dis_config()).eval()
    frames = torch.rand(12, 3, 64, 192) * 2 - 1
    return model, frames


@pytest.mark.parametrize("period", [0, 1, 4, 5])
def test_matches_the_runtime_stepping(model_and_frames, period):
    model, frames = model_and_frames
    expected = step_by_step(model, frames, period)
    got = predict_motions(model, frames, state_reset_period=period, flow_batch=3)
    assert got.shape == (11, 6)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)


def test_the_reset_period_changes_the_prediction(model_and_frames):
    model, frames = model_and_frames
    never = predict_motions(model, frames, state_reset_period=0)
    every_four = predict_motions(model, frames, state_reset_period=4)
    np.testing.assert_allclose(
        never[:4], every_four[:4], rtol=1e-5, atol=1e-6
    )  # identical until the first reset
    assert not np.allclose(never[4:], every_four[4:], rtol=1e-5, atol=1e-6)


def test_takes_a_list_of_arrays_and_leaves_the_model_mode(model_and_frames):
    model, frames = model_and_frames
    model.train()
    listed = predict_motions(model, [f.numpy() for f in frames], state_reset_period=4)
    assert model.head.training  # restored
    np.testing.assert_allclose(listed, step_by_step(model.eval(), frames, 4), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("period", [0, 4, 5])
def test_from_flow_with_features_given_is_the_same_prediction(model_and_frames, period):
    # Blocks of 32 pairs at period 0, of whole reset periods (with a tail) otherwise: every slice used.
    model, _ = model_and_frames
    flows = list(torch.randn(70, 2, 64, 192))
    asked = []

    def encode(first_pair, flow):
        asked.append((first_pair, len(flow)))
        return model.head.encoder(flow).flatten(1)

    plain = predict_motions_from_flow(model.head, flows, state_reset_period=period)
    given = predict_motions_from_flow(model.head, flows, state_reset_period=period, encode=encode)
    np.testing.assert_allclose(given, plain, rtol=1e-6, atol=1e-7)
    firsts = [first for first, _ in asked]
    assert firsts[0] == 0 and sum(n for _, n in asked) == 70
    assert firsts == list(np.cumsum([0] + [n for _, n in asked[:-1]]))  # each block says where it starts


def test_from_flow_of_no_pairs_is_empty(model_and_frames):
    model, _ = model_and_frames
    assert predict_motions_from_flow(model.head, [], state_reset_period=4).shape == (0, 6)


def test_endpoint_drift_is_the_final_gap_over_the_distance():
    gt = np.tile(np.eye(4), (3, 1, 1))
    gt[:, 2, 3] = [0.0, 5.0, 10.0]
    pred = gt.copy()
    pred[-1, 0, 3] = 0.5
    assert endpoint_drift_pct(gt, pred) == pytest.approx(5.0)
    assert endpoint_drift_pct(np.tile(np.eye(4), (3, 1, 1)), pred) is None

"""LazyHead: the head run only when asked, answering exactly what an always-running head answers."""

from __future__ import annotations

import numpy as np
import pytest

from deepvo.runtime.model.contract import state_reset_due
from deepvo.runtime.model.preprocess import preprocess_frame
from deepvo.runtime.model.session import NonFiniteOutput, VisualOdometer
from deepvo.runtime.motion.lazy_head import LazyHead
from deepvo.runtime.poses.se3 import PoseIntegrator, euler_to_matrix
from deepvo.runtime.sources.readers import ArraySource
from deepvo.runtime.stream.track import track_frames


class RecurrentStub:
    """An LSTM-like stepper with the odometer's reset rule: its output depends on every flow since the reset, in order."""

    def __init__(self, *, period: int, fail_at_pair: int | None = None) -> None:
        self.period, self.fail_at_pair = period, fail_at_pair
        self.steps = 0
        self.reset_state()

    def reset_state(self) -> None:
        self.state = np.zeros(2)
        self.steps_since_reset = 0

    def step(self, flow: np.ndarray) -> np.ndarray:
        if state_reset_due(steps_since_reset=self.steps_since_reset, period=self.period):
            self.reset_state()
        self.steps += 1
        pair = int(flow.ravel()[0])  # each test flow carries its pair's number
        if pair == self.fail_at_pair:
            self.reset_state()  # as VisualOdometer.head_step does on a non-finite output
            raise NonFiniteOutput(f"pair {pair}")
        x = float(flow.mean())
        self.state = np.tanh(np.array([0.7 * self.state[0] + x, 0.5 * self.state[1] - 0.3 * x + 0.1]))
        self.steps_since_reset += 1
        return np.array([*self.state, float(self.steps_since_reset), x, 0.0, 0.0])


def flows(count: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(count):
        flow = rng.normal(0, 1, (1, 2, 3, 4)).astype(np.float32)
        flow.ravel()[0] = k
        out.append(flow)
    return out


def always_running(pairs: list[np.ndarray], period: int) -> list[np.ndarray]:
    stub = RecurrentStub(period=period)
    return [stub.step(flow) for flow in pairs]


def patterns(count: int, seed: int):
    rng = np.random.default_rng(seed)
    yield np.ones(count, bool)  # --motion deepvo: every pair
    yield np.zeros(count, bool)  # the road scales everything
    yield np.arange(count) % 7 == 6
    yield np.arange(count) >= count - 3  # a long stretch of road, then the road is lost
    for share in (0.05, 0.2, 0.5, 0.9):
        for _ in range(6):
            yield rng.random(count) < share


@pytest.mark.parametrize("period", [4, 1, 5])
def test_answers_are_the_always_running_heads_for_any_pattern_of_asked_pairs(period):
    pairs = flows(40)
    truth = always_running(pairs, period)
    for k, asked in enumerate(patterns(len(pairs), seed=period)):
        stub = RecurrentStub(period=period)
        lazy = LazyHead(step=stub.step, reset=stub.reset_state, period=period)
        for i, flow in enumerate(pairs):
            run = lazy.new_pair(flow)
            if asked[i]:
                np.testing.assert_array_equal(run(), truth[i], err_msg=f"pattern {k}, pair {i}")
                np.testing.assert_array_equal(run(), truth[i])  # asked again: the same, not run again
        assert lazy.steps == stub.steps
        # Only the pairs since the state's last reset are replayed: never more than the pairs up to
        # the last asked one, at most period per asked pair.
        last = int(np.flatnonzero(asked)[-1]) + 1 if asked.any() else 0
        assert lazy.steps <= min(last, period * int(asked.sum()))


def test_few_asked_pairs_cost_few_steps():
    period = 4
    pairs = flows(200)
    stub = RecurrentStub(period=period)
    lazy = LazyHead(step=stub.step, reset=stub.reset_state, period=period)
    asked = np.zeros(len(pairs), bool)
    asked[[17, 90, 91, 150]] = True
    for i, flow in enumerate(pairs):
        run = lazy.new_pair(flow)
        if asked[i]:
            run()
    # 17 is the second of its period (16..19): 2 steps; 90 is the third (88..91) and 91 one more; 150, 3.
    assert lazy.steps == stub.steps == 2 + 3 + 1 + 3


def test_warmup_without_a_reset_period():
    # A model with no reset period (0): within `warmup` pairs of the last asked one the answer is
    # still exact; after a longer gap the state is rebuilt from the last warmup + 1 pairs.
    warmup = 3
    pairs = flows(30)
    truth = always_running(pairs, 0)
    stub = RecurrentStub(period=0)
    lazy = LazyHead(step=stub.step, reset=stub.reset_state, period=0, warmup=warmup)
    for i in range(6):
        run = lazy.new_pair(pairs[i])
        if i in (0, 2, 5):  # gaps of 1 and 2 pairs: all kept
            np.testing.assert_array_equal(run(), truth[i])
    for i in range(6, 20):
        run = lazy.new_pair(pairs[i])
    rebuilt = always_running(pairs[19 - warmup : 20], 0)[-1]
    np.testing.assert_array_equal(run(), rebuilt)
    assert not np.array_equal(rebuilt, truth[19])  # the stub's state does depend on older pairs
    assert lazy.steps == 1 + 2 + 3 + (warmup + 1)


def test_a_failure_while_replaying_an_unasked_pair_does_not_lose_the_asked_one():
    period, fail = 6, 7
    pairs = flows(20)
    stub = RecurrentStub(period=period, fail_at_pair=fail)
    truth = {}
    for i, flow in enumerate(pairs):  # the always-running head: pair 7 fails, pairs 8 and 9 run from zero
        try:
            truth[i] = stub.step(flow)
        except NonFiniteOutput:
            pass
    stub = RecurrentStub(period=period, fail_at_pair=fail)
    lazy = LazyHead(step=stub.step, reset=stub.reset_state, period=period)
    answers = {}
    for i, flow in enumerate(pairs):
        run = lazy.new_pair(flow)
        if i in (9, 10, 15):
            answers[i] = run()
    for i, answer in answers.items():
        np.testing.assert_array_equal(answer, truth[i], err_msg=f"pair {i}")


# ----------------------------------------------------------------------- through the real VisualOdometer


def source_frames(images) -> list[np.ndarray]:
    return [frame.image for frame in ArraySource(frames=images)]


def always_stepped(model_dir, images) -> list[np.ndarray]:
    """Every pair's head motion from VisualOdometer.step, as the seed's loop ran it."""
    odometer = VisualOdometer(model_dir=model_dir, threads=1)
    chw = [
        preprocess_frame(image, width=odometer.width, height=odometer.height)
        for image in source_frames(images)
    ]
    odometer.prime(chw[0])
    return [odometer.step(frame)[0] for frame in chw[1:]]


@pytest.fixture(scope="module")
def stateful_model(make_model):
    # The state shows in the output (state_gain), it is reset every 3 steps, and the flow matters.
    return make_model(state_reset_period=3, state_gain=0.25, flow_gain=0.5)


def test_motion_deepvo_is_bit_identical_to_stepping_the_odometer_every_pair(stateful_model, make_frames):
    images = make_frames(14, shift_px=3)
    motions = always_stepped(stateful_model, images)
    assert len({round(float(m[4]), 6) for m in motions}) >= 3  # the reset period shows in ty
    integrator, expected = PoseIntegrator(), [np.eye(4)]
    for motion in motions:
        integrator.step(motion)
        expected.append(integrator.T_world_cam.copy())
    with track_frames(images, model=stateful_model, motion="deepvo", threads=1) as poses:
        records = list(poses)
    assert [r.scale for r in records] == ["none"] + ["head"] * len(motions)
    for record, T in zip(records, expected, strict=True):
        np.testing.assert_array_equal(record.T_world_cam, T)


def test_hybrid_head_rows_carry_the_always_running_heads_motion(stateful_model, make_frames):
    # Hybrid mode asks the head only on some pairs; where it does, the step is the always-running
    # head's: its whole motion on a 'head' motion row, its translation's norm on an 'essential' one.
    images = make_frames(16, shift_px=3, seed=3)
    motions = always_stepped(stateful_model, images)
    with track_frames(images, model=stateful_model, motion="hybrid", hfov_deg=60.0, threads=1) as poses:
        records = list(poses)
    checked = 0
    for k, record in enumerate(records[1:]):
        step_m = float(np.linalg.norm(record.position_xyz - records[k].position_xyz))
        if record.motion == "head":
            T_prev_curr = np.linalg.inv(records[k].T_world_cam) @ record.T_world_cam
            np.testing.assert_allclose(T_prev_curr[:3, 3], motions[k][3:], atol=1e-9)
            np.testing.assert_allclose(T_prev_curr[:3, :3], euler_to_matrix(motions[k][:3]), atol=1e-9)
            checked += 1
        elif record.scale == "head":
            assert step_m == pytest.approx(float(np.linalg.norm(motions[k][3:])), rel=1e-9)
            checked += 1
    assert checked >= 3, [(r.motion, r.scale) for r in records]


def test_an_earlier_pairs_run_called_late_is_its_own_answer_or_refused():
    pairs = flows(2)
    truth = always_running(pairs, 4)
    stub = RecurrentStub(period=4)
    lazy = LazyHead(step=stub.step, reset=stub.reset_state, period=4)
    run0 = lazy.new_pair(pairs[0])
    run1 = lazy.new_pair(pairs[1])
    try:
        first = run0()
    except (RuntimeError, ValueError):  # a clear refusal is fine too
        first = None
    if first is not None:
        np.testing.assert_array_equal(first, truth[0])
    np.testing.assert_array_equal(run1(), truth[1])

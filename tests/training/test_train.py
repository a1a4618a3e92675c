"""The training loop: learning, the frozen front-end, cache equivalence, resume, stateful mode."""

from __future__ import annotations

import csv
import json

import pytest

torch = pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")

import numpy as np  # noqa: E402

from deepvo.runtime.errors import InputError  # noqa: E402
from deepvo.runtime.poses.se3 import relative_to_absolute  # noqa: E402
from deepvo.training import train as train_module  # noqa: E402
from deepvo.training.cache import FlowCache, quantize_flow  # noqa: E402
from deepvo.training.checkpoint import load_checkpoint  # noqa: E402
from deepvo.training.data import open_sequences, read_frame  # noqa: E402
from deepvo.training.model import DeepVO, DeepVOHead  # noqa: E402
from deepvo.training.predict import predict_motions  # noqa: E402
from deepvo.training.refit import MIN_FEATURE_STD, FeatureMemo, measure_feature_stats  # noqa: E402
from deepvo.training.train import carry_state, train  # noqa: E402


def read_metrics(run_dir):
    with open(run_dir / "metrics.csv") as f:
        return list(csv.DictReader(f))


def assert_same_weights(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for name in sa:
        assert torch.equal(sa[name], sb[name]), name


@pytest.mark.slow
def test_training_lowers_the_loss_and_writes_the_run(tmp_path, dis_config, train_config):
    config = train_config(lr=1e-3, max_epochs=6, batch_size=3, early_stop_patience=10)
    result = train(dis_config(dropout=0.0), config, out_dir=tmp_path / "run")

    rows = read_metrics(tmp_path / "run")
    assert [int(r["epoch"]) for r in rows] == list(range(1, 7))
    assert float(rows[-1]["train_loss"]) < 0.8 * float(rows[0]["train_loss"])
    assert {"val_loss", "val_drift_pct", "lr", "seconds", "drift_pct_01"} <= set(rows[0])
    assert result.epochs == 6 and not result.stopped_early
    for name in ("config.json", "best.pt", "last.pt"):
        assert (tmp_path / "run" / name).is_file()
    last = load_checkpoint(tmp_path / "run" / "last.pt")
    assert last.epoch == 6
    # The recorded drift, recomputed from the saved model by the plain (unquantised, uncached) path.
    seq = open_sequences(config.data, ["01"], camera=0, chunk_frames=5)[0]
    frames = [read_frame(p, width=192, height=64) for p in seq.image_paths]
    motions = predict_motions(last.model, frames, state_reset_period=last.state_reset_period)
    end_gap_m = np.linalg.norm(
        relative_to_absolute(motions)[-1, :3, 3] - relative_to_absolute(seq.motions_6)[-1, :3, 3]
    )
    gt_length_m = np.linalg.norm(np.diff(seq.poses_world_cam[:, :3, 3], axis=0), axis=1).sum()
    assert float(rows[-1]["drift_pct_01"]) == pytest.approx(100 * end_gap_m / gt_length_m, rel=0.01)
    assert rows[-1]["val_drift_pct"] == rows[-1]["drift_pct_01"]  # the mean over one sequence


@pytest.mark.slow
def test_front_end_weights_stay_bit_identical(tmp_path, raft_config, train_config):
    torch.manual_seed(0)
    before = DeepVO(config=raft_config(), load_flow_weights=False).flow.state_dict()
    config = train_config(lr=1e-2, max_epochs=1, limit_train_batches=2, seed=0)
    train(raft_config(), config, out_dir=tmp_path / "run")

    after = load_checkpoint(tmp_path / "run" / "last.pt").model
    for name, tensor in before.items():
        assert torch.equal(tensor, after.flow.state_dict()[name]), name
    # The head did learn, so the comparison above is not between two untouched models.
    torch.manual_seed(0)
    untouched = DeepVO(config=raft_config(), load_flow_weights=False)
    changed = [
        n for n, t in untouched.head.state_dict().items() if not torch.equal(t, after.head.state_dict()[n])
    ]
    assert changed


@pytest.mark.slow
def test_cached_and_uncached_runs_train_the_same_model(tmp_path, dis_config, train_config):
    plain = train(dis_config(), train_config(), out_dir=tmp_path / "plain")
    cache_dir = tmp_path / "cache"
    cached = train(dis_config(), train_config(cache_dir=str(cache_dir)), out_dir=tmp_path / "cached")

    assert [r["train_loss"] for r in plain.history] == [r["train_loss"] for r in cached.history]
    assert [r["val_loss"] for r in plain.history] == [r["val_loss"] for r in cached.history]
    assert_same_weights(
        load_checkpoint(tmp_path / "plain" / "last.pt").model,
        load_checkpoint(tmp_path / "cached" / "last.pt").model,
    )
    assert len(list(cache_dir.rglob("*.flow"))) == 2 * 12  # every pair of 00 and 01


@pytest.mark.slow
def test_a_corrupt_cache_entry_is_recomputed_not_trained_on(tmp_path, dis_config, train_config, capsys):
    cache_dir = tmp_path / "cache"
    reference = train(dis_config(), train_config(cache_dir=str(cache_dir)), out_dir=tmp_path / "first")
    entries = sorted(cache_dir.rglob("*.flow"))
    flipped, truncated = entries[0], entries[1]
    original = flipped.read_bytes()
    corrupt = bytearray(original)
    # Same size, wrong payload: only the checksum can tell.
    corrupt[-100:] = bytes(255 - b for b in corrupt[-100:])
    flipped.write_bytes(bytes(corrupt))
    truncated.write_bytes(truncated.read_bytes()[:-10])
    capsys.readouterr()

    again = train(dis_config(), train_config(cache_dir=str(cache_dir)), out_dir=tmp_path / "again")

    assert "1 pairs computed" in capsys.readouterr().err  # the truncated one, found by the fill pass
    assert flipped.read_bytes() == original  # the flipped one, rewritten when first read
    assert [r["train_loss"] for r in again.history] == [r["train_loss"] for r in reference.history]
    assert [r["val_loss"] for r in again.history] == [r["val_loss"] for r in reference.history]


@pytest.mark.slow
def test_a_refit_keeps_the_encoder_and_trains_a_fresh_lstm_on_standardised_features(
    tmp_path, monkeypatch, dis_config, train_config
):
    source_config = dis_config(conv_norm="batch")
    train(source_config, train_config(max_epochs=1), out_dir=tmp_path / "source")
    source = load_checkpoint(tmp_path / "source" / "last.pt").model
    refit_config = dis_config(conv_norm="batch", feature_norm="standardize")
    settings = dict(init_from=str(tmp_path / "source" / "last.pt"), freeze_encoder=True, mirror=0.5, lr=1e-3)
    train(refit_config, train_config(**settings), out_dir=tmp_path / "refit")
    refit = load_checkpoint(tmp_path / "refit" / "last.pt")

    # The encoder, batch-norm statistics included, is the source's to the bit: frozen in eval mode.
    assert_same_weights(refit.model.head.encoder, source.head.encoder)
    torch.manual_seed(0)
    fresh = DeepVO(config=refit_config).head
    for name, tensor in refit.model.head.lstm.state_dict().items():
        assert not torch.equal(tensor, fresh.lstm.state_dict()[name]), name  # it learned
    # The statistics: every training pair of 00, plain and mirrored (training mirrors half the chunks).
    seq = open_sequences(train_config().data, ["00"], camera=0, chunk_frames=5)[0]
    frames = torch.from_numpy(np.stack([read_frame(p, width=192, height=64) for p in seq.image_paths]))
    with torch.no_grad():
        flow = quantize_flow(source.flow(frames[:-1], frames[1:]))  # (12, 2, H, W)
        mirrored = torch.flip(flow, dims=[-1]) * torch.tensor([-1.0, 1.0])[:, None, None]
        features = source.head.encoder.eval()(torch.cat([flow, mirrored])).flatten(1).double()  # (24, F)
    head = refit.model.head
    torch.testing.assert_close(head.feature_mean.double(), features.mean(0), rtol=1e-5, atol=1e-6)
    std = features.std(0, unbiased=False).clamp(min=MIN_FEATURE_STD)
    expected_scale = 1.0 / (std * features.shape[1] ** 0.5)  # unit-scale gate pre-activations at init
    torch.testing.assert_close(head.feature_scale.double(), expected_scale, rtol=1e-4, atol=1e-6)
    assert (features.std(0) < MIN_FEATURE_STD).any()  # dead ReLUs: the floor is exercised

    # A resume keeps the saved statistics rather than measuring them again.
    monkeypatch.setattr(train_module, "measure_feature_stats", lambda *a, **k: pytest.fail("measured again"))
    train(refit_config, train_config(**settings, max_epochs=3), out_dir=tmp_path / "refit", resume_from=refit)
    assert torch.equal(
        load_checkpoint(tmp_path / "refit" / "last.pt").model.head.feature_mean, head.feature_mean
    )


@pytest.mark.slow
def test_a_frozen_encoder_s_remembered_features_train_as_the_encoder_itself_would(
    tmp_path, monkeypatch, dis_config, train_config
):
    train(dis_config(conv_norm="batch"), train_config(max_epochs=1), out_dir=tmp_path / "source")
    config = train_config(
        init_from=str(tmp_path / "source" / "last.pt"),
        freeze_encoder=True,
        mirror=0.5,
        max_epochs=3,
        cache_dir=str(tmp_path / "cache"),  # the memo keeps the features of cached flow only
    )
    remembered = train(dis_config(conv_norm="batch"), config, out_dir=tmp_path / "remembered")

    class Forgetful(FeatureMemo):
        def lookup(self, batch, flow):
            return None  # the head runs its encoder on every batch

    monkeypatch.setattr(train_module, "FeatureMemo", Forgetful)
    recomputed = train(dis_config(conv_norm="batch"), config, out_dir=tmp_path / "recomputed")
    for a, b in zip(remembered.history, recomputed.history):
        assert float(a["train_loss"]) == pytest.approx(float(b["train_loss"]), rel=1e-4)
        assert float(a["val_loss"]) == pytest.approx(float(b["val_loss"]), rel=1e-4)
    a, b = (load_checkpoint(tmp_path / name / "last.pt").model.head for name in ("remembered", "recomputed"))
    for name, tensor in a.state_dict().items():
        torch.testing.assert_close(tensor, b.state_dict()[name], rtol=1e-3, atol=1e-5)


def test_feature_memo_runs_the_encoder_once_per_chunk_and_variant(dis_config):
    encoder = DeepVO(config=dis_config()).head.encoder.eval()
    calls = []
    encoder.register_forward_hook(lambda module, inputs, output: calls.append(len(inputs[0])))
    memo = FeatureMemo(encoder)
    flow = torch.randn(3, 4, 2, 64, 192)
    batch = {
        "sequence": torch.tensor([0, 0, 1]),
        "start": torch.tensor([0, 4, 0]),
        "mirrored": torch.tensor([False, True, False]),
    }
    first = memo.lookup(batch, flow)
    with torch.no_grad():
        expected = encoder(flow.flatten(0, 1)).reshape(3, 4, -1)
    torch.testing.assert_close(first, expected)
    calls.clear()
    again = {**batch, "mirrored": torch.tensor([False, False, False])}  # row 1 is a new variant
    second = memo.lookup(again, flow)
    assert calls == [4]  # one chunk of 4 pairs computed, the other two remembered
    torch.testing.assert_close(second[[0, 2]], first[[0, 2]])


def test_the_statistics_pass_fills_the_memo_the_chunks_then_read(dis_config):
    model = DeepVO(config=dis_config(conv_norm="batch", feature_norm="standardize"))
    encoder = model.head.encoder.eval()
    torch.manual_seed(0)
    flows = [torch.randn(21, 2, 64, 192), torch.randn(9, 2, 64, 192)]  # two sequences, 16 pairs per call
    plain_stats = measure_feature_stats(model, [list(f) for f in flows], mirror=True)
    memo = FeatureMemo(encoder)
    memo_stats = measure_feature_stats(model, [list(f) for f in flows], mirror=True, memo=memo)
    for a, b in zip(plain_stats, memo_stats):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert len(memo.features) == 2 * (21 + 9)  # every pair, plain and mirrored
    calls = []
    encoder.register_forward_hook(lambda module, inputs, output: calls.append(len(inputs[0])))
    chunks = torch.stack(
        [flows[0][4:8], flows[1][4:8], flows[0][16:20].flip(-1) * torch.tensor([-1.0, 1.0])[:, None, None]]
    )
    batch = {
        "sequence": torch.tensor([0, 1, 0]),
        "start": torch.tensor([4, 4, 16]),
        "mirrored": torch.tensor([False, False, True]),
    }
    features = memo.lookup(batch, chunks)  # (3, 4, feature_size)
    assert calls == []  # nothing left to encode
    with torch.no_grad():
        expected = encoder(chunks.flatten(0, 1)).reshape(3, 4, -1)
    torch.testing.assert_close(features, expected, rtol=1e-6, atol=1e-6)


@pytest.mark.slow
def test_a_refit_encodes_each_pair_once_and_its_epochs_only_run_the_lstm(
    tmp_path, monkeypatch, dis_config, train_config
):
    train(dis_config(conv_norm="batch"), train_config(max_epochs=1), out_dir=tmp_path / "source")
    computed = []  # pairs the memos had to encode, per call

    class Counting(FeatureMemo):
        def encode(self, keys, flow):
            computed.append(sum(key not in self.features for key in keys))
            return super().encode(keys, flow)

    before_epoch = []
    real_one_epoch = train_module.one_epoch

    def one_epoch(*args, **kwargs):
        before_epoch.append(sum(computed))
        return real_one_epoch(*args, **kwargs)

    monkeypatch.setattr(train_module, "FeatureMemo", Counting)
    monkeypatch.setattr(train_module, "one_epoch", one_epoch)
    config = train_config(
        init_from=str(tmp_path / "source" / "last.pt"),
        freeze_encoder=True,
        mirror=0.5,
        max_epochs=3,
        cache_dir=str(tmp_path / "cache"),
    )
    train(dis_config(conv_norm="batch", feature_norm="standardize"), config, out_dir=tmp_path / "refit")
    (train_seq,), (val_seq,) = (
        open_sequences(config.data, names, camera=0, chunk_frames=5)
        for names in (config.train_seqs, config.val_seqs)
    )
    train_pairs, val_pairs = len(train_seq) - 1, len(val_seq) - 1
    # The statistics pass encodes every training pair, plain and mirrored; epoch 1 adds each
    # validation pair once (its loss and its trajectories share them); later epochs encode nothing.
    assert before_epoch == [2 * train_pairs, 2 * train_pairs + val_pairs, 2 * train_pairs + val_pairs]
    assert sum(computed) == 2 * train_pairs + val_pairs


def test_init_from_refuses_an_encoder_trained_for_other_inputs(tmp_path, dis_config, train_config):
    train(dis_config(), train_config(max_epochs=1, limit_train_batches=1), out_dir=tmp_path / "source")
    config = train_config(init_from=str(tmp_path / "source" / "last.pt"), freeze_encoder=True)
    with pytest.raises(InputError, match=r"other settings: conv_norm 'none' \(this run: 'batch'\)"):
        train(dis_config(conv_norm="batch"), config, out_dir=tmp_path / "refit")
    assert not (tmp_path / "refit").exists()


@pytest.mark.slow
def test_resume_continues_from_the_saved_epoch(tmp_path, dis_config, train_config):
    straight = train(dis_config(), train_config(max_epochs=3), out_dir=tmp_path / "straight")
    train(dis_config(), train_config(max_epochs=1), out_dir=tmp_path / "split")
    saved = load_checkpoint(tmp_path / "split" / "last.pt")
    assert saved.epoch == 1
    resumed = train(dis_config(), train_config(max_epochs=3), out_dir=tmp_path / "split", resume_from=saved)

    assert [int(r["epoch"]) for r in read_metrics(tmp_path / "split")] == [1, 2, 3]
    assert resumed.epochs == 3
    assert [r["train_loss"] for r in resumed.history] == [r["train_loss"] for r in straight.history]
    assert_same_weights(
        load_checkpoint(tmp_path / "split" / "last.pt").model,
        load_checkpoint(tmp_path / "straight" / "last.pt").model,
    )


def test_stateful_training_carries_the_state_across_chunks(tmp_path, monkeypatch, dis_config, train_config):
    received, returned, chunk_ids = [], [], []
    real_forward = DeepVOHead.forward
    real_carry = train_module.carry_state

    def recording_forward(self, flow, state=None, *, features=None):
        angles, translations, new_state = real_forward(self, flow, state, features=features)
        if self.training:
            received.append(state)
            returned.append(tuple(s.detach().clone() for s in new_state))
        return angles, translations, new_state

    def recording_carry(state, previous, current, *, steps):
        chunk_ids.append(current)
        return real_carry(state, previous, current, steps=steps)

    monkeypatch.setattr(DeepVOHead, "forward", recording_forward)
    monkeypatch.setattr(train_module, "carry_state", recording_carry)
    # 00 and 02 have 3 chunks each: 2 streams of 3 chunks, walked side by side over 3 batches.
    config = train_config(stateful=True, train_seqs=("00", "02"), batch_size=2, max_epochs=1)
    train(dis_config(), config, out_dir=tmp_path / "run")

    assert len(received) == 3 and received[0] is None
    continued = 0
    for t in (1, 2):
        (prev_seq, prev_start), (seq, start) = chunk_ids[t - 1], chunk_ids[t]
        for row in range(2):
            h_in, c_in = (s[:, row] for s in received[t])
            if seq[row] == prev_seq[row] and start[row] == prev_start[row] + 4:
                continued += 1
                h_prev, c_prev = (s[:, row] for s in returned[t - 1])
                assert torch.equal(h_in, h_prev) and torch.equal(c_in, c_prev)
                assert h_in.abs().sum() > 0
            else:
                assert not h_in.any() and not c_in.any()
    assert continued >= 2  # of the 4 row transitions, at most 2 cross a sequence boundary
    assert load_checkpoint(tmp_path / "run" / "last.pt").state_reset_period == 0


def test_chunked_training_starts_every_chunk_from_zero_state(tmp_path, monkeypatch, dis_config, train_config):
    received = []
    real_forward = DeepVOHead.forward

    def recording_forward(self, flow, state=None, *, features=None):
        if self.training:
            received.append(state)
        return real_forward(self, flow, state, features=features)

    monkeypatch.setattr(DeepVOHead, "forward", recording_forward)
    train(dis_config(), train_config(max_epochs=1), out_dir=tmp_path / "run")
    assert received and all(state is None for state in received)
    assert load_checkpoint(tmp_path / "run" / "last.pt").state_reset_period == 4


def test_carry_state_zeroes_rows_that_do_not_continue():
    state = (torch.ones(2, 3, 4), torch.full((2, 3, 4), 2.0))
    previous = (torch.tensor([0, 0, 1]), torch.tensor([0, 8, 4]))
    # Row 0 continues, row 1 starts a new sequence, row 2 continues.
    current = (torch.tensor([0, 1, 1]), torch.tensor([4, 0, 8]))
    h, c = carry_state(state, previous, current, steps=4)
    assert h[:, :, 0].tolist() == [[1, 0, 1], [1, 0, 1]]
    assert c[:, :, 0].tolist() == [[2, 0, 2], [2, 0, 2]]
    assert carry_state(None, previous, current, steps=4) is None


def test_cache_fill_covers_every_pair_once(tmp_path, dis_config, synth_data):
    config = dis_config()
    model = DeepVO(config=config)
    seqs = open_sequences(synth_data, ["00"], camera=0, chunk_frames=5)
    cache = FlowCache(root=tmp_path, config=config, flow_state=model.flow.state_dict())
    assert (
        cache.fill([s.image_paths for s in seqs], flow=model.flow, device=torch.device("cpu"), batch_pairs=5)
        == 12
    )
    assert (
        cache.fill([s.image_paths for s in seqs], flow=model.flow, device=torch.device("cpu"), batch_pairs=5)
        == 0
    )


def scripted_scores(monkeypatch, t_rel_pcts):
    """Validation trajectories whose mean t_rel follows the script, one value per epoch."""
    values = iter(t_rel_pcts)

    def scores(model, sequences, **kwargs):
        t_rel = next(values)
        return {s.name: {"drift_pct": 2 * t_rel, "t_rel_pct": t_rel, "ate_rmse_m": 1.0} for s in sequences}

    monkeypatch.setattr(train_module, "validate_trajectories", scores)
    # The 13-frame drives hold no 100 m segment: the scores above stand in for long ones.
    monkeypatch.setattr(train_module, "check_best_metric", lambda cfg, seqs: None)


def scripted_losses(monkeypatch, val_losses):
    losses = iter(val_losses)
    real_run_epoch = train_module.run_epoch

    def scripted_val(**kwargs):
        loss = real_run_epoch(**kwargs)
        return next(losses) if kwargs["label"].endswith("val") else loss

    monkeypatch.setattr(train_module, "run_epoch", scripted_val)


@pytest.mark.slow
def test_early_stopping_fires_and_best_pt_is_the_best_epoch(tmp_path, monkeypatch, dis_config, train_config):
    # The real loop trains; only the validation losses are scripted: best at epoch 2, then 2 worse ones.
    scripted_losses(monkeypatch, [3.0, 2.0, 2.5, 2.1, 9.0, 9.0])
    config = train_config(max_epochs=6, early_stop_patience=2, lr_patience=10)
    result = train(dis_config(), config, out_dir=tmp_path / "run")

    assert result.stopped_early and result.epochs == 4
    assert (result.best_value, result.best_epoch) == (2.0, 2)
    assert [float(r["val_loss"]) for r in read_metrics(tmp_path / "run")] == [3.0, 2.0, 2.5, 2.1]
    best, last = (load_checkpoint(tmp_path / "run" / name) for name in ("best.pt", "last.pt"))
    assert (best.epoch, last.epoch) == (2, 4)
    changed = [
        n for n, t in best.model.state_dict().items() if not torch.equal(t, last.model.state_dict()[n])
    ]
    assert changed  # best.pt holds epoch 2's weights, not the last ones


@pytest.mark.slow
def test_best_metric_val_t_rel_picks_best_pt_while_the_loss_stops_the_run(
    tmp_path, monkeypatch, dis_config, train_config
):
    # The loss is best at epoch 2 and stops the run 2 epochs later; t_rel is best at epoch 3.
    scripted_losses(monkeypatch, [3.0, 2.0, 2.5, 2.6, 9.0])
    scripted_scores(monkeypatch, [30.0, 20.0, 10.0, 11.0, 12.0])
    config = train_config(max_epochs=5, early_stop_patience=2, lr_patience=10, best_metric="val_t_rel")
    result = train(dis_config(), config, out_dir=tmp_path / "run")

    assert result.stopped_early and result.epochs == 4
    assert (result.best_value, result.best_epoch) == (10.0, 3)
    assert load_checkpoint(tmp_path / "run" / "best.pt").epoch == 3


@pytest.mark.slow
def test_resume_with_another_best_metric_moves_best_pt_or_refuses(
    tmp_path, monkeypatch, dis_config, train_config
):
    # By the loss epoch 1 is best; by t_rel epoch 3, the last one, whose weights last.pt holds.
    scripted_losses(monkeypatch, [1.0, 2.0, 3.0, 1.5, 1.5])
    scripted_scores(monkeypatch, [30.0, 20.0, 10.0, 9.0, 8.0])
    run = tmp_path / "run"
    train(dis_config(), train_config(max_epochs=3, lr_patience=10), out_dir=run)
    assert load_checkpoint(run / "best.pt").epoch == 1

    last = load_checkpoint(run / "last.pt")
    result = train(
        dis_config(), train_config(max_epochs=3, best_metric="val_t_rel"), out_dir=run, resume_from=last
    )
    assert (result.epochs, result.best_epoch, result.best_value) == (3, 3, 10.0)
    best = load_checkpoint(run / "best.pt")
    assert best.epoch == 3
    assert_same_weights(best.model, last.model)
    assert load_checkpoint(run / "last.pt").train_config.best_metric == "val_t_rel"  # though no epoch ran

    # Back to the loss after two more epochs: its best (epoch 1) is gone from best.pt, now epoch 3.
    longer = train(
        dis_config(), train_config(max_epochs=5, best_metric="val_t_rel"), out_dir=run, resume_from=last
    )
    assert longer.best_epoch == 5
    with pytest.raises(InputError, match="best epoch is 1, but .* holds epoch 5"):
        train(
            dis_config(),
            train_config(max_epochs=6),
            out_dir=run,
            resume_from=load_checkpoint(run / "last.pt"),
        )
    # The refused resume left the run as it was.
    assert json.loads((run / "config.json").read_text())["train"]["best_metric"] == "val_t_rel"
    kept = load_checkpoint(run / "last.pt")
    assert (kept.epoch, kept.train_config.best_metric) == (5, "val_t_rel")


@pytest.mark.slow
def test_resume_by_the_same_metric_keeps_best_pt_though_the_history_disagrees(
    tmp_path, monkeypatch, dis_config, train_config
):
    # An interrupt between writing best.pt and returning the epoch's progress can leave best.pt one
    # epoch ahead of last.pt's history; the same metric chose best.pt as the run went, so it stays.
    scripted_losses(monkeypatch, [1.0, 2.0])
    run = tmp_path / "run"
    train(dis_config(), train_config(max_epochs=2), out_dir=run)
    (run / "best.pt").write_bytes((run / "last.pt").read_bytes())  # best.pt: epoch 2; the history says 1
    train(dis_config(), train_config(max_epochs=2), out_dir=run, resume_from=load_checkpoint(run / "last.pt"))
    assert load_checkpoint(run / "best.pt").epoch == 2


def test_best_metric_val_t_rel_refuses_validation_drives_without_a_100_m_segment(
    tmp_path, dis_config, train_config
):
    with pytest.raises(InputError, match="over 100 m; 01 are shorter"):
        train(dis_config(), train_config(best_metric="val_t_rel"), out_dir=tmp_path / "run")
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_data_loader_workers_read_the_flow_cache_and_repair_it(tmp_path, dis_config, train_config):
    cache_dir = tmp_path / "cache"
    reference = train(dis_config(), train_config(cache_dir=str(cache_dir)), out_dir=tmp_path / "inline")
    entry = sorted(cache_dir.rglob("*.flow"))[3]
    original = entry.read_bytes()
    entry.write_bytes(original[:-2] + bytes(255 - b for b in original[-2:]))  # same size, bad checksum

    # Two worker processes (the default setting) load the cached flow; one of them meets the bad entry.
    workers = train(
        dis_config(), train_config(cache_dir=str(cache_dir), workers=2), out_dir=tmp_path / "workers"
    )

    assert [r["train_loss"] for r in workers.history] == [r["train_loss"] for r in reference.history]
    assert [r["val_loss"] for r in workers.history] == [r["val_loss"] for r in reference.history]
    assert entry.read_bytes() == original  # recomputed and rewritten inside the worker
    assert_same_weights(
        load_checkpoint(tmp_path / "inline" / "last.pt").model,
        load_checkpoint(tmp_path / "workers" / "last.pt").model,
    )


@pytest.mark.slow
@pytest.mark.skipif(not torch.cuda.is_available(), reason="AMP and GradScaler need a CUDA GPU")
def test_amp_resume_restores_the_grad_scaler_and_continues_identically(tmp_path, dis_config, train_config):
    cuda = dict(device="cuda", amp=True)
    straight = train(dis_config(), train_config(max_epochs=3, **cuda), out_dir=tmp_path / "straight")
    train(dis_config(), train_config(max_epochs=1, **cuda), out_dir=tmp_path / "split")
    saved = load_checkpoint(tmp_path / "split" / "last.pt")
    assert saved.extra["scaler"]["scale"] > 0  # a CUDA AMP run saves its loss scale
    resumed = train(
        dis_config(), train_config(max_epochs=3, **cuda), out_dir=tmp_path / "split", resume_from=saved
    )
    assert [r["train_loss"] for r in resumed.history] == [r["train_loss"] for r in straight.history]
    last_straight = load_checkpoint(tmp_path / "straight" / "last.pt")
    last_split = load_checkpoint(tmp_path / "split" / "last.pt")
    assert last_split.extra["scaler"] == last_straight.extra["scaler"]
    assert_same_weights(last_split.model, last_straight.model)

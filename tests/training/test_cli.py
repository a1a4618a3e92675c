"""vo-train's command line: presets and flags, one-line errors for bad input and divergence, DDP on CPU."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")

from typer.testing import CliRunner  # noqa: E402

from deepvo.training.checkpoint import load_checkpoint  # noqa: E402
from deepvo.training.cli import app  # noqa: E402

TINY_DIS = ["--preset", "dis", "--width", "192", "--height", "64", "--hidden-size", "16"]
QUICK = ["--max-epochs", "1", "--workers", "0", "--batch-size", "2", "--device", "cpu"]
NAMED_OUTPUTS = {"config.json", "last.pt", "best.pt", "metrics.csv"}


def run_cli(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


def vo_train(*args) -> tuple[int, list[str]]:
    result = run_cli(*args)
    return result.exit_code, result.stderr.strip().splitlines()


def assert_one_error_line(code: int, lines: list[str], *expected: str, after: tuple[str, ...] = ()) -> None:
    """Exit 1 and one error line, the last; before it only progress lines starting with ``after``."""
    assert code == 1, lines
    assert lines and lines[-1].startswith("vo-train: error: "), lines
    assert all(line.startswith(after) for line in lines[:-1]) if after else len(lines) == 1, lines
    for text in expected:
        assert text in lines[-1], lines[-1]


def file_states(*roots: Path) -> dict[Path, tuple[int, int, bytes]]:
    """Every file under the roots with its size, mtime and content."""
    return {
        p: (p.stat().st_size, p.stat().st_mtime_ns, p.read_bytes())
        for root in roots
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_every_config_field_is_a_flag_showing_the_dataclass_default():
    import dataclasses

    import typer.main

    from deepvo.runtime.model.config import ModelConfig
    from deepvo.training.config import TrainConfig

    options = {p.name: p for p in typer.main.get_command(app).params}
    # Photometric augmentation is a nested section set in the preset (tests/training/test_augment.py).
    assert {f.name for f in dataclasses.fields(TrainConfig)} - {"augment"} <= set(options)
    # The model flags: every ModelConfig field but the fixed 2-layer LSTM, and the front-end's settings.
    model = {f.name for f in dataclasses.fields(ModelConfig)} - {"flow", "num_layers"}
    assert model | {"backend", "raft_weights", "flow_iters", "dis_preset"} <= set(options)
    defaults = TrainConfig()
    assert options["lr"].default == defaults.lr and options["lr"].show_default is True
    assert options["train_seqs"].default == ",".join(defaults.train_seqs)


def test_a_phase_line_reads_batches_loss_and_pairs_per_second():
    from deepvo.training.setup import phase_text

    assert (
        phase_text("train", 3, 10, pairs=150, elapsed_s=2.0, loss=0.25)
        == "train 3/10 loss 0.2500 75.0 pairs/s"
    )
    assert phase_text("flow cache", 4, 4, pairs=8, elapsed_s=0.5) == "flow cache 4/4 16.0 pairs/s"


def test_help_fits_80_columns_and_shows_defaults_as_the_other_commands():
    # Rich cuts an option name short ("--early-stop-pati…") when one table cannot fit them all, and a
    # default given as text prints in parentheses ("[default: (0.0001)]"), unlike vo-run's "[default: auto]".
    from deepvo.training.config import TrainConfig

    text = CliRunner().invoke(app, ["--help"], env={"COLUMNS": "80"}).output
    assert "…" not in text and "[default: (" not in text
    for flag in (
        "--early-stop-patience",
        "--translation-weight",
        "--limit-train-batches",
        "--freeze-encoder",
    ):
        assert flag in text
    joined = " ".join(text.split())
    assert f"[default: {TrainConfig().lr}]" in joined and "[default: 00,02,08,09]" in joined


def test_preset_with_flag_overrides_writes_the_run(tmp_path, synth_data):
    out = tmp_path / "run"
    result = run_cli(
        "--data", synth_data, "--train-seqs", "00", "--val-seqs", "01", *TINY_DIS, *QUICK, "--lr", "0.001",
        "--out", out,
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    config = json.loads((out / "config.json").read_text())
    # From the preset: the DIS front-end; from the flags: the resolution, hidden size and learning rate.
    assert config["model"]["flow"]["backend"] == "dis"
    assert (config["model"]["width"], config["model"]["height"], config["model"]["hidden_size"]) == (
        192,
        64,
        16,
    )
    assert config["train"]["lr"] == 0.001 and config["train"]["train_seqs"] == ["00"]
    assert [line.split(",")[0] for line in (out / "metrics.csv").read_text().splitlines()] == ["epoch", "1"]
    checkpoint = load_checkpoint(out / "best.pt")
    assert checkpoint.model_config.hidden_size == 16 and checkpoint.camera == 0


def test_resume_flag_continues_the_saved_run(tmp_path, synth_data):
    out = tmp_path / "run"
    base = ["--data", synth_data, "--train-seqs", "00", "--val-seqs", "01", *TINY_DIS, *QUICK, "--out", out]
    assert run_cli(*base).exit_code == 0
    result = run_cli("--out", out, "--resume", "--max-epochs", "2")
    assert result.exit_code == 0, result.output
    assert load_checkpoint(out / "last.pt").epoch == 2
    assert len((out / "metrics.csv").read_text().splitlines()) == 3
    changed = run_cli("--out", out, "--resume", "--hidden-size", "32", "--max-epochs", "3")
    assert changed.exit_code == 1 and "cannot change the model" in changed.stderr


@pytest.mark.slow
def test_ctrl_c_saves_last_and_exits_130(tmp_path, synth_data, monkeypatch):
    from deepvo.training import train as train_module

    real_run_epoch = train_module.run_epoch
    calls = []

    def interrupt_in_second_epoch(**kwargs):
        calls.append(kwargs["label"])
        if len(calls) == 3:  # epoch 1 train, epoch 1 val, epoch 2 train
            raise KeyboardInterrupt
        return real_run_epoch(**kwargs)

    monkeypatch.setattr(train_module, "run_epoch", interrupt_in_second_epoch)
    out = tmp_path / "run"
    base = ["--data", synth_data, "--train-seqs", "00", "--val-seqs", "01", *TINY_DIS, *QUICK]
    result = run_cli(*base, "--max-epochs", "3", "--out", out)
    assert result.exit_code == 130
    assert "interrupted" in result.stderr and "--resume" in result.stderr
    saved = load_checkpoint(out / "last.pt")
    assert saved.epoch == 1 and saved.extra["interrupted"]
    monkeypatch.setattr(train_module, "run_epoch", real_run_epoch)
    assert run_cli("--out", out, "--resume").exit_code == 0
    assert load_checkpoint(out / "last.pt").epoch == 3


@pytest.fixture
def garbage_weights(tmp_path):
    path = tmp_path / "weights.pt"
    path.write_bytes(b"not a state dict")
    return path


@pytest.fixture
def blocked_cache(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    return blocker / "cache"  # a folder inside a regular file cannot be created


@pytest.mark.parametrize(
    ("case", "expected"),
    [
        ("missing data", "data folder does not exist"),
        ("missing sequence", "missing sequence folder"),
        ("short sequence", "shorter than one chunk"),
        ("unknown preset", "available: dis, edge, pretrained, quickstart, seed"),
        ("bad resolution", "multiple of 8"),
        ("unreadable weights", "unreadable"),
        ("cache not writable", "is not writable"),
        ("nothing to resume", "does not exist"),
        ("unknown best metric", "best_metric: expected one of val_loss, val_t_rel, got 'val_ate'"),
        ("short drives for t_rel", "val_t_rel needs validation drives of over 100 m; 01 are shorter"),
        ("frozen random encoder", "freeze_encoder keeps the encoder a run starts with; give init_from"),
        ("init from nothing", "does not exist"),
        ("unknown feature norm", "unknown feature_norm 'layer'; expected one of none, standardize"),
    ],
)
def test_bad_input_is_one_line_and_exit_1(
    case, expected, tmp_path, synth_data, garbage_weights, blocked_cache
):
    data = ["--data", synth_data, "--train-seqs", "00", "--val-seqs", "01"]
    args = {
        "missing data": ["--data", tmp_path / "nowhere", *TINY_DIS],
        "missing sequence": ["--data", synth_data, "--train-seqs", "00", "--val-seqs", "42", *TINY_DIS],
        "short sequence": [*data, *TINY_DIS, "--chunk-frames", "20"],
        "unknown preset": [*data, "--preset", "nope"],
        "bad resolution": [*data, "--backend", "raft_small", "--raft-weights", "none", "--width", "100"],
        "unreadable weights": [*data, "--backend", "raft_small", "--raft-weights", garbage_weights, "--width", "384",
                               "--height", "128"],
        "cache not writable": [*data, *TINY_DIS, "--cache-dir", blocked_cache],
        "nothing to resume": ["--resume"],
        "unknown best metric": [*data, *TINY_DIS, "--best-metric", "val_ate"],
        "short drives for t_rel": [*data, *TINY_DIS, "--best-metric", "val_t_rel"],
        "frozen random encoder": [*data, *TINY_DIS, "--freeze-encoder"],
        "init from nothing": [*data, *TINY_DIS, "--init-from", tmp_path / "none.pt", "--freeze-encoder"],
        "unknown feature norm": [*data, *TINY_DIS, "--feature-norm", "layer"],
    }[case]  # fmt: skip
    result = run_cli(*args, *QUICK, "--out", tmp_path / "run")
    assert result.exit_code == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vo-train: error: "), result.stderr
    assert expected in lines[0]
    assert "Traceback" not in result.output


@pytest.fixture
def run_args(tmp_path, synth_data):
    return [
        "--data",
        synth_data,
        "--train-seqs",
        "00",
        "--val-seqs",
        "01",
        *TINY_DIS,
        *QUICK,
        "--out",
        tmp_path / "run",
    ]


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        (["--angle-weight", "nan"], "angle_weight must be a finite number >= 0, got nan"),
        (["--lr", "nan"], "lr must be a finite number > 0, got nan"),
        (["--lr", "0"], "lr must be a finite number > 0, got 0.0"),
        (["--lr", "inf"], "lr must be a finite number > 0, got inf"),
        (["--angle-weight", "-1"], "angle_weight must be a finite number >= 0, got -1.0"),
        (["--translation-weight", "-0.5"], "translation_weight must be a finite number >= 0"),
        (["--angle-weight", "0", "--translation-weight", "0"], "both 0"),
        (["--workers", "100000"], "workers must be an integer in [0, 256]"),
        (["--batch-size", "0"], "batch_size must be an integer in [1, 65536]"),
        (["--max-epochs", "0"], "max_epochs must be an integer in [1, 1000000]"),
        (["--seed", "-1"], "seed must be an integer in [0, 4294967295]"),
        (["--dropout", "nan"], "dropout must be a finite number in [0, 1)"),
        (["--flow-iters", "0"], "flow iterations must be an integer in [1, 1000]"),
        (["--hidden-size", "1000000000"], "hidden_size must be an integer in [1, 65536]"),
    ],
)
def test_a_bad_number_is_refused_before_anything_is_written(flags, expected, run_args, tmp_path, synth_data):
    before = file_states(tmp_path, synth_data)
    assert_one_error_line(*vo_train(*run_args, *flags), expected)
    assert file_states(tmp_path, synth_data) == before
    assert not (tmp_path / "run").exists()


def test_a_diverging_run_stops_at_the_batch_that_went_non_finite(run_args, tmp_path, synth_data):
    before = file_states(tmp_path, synth_data)
    # One Adam step moves every weight by about the rate: the second batch's loss overflows.
    code, lines = vo_train(*run_args, "--lr", "1e30")
    assert_one_error_line(code, lines, "non-finite loss", "epoch 1/1 train, batch 2/2", "nothing was saved")
    assert "Traceback" not in "\n".join(lines)
    after = file_states(tmp_path, synth_data)
    changed = {p for p in after if before.get(p) != after[p]} | (set(before) - set(after))
    assert {p.relative_to(tmp_path) for p in changed} == {Path("run/config.json")}


def test_divergence_after_a_finite_epoch_keeps_that_epochs_checkpoints(run_args, tmp_path, synth_data):
    run = tmp_path / "run"
    assert vo_train(*run_args)[0] == 0
    before = file_states(tmp_path, synth_data)
    code, lines = vo_train("--out", run, "--resume", "--max-epochs", "2", "--lr", "1e30")
    expected = ("epoch 2/2 train, batch 2/2", f"{run / 'last.pt'} holds epoch 1")
    assert_one_error_line(code, lines, *expected, after=("resuming ",))
    after = file_states(tmp_path, synth_data)
    changed = {p for p in after if before.get(p) != after[p]} | (set(before) - set(after))
    assert {p.name for p in changed} <= NAMED_OUTPUTS and {p.parent for p in changed} <= {run}
    # The checkpoints and metrics of the finite epoch are untouched; only config.json records the new rate.
    assert {p.name for p in changed} == {"config.json"}
    assert load_checkpoint(run / "last.pt").epoch == 1
    assert torch.isfinite(
        torch.cat([t.flatten().float() for t in load_checkpoint(run / "last.pt").model.state_dict().values()])
    ).all()


@pytest.mark.slow
def test_torchrun_ddp_on_cpu_with_two_processes(tmp_path, synth_data):
    out, cache = tmp_path / "run", tmp_path / "cache"
    command = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
        "-m", "deepvo.training.cli",
        "--data", synth_data, "--train-seqs", "00", "--val-seqs", "01", *TINY_DIS, *QUICK, "--batch-size", "1",
        "--cache-dir", cache, "--out", out,
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run([str(c) for c in command], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    # Rank 0 alone logs; each rank walks half of the 3 training chunks (DistributedSampler pads to 2 each).
    assert done.stderr.count("epoch 1/1: train") == 1
    assert "epoch 1/1 train 2/2" in done.stderr
    assert len(list(cache.rglob("*.flow"))) == 24  # both ranks filled their share of one cache
    assert load_checkpoint(out / "last.pt").epoch == 1
    assert len((out / "metrics.csv").read_text().splitlines()) == 2


@pytest.mark.slow
def test_torchrun_ddp_picks_best_pt_by_the_validation_t_rel_rank_0_scores(tmp_path):
    from deepvo.runtime.synth import generate_dataset

    data, out = tmp_path / "data", tmp_path / "run"
    generate_dataset(data, sequences=["00", "05"], frames=130, seed=0, width=192, height=64)  # ~120 m each
    command = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
        "-m", "deepvo.training.cli", "--data", data, "--train-seqs", "00", "--val-seqs", "05", *TINY_DIS,
        *QUICK, "--max-epochs", "3", "--limit-train-batches", "2", "--best-metric", "val_t_rel", "--out", out,
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run([str(c) for c in command], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    t_rel, loss = ([float(row[key]) for row in rows] for key in ("val_t_rel_pct", "val_loss"))
    assert len(t_rel) == 3
    # Rank 0 scores the drive and writes best.pt: the epoch of the lowest t_rel, not of the lowest loss.
    assert t_rel.index(min(t_rel)) != loss.index(min(loss)), (t_rel, loss)
    assert load_checkpoint(out / "best.pt").epoch == 1 + t_rel.index(min(t_rel))
    assert f"best val_t_rel {min(t_rel):.4g} (epoch" in done.stderr


@pytest.mark.slow
def test_torchrun_ddp_refits_the_lstm_on_a_frozen_encoder(tmp_path, synth_data):
    source, out, cache = tmp_path / "source", tmp_path / "refit", tmp_path / "cache"
    data = ["--data", synth_data, "--train-seqs", "00", "--val-seqs", "01", *TINY_DIS, "--conv-norm", "batch"]
    assert run_cli(*data, *QUICK, "--out", source).exit_code == 0
    command = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
        "-m", "deepvo.training.cli", *data, *QUICK, "--batch-size", "1", "--max-epochs", "2",
        "--cache-dir", cache, "--mirror", "0.5", "--init-from", source / "last.pt", "--freeze-encoder",
        "--feature-norm", "standardize", "--out", out,
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run([str(c) for c in command], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    refit, original = (load_checkpoint(p / "last.pt").model.head for p in (out, source))
    assert load_checkpoint(out / "last.pt").epoch == 2
    for name, tensor in original.encoder.state_dict().items():
        assert torch.equal(refit.encoder.state_dict()[name], tensor), name  # frozen on both ranks
    assert refit.feature_mean.abs().sum() > 0 and torch.isfinite(refit.feature_scale).all()
    for name, tensor in refit.lstm.state_dict().items():
        assert not torch.equal(tensor, original.lstm.state_dict()[name]), name  # a fresh LSTM, trained

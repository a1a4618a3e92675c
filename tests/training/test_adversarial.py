"""vo-train under hostile numbers: refused up front, or stopped cleanly when the loss diverges.

Each case must exit 1 with a single ``vo-train: error: ...`` line, and leave everything but the
run's named outputs (config.json, last.pt, best.pt, metrics.csv) exactly as it was.
"""

from __future__ import annotations

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from typer.testing import CliRunner  # noqa: E402

from deepvo.training.checkpoint import load_checkpoint  # noqa: E402
from deepvo.training.cli import app  # noqa: E402

TINY = ["--preset", "dis", "--width", "192", "--height", "64", "--hidden-size", "16"]
QUICK = ["--max-epochs", "1", "--workers", "0", "--batch-size", "2", "--device", "cpu"]
NAMED_OUTPUTS = {"config.json", "last.pt", "best.pt", "metrics.csv"}


def snapshot(*roots: Path) -> dict[Path, tuple[int, int, bytes]]:
    """Every file under the roots with its size, mtime and content."""
    return {
        p: (p.stat().st_size, p.stat().st_mtime_ns, p.read_bytes())
        for root in roots
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def vo_train(*args) -> tuple[int, list[str]]:
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.stderr.strip().splitlines()


def assert_one_error_line(code: int, lines: list[str], *expected: str, after: tuple[str, ...] = ()) -> None:
    """Exit 1 and one error line, the last; before it only progress lines starting with ``after``."""
    assert code == 1, lines
    assert lines and lines[-1].startswith("vo-train: error: "), lines
    assert all(line.startswith(after) for line in lines[:-1]) if after else len(lines) == 1, lines
    for text in expected:
        assert text in lines[-1], lines[-1]


@pytest.fixture
def run_args(tmp_path, synth_data):
    return [
        "--data",
        synth_data,
        "--train-seqs",
        "00",
        "--val-seqs",
        "01",
        *TINY,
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
    before = snapshot(tmp_path, synth_data)
    assert_one_error_line(*vo_train(*run_args, *flags), expected)
    assert snapshot(tmp_path, synth_data) == before
    assert not (tmp_path / "run").exists()


def test_a_diverging_run_stops_at_the_batch_that_went_non_finite(run_args, tmp_path, synth_data):
    before = snapshot(tmp_path, synth_data)
    # One Adam step moves every weight by about the rate: the second batch's loss overflows.
    code, lines = vo_train(*run_args, "--lr", "1e30")
    assert_one_error_line(code, lines, "non-finite loss", "epoch 1/1 train, batch 2/2", "nothing was saved")
    assert "Traceback" not in "\n".join(lines)
    after = snapshot(tmp_path, synth_data)
    changed = {p for p in after if before.get(p) != after[p]} | (set(before) - set(after))
    assert {p.relative_to(tmp_path) for p in changed} == {Path("run/config.json")}


def test_divergence_after_a_finite_epoch_keeps_that_epochs_checkpoints(run_args, tmp_path, synth_data):
    run = tmp_path / "run"
    assert vo_train(*run_args)[0] == 0
    before = snapshot(tmp_path, synth_data)
    code, lines = vo_train("--out", run, "--resume", "--max-epochs", "2", "--lr", "1e30")
    expected = ("epoch 2/2 train, batch 2/2", f"{run / 'last.pt'} holds epoch 1")
    assert_one_error_line(code, lines, *expected, after=("resuming ",))
    after = snapshot(tmp_path, synth_data)
    changed = {p for p in after if before.get(p) != after[p]} | (set(before) - set(after))
    assert {p.name for p in changed} <= NAMED_OUTPUTS and {p.parent for p in changed} <= {run}
    # The checkpoints and metrics of the finite epoch are untouched; only config.json records the new rate.
    assert {p.name for p in changed} == {"config.json"}
    assert load_checkpoint(run / "last.pt").epoch == 1
    assert torch.isfinite(
        torch.cat([t.flatten().float() for t in load_checkpoint(run / "last.pt").model.state_dict().values()])
    ).all()

"""Accuracy bench: a ``dis``-preset DeepVO trained on synthetic sequences against a constant-velocity baseline.

Generates synthetic KITTI-format sequences (deepvo.runtime.synth), trains the ``dis`` preset on some
of them with the ordinary training loop (validating on another), then predicts a held-out sequence
the way the runtime does (deepvo.training.predict with the checkpoint's state reset period) and
scores it against the ground truth. The baseline predicts the mean training motion at every step:
a car cruising at its average speed and turn rate. The defaults (three training sequences of 160
frames, Adam at 5e-4 instead of the preset's 1e-4 so that a short CPU run converges, at most 25
epochs) take about 15 minutes on two CPU cores. Writes a JSON report::

    python bench/accuracy.py --out bench/results/accuracy.json
"""

from __future__ import annotations

import json
import platform
import tempfile
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
import typer

from deepvo.runtime.cli_common import make_app, reports_errors
from deepvo.runtime.evaluation import evaluate
from deepvo.runtime.geometry import path_length, relative_to_absolute
from deepvo.runtime.synth import generate_dataset
from deepvo.training.checkpoint import load_checkpoint
from deepvo.training.config import build_model_config, build_train_config, load_preset
from deepvo.training.data import open_sequences, read_frame
from deepvo.training.predict import endpoint_drift_pct, predict_motions
from deepvo.training.train import train

app = make_app(__doc__)
DEFAULT_WORKDIR = Path(tempfile.gettempdir()) / "deepvo-bench-accuracy"


def _names(value: str) -> list[str]:
    return [s.strip() for s in value.split(",") if s.strip()]


def score(motions_6: np.ndarray, gt_motions_6: np.ndarray, gt_poses_world_cam: np.ndarray) -> dict:
    """Per-step errors of (N-1, 6) motions and the errors of the trajectory they integrate to."""
    poses = relative_to_absolute(motions_6, gt_poses_world_cam[0])  # (N, 4, 4)
    result = evaluate(gt_poses_world_cam, poses, align="none")
    error = motions_6 - gt_motions_6  # (N-1, 6)
    return {
        "loss": float(100 * np.mean(error[:, :3] ** 2) + np.mean(error[:, 3:] ** 2)),
        "rot_rmse_deg_per_frame": float(np.degrees(np.sqrt(np.mean(error[:, :3] ** 2)))),
        "trans_rmse_m_per_frame": float(np.sqrt(np.mean(error[:, 3:] ** 2))),
        "endpoint_drift_pct": endpoint_drift_pct(gt_poses_world_cam, poses),
        "ate_rmse_m": result.ate_rmse_m,
        "t_rel_pct": result.t_rel_pct,
        "r_rel_deg_per_100m": result.r_rel_deg_per_100m,
    }


@app.command()
@reports_errors("bench/accuracy.py")
def command(
    out: Annotated[Path, typer.Option(help="JSON report to write.")],
    workdir: Annotated[
        Path, typer.Option(help="Synthetic data, flow cache and run folder.")
    ] = DEFAULT_WORKDIR,
    train_seqs: Annotated[str, typer.Option(help="Training sequences.")] = "00,01,02",
    val_seqs: Annotated[str, typer.Option(help="Validation sequence(s).")] = "03",
    test_seq: Annotated[str, typer.Option(help="Held-out test sequence.")] = "04",
    frames: Annotated[int, typer.Option(help="Frames per synthetic sequence.")] = 160,
    width: Annotated[int, typer.Option(help="Image and model width.")] = 384,
    height: Annotated[int, typer.Option(help="Image and model height.")] = 128,
    max_epochs: Annotated[int, typer.Option(help="Training epochs at most.")] = 25,
    lr: Annotated[float, typer.Option(help="Adam learning rate (the preset has 1e-4).")] = 5e-4,
    seed: Annotated[int, typer.Option(help="Seed of the data and the training.")] = 0,
) -> None:
    """Train the dis preset on synthetic data; score it and the baseline on a held-out sequence."""
    data = workdir / "data"
    names = _names(train_seqs) + _names(val_seqs) + [test_seq]
    started = time.perf_counter()
    missing = [n for n in names if not (data / "sequences" / n).is_dir()]
    if missing:
        generate_dataset(data, sequences=missing, frames=frames, seed=seed, width=width, height=height)
    generate_s = time.perf_counter() - started

    sections = load_preset("dis")
    model_config = build_model_config(sections["model"], {"width": width, "height": height})
    train_config = build_train_config(
        sections["train"],
        {
            "data": str(data),
            "train_seqs": tuple(_names(train_seqs)),
            "val_seqs": tuple(_names(val_seqs)),
            "max_epochs": max_epochs,
            "lr": lr,
            "seed": seed,
            "workers": 0,
            "cache_dir": str(workdir / "cache"),
        },
    )
    run_dir = workdir / "run"
    started = time.perf_counter()
    result = train(model_config, train_config, out_dir=run_dir)
    train_s = time.perf_counter() - started

    checkpoint = load_checkpoint(run_dir / "best.pt")
    (test,) = open_sequences(data, [test_seq], camera=0, chunk_frames=2)
    frames_chw = (read_frame(p, width=width, height=height) for p in test.image_paths)
    started = time.perf_counter()
    predicted = predict_motions(
        checkpoint.model, frames_chw, state_reset_period=checkpoint.state_reset_period
    )
    predict_s = time.perf_counter() - started
    train_sequences = open_sequences(data, _names(train_seqs), camera=0, chunk_frames=2)
    mean_motion = np.concatenate([s.motions_6 for s in train_sequences]).astype(np.float64).mean(axis=0)
    constant = np.tile(mean_motion, (len(test.motions_6), 1))  # (N-1, 6)

    gt_length_m = float(path_length(test.poses_world_cam[:, :3, 3])[-1])
    report = {
        "bench": "accuracy",
        "setup": {
            "preset": "dis",
            "model": model_config.to_dict(),
            "train": train_config.to_dict(),
            "test_seq": test_seq,
            "frames_per_sequence": frames,
            "test_length_m": gt_length_m,
            "epochs_run": result.epochs,
            "best_epoch": checkpoint.epoch,
            "best_val_loss": result.best_val_loss,
        },
        "deepvo": score(predicted, test.motions_6, test.poses_world_cam),
        "constant_velocity": score(constant, test.motions_6, test.poses_world_cam),
        "seconds": {"generate": generate_s, "train": train_s, "predict_test": predict_s},
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__,
        },
    }
    report["deepvo_beats_baseline"] = report["deepvo"]["loss"] < report["constant_velocity"]["loss"]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    for method in ("deepvo", "constant_velocity"):
        s = report[method]
        print(
            f"{method:18s} loss {s['loss']:.4f}  rot {s['rot_rmse_deg_per_frame']:.3f} deg/frame  "
            f"trans {s['trans_rmse_m_per_frame']:.3f} m/frame  drift {s['endpoint_drift_pct']:.1f}%  "
            f"ATE {s['ate_rmse_m']:.2f} m"
        )
    print(f"wrote {out}")


if __name__ == "__main__":
    app()

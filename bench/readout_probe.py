"""Read-out probe: how much of the motion a run's conv features hold, against what its own LSTM reads.

For a vo-train checkpoint, the eval-mode encoder's features of every training pair (and of its
mirror, when the run mirrored) fit a ridge regression to the six motion components; then, on each
validation drive, the ridge's motions and the checkpoint's own head (state reset as the runtime
resets it) are scored alike: per-frame yaw error, yaw gain, and t_rel with ``align='none'``.
A read-out far better than the head says the encoder has the motion and the LSTM does not read it
(the reason for ``vo-train --init-from --freeze-encoder --feature-norm standardize``). Validation
drives only; nothing here touches a test sequence::

    python bench/readout_probe.py build/pretrained/run/best.pt --out bench/results/readout_probe.json
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from common import command_line, machine, machine_load, write_report, yaw_gain

from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.errors import InputError
from deepvo.runtime.evaluation.metrics import evaluate
from deepvo.runtime.poses.se3 import relative_to_absolute

app = make_app(__doc__)
LAMBDAS = (10.0, 100.0, 1000.0)


def encode(checkpoint, seqs, cache, *, mirror: bool) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Features (N, F) and motions (N, 6) of every pair of ``seqs``, and each sequence's pair count."""
    import torch

    from deepvo.training.augment import mirror_flow, mirror_motions
    from deepvo.training.train import sequence_flows

    encoder = checkpoint.model.head.encoder.eval()
    features, motions, counts = [], [], []
    for seq in seqs:
        flow = torch.stack(
            list(sequence_flows(checkpoint.model, seq, cache=cache, device=torch.device("cpu")))
        )
        variants = [(flow, seq.motions_6)]
        if mirror:
            variants.append((torch.from_numpy(mirror_flow(flow.numpy())), mirror_motions(seq.motions_6)))
        for x, y in variants:
            with torch.no_grad():
                features.append(torch.cat([encoder(b).flatten(1) for b in x.split(32)]).double().numpy())
            motions.append(y.astype(np.float64))
        counts.append(len(flow))
    return np.concatenate(features), np.concatenate(motions), counts


def scores(seqs, motions_per_seq: list[np.ndarray]) -> dict[str, Any]:
    """Per validation drive: yaw rmse (deg/frame), yaw gain (as bench/accuracy.py's) and t_rel (%, align none)."""
    out = {}
    for seq, pred in zip(seqs, motions_per_seq):
        true = seq.motions_6
        result = evaluate(
            seq.poses_world_cam, relative_to_absolute(pred, seq.poses_world_cam[0]), align="none"
        )
        out[seq.name] = {
            "yaw_rmse_deg": float(np.degrees(np.sqrt(np.mean((pred[:, 0] - true[:, 0]) ** 2)))),
            "yaw_gain": yaw_gain(pred[:, 0], true[:, 0]),
            "t_rel_pct": result.t_rel_pct,
        }
    t_rels = [s["t_rel_pct"] for s in out.values()]
    out["mean_t_rel_pct"] = float(np.mean(t_rels)) if None not in t_rels else None
    return out


@app.command()
@reports_errors("readout_probe.py")
def main(
    checkpoint_path: Annotated[Path, typer.Argument(help="A vo-train checkpoint (best.pt or last.pt).")],
    out: Annotated[Path, typer.Option(help="The JSON report.")] = Path("build/bench/readout_probe.json"),
) -> None:
    import torch

    from deepvo.training.cache import FlowCache
    from deepvo.training.checkpoint import load_checkpoint
    from deepvo.training.data import open_sequences
    from deepvo.training.predict import predict_motions_from_flow
    from deepvo.training.train import sequence_flows

    t0, load_before = time.perf_counter(), machine_load()
    checkpoint = load_checkpoint(checkpoint_path)
    cfg = checkpoint.train_config
    if not cfg.cache_dir:
        raise InputError(f"{checkpoint_path}: the probe reads the run's flow cache; its run had no cache_dir")
    cache = FlowCache(
        root=cfg.cache_dir, config=checkpoint.model_config, flow_state=checkpoint.model.flow.state_dict()
    )
    train_seqs, val_seqs = (
        open_sequences(cfg.data, names, camera=cfg.camera, chunk_frames=cfg.chunk_frames)
        for names in (cfg.train_seqs, cfg.val_seqs)
    )
    x_train, y_train, _ = encode(checkpoint, train_seqs, cache, mirror=cfg.mirror > 0)
    x_val, _, val_counts = encode(checkpoint, val_seqs, cache, mirror=False)
    mean_x, mean_y = x_train.mean(0), y_train.mean(0)
    x_train -= mean_x
    x_val -= mean_x
    gram = x_train @ x_train.T  # (N, N): the dual form, N pairs << F features
    readouts = {}
    for lam in LAMBDAS:
        weights = x_train.T @ np.linalg.solve(gram + lam * np.eye(len(gram)), y_train - mean_y)  # (F, 6)
        pred = np.split(x_val @ weights + mean_y, np.cumsum(val_counts)[:-1])
        readouts[f"ridge_lambda_{lam:g}"] = scores(val_seqs, pred)
    head_pred = [
        predict_motions_from_flow(
            checkpoint.model.head,
            sequence_flows(checkpoint.model, seq, cache=cache, device=torch.device("cpu")),
            state_reset_period=checkpoint.state_reset_period,
        )
        for seq in val_seqs
    ]
    readouts["checkpoint_head"] = scores(val_seqs, head_pred)
    lines = [
        "| read-out | "
        + " | ".join(f"{s.name} yaw rmse deg / gain / t_rel %" for s in val_seqs)
        + " | mean t_rel % |"
    ]
    lines.append("|---|" + "---|" * (len(val_seqs) + 1))
    for name, r in readouts.items():
        cells = [
            f"{r[s.name]['yaw_rmse_deg']:.3f} / {r[s.name]['yaw_gain']:.2f} / {r[s.name]['t_rel_pct']:.1f}"
            for s in val_seqs
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {r['mean_t_rel_pct']:.1f} |")
    report = {
        "bench": "readout_probe",
        "command": command_line(),
        "setup": {
            "checkpoint": str(checkpoint_path),
            "epoch": checkpoint.epoch,
            "train_pairs": len(x_train),
            "feature_size": int(x_train.shape[1]),
            "mirrored": cfg.mirror > 0,
            "val_seqs": list(cfg.val_seqs),
        },
        "results": readouts,
        "seconds": time.perf_counter() - t0,
        "machine": machine(),
        "load": {"before": load_before, "after": machine_load()},
        "tables_markdown": "\n".join(lines),
    }
    write_report(out, report)
    print(report["tables_markdown"])


if __name__ == "__main__":
    app()

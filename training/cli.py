"""``vo-train``: train DeepVO on KITTI-layout data (settings: defaults < --preset < flags)."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated

import typer

from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.core.errors import InputError

from .checkpoint import LAST_FILE, load_checkpoint
from .config import build_model_config, build_train_config, load_preset
from .train import train

app = make_app(__doc__)


def _seqs(value: str | None) -> tuple[str, ...] | None:
    return None if value is None else tuple(s.strip() for s in value.split(",") if s.strip())


def _given(**values) -> dict:
    return {k: v for k, v in values.items() if v is not None}


@app.command()
@reports_errors("vo-train")
def command(
    out: Annotated[
        Path, typer.Option("--out", help="Run folder: config.json, best.pt, last.pt, metrics.csv.")
    ],
    data: Annotated[
        str | None, typer.Option("--data", help="KITTI odometry folder (sequences/XX, poses/XX.txt).")
    ] = None,
    preset: Annotated[
        str | None, typer.Option(help="models/presets/NAME.json, or a path to such a JSON file.")
    ] = None,
    train_seqs: Annotated[
        str | None, typer.Option(help="Comma-separated training sequences [00,02,08,09].")
    ] = None,
    val_seqs: Annotated[
        str | None, typer.Option(help="Comma-separated validation sequences [03,04,06,07,10].")
    ] = None,
    camera: Annotated[
        int | None, typer.Option(help="KITTI camera whose images and poses to use [0].")
    ] = None,
    width: Annotated[int | None, typer.Option(help="Model input width [640].")] = None,
    height: Annotated[int | None, typer.Option(help="Model input height [192].")] = None,
    backend: Annotated[
        str | None, typer.Option(help="Flow front-end: raft_large, raft_small or dis [raft_large].")
    ] = None,
    raft_weights: Annotated[
        str | None, typer.Option(help="RAFT weights: default (pretrained), none (random) or PATH.")
    ] = None,
    flow_iters: Annotated[int | None, typer.Option(help="RAFT flow refinement iterations [12].")] = None,
    dis_preset: Annotated[
        str | None, typer.Option(help="DIS preset: ultrafast, fast or medium [medium].")
    ] = None,
    hidden_size: Annotated[int | None, typer.Option(help="LSTM hidden size [1000].")] = None,
    dropout: Annotated[float | None, typer.Option(help="Dropout after the LSTM [0.5].")] = None,
    chunk_frames: Annotated[int | None, typer.Option(help="Frames per training chunk [5].")] = None,
    overlap: Annotated[int | None, typer.Option(help="Frames shared by consecutive chunks [1].")] = None,
    stateful: Annotated[
        bool | None, typer.Option("--stateful/--no-stateful", help="Carry LSTM state across chunks.")
    ] = None,
    batch_size: Annotated[
        int | None, typer.Option(help="Chunks per batch (streams when stateful) [8].")
    ] = None,
    workers: Annotated[int | None, typer.Option(help="Data-loader worker processes [2].")] = None,
    lr: Annotated[float | None, typer.Option(help="Adam learning rate [1e-4].")] = None,
    max_epochs: Annotated[int | None, typer.Option(help="Epoch cap [100].")] = None,
    lr_patience: Annotated[int | None, typer.Option(help="ReduceLROnPlateau patience in epochs [3].")] = None,
    early_stop_patience: Annotated[
        int | None, typer.Option(help="Epochs without val improvement before stopping [6].")
    ] = None,
    angle_weight: Annotated[float | None, typer.Option(help="Loss weight of the angle MSE [100].")] = None,
    translation_weight: Annotated[
        float | None, typer.Option(help="Loss weight of the translation MSE [1].")
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Random seed [0].")] = None,
    device: Annotated[str | None, typer.Option(help="auto, cpu, cuda or cuda:N [auto].")] = None,
    amp: Annotated[bool | None, typer.Option("--amp/--no-amp", help="Mixed precision on CUDA [on].")] = None,
    limit_train_batches: Annotated[int | None, typer.Option(help="Train batches per epoch at most.")] = None,
    limit_val_batches: Annotated[
        int | None, typer.Option(help="Validation batches per epoch at most.")
    ] = None,
    cache_dir: Annotated[
        str | None, typer.Option(help="Flow cache folder (float16 flow per frame pair).")
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue OUT/last.pt (flags override its settings).")
    ] = False,
) -> None:
    """Train a DeepVO model: frozen optical flow, conv + LSTM head, relative-motion targets."""
    model_flags = _given(
        width=width,
        height=height,
        backend=backend,
        weights=raft_weights,
        iters=flow_iters,
        dis_preset=dis_preset,
        hidden_size=hidden_size,
        dropout=dropout,
    )
    train_flags = _given(
        data=data,
        train_seqs=_seqs(train_seqs),
        val_seqs=_seqs(val_seqs),
        camera=camera,
        chunk_frames=chunk_frames,
        overlap=overlap,
        stateful=stateful,
        batch_size=batch_size,
        workers=workers,
        lr=lr,
        max_epochs=max_epochs,
        lr_patience=lr_patience,
        early_stop_patience=early_stop_patience,
        angle_weight=angle_weight,
        translation_weight=translation_weight,
        seed=seed,
        device=device,
        amp=amp,
        limit_train_batches=limit_train_batches,
        limit_val_batches=limit_val_batches,
        cache_dir=cache_dir,
    )
    checkpoint = None
    if resume:
        if preset is not None:
            raise InputError("--resume continues the saved run's settings; drop --preset")
        checkpoint = load_checkpoint(out / LAST_FILE)
        model_config = build_model_config(checkpoint.model_config.to_dict(), model_flags)
        if model_config != checkpoint.model_config:
            raise InputError(
                f"--resume cannot change the model ({', '.join(sorted(model_flags))} given); "
                f"{out / LAST_FILE} holds {checkpoint.model_config}"
            )
        train_config = build_train_config(checkpoint.train_config.to_dict(), train_flags)
    else:
        sections = load_preset(preset) if preset is not None else {"model": {}, "train": {}}
        model_config = build_model_config(sections["model"], model_flags)
        train_config = build_train_config(sections["train"], train_flags)
    try:
        result = train(model_config, train_config, out_dir=out, resume_from=checkpoint)
    except KeyboardInterrupt:
        last = out / LAST_FILE
        saved = f"{last} holds the run so far (--resume continues)" if last.is_file() else "nothing saved yet"
        print(f"vo-train: interrupted; {saved}", file=sys.stderr)
        raise typer.Exit(130) from None
    if int(os.environ.get("RANK", 0)) == 0:  # under torchrun, one summary for all ranks
        how = "early stop" if result.stopped_early else "done"
        print(
            f"vo-train: {how} after {result.epochs} epoch{'s' * (result.epochs != 1)}, "
            f"best val loss {result.best_val_loss:.4f}; {out / 'best.pt'}",
            file=sys.stderr,
        )


def main() -> None:
    app()


if __name__ == "__main__":
    main()

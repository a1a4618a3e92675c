"""``vo-train``: train DeepVO on KITTI-layout data (settings: defaults < --preset < flags).

Every setting flag is made from a field of TrainConfig, ModelConfig or FlowConfig: its type and its
shown default come from the dataclass (runtime.cli.options builds the flags), so the command line cannot
drift from the configs. Only the flags given on the command line override a preset or a resumed run.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.cli.options import Flag, given_flags, with_flags
from deepvo.runtime.errors import InputError
from deepvo.runtime.model.config import FlowConfig, ModelConfig

from .checkpoint import LAST_FILE, load_checkpoint
from .config import TrainConfig, build_model_config, build_train_config, load_preset
from .train import train

app = make_app(__doc__.splitlines()[0])

# Model flags go to ModelConfig, or to FlowConfig for its fields.
MODEL_FLAGS = [
    Flag("width", ModelConfig, "width", "Model input width.", panel="Model"),
    Flag("height", ModelConfig, "height", "Model input height.", panel="Model"),
    Flag("backend", FlowConfig, "backend", "Flow front-end: raft_large, raft_small or dis.", panel="Model"),
    Flag(
        "raft_weights",
        FlowConfig,
        "weights",
        "RAFT weights: default (pretrained), none (random) or PATH.",
        panel="Model",
    ),
    Flag("flow_iters", FlowConfig, "iters", "RAFT flow refinement iterations.", panel="Model"),
    Flag("dis_preset", FlowConfig, "dis_preset", "DIS preset: ultrafast, fast or medium.", panel="Model"),
    Flag("hidden_size", ModelConfig, "hidden_size", "LSTM hidden size.", panel="Model"),
    Flag("dropout", ModelConfig, "dropout", "Dropout after the LSTM.", panel="Model"),
    Flag(
        "conv_norm",
        ModelConfig,
        "conv_norm",
        "Conv stack normalisation: none (the seed's) or batch.",
        panel="Model",
    ),
    Flag(
        "feature_norm",
        ModelConfig,
        "feature_norm",
        "LSTM input: none, or standardize (less the conv features' mean, over their deviation times "
        "sqrt(feature count), measured on the training flows).",
        panel="Model",
    ),
]
TRAIN_HELP = {
    "data": "KITTI odometry folder (sequences/XX, poses/XX.txt).",
    "train_seqs": "Comma-separated training sequences.",
    "val_seqs": "Comma-separated validation sequences.",
    "camera": "KITTI camera whose images and poses to use.",
    "chunk_frames": "Frames per training chunk.",
    "overlap": "Frames shared by consecutive chunks.",
    "stateful": "Carry LSTM state across chunks.",
    "batch_size": "Chunks per batch (streams when stateful).",
    "workers": "Data-loader worker processes.",
    "lr": "Adam learning rate.",
    "max_epochs": "Epoch cap.",
    "lr_patience": "ReduceLROnPlateau patience in epochs.",
    "early_stop_patience": "Epochs without val improvement before stopping.",
    "angle_weight": "Loss weight of the angle MSE.",
    "translation_weight": "Loss weight of the translation MSE.",
    "seed": "Random seed.",
    "device": "auto, cpu, cuda or cuda:N.",
    "amp": "Mixed precision on CUDA.",
    "limit_train_batches": "Train batches per epoch at most.",
    "limit_val_batches": "Validation batches per epoch at most.",
    "cache_dir": "Flow cache folder (float16 flow per frame pair).",
    "mirror": "Probability a training chunk is mirrored left-right (flow and motion alike).",
    "best_metric": "Which epoch best.pt keeps: lowest val_loss or val_t_rel (the validation drives' mean t_rel).",
    "init_from": "Checkpoint whose conv encoder starts a new run (same size, flow and conv_norm); the rest starts fresh.",
    "freeze_encoder": "Keep the conv encoder as it starts; train the LSTM and output layers only.",
}
SEQUENCE_FIELDS = ("train_seqs", "val_seqs")


def _seqs(value: str) -> tuple[str, ...]:
    return tuple(s.strip() for s in value.split(",") if s.strip())


# --help's panels (the rest is under Options): narrower tables than one of every flag, which would
# cut the longest names short on an 80-column terminal.
PANELS = {
    "Data": (
        "train_seqs",
        "val_seqs",
        "camera",
        "chunk_frames",
        "overlap",
        "stateful",
        "batch_size",
        "mirror",
    ),
    "Optimisation": (
        "lr",
        "max_epochs",
        "lr_patience",
        "early_stop_patience",
        "angle_weight",
        "translation_weight",
        "best_metric",
        "limit_train_batches",
        "limit_val_batches",
    ),
    "Model": ("init_from", "freeze_encoder"),
}
PANEL_OF = {name: panel for panel, names in PANELS.items() for name in names}
# Train settings first, as --help lists them.
TRAIN_FLAGS = [
    Flag(
        name,
        TrainConfig,
        name,
        text,
        parse=_seqs if name in SEQUENCE_FIELDS else None,
        panel=PANEL_OF.get(name),
    )
    for name, text in TRAIN_HELP.items()
]


def vo_train(
    context: typer.Context,
    out: Annotated[
        Path, typer.Option("--out", help="Run folder: config.json, best.pt, last.pt, metrics.csv.")
    ],
    preset: Annotated[
        str | None, typer.Option(help="models/presets/NAME.json, or a path to such a JSON file.")
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue OUT/last.pt (flags override its settings).")
    ] = False,
    **flags: Any,
) -> None:
    """Train a DeepVO model: frozen optical flow, conv + LSTM head, relative-motion targets."""
    # Only the flags typed on the command line override the preset or the resumed run.
    model_flags = given_flags(MODEL_FLAGS, flags, context)
    train_flags = given_flags(TRAIN_FLAGS, flags, context)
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
        best = (
            f"best {train_config.best_metric} {result.best_value:.4g} (epoch {result.best_epoch}); {out / 'best.pt'}"
            if result.best_epoch
            else f"no epoch had a finite {train_config.best_metric}, so there is no {out / 'best.pt'}"
        )
        print(
            f"vo-train: {how} after {result.epochs} epoch{'s' * (result.epochs != 1)}, {best}",
            file=sys.stderr,
        )


command = app.command()(
    reports_errors("vo-train")(with_flags(vo_train, [*TRAIN_FLAGS, *MODEL_FLAGS], after="out"))
)


def main() -> None:
    app()


if __name__ == "__main__":
    main()

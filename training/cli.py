"""``vo-train``: train DeepVO on KITTI-layout data (settings: defaults < --preset < flags).

Every setting flag is made from a field of TrainConfig, ModelConfig or FlowConfig: its type and its
shown default come from the dataclass, so the command line cannot drift from the configs.
"""

from __future__ import annotations

import dataclasses
import inspect
import os
import sys
import typing
from pathlib import Path
from typing import Annotated, Any

import typer

from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.errors import InputError
from deepvo.runtime.model.config import FlowConfig, ModelConfig

from .checkpoint import LAST_FILE, load_checkpoint
from .config import TrainConfig, build_model_config, build_train_config, load_preset
from .train import train

app = make_app(__doc__.splitlines()[0])

# Flag name -> (config class, field, help). Model flags go to ModelConfig, or to FlowConfig for its fields.
MODEL_FLAGS: dict[str, tuple[type, str, str]] = {
    "width": (ModelConfig, "width", "Model input width."),
    "height": (ModelConfig, "height", "Model input height."),
    "backend": (FlowConfig, "backend", "Flow front-end: raft_large, raft_small or dis."),
    "raft_weights": (FlowConfig, "weights", "RAFT weights: default (pretrained), none (random) or PATH."),
    "flow_iters": (FlowConfig, "iters", "RAFT flow refinement iterations."),
    "dis_preset": (FlowConfig, "dis_preset", "DIS preset: ultrafast, fast or medium."),
    "hidden_size": (ModelConfig, "hidden_size", "LSTM hidden size."),
    "dropout": (ModelConfig, "dropout", "Dropout after the LSTM."),
    "conv_norm": (ModelConfig, "conv_norm", "Conv stack normalisation: none (the seed's) or batch."),
    "feature_norm": (
        ModelConfig,
        "feature_norm",
        "LSTM input: none, or standardize (less the conv features' mean, over their deviation times "
        "sqrt(feature count), measured on the training flows).",
    ),
}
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
TRAIN_FLAGS = {name: (TrainConfig, name, text) for name, text in TRAIN_HELP.items()}


def _shown(value: Any) -> str:
    if isinstance(value, tuple):
        return ",".join(value)
    if isinstance(value, bool):
        return "on" if value else "off"
    return "" if value in (None, "") else str(value)


def _flag_parameter(name: str, config: type, field_name: str, text: str) -> inspect.Parameter:
    """A keyword parameter typer turns into ``--name``: the field's type (sequences as one string), None if not given."""
    field = next(f for f in dataclasses.fields(config) if f.name == field_name)
    kind = typing.get_type_hints(config)[field_name]
    kind = next((a for a in typing.get_args(kind) if a is not type(None)), kind)  # X | None -> X
    if typing.get_origin(kind) is tuple:
        kind = str  # "00,02"
    default = field.default if field.default is not dataclasses.MISSING else field.default_factory()
    declaration = f"--{name.replace('_', '-')}"
    if kind is bool:
        declaration += f"/--no-{name.replace('_', '-')}"
    option = typer.Option(declaration, help=text, show_default=_shown(default) or False)
    return inspect.Parameter(
        name, inspect.Parameter.KEYWORD_ONLY, default=None, annotation=Annotated[kind | None, option]
    )


def _seqs(value: str) -> tuple[str, ...]:
    return tuple(s.strip() for s in value.split(",") if s.strip())


def _settings(flags: dict[str, tuple[type, str, str]], given: dict[str, Any]) -> dict[str, Any]:
    """Field name -> value of the flags given on the command line."""
    out = {}
    for name, (_, field_name, _) in flags.items():
        value = given.get(name)
        if value is not None:
            out[field_name] = _seqs(value) if field_name in ("train_seqs", "val_seqs") else value
    return out


def vo_train(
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
    model_flags = _settings(MODEL_FLAGS, flags)
    train_flags = _settings(TRAIN_FLAGS, flags)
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


def _command_signature() -> inspect.Signature:
    """vo_train's own options, then one per config field flag (train settings first, as --help lists them)."""
    own = [p for p in inspect.signature(vo_train, eval_str=True).parameters.values() if p.name != "flags"]
    made = [_flag_parameter(name, *spec) for name, spec in {**TRAIN_FLAGS, **MODEL_FLAGS}.items()]
    return inspect.Signature(
        [own[0].replace(kind=inspect.Parameter.KEYWORD_ONLY)]
        + made
        + [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own[1:]]
    )


vo_train.__signature__ = _command_signature()
vo_train.__annotations__ = {p.name: p.annotation for p in vo_train.__signature__.parameters.values()}
command = app.command()(reports_errors("vo-train")(vo_train))


def main() -> None:
    app()


if __name__ == "__main__":
    main()

"""vo-export: a trained checkpoint -> an ONNX model folder for vo-run, optionally checked for parity."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.errors import InputError

from .limits import (
    DEFAULT_CALIBRATION_PAIRS,
    DEFAULT_OPSET,
    MAX_OPSET,
    MIN_OPSET,
    MIN_STEPS,
    CheckOptions,
    check_opset,
)

app = make_app("Export a DeepVO checkpoint to ONNX and check its parity with PyTorch.")

INSTALL_HINT = "pip install 'deepvo[export]'"

COMMAND_HELP = (
    "Export RUN_DIR_OR_CHECKPOINT (a vo-train run folder, whose best.pt is used, or a checkpoint file) to "
    "--out: encoder.onnx and update.onnx (RAFT backends, split so that vo-run encodes each frame once; DIS "
    "is computed by the runtime with OpenCV), head.onnx (one step with explicit LSTM state) with their "
    "external weights, and manifest.json. The folder is written beside "
    "--out and renamed into place at the end, replacing an earlier export. --check-parity runs PyTorch "
    "and onnxruntime (through the runtime's own VisualOdometer) on the same frames, prints a table and "
    "exits 1 unless every figure is within its tolerance; a failed export is not written. --int8 also "
    "quantises the head (static QDQ convolutions calibrated on flow fields of --data frames after the gate's "
    "frames, or of a second synthetic drive; the LSTM stays float32) and refuses it, exit 1, unless its "
    "trajectory stays within the int8 gate of the float32 model's over 100 rolled steps: positions within "
    "2 % of the path length, angles within 5e-3 rad per step, the path length within 2 % and the rotation drift "
    "small enough to keep a 1000-step run within 2 % of its path."
)


def _require_export_stack() -> None:
    """torch and onnx come with the export extra; a base install has neither."""
    for module in ("torch", "torchvision", "onnx"):
        try:
            __import__(module)
        except ImportError:
            raise InputError(f"vo-export needs {module}, which is not installed: {INSTALL_HINT}") from None


Source = Annotated[
    Path, typer.Argument(metavar="RUN_DIR_OR_CHECKPOINT", help="A vo-train run folder or a checkpoint file.")
]
Out = Annotated[Path, typer.Option("--out", help="The model folder to write (e.g. RUN/onnx).")]
CheckParity = Annotated[
    bool, typer.Option("--check-parity", help="Compare PyTorch and onnxruntime; exit 1 on a mismatch.")
]
CheckOnly = Annotated[
    bool, typer.Option("--check-only", help="Check the parity of the export already in --out; write nothing.")
]
Data = Annotated[
    Path | None,
    typer.Option("--data", help="KITTI-layout folder with parity frames (default: synthetic frames)."),
]
Sequence = Annotated[str | None, typer.Option("--sequence", help="The sequence of --data, e.g. 06.")]
Steps = Annotated[int, typer.Option("--steps", help=f"Frame pairs to compare (at least {MIN_STEPS}).")]
Opset = Annotated[int, typer.Option("--opset", help=f"ONNX opset, {MIN_OPSET} to {MAX_OPSET}.")]
Int8 = Annotated[
    bool,
    typer.Option(
        "--int8", help="Quantise the head to int8 behind its accuracy gate (implies --check-parity)."
    ),
]
CalibrationPairs = Annotated[
    int, typer.Option("--calibration-pairs", help="Flow fields to calibrate the int8 head on.")
]


@app.command(help=COMMAND_HELP)
@reports_errors("vo-export")
def vo_export(
    source: Source,
    out: Out,
    parity_flag: CheckParity = False,
    check_only: CheckOnly = False,
    data: Data = None,
    sequence: Sequence = None,
    steps: Steps = MIN_STEPS,
    opset: Opset = DEFAULT_OPSET,
    int8: Int8 = False,
    calibration_pairs: CalibrationPairs = DEFAULT_CALIBRATION_PAIRS,
) -> None:
    """Export the checkpoint (or, with --check-only, check the export in --out) and say what was done."""
    options = CheckOptions(data=data, sequence=sequence, steps=steps, calibration_pairs=calibration_pairs)
    if int8 and check_only:
        raise InputError("--check-only checks the export in --out as it is (int8 or not); drop --int8")
    _require_export_stack()
    from deepvo.runtime.model.folder import load_manifest
    from deepvo.training.checkpoint import load_checkpoint, resolve_checkpoint

    from .exporter import check_export, check_frames, export_checkpoint
    from .folder import check_replaceable
    from .parity import reset_text

    check_opset(opset)
    if not check_only:
        check_replaceable(out)  # before anything is loaded or printed: a refusal is the only line
    checkpoint = load_checkpoint(resolve_checkpoint(source))
    config = checkpoint.model_config
    typer.echo(
        f"checkpoint {checkpoint.path} (epoch {checkpoint.epoch}): {config.flow.backend} "
        f"{config.width}x{config.height}, hidden {config.hidden_size}, "
        f"{reset_text(checkpoint.state_reset_period)}"
    )
    gated = int8 or (check_only and "int8" in load_manifest(out, verify_hashes=False).precision.values())
    frames = None
    if parity_flag or check_only or int8:
        frames = check_frames(checkpoint, options, gated=gated, int8=int8)
    if check_only:
        check_export(checkpoint, out, frames, steps=steps, gated=gated, echo=typer.echo)
        return
    export_checkpoint(checkpoint, out, opset=opset, frames=frames, steps=steps, int8=int8, echo=typer.echo)
    typer.echo(f"wrote {out}")


def main() -> None:
    """The ``vo-export`` console script."""
    app()

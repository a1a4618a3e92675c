"""vo-export: a trained checkpoint -> an ONNX model folder for vo-run, optionally checked for parity."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer

from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.core.errors import InputError

from .limits import DEFAULT_OPSET, MAX_OPSET, MIN_OPSET, MIN_STEPS, check_opset

app = make_app("Export a DeepVO checkpoint to ONNX and check its parity with PyTorch.")

INSTALL_HINT = "pip install 'deepvo[export]'"

COMMAND_HELP = (
    "Export RUN_DIR_OR_CHECKPOINT (a vo-train run folder, whose best.pt is used, or a checkpoint file) to "
    "--out: flow.onnx (RAFT backends; DIS is computed by the runtime with OpenCV), head.onnx (one step with "
    "explicit LSTM state) with their external weights, and manifest.json. The folder is written beside "
    "--out and renamed into place at the end, replacing an earlier export. --check-parity runs PyTorch "
    "and onnxruntime (through the runtime's own VisualOdometer) on the same frames, prints a table and "
    "exits 1 unless every figure is within its tolerance; a failed export is not written."
)


def _require_export_stack() -> None:
    """torch and onnx come with the export extra; a base install has neither."""
    for module in ("torch", "torchvision", "onnx"):
        try:
            __import__(module)
        except ImportError:
            raise InputError(f"vo-export needs {module}, which is not installed: {INSTALL_HINT}") from None


def _format_bytes(size: int) -> str:
    return f"{size / 1e6:.1f} MB" if size >= 1e5 else f"{size / 1e3:.1f} kB"


@app.command(help=COMMAND_HELP)
@reports_errors("vo-export")
def vo_export(
    source: Annotated[
        Path,
        typer.Argument(metavar="RUN_DIR_OR_CHECKPOINT", help="A vo-train run folder or a checkpoint file."),
    ],
    out: Annotated[Path, typer.Option("--out", help="The model folder to write (e.g. RUN/onnx).")],
    parity_flag: Annotated[
        bool, typer.Option("--check-parity", help="Compare PyTorch and onnxruntime; exit 1 on a mismatch.")
    ] = False,
    check_only: Annotated[
        bool,
        typer.Option("--check-only", help="Check the parity of the export already in --out; write nothing."),
    ] = False,
    data: Annotated[
        Path | None,
        typer.Option("--data", help="KITTI-layout folder with parity frames (default: synthetic frames)."),
    ] = None,
    sequence: Annotated[
        str | None, typer.Option("--sequence", help="The sequence of --data, e.g. 06.")
    ] = None,
    steps: Annotated[int, typer.Option("--steps", help=f"Frame pairs to compare (at least {MIN_STEPS}).")] = (
        MIN_STEPS
    ),
    opset: Annotated[
        int, typer.Option("--opset", help=f"ONNX opset, {MIN_OPSET} to {MAX_OPSET}.")
    ] = DEFAULT_OPSET,
) -> None:
    if (data is None) != (sequence is None):
        raise InputError("--data and --sequence go together: a KITTI folder and one of its sequences")
    if steps < MIN_STEPS:
        raise InputError(f"--steps must be at least {MIN_STEPS}, got {steps}")
    parity_wanted = parity_flag or check_only
    _require_export_stack()
    from deepvo.training.checkpoint import load_checkpoint, resolve_checkpoint

    from .exporter import check_replaceable, export_model, staged_folder, write_manifest
    from .parity import ParityError, check_parity, read_frames, reset_text, synthetic_frames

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

    # Frames first: bad --data should fail before minutes of export, not after.
    if not parity_wanted:
        frames, frames_source = [], ""
    elif data is not None:
        frames = read_frames(data, sequence, camera=checkpoint.camera, count=steps + 1, config=config)
        frames_source = f"{data} sequence {sequence} camera {checkpoint.camera}"
    else:
        frames = synthetic_frames(count=steps + 1, config=config, camera=checkpoint.camera)
        frames_source = "synthetic drive (deepvo.runtime.synth)"

    def parity(model_dir: Path):
        report = check_parity(
            checkpoint.model,
            model_dir,
            frames=frames,
            frames_source=frames_source,
            state_reset_period=checkpoint.state_reset_period,
            camera=checkpoint.camera,
        )
        typer.echo(report.table())
        return report

    def failed(report, what: str) -> ParityError:
        figures = "; ".join(f.describe() for f in report.failures)
        return ParityError(f"parity failed: {figures}; {what}")

    if check_only:
        report = parity(out)
        if not report.passed:
            raise failed(report, f"the export in {out} does not match {checkpoint.path}")
        return

    with staged_folder(out) as staging:
        manifest = export_model(
            checkpoint.model,
            staging,
            camera=checkpoint.camera,
            state_reset_period=checkpoint.state_reset_period,
            opset=opset,
            source={"checkpoint": str(checkpoint.path.resolve()), "epoch": checkpoint.epoch},
        )
        for role, entry in manifest.graphs.items():
            sizes = manifest.export["bytes"]
            files = ", ".join(f"{name} {_format_bytes(sizes[name])}" for name in entry.sha256)
            typer.echo(f"exported {role} graph in {manifest.export['seconds'][role]:.2f} s: {files}")
        if parity_wanted:
            report = parity(staging)
            write_manifest(staging, replace(manifest, parity=report.to_dict()))
            if not report.passed:
                raise failed(report, f"nothing was written to {out}")
    typer.echo(f"wrote {out}")


def main() -> None:
    """The ``vo-export`` console script."""
    app()

"""vo-export: a trained checkpoint -> an ONNX model folder for vo-run, optionally checked for parity."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer

from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.errors import InputError

from .limits import DEFAULT_OPSET, MAX_OPSET, MIN_OPSET, MIN_STEPS, check_opset

app = make_app("Export a DeepVO checkpoint to ONNX and check its parity with PyTorch.")

DEFAULT_CALIBRATION_PAIRS = 24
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
    int8: Annotated[
        bool,
        typer.Option(
            "--int8", help="Quantise the head to int8 behind its accuracy gate (implies --check-parity)."
        ),
    ] = False,
    calibration_pairs: Annotated[
        int, typer.Option("--calibration-pairs", help="Flow fields to calibrate the int8 head on.")
    ] = DEFAULT_CALIBRATION_PAIRS,
) -> None:
    if (data is None) != (sequence is None):
        raise InputError("--data and --sequence go together: a KITTI folder and one of its sequences")
    if steps < MIN_STEPS:
        raise InputError(f"--steps must be at least {MIN_STEPS}, got {steps}")
    if calibration_pairs < 1:
        raise InputError(f"--calibration-pairs must be at least 1, got {calibration_pairs}")
    if int8 and check_only:
        raise InputError("--check-only checks the export in --out as it is (int8 or not); drop --int8")
    parity_wanted = parity_flag or check_only or int8
    _require_export_stack()
    from deepvo.runtime.model.folder import load_manifest
    from deepvo.training.checkpoint import load_checkpoint, resolve_checkpoint

    from .exporter import (
        check_replaceable,
        export_model,
        staged_folder,
        training_intrinsics,
        write_manifest,
    )
    from .parity import ParityError, check_int8_gate, check_parity, read_frames, reset_text, synthetic_frames
    from .quantize import INT8_GATE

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

    # Frames first: bad --data should fail before minutes of export, not after. The int8 gate rolls
    # more steps than parity (a long run's drift), and the int8 head is calibrated on frames the gate
    # does not see: the ones after the gate's frames, or another drive.
    gating = int8 or (check_only and "int8" in load_manifest(out, verify_hashes=False).precision.values())
    rolled = max(steps, INT8_GATE.steps) if gating else steps
    calibration_frames, calibration_source = [], ""
    if not parity_wanted:
        frames, frames_source = [], ""
    elif data is not None:
        count = rolled + 1 + (calibration_pairs + 1 if int8 else 0)
        frames = read_frames(data, sequence, camera=checkpoint.camera, count=count, config=config)
        frames, calibration_frames = frames[: rolled + 1], frames[rolled + 1 :]
        frames_source = f"{data} sequence {sequence} camera {checkpoint.camera}"
        calibration_source = f"{frames_source}, frames {rolled + 1} to {count - 1}"
    else:
        frames = synthetic_frames(count=rolled + 1, config=config, camera=checkpoint.camera)
        frames_source = "synthetic drive (deepvo.runtime.synth)"
        if int8:
            calibration_frames = synthetic_frames(
                count=calibration_pairs + 1, config=config, camera=checkpoint.camera, seed=1
            )
            calibration_source = (
                f"synthetic drive (deepvo.runtime.synth, seed 1), {calibration_pairs + 1} frames"
            )

    def parity(model_dir: Path):
        report = check_parity(
            checkpoint.model,
            model_dir,
            frames=frames[: steps + 1],
            frames_source=frames_source,
            state_reset_period=checkpoint.state_reset_period,
            camera=checkpoint.camera,
        )
        typer.echo(report.table())
        return report

    def quantised_head(folder: Path, manifest):
        """The head graph in int8, calibrated on the calibration frames' flows; -> the manifest that says so."""
        from .parity import torch_flows
        from .quantize import quantize_export

        # The gate runs the folder through the runtime's own session, so the manifest describes the
        # int8 graph before the gate runs; the gate's report is added to it after.
        flows = torch_flows(checkpoint.model, calibration_frames)
        manifest, sizes = quantize_export(
            folder, manifest, flows=flows, calibration_source=calibration_source
        )
        typer.echo(
            f"quantised the head to int8 on {len(flows)} flow fields: "
            + ", ".join(f"{name} {_format_bytes(size)}" for name, size in sizes.items())
        )
        return manifest

    def failed(report, what: str) -> ParityError:
        figures = "; ".join(f.describe() for f in report.failures)
        return ParityError(f"parity failed: {figures}; {what}")

    def int8_gate(model_dir: Path):
        report = check_int8_gate(
            checkpoint.model,
            model_dir,
            frames=frames,
            frames_source=frames_source,
            state_reset_period=checkpoint.state_reset_period,
            camera=checkpoint.camera,
        )
        typer.echo(report.table().replace("parity:", "int8 gate:"))
        return report

    if check_only:
        report = int8_gate(out) if gating else parity(out)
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
            intrinsics=training_intrinsics(
                data=checkpoint.train_config.data,
                sequences=checkpoint.train_config.train_seqs,
                camera=checkpoint.camera,
                config=config,
            ),
        )
        for role, entry in manifest.graphs.items():
            sizes = manifest.export["bytes"]
            files = ", ".join(f"{name} {_format_bytes(sizes[name])}" for name in entry.sha256)
            typer.echo(f"exported {role} graph in {manifest.export['seconds'][role]:.2f} s: {files}")
        if parity_wanted:
            report = parity(staging)
            manifest = replace(manifest, parity=report.to_dict())
            write_manifest(staging, manifest)
            if not report.passed:
                raise failed(report, f"nothing was written to {out}")
        if int8:
            manifest = quantised_head(staging, manifest)
            report = int8_gate(staging)
            manifest.quantization["head"]["gate"] = report.to_dict()
            write_manifest(staging, manifest)
            if not report.passed:
                raise failed(report, f"the int8 head misses its accuracy gate; nothing was written to {out}")
    typer.echo(f"wrote {out}")


def main() -> None:
    """The ``vo-export`` console script."""
    app()

"""Write an exported model folder (the ONNX graphs, their external data and ``manifest.json``) from a
checkpoint, checked against it before it replaces ``--out``: parity, and the int8 head's gate.

The exporter is pinned to TorchScript (``torch.onnx.export(..., dynamo=False)``), tried against
the dynamo exporter on torch 2.14: the dynamo exporter translates at opset 18 and its down-conversion
to 17 produced an invalid graph for RAFT (a ``Split`` keeping opset 18's ``num_outputs``
attribute), and it took about 4x longer. Tracing is exact here because every shape is fixed:
RAFT's iteration loop unrolls to the checkpoint's iteration count and each nn.LSTM layer becomes
one ONNX ``LSTM`` node.
"""

from __future__ import annotations

import platform
import shutil
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime
import torch
import torchvision

from deepvo.runtime.camera.calibration import read_calibration
from deepvo.runtime.camera.intrinsics import CameraIntrinsics
from deepvo.runtime.errors import InputError
from deepvo.runtime.files import read_image
from deepvo.runtime.model.config import ModelConfig
from deepvo.runtime.model.contract import GRAPH_FILES, fallback_intrinsics, graph_metadata
from deepvo.runtime.model.manifest import GraphEntry, Manifest
from deepvo.training.checkpoint import Checkpoint
from deepvo.training.model import DeepVO

from .folder import save_graph, staged_folder, write_manifest
from .graphs import example_inputs, graph_modules
from .limits import DEFAULT_OPSET, CheckOptions, check_opset
from .parity import (
    INT8_GATE,
    ParityError,
    ParityReport,
    check_int8_gate,
    check_parity,
    read_frames,
    synthetic_frames,
    torch_flows,
)
from .quantize import quantize_export

EXPORTER = "torch.onnx.export(dynamo=False)"


def versions() -> dict[str, str]:
    """The library versions that made the graphs, for the manifest."""
    try:
        deepvo_version = metadata.version("deepvo")
    except metadata.PackageNotFoundError:
        deepvo_version = "unknown"
    return {
        "deepvo": deepvo_version,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torchvision": torchvision.__version__,
        "onnx": onnx.__version__,
        "onnxruntime": onnxruntime.__version__,
        "numpy": np.__version__,
    }


def export_graph(
    role: str, model: DeepVO, folder: Path, *, opset: int, state_reset_period: int, split_flow: bool = True
) -> tuple[GraphEntry, dict[str, int]]:
    """Trace one graph into ``folder``; -> its manifest entry and {file: bytes}."""
    module, input_names, output_names = graph_modules(model, split_flow=split_flow)[role]
    file = GRAPH_FILES[role]
    raw_dir = Path(tempfile.mkdtemp(prefix=f".{role}-trace-", dir=folder))
    try:
        with warnings.catch_warnings():
            # Shapes are fixed, so the tracer's "might not generalize" notes do not apply, and
            # the legacy exporter is chosen deliberately (module docstring).
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            # InstanceNorm has no running statistics, so "train=True" computes the same in eval; RAFT
            # builds a scalar with torch.tensor(tensor); the LSTM state is a graph input, as advised.
            warnings.filterwarnings("ignore", message=".*instance_norm.*train=True")
            warnings.filterwarnings("ignore", message="To copy construct from a tensor")
            warnings.filterwarnings(
                "ignore", message="Exporting a model to ONNX with a batch_size other than 1"
            )
            torch.onnx.export(
                module,
                example_inputs(role, model.config),
                str(raw_dir / file),
                input_names=list(input_names),
                output_names=list(output_names),
                opset_version=opset,
                dynamo=False,
                do_constant_folding=True,
            )
        graph = onnx.load(str(raw_dir / file))
    finally:
        shutil.rmtree(raw_dir, ignore_errors=True)
    onnx.helper.set_model_props(graph, graph_metadata(role, model.config, state_reset_period))
    return save_graph(graph, folder, role=role, config=model.config)


def export_model(
    model: DeepVO,
    folder: str | Path,
    *,
    camera: int,
    state_reset_period: int,
    opset: int = DEFAULT_OPSET,
    source: dict[str, Any] | None = None,
    intrinsics: CameraIntrinsics | None = None,
    split_flow: bool = True,
) -> Manifest:
    """Write the graphs and ``manifest.json`` of ``model`` into the existing folder ``folder``.

    ``source`` (e.g. the checkpoint path and epoch) is recorded in the manifest's export info;
    ``intrinsics`` is the training camera at the model's resolution (default: the contract's fallback).
    A RAFT model's flow is written as the encoder and update graphs, or with ``split_flow=False`` as
    the one flow graph of earlier exports (for comparisons: it encodes every frame twice).
    """
    folder = Path(folder)
    check_opset(opset)
    model = model.eval()
    graphs: dict[str, GraphEntry] = {}
    seconds: dict[str, float] = {}
    sizes: dict[str, int] = {}
    for role in graph_modules(model, split_flow=split_flow):
        start = time.perf_counter()
        graphs[role], files = export_graph(
            role, model, folder, opset=opset, state_reset_period=state_reset_period, split_flow=split_flow
        )
        seconds[role] = round(time.perf_counter() - start, 3)
        sizes.update(files)
    manifest = Manifest(
        model=model.config,
        camera=camera,
        state_reset_period=state_reset_period,
        graphs=graphs,
        opset=opset,
        versions=versions(),
        created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        export={"exporter": EXPORTER, "seconds": seconds, "bytes": sizes, "source": source or {}},
        intrinsics=intrinsics,
    )
    write_manifest(folder, manifest)
    return manifest


def training_intrinsics(
    *, data: str | Path, sequences: tuple[str, ...], camera: int, config: ModelConfig
) -> CameraIntrinsics:
    """The training camera at model resolution, from the first training sequence's ``calib.txt``.

    Training resizes each frame whole to the model's size, so K scales per axis. Without the data
    (moved, or a run trained elsewhere) the contract's fallback (KITTI's camera) is used.
    """
    for sequence in sequences[:1]:
        seq_dir = Path(data) / "sequences" / sequence
        images = sorted((seq_dir / f"image_{camera}").glob("*.png"))
        if not ((seq_dir / "calib.txt").is_file() and images):
            break
        first = read_image(images[0])
        if first is None:
            break
        try:
            spec = read_calibration(seq_dir / "calib.txt", camera=camera)
            source = spec.resolve(width=first.shape[1], height=first.shape[0])
        except InputError:
            break
        return source.scaled(width=config.width, height=config.height)
    return fallback_intrinsics(config)


def format_bytes(size: int) -> str:
    return f"{size / 1e6:.1f} MB" if size >= 1e5 else f"{size / 1e3:.1f} kB"


@dataclass(frozen=True)
class CheckFrames:
    """The frames a check rolls and the int8 head's calibration frames, each with where it came from."""

    frames: list[np.ndarray]
    source: str
    calibration: list[np.ndarray]
    calibration_source: str


def check_frames(checkpoint: Checkpoint, options: CheckOptions, *, gated: bool, int8: bool) -> CheckFrames:
    """Frames to check ``checkpoint``'s export on, read before minutes of export so bad ``data`` fails first.

    ``gated``: the int8 gate runs, which rolls more steps than parity (a long run's drift). ``int8``:
    the head is calibrated on frames the gate does not see: those after the gate's, or another drive.
    """
    config, camera = checkpoint.model_config, checkpoint.camera
    rolled = max(options.steps, INT8_GATE.steps) if gated else options.steps
    pairs = options.calibration_pairs
    if options.data is not None:
        count = rolled + 1 + (pairs + 1 if int8 else 0)
        frames = read_frames(options.data, options.sequence, camera=camera, count=count, config=config)
        source = f"{options.data} sequence {options.sequence} camera {camera}"
        calibration_source = f"{source}, frames {rolled + 1} to {count - 1}"
        return CheckFrames(frames[: rolled + 1], source, frames[rolled + 1 :], calibration_source)
    frames = synthetic_frames(count=rolled + 1, config=config, camera=camera)
    source = "synthetic drive (deepvo.runtime.synth)"
    if not int8:
        return CheckFrames(frames, source, [], "")
    calibration = synthetic_frames(count=pairs + 1, config=config, camera=camera, seed=1)
    return CheckFrames(
        frames, source, calibration, f"synthetic drive (deepvo.runtime.synth, seed 1), {pairs + 1} frames"
    )


def _parity(checkpoint: Checkpoint, folder: Path, frames: CheckFrames, *, steps: int, echo) -> ParityReport:
    report = check_parity(
        checkpoint.model,
        folder,
        frames=frames.frames[: steps + 1],
        frames_source=frames.source,
        state_reset_period=checkpoint.state_reset_period,
        camera=checkpoint.camera,
    )
    echo(report.table())
    return report


def _int8_gate(checkpoint: Checkpoint, folder: Path, frames: CheckFrames, *, echo) -> ParityReport:
    report = check_int8_gate(
        checkpoint.model,
        folder,
        frames=frames.frames,
        frames_source=frames.source,
        state_reset_period=checkpoint.state_reset_period,
        camera=checkpoint.camera,
    )
    echo(report.table().replace("parity:", "int8 gate:"))
    return report


def _failed(report: ParityReport, what: str) -> ParityError:
    figures = "; ".join(f.describe() for f in report.failures)
    return ParityError(f"parity failed: {figures}; {what}")


def check_export(
    checkpoint: Checkpoint,
    folder: Path,
    frames: CheckFrames,
    *,
    steps: int,
    gated: bool,
    echo: Callable[[str], None],
) -> None:
    """Check the export in ``folder`` against ``checkpoint`` as it is: its int8 gate if ``gated``, else parity."""
    report = (
        _int8_gate(checkpoint, folder, frames, echo=echo)
        if gated
        else _parity(checkpoint, folder, frames, steps=steps, echo=echo)
    )
    if not report.passed:
        raise _failed(report, f"the export in {folder} does not match {checkpoint.path}")


def export_checkpoint(
    checkpoint: Checkpoint,
    out: Path,
    *,
    opset: int,
    frames: CheckFrames | None,
    steps: int,
    int8: bool,
    echo: Callable[[str], None],
) -> None:
    """Export ``checkpoint`` to ``out``; with ``frames``, check its parity, and with ``int8``, quantise its
    head behind the int8 gate. Nothing is written to ``out`` unless every check passes."""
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
                config=checkpoint.model_config,
            ),
        )
        for role, entry in manifest.graphs.items():
            sizes = manifest.export["bytes"]
            files = ", ".join(f"{name} {format_bytes(sizes[name])}" for name in entry.sha256)
            echo(f"exported {role} graph in {manifest.export['seconds'][role]:.2f} s: {files}")
        if frames is not None:
            report = _parity(checkpoint, staging, frames, steps=steps, echo=echo)
            manifest = replace(manifest, parity=report.to_dict())
            write_manifest(staging, manifest)
            if not report.passed:
                raise _failed(report, f"nothing was written to {out}")
        if int8:
            # The gate runs the folder through the runtime's own session, so the manifest describes the
            # int8 graph before the gate runs; the gate's report is added to it after.
            flows = torch_flows(checkpoint.model, frames.calibration)
            manifest, sizes = quantize_export(
                staging, manifest, flows=flows, calibration_source=frames.calibration_source
            )
            echo(
                f"quantised the head to int8 on {len(flows)} flow fields: "
                + ", ".join(f"{name} {format_bytes(size)}" for name, size in sizes.items())
            )
            report = _int8_gate(checkpoint, staging, frames, echo=echo)
            manifest.quantization["head"]["gate"] = report.to_dict()
            write_manifest(staging, manifest)
            if not report.passed:
                raise _failed(report, f"the int8 head misses its accuracy gate; nothing was written to {out}")

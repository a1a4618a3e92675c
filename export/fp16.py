"""Store an exported model's weights as float16, computed in float32, with parity against its checkpoint.

Every float32 weight of at least ``MIN_ELEMENTS`` values becomes a float16 initializer followed by a
``Cast`` to float32, so the graph file halves while onnxruntime still computes in float32 (it folds
the casts once, when a session is made). The I/O, metadata and manifest fields stay as exported;
the manifest's export info records the storage and its parity report the float16 tolerances.

    python -m deepvo.export.fp16 EXPORT --checkpoint RUN/best.pt --out MODEL [--data DIR --sequence XX]
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated

import numpy as np
import onnx
import typer
from onnx import TensorProto, helper, numpy_helper

from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.errors import ContractError, InputError
from deepvo.runtime.model.contract import HEAD_GRAPH_FILE
from deepvo.runtime.model.folder import load_manifest
from deepvo.training.checkpoint import load_checkpoint

from .folder import save_graph, staged_folder, write_manifest
from .limits import MIN_STEPS, CheckOptions
from .parity import TF32, ParityError, check_parity, read_frames, synthetic_frames

MIN_ELEMENTS = 1024  # smaller tensors (biases, shape constants) stay float32
FLOAT16_MAX = float(np.finfo(np.float16).max)
# float16 keeps 10 mantissa bits (unit roundoff 4.9e-4), as TF32 does, so the parity budget is
# TF32's: 1e-2 relative plus 1e-3 absolute on poses and state. A wrong graph stays far outside it
# (export/parity.py: one head weight scaled by 1% moves h and c by 2e-3 to 6e-3 absolute *per
# weight*, a whole graph of wrong weights by orders more), while float16 rounding of every weight
# moved the shipped model's poses by the figures its manifest records.
FLOAT16_WEIGHTS = {"cpu": TF32, "cuda": TF32}

app = make_app("Store an exported DeepVO model's weights as float16 and check parity with its checkpoint.")


def float16_weights(graph: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    """A copy of ``graph`` with its large float32 initializers stored as float16; -> (graph, count)."""
    out = onnx.ModelProto()
    out.CopyFrom(graph)
    casts, count = [], 0
    for init in out.graph.initializer:
        if init.data_type != TensorProto.FLOAT or int(np.prod(init.dims)) < MIN_ELEMENTS:
            continue
        values = numpy_helper.to_array(init)
        peak = float(np.max(np.abs(values)))
        if not np.isfinite(peak) or peak > FLOAT16_MAX:
            raise ContractError(f"weight {init.name} reaches {peak:g}, beyond float16's {FLOAT16_MAX:g}")
        name = init.name
        init.CopyFrom(numpy_helper.from_array(values.astype(np.float16), f"{name}.float16"))
        casts.append(helper.make_node("Cast", [init.name], [name], to=TensorProto.FLOAT, name=f"{name}.cast"))
        count += 1
    nodes = casts + list(out.graph.node)
    del out.graph.node[:]
    out.graph.node.extend(nodes)
    return out, count


def convert(export_dir: Path, staging: Path) -> int:
    """Write the export's manifest and graphs, the head's weights as float16, into the existing folder ``staging``.

    Returns the number of weights converted.
    """
    manifest = load_manifest(export_dir)
    if manifest.has_flow_graph:
        raise InputError(
            f"{export_dir}: only DIS models (no flow graph) are converted, got flow graphs {sorted(r for r in manifest.graphs if r != 'head')}"
        )
    graph = onnx.load(str(export_dir / HEAD_GRAPH_FILE))  # reads the external data too
    half, count = float16_weights(graph)
    entry, sizes = save_graph(half, staging, role="head", config=manifest.model)
    export = {
        **manifest.export,
        "bytes": sizes,
        "weights": {
            "storage": "float16",
            "compute": "float32",
            "converted": count,
            "min_elements": MIN_ELEMENTS,
        },
    }
    write_manifest(staging, replace(manifest, graphs={"head": entry}, export=export, parity=None))
    return count


@app.command()
@reports_errors("deepvo.export.fp16")
def command(
    export_dir: Annotated[Path, typer.Argument(help="An exported DIS model folder (vo-export --out).")],
    checkpoint_path: Annotated[
        Path, typer.Option("--checkpoint", help="The checkpoint it was exported from.")
    ],
    out: Annotated[Path, typer.Option("--out", help="The float16 model folder to write.")],
    data: Annotated[
        Path | None,
        typer.Option("--data", help="KITTI-layout folder with parity frames (default: synthetic)."),
    ] = None,
    sequence: Annotated[str, typer.Option("--sequence", help="Its sequence to take frames from.")] = "00",
    steps: Annotated[int, typer.Option("--steps", help=f"Frame pairs compared (>= {MIN_STEPS}).")] = 40,
) -> None:
    """Convert, then compare onnxruntime on the float16 folder with PyTorch on the checkpoint."""
    CheckOptions(steps=steps)
    checkpoint = load_checkpoint(checkpoint_path)
    config = checkpoint.model_config
    if data is not None:
        frames = read_frames(data, sequence, camera=checkpoint.camera, count=steps + 1, config=config)
        source = f"{data} sequence {sequence} camera {checkpoint.camera}"
    else:
        frames, source = (
            synthetic_frames(count=steps + 1, config=config, camera=checkpoint.camera),
            "synthetic",
        )
    # Staged: a failed parity check leaves --out as it was.
    with staged_folder(out) as staging:
        count = convert(export_dir, staging)
        report = check_parity(
            checkpoint.model,
            staging,
            frames=frames,
            frames_source=source,
            state_reset_period=checkpoint.state_reset_period,
            camera=checkpoint.camera,
            tolerances=FLOAT16_WEIGHTS,
        )
        manifest = load_manifest(staging)
        parity = {**report.to_dict(), "tolerances": "float16 weights: TF32 budget (export/fp16.py)"}
        write_manifest(staging, replace(manifest, parity=parity))
        typer.echo(report.table())
        size = sum((staging / f).stat().st_size for f in manifest.graphs["head"].sha256)
        if not report.passed:
            figures = "; ".join(f.describe() for f in report.failures)
            raise ParityError(f"float16 parity failed: {figures}; nothing was written to {out}")
    typer.echo(f"wrote {out}: {count} weights as float16, head {size / 2**20:.1f} MiB")


if __name__ == "__main__":
    app()
